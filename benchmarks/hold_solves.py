"""The terminal hold's samples: the fast backend's hold SQP against IPOPT, in one run.

Every guarded case of the fall study (``drake_arm/studies/fall_study.py``: references
that need more torque than the limit, where NmpcConfig.terminal_hold acts) is simulated
with each solver, round robin over ``--repeats``:

  ipopt      the casadi backend (IPOPT on the hold's NLP): the reference
  fast       the fast backend with its defaults (SqpOptions.hold_solver = "sqp": the
             Gauss-Newton SQP on the hold's NLP, IPOPT only for a rejected answer)
  compiled   the compiled backend with its defaults (the same hold SQP on hold samples,
             its compiled step on the others)

For the hold samples (those whose reference needs more than the limit: the statistics'
``torque_reference_excess`` > 0) and for all samples, it prints the solve time's mean,
p50, p99 and max (ms), the ratio of each to IPOPT's (same run), the fallbacks to
IPOPT, the failures, the run's wall time and the largest |x − x_ipopt| (rad, rad/s) of
each over the run.

    .venv/bin/python benchmarks/hold_solves.py [--duration 10] [--dt 0.01] [--repeats 1]
        [--cases "paper 1.5 rad" ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drake_arm.diagram import SimulateClosedLoop  # noqa: E402
from drake_arm.studies.fall_study import FALL_CASES, fall_study_scenarios  # noqa: E402

SOLVERS = ("ipopt", "fast", "compiled")
BACKENDS = {"ipopt": "casadi", "fast": "fast", "compiled": "compiled"}


def summary_ms(times) -> np.ndarray:
    times = np.asarray(times, dtype=float)
    if times.size == 0:
        return np.full(4, np.nan)
    return 1e3 * np.array([times.mean(), *np.percentile(times, [50, 99]), times.max()])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=10.0)
    parser.add_argument("--dt", type=float, default=0.01)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--cases", nargs="+", default=list(FALL_CASES), choices=list(FALL_CASES))
    args = parser.parse_args(argv)
    print(
        f"load average {os.getloadavg()[0]:.2f}; {args.duration:g} s per run at dt = "
        f"{args.dt:g} s (the 3-DOF case at its own 0.05 s), {args.repeats} repeat(s)"
    )
    for case, guard, scenario in fall_study_scenarios(args.dt, args.duration, cases=args.cases):
        if guard != "guarded":
            continue
        runs = {solver: [] for solver in SOLVERS}
        for _ in range(args.repeats):
            for solver in SOLVERS:  # round robin: the machine's load shared alike
                controller = dataclasses.replace(scenario.controller, backend=BACKENDS[solver])
                run = dataclasses.replace(scenario, controller=controller)
                SimulateClosedLoop(dataclasses.replace(run, duration=2 * run.dt))  # build
                start = time.perf_counter()
                result = SimulateClosedLoop(run)
                runs[solver].append((result, time.perf_counter() - start))
        print(f"\n{case} (guarded)")
        print(f"  {'solver':6} {'samples':8} {'mean':>8} {'p50':>8} {'p99':>8} {'max':>8}  (ms)"
              f"   ratio p50 / p99   fallbacks  failures  wall (s)")  # fmt: skip
        reference = None
        for solver in SOLVERS:
            results = runs[solver]
            solve = np.concatenate([r.stat("solve_time")[1:] for r, _ in results])
            holds = np.concatenate([r.stat("torque_reference_excess")[1:] > 0 for r, _ in results])
            fallbacks = sum(int(r.stat("backend_fallbacks")[-1]) for r, _ in results)
            failures = sum(int(r.stat("failures")[-1]) for r, _ in results)
            wall = np.mean([w for _, w in results])
            for label, mask in (("hold", holds), ("all", np.ones_like(holds))):
                row = summary_ms(solve[mask])
                if solver == "ipopt":
                    reference = reference or {}
                    reference[label] = row
                    ratio = ""
                else:
                    base = reference[label]
                    ratio = f"{row[1] / base[1]:.3f} / {row[2] / base[2]:.3f}"
                print(f"  {solver:6} {label:5}{int(mask.sum()):>4}  "
                      + " ".join(f"{v:8.3f}" for v in row)
                      + f"   {ratio:>15}   {fallbacks:>9}  {failures:>8}  {wall:8.2f}")  # fmt: skip
        x_ipopt = runs["ipopt"][0][0].x
        gaps = ", ".join(
            f"{solver} {np.max(np.abs(runs[solver][0][0].x - x_ipopt)):.3g}"
            for solver in SOLVERS[1:]
        )
        completed = all(r.completed for solver in SOLVERS for r, _ in runs[solver])
        print(f"  max |x - x_ipopt|: {gaps}; every run completed within its bounds: {completed}")


if __name__ == "__main__":
    main()
