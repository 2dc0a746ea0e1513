"""Fault study: NMPC and PID under model mismatch, torque pulses, noise, a sensor dropout
and an unfollowable reference; writes a markdown table and plots of the tracking error.

Writes fault_study.md, fault_study.json and fault_study_errors.png into --out
and prints the table. The cases are described in drake_arm/studies/fault_study.py.
"""

import argparse
import sys
from pathlib import Path

from drake_arm.scenario import PLANTS
from drake_arm.studies.fault_study import FAULT_CASES, fault_table_markdown, run_fault_study


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--duration", type=float, default=10.0, help="s per run (default 10)")
    parser.add_argument("--dt", type=float, default=0.01, help="control period, s")
    parser.add_argument("--plant", choices=PLANTS, default="multibody")
    parser.add_argument("--cases", nargs="+", choices=list(FAULT_CASES), help="default: all")
    parser.add_argument("--out", type=Path, default=Path("out/fault_study"))
    args = parser.parse_args(argv)
    records, files = run_fault_study(
        args.out,
        dt=args.dt,
        duration=args.duration,
        plant=args.plant,
        cases=args.cases,
        progress=lambda line: print(line, file=sys.stderr),
    )
    print(fault_table_markdown([(record["fault"], record) for record in records]))
    print(f"wrote {len(files)} files into {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
