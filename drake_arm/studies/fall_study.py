"""The fall study: references the torque limits cannot follow, with and without the guards.

Each case is a reference that needs more torque than the limit, all the time or for a
moment, on the paper's arm or the 3-DOF arm; each runs twice with the NMPC (the
MultibodyPlant arm, the scenario's settings otherwise):

- ``unguarded``: ``reference_governor: null, terminal_hold: null`` (the NMPC as in the
  paper: it follows the reference into poses it cannot hold);
- ``guarded``: the defaults (``reference_governor: 0.9``, ``terminal_hold: 0.9``: the
  reference scaled towards its centre where it needs more than 90 % of the limit, and on
  the samples whose reference needs more than the limit the plan ends at rest at a pose
  held within 90 % of it; see NmpcConfig).

The cases (:data:`FALL_CASES`):

- ``paper 1.5 rad``: the paper's arm (Table 2 settings) on sinusoids of 1.5 rad at the
  default 0.8 / 1.3 rad/s: holding θ1 near ±1.5 rad needs ~29 N·m of the 20;
- ``paper fast``: 1.0 / 1.2 rad at 1.5 / 2.0 rad/s, which needs more than the limit only
  around its peaks;
- ``paper beyond``: a fixed pose θ1 = 1.0 rad, θ2 = 0 (holding it needs 24.8 N·m), reached
  by a 0.5 rad sinusoid around it;
- ``3-DOF weak shoulder``: the 3-DOF arm of scenarios/three_link_arm.yaml with the
  shoulder's torque limit cut from 30 to 8 N·m (its gravity torque reaches 11.2 N·m), on a
  1.0 rad shoulder sinusoid.

:func:`run_fall_study` writes ``fall_study.md`` (the table), ``fall_study.json`` (the
metrics records) and ``fall_study_angles.png`` (θ_i over time with the bounds), and
returns the records.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from drake_arm import metrics
from drake_arm.outputs import write_text_atomic
from drake_arm.scenario import NmpcSpec, Scenario, SinusoidSpec, default_reference
from drake_arm.studies.fault_study import UNGUARDED, _cell
from drake_arm.studies.paper_2020 import paper_scenarios

GUARDS = {"unguarded": UNGUARDED, "guarded": {}}


def _paper(dt: float, duration: float, **reference) -> Scenario:
    base = next(s for s in paper_scenarios([dt], duration) if s.controller.kind == "nmpc")
    sinusoid = SinusoidSpec(**{**dataclasses.asdict(default_reference()), **reference})
    return dataclasses.replace(base, reference=sinusoid)


def _three_link(dt: float, duration: float) -> Scenario:
    # scenarios/three_link_arm.yaml's NMPC and reference, the shoulder's limit and
    # amplitude changed.
    controller = NmpcSpec(
        horizon=10,
        dt=0.05,
        Q=[100.0] * 3 + [1.0] * 3,
        R=[1e-3] * 3,
        torque_limit=[15.0, 8.0, 10.0],
    )
    reference = SinusoidSpec(
        offset=[0.0, 0.4, 0.6],
        amplitude=[0.6, 0.8, 0.4],
        frequency=[0.5, 0.7, 0.9],
        phase=[0.0, 0.0, 0.0],
    )
    return Scenario(
        name="three_link_nmpc",
        model="package://drake_arm/three_link_arm.urdf",
        controller=controller,
        reference=reference,
        duration=duration,
    )


# name -> (dt, duration) -> the case's scenario (the guards as the scenario's defaults).
FALL_CASES: dict[str, Callable[[float, float], Scenario]] = {
    "paper 1.5 rad": lambda dt, T: _paper(dt, T, amplitude=[1.5, 1.5]),
    "paper fast": lambda dt, T: _paper(dt, T, amplitude=[1.0, 1.2], frequency=[1.5, 2.0]),
    "paper beyond": lambda dt, T: _paper(dt, T, offset=[1.0, 0.0], amplitude=[0.5, 0.0]),
    "3-DOF weak shoulder": _three_link,
}


def fall_study_scenarios(
    dt: float = 0.01, duration: float = 20.0, *, cases=None
) -> list[tuple[str, str, Scenario]]:
    """(case, guard, scenario) for each case, unguarded then guarded. ``dt`` is the paper
    arm's control period (the 3-DOF arm keeps its scenario's 0.05 s)."""
    cases = list(FALL_CASES) if cases is None else list(cases)
    unknown = [case for case in cases if case not in FALL_CASES]
    if unknown:
        raise ValueError(f"unknown fall case(s) {unknown}: choose from {list(FALL_CASES)}")
    runs = []
    for case in cases:
        base = FALL_CASES[case](dt, duration)
        for guard, changes in GUARDS.items():
            controller = dataclasses.replace(base.controller, **changes)
            slug = case.replace(" ", "_").replace(".", "p").replace("-", "")
            name = f"nmpc_{slug}_{guard}"
            runs.append((case, guard, dataclasses.replace(base, name=name, controller=controller)))
    return runs


def fall_table_markdown(records: Sequence[dict]) -> str:
    """One row per (case, guard) metrics record."""
    lines = [
        "| case | NMPC | RMS error per joint (rad) | max abs θ per joint (rad) "
        "| samples beyond τ_max | solver failures | solve p50 / p99 (ms) | left bounds |",
        "| --- " * 8 + "|",
    ]
    for record in records:
        faults = record["faults"]
        left = faults.get("left_bounds_time")
        left_text = "–" if left is None else f"{left:.2f} s: {faults['left_bounds']}"
        if not record["completed"]:
            left_text += f" (stopped at {record['duration']:.2f} s)"
        timing = record.get("solve_time") or {}
        solve = (
            f"{1e3 * timing['p50']:.1f} / {1e3 * timing['p99']:.1f}" if timing else "–"
        )
        cells = [
            record["fall_case"],
            record["guard"],
            ", ".join(_cell(v, 3) for v in record["error"]["rms"]),
            ", ".join(_cell(v, 2) for v in record["angle_abs_max"]),
            str(faults["unfollowable_reference_samples"]),
            str(record["solver_failures"]),
            solve,
            left_text,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def fall_angle_figure(rows: Sequence[tuple[str, str, object]]):
    """θ_i(t) of each case (a row of axes per case, a column per joint): the reference,
    the unguarded and the guarded NMPC, and the angle bounds."""
    from matplotlib.figure import Figure

    cases = list(dict.fromkeys(case for case, _, _ in rows))
    joints = max(result.x.shape[1] // 2 for _, _, result in rows)
    figure = Figure(figsize=(3.6 * joints + 1.0, 2.1 * len(cases) + 0.8), layout="constrained")
    axes = figure.subplots(len(cases), joints, sharex=False, squeeze=False)
    colors = {"unguarded": "tab:red", "guarded": "tab:blue"}
    for row, case in enumerate(cases):
        for joint in range(joints):
            ax = axes[row, joint]
            if all(r.x.shape[1] // 2 <= joint for c, _, r in rows if c == case):
                ax.set_visible(False)  # an arm with fewer joints than the widest
                continue
            ax.set_title(f"{case}: joint {joint + 1}", fontsize=9)
            for result_case, guard, result in rows:
                n = result.x.shape[1] // 2
                if result_case != case or joint >= n or len(result.t) == 0:
                    continue
                if guard == "guarded":
                    ax.plot(result.t, result.x_ref[:, joint], color="0.5", lw=0.8, ls="--",
                            label="reference")
                    config = result.scenario.controller_config()
                    for bound in (config.position_lower[joint], config.position_upper[joint]):
                        if math.isfinite(bound):
                            ax.axhline(bound, color="k", lw=0.6, ls=":")
                ax.plot(result.t, result.x[:, joint], color=colors[guard], lw=1.0, label=guard)
            ax.set_ylabel("θ (rad)", fontsize=8)
            ax.grid(True, alpha=0.3)
            if row == 0 and joint == 0:
                ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    return figure


def run_fall_study(
    out_dir,
    *,
    dt: float = 0.01,
    duration: float = 20.0,
    cases=None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[dict], list[Path]]:
    """Run every case unguarded and guarded; write the table, the records and the plot."""
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.studies.estimation_study import save_png

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    records, rows = [], []
    for case, guard, scenario in fall_study_scenarios(dt, duration, cases=cases):
        result = SimulateClosedLoop(scenario)
        record = metrics.metrics_from_run(result)
        n = result.x.shape[1] // 2
        record["fall_case"], record["guard"] = case, guard
        record["angle_abs_max"] = np.abs(result.x[:, :n]).max(axis=0).tolist()
        records.append(record)
        rows.append((case, guard, result))
        if progress is not None:
            left = record["faults"]["left_bounds_time"]
            state = "in bounds" if left is None else f"left its bounds at {left:.2f} s"
            progress(f"{case}, {guard}: {state}")
    table = fall_table_markdown(records)
    header = (
        f"# Fall study: the NMPC on references beyond its torque limits, dt = {dt:g} s "
        f"(3-DOF arm: 0.05 s), {duration:g} s per run\n\n"
        "See drake_arm/studies/fall_study.py for the cases.\n\n"
    )
    files = [
        write_text_atomic(out_dir / "fall_study.md", header + table),
        metrics.write_metrics_json(out_dir / "fall_study.json", records),
        save_png(fall_angle_figure(rows), out_dir / "fall_study_angles.png"),
    ]
    return records, files
