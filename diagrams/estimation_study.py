"""Estimation study: the NMPC with encoders and an extended Kalman filter (and the
filter's disturbance torque in its prediction: offset-free) against the NMPC that reads
the state and the PID, under encoder noise, a 50 % heavier forearm and torque pulses.

Writes estimation_study.md, estimation_study.json and estimation_study.png into --out
and prints the table. The cases are described in drake_arm/studies/estimation_study.py.
"""

import argparse
import sys
from pathlib import Path

from drake_arm.studies.estimation_study import (
    ESTIMATION_CASES,
    estimation_table_markdown,
    run_estimation_study,
)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=10.0, help="s per run (default 10)")
    parser.add_argument("--dt", type=float, default=0.01, help="control period, s")
    parser.add_argument("--cases", nargs="+", choices=list(ESTIMATION_CASES), help="default: all")
    parser.add_argument("--out", type=Path, default=Path("out/estimation_study"))
    args = parser.parse_args(argv)
    records, files = run_estimation_study(
        args.out,
        dt=args.dt,
        duration=args.duration,
        cases=args.cases,
        progress=lambda line: print(line, file=sys.stderr),
    )
    rows = [(r["case"], r["controller_label"], r) for r in records]
    print(estimation_table_markdown(rows))
    print(f"wrote {len(files)} files into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
