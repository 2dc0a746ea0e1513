"""The paper's comparison: NMPC vs PID at dt = 0.01 s and 0.1 s, 50 s each (Table 2, Figs. 3-7).

Writes metrics.json, table.md, the plots, replay.html and the diagram picture
into --out and prints the Table-2 layout. Same as `drake-arm compare`.
"""

import argparse
import sys
from pathlib import Path

from drake_arm.cli import run_comparison
from drake_arm.controllers.ocp import BACKENDS
from drake_arm.metrics import print_table


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=50.0, help="s per run (default 50)")
    parser.add_argument("--dt", type=float, nargs="+", default=[0.01, 0.1], help="s")
    parser.add_argument("--backend", choices=BACKENDS, default="casadi")
    parser.add_argument("--out", type=Path, default=Path("out/paper_comparison"))
    args = parser.parse_args(argv)
    records, files = run_comparison(
        args.out, dt_values=args.dt, duration=args.duration, backend=args.backend
    )
    print(print_table(records))
    print(f"wrote {len(files)} files into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
