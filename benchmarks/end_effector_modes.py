"""End-effector tasks, the two ways of tracking them, side by side (issue 16).

For each task it runs two shipped scenarios of the same path with the NMPC:

  ik    joint references from Drake's InverseKinematics along the path (the
        scenario without suffix): the NMPC's usual joint-space cost;
  cost  no IK along the path: the NMPC's cost penalises the point's distance to the
        path (CasADi forward kinematics), a joint-space regulariser (``_cost.yaml``).

Tasks: ``circle`` (the paper's arm, scenarios/two_link_circle*.yaml, 12 s) and
``figure8`` (the iiwa 14, scenarios/iiwa14_figure8*.yaml, 16 s). For each run it
prints the end-effector error (mm: mean, max, RMS, from metrics.json's
``end_effector_error``), whether every bound held (torque violations, the state
leaving its bounds, solver failures), the time to load the scenario (with its reference:
the IK along the path, or of its first point only), and the solve time per sample in
wall-clock ms (mean, p50, p99, max; the first sample, a cold start, left out),
with the ratio of the cost mode's mean and p99 to the IK mode's, measured in the
same process with the same solver: where the IK scenario uses another backend (the
iiwa's fast SQP), it also runs with IPOPT (backend casadi), the cost mode's only one.

    .venv/bin/python benchmarks/end_effector_modes.py                 # both tasks
    .venv/bin/python benchmarks/end_effector_modes.py --tasks circle --duration 6
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drake_arm.diagram import SimulateClosedLoop  # noqa: E402
from drake_arm.metrics import metrics_from_run  # noqa: E402
from drake_arm.scenario import load_scenario  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TASKS = {"circle": "two_link_circle", "figure8": "iiwa14_figure8"}


def _run(path: Path, duration: float | None, backend: str | None = None) -> dict:
    start = time.perf_counter()
    scenario = load_scenario(path)  # builds the reference once (the IK, cached)
    build = time.perf_counter() - start
    if duration is not None:
        scenario = dataclasses.replace(scenario, duration=duration)
    if backend is not None:
        controller = dataclasses.replace(scenario.controller, backend=backend)
        scenario = dataclasses.replace(scenario, controller=controller,
                                       name=f"{scenario.name} ({backend})")  # fmt: skip
    result = SimulateClosedLoop(scenario)
    record = metrics_from_run(result)
    solve = result.stat("solve_time")[1:] * 1e3  # ms, the cold first sample left out
    return {
        "name": scenario.name,
        "ee": record["end_effector_error"],
        "bounds_held": record["torque_violations"] == 0
        and record["faults"]["left_bounds_time"] is None
        and record["solver_failures"] == 0
        and record["completed"],
        "build": build,
        "solve": solve,
    }


def _stats(values: np.ndarray) -> tuple[float, float, float, float]:
    return (
        float(np.mean(values)),
        float(np.percentile(values, 50)),
        float(np.percentile(values, 99)),
        float(np.max(values)),
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--tasks", nargs="+", choices=list(TASKS), default=list(TASKS))
    parser.add_argument("--duration", type=float, help="s per run (default: the scenario's)")
    args = parser.parse_args(argv)
    print(
        f"{'run':<24} {'EE mean':>8} {'EE max':>8} {'EE RMS':>8}  bounds  {'load s':>7}  "
        f"{'solve mean':>10} {'p50':>6} {'p99':>6} {'max':>6}  (mm, ms)"
    )
    for task in args.tasks:
        ik_file = REPO / "scenarios" / f"{TASKS[task]}.yaml"
        runs = [_run(ik_file, args.duration)]
        if load_scenario(ik_file).controller.backend != "casadi":  # the cost mode's solver too
            runs.append(_run(ik_file, args.duration, backend="casadi"))
        runs.append(_run(REPO / "scenarios" / f"{TASKS[task]}_cost.yaml", args.duration))
        for run in runs:
            ee = {key: 1e3 * value for key, value in run["ee"].items()}
            mean, p50, p99, peak = _stats(run["solve"])
            print(
                f"{run['name']:<24} {ee['mean']:8.3f} {ee['max']:8.3f} {ee['rms']:8.3f}  "
                f"{'held' if run['bounds_held'] else 'NOT':>6}  {run['build']:7.2f}  "
                f"{mean:10.2f} {p50:6.2f} {p99:6.2f} {peak:6.2f}"
            )
        ik, cost = _stats(runs[-2]["solve"]), _stats(runs[-1]["solve"])  # both IPOPT
        print(f"  {task}: solve time cost / ik (both IPOPT): mean {cost[0] / ik[0]:.2f}x, p99 "
              f"{cost[2] / ik[2]:.2f}x")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
