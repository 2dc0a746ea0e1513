"""Fall study: the NMPC on references its torque limits cannot follow, without and with
its guards (the reference governor and the terminal hold); writes a markdown table and a
plot of the joint angles against their bounds.

Writes fall_study.md, fall_study.json and fall_study_angles.png into --out and prints the
table. The cases are described in drake_arm/studies/fall_study.py.
"""

import argparse
import sys
from pathlib import Path

from drake_arm.studies.fall_study import FALL_CASES, fall_table_markdown, run_fall_study


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=20.0, help="s per run (default 20)")
    parser.add_argument("--dt", type=float, default=0.01, help="the paper arm's control period, s")
    parser.add_argument("--cases", nargs="+", choices=list(FALL_CASES), help="default: all")
    parser.add_argument("--out", type=Path, default=Path("out/fall_study"))
    args = parser.parse_args(argv)
    records, files = run_fall_study(
        args.out,
        dt=args.dt,
        duration=args.duration,
        cases=args.cases,
        progress=lambda line: print(line, file=sys.stderr),
    )
    print(fall_table_markdown(records))
    print(f"wrote {len(files)} files into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
