"""The fault study: NMPC and PID under each fault, as a table and error plots.

Each case (:data:`FAULT_CASES`) changes the paper's runs at one dt
(:func:`~drake_arm.studies.paper_2020.paper_scenarios`: NMPC and PID with Table 2's
settings) by one fault, for a run of ``duration`` seconds:

- ``none``: no fault, the baseline;
- ``mass +50 %``: model mismatch, the plant's end mass M2 is 1.5 kg, the
  controllers' model keeps 1 kg (a payload; the paper's future work iv);
- ``torque pulses``: +10 N·m at the shoulder for 0.2 s at 0.3·T, −10 N·m at
  the elbow for 0.2 s at 0.6·T, added after the controller;
- ``noise``: Gaussian measurement noise, std 0.005 rad on the angles and
  0.05 rad/s on the velocities, a fresh draw every control sample (seed 1);
- ``sensor dropout``: the measurement is NaN for 0.1 s from 0.45·T;
- ``reference 1.5 rad, unguarded``: amplitudes of 1.5 rad, which the 20 N·m
  limit cannot follow (a fault of the task rather than of the loop), the NMPC
  without its guards (``reference_governor`` and ``terminal_hold`` off);
- ``reference 1.5 rad``: the same with the NMPC's defaults (the reference
  governor at 0.9 and the terminal hold at 0.9, see NmpcConfig).

:func:`run_fault_study` runs every case with both controllers and writes
``fault_study.md`` (the table), ``fault_study.json`` (the metrics records)
and ``fault_study_errors.png`` (|θ_i − θ_ref,i| over time, per case).

Measured (``python diagrams/fault_study.py``: dt = 0.01 s, 10 s, multibody
plant), RMS errors of joints 1 / 2 in rad: no fault, NMPC 0.0011 / 0.0026 and
PID 0.038 / 0.0099. With M2 50 % heavier the NMPC keeps the arm up (0.020 /
0.105) while the PID, saturated with its integrator winding up, falls over
(2.67 / 0.018; |θ1| > π from t = 2.03 s). The PID's stiff gains reject the
torque pulses better (max error 0.12 / 0.021 against the NMPC's 0.12 / 0.32:
the NMPC has no disturbance model or integral action). Noise doubles the NMPC's
errors and leaves the PID's unchanged; the 0.1 s dropout is absorbed by both
(NMPC: its shifted plan for 10 samples, PID: the held torque). Neither follows
the 1.5 rad reference: the unguarded NMPC's arm swings just past θ1 = π between
its prediction nodes at t = 3.78 s, the PID lags by up to 3.7 rad at the
shoulder; the NMPC with its default guards keeps the arm within its bounds
(0.44 / 0.49 RMS; drake_arm/studies/fall_study.py has more such references).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from drake_arm import metrics
from drake_arm.outputs import write_text_atomic
from drake_arm.scenario import (
    ArmSpec,
    FaultSpec,
    Scenario,
    SinusoidSpec,
    TorquePulseSpec,
    default_reference,
)
from drake_arm.studies.paper_2020 import paper_scenarios

NOISE_STD = (0.005, 0.005, 0.05, 0.05)  # rad, rad, rad/s, rad/s
NOISE_SEED = 1


def _mass(duration: float) -> dict:
    return dict(faults=FaultSpec(plant_arm=ArmSpec(M2=1.5)))


def _pulses(duration: float) -> dict:
    pulses = [
        TorquePulseSpec(start=0.3 * duration, duration=0.2, torque=[10.0, 0.0]),
        TorquePulseSpec(start=0.6 * duration, duration=0.2, torque=[0.0, -10.0]),
    ]
    return dict(faults=FaultSpec(torque_pulses=pulses))


def _noise(duration: float) -> dict:
    return dict(faults=FaultSpec(noise_std=list(NOISE_STD)), seed=NOISE_SEED)


def _dropout(duration: float) -> dict:
    return dict(faults=FaultSpec(sensor_dropouts=[[0.45 * duration, 0.1]]))


def _large_reference(duration: float) -> dict:
    reference = default_reference()
    return dict(
        reference=SinusoidSpec(**{**dataclasses.asdict(reference), "amplitude": [1.5, 1.5]})
    )


# The NMPC without its guards (NmpcSpec.reference_governor and terminal_hold, on by
# default): as the paper's, it follows the reference into poses it cannot hold.
UNGUARDED = {"reference_governor": None, "terminal_hold": None}


def _unguarded_reference(duration: float) -> dict:
    return {**_large_reference(duration), "nmpc": UNGUARDED}


# name -> changes of the Scenario for a run of ``duration`` s ("nmpc": of the NMPC's spec).
FAULT_CASES: dict[str, Callable[[float], dict]] = {
    "none": lambda duration: {},
    "mass +50 %": _mass,
    "torque pulses": _pulses,
    "noise": _noise,
    "sensor dropout": _dropout,
    "reference 1.5 rad, unguarded": _unguarded_reference,
    "reference 1.5 rad": _large_reference,
}


def fault_study_scenarios(
    dt: float = 0.01, duration: float = 10.0, *, plant: str = "multibody", cases=None
) -> list[tuple[str, Scenario]]:
    """(case, scenario) for each fault case and controller (NMPC, then PID)."""
    cases = list(FAULT_CASES) if cases is None else list(cases)
    unknown = [case for case in cases if case not in FAULT_CASES]
    if unknown:
        raise ValueError(f"unknown fault case(s) {unknown}: choose from {list(FAULT_CASES)}")
    runs = []
    for case in cases:
        for base in paper_scenarios([dt], duration, plant=plant):
            changes = FAULT_CASES[case](duration)
            nmpc = changes.pop("nmpc", None)
            if nmpc and base.controller.kind == "nmpc":
                changes["controller"] = dataclasses.replace(base.controller, **nmpc)
            slug = case.replace(" ", "_").replace("%", "pct").replace(",", "")
            name = f"{base.controller.kind}_{slug}"
            runs.append((case, dataclasses.replace(base, name=name, **changes)))
    return runs


def _detected(record: dict) -> str:
    """The faults a run's controller detected and handled, as short text."""
    faults = record["faults"]
    labels = [
        ("fallback_samples", "fallback"),
        ("held_samples", "held"),
        ("measurement_faults", "NaN x̂"),
        ("reference_clipped", "ref clipped"),
        ("unfollowable_reference_samples", "ref > τ_max"),
        ("infeasible", "infeasible"),
        ("time_overruns", "overrun"),
    ]
    parts = [f"{label} {faults[key]}" for key, label in labels if faults.get(key)]
    if faults.get("max_consecutive_failures"):
        parts.append(f"max run {faults['max_consecutive_failures']}")
    return ", ".join(parts) if parts else "–"


def _cell(value, digits=4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}"


def fault_table_markdown(rows: Sequence[tuple[str, dict]]) -> str:
    """The fault study's table: one row per (case, controller) metrics record."""
    lines = [
        "| fault | controller | J1 RMS (rad) | J2 RMS (rad) | J1 max (rad) | J2 max (rad) "
        "| max abs τ (N·m) | solver failures | detected and handled (samples) "
        "| left bounds at (s) | run |",
        "| --- " * 11 + "|",
    ]
    for case, record in rows:
        error = record["error"]
        left = record["faults"].get("left_bounds_time")
        run = "completed" if record["completed"] else f"stopped at {record['duration']:.2f} s"
        failures = record["solver_failures"] if record["controller"] == "nmpc" else "–"
        cells = [
            case,
            record["controller"].upper(),
            _cell(error["rms"][0]),
            _cell(error["rms"][1]),
            _cell(error["max"][0]),
            _cell(error["max"][1]),
            _cell(max(record["torque_abs_max"]), 2),
            str(failures),
            _detected(record),
            _cell(left, 2),
            run,
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def fault_error_figure(rows: Sequence[tuple[str, object]]):
    """|θ_i − θ_ref,i| (log scale) over time: a row of axes per case, a column per joint.

    Torque pulses and sensor dropouts are shaded grey.

    ``rows`` are (case, RunResult) pairs, NMPC and PID of each case together.
    """
    from matplotlib.figure import Figure

    from drake_arm.plotting import CONTROLLER_COLORS, CONTROLLER_LABELS

    cases = list(dict.fromkeys(case for case, _ in rows))
    spans = {}  # case -> [(start, end)] of its pulses and dropouts, shaded
    for case, result in rows:
        faults = result.scenario.faults
        spans[case] = [(p.start, p.start + p.duration) for p in faults.torque_pulses] + [
            (start, start + duration) for start, duration in faults.sensor_dropouts
        ]
    figure = Figure(figsize=(11.0, 2.1 * len(cases) + 0.8), layout="constrained")
    axes = figure.subplots(len(cases), 2, sharex=True, squeeze=False)
    for row, case in enumerate(cases):
        for joint in (0, 1):
            ax = axes[row, joint]
            for result_case, result in rows:
                if result_case != case or len(result.t) == 0:
                    continue
                error = np.abs(result.x[:, joint] - result.x_ref[:, joint])
                kind = result.scenario.controller.kind
                ax.semilogy(
                    result.t,
                    np.maximum(error, 1e-7),
                    color=CONTROLLER_COLORS[kind][0],
                    linewidth=1.0,
                    label=CONTROLLER_LABELS[kind],
                )
            for start, end in spans[case]:
                ax.axvspan(start, end, color="0.85", zorder=0)
            ax.set_title(f"{case}: joint {joint + 1}", fontsize=9)
            ax.set_ylabel("|θ − θ_ref| (rad)", fontsize=8)
            ax.grid(True, which="major", alpha=0.3)
            if row == 0 and joint == 0:
                ax.legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    return figure


def run_fault_study(
    out_dir,
    *,
    dt: float = 0.01,
    duration: float = 10.0,
    plant: str = "multibody",
    cases=None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[dict], list[Path]]:
    """Run every fault case with NMPC and PID; write the table, records and the plot."""

    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.plotting import save_png

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results, rows = [], []
    for case, scenario in fault_study_scenarios(dt, duration, plant=plant, cases=cases):
        result = SimulateClosedLoop(scenario)
        record = metrics.metrics_from_run(result)
        record["fault"] = case
        results.append((case, result))
        rows.append((case, record))
        if progress is not None:
            progress(f"{scenario.name}: {result.stopped_reason or 'completed'}")
    table = fault_table_markdown(rows)
    header = (
        f"# Fault study: NMPC and PID at dt = {dt:g} s, {duration:g} s per run, "
        f"{plant} plant\n\nSee drake_arm/studies/fault_study.py for the cases. Errors are "
        "|θ − θ_ref| at the control samples. 'left bounds at' is the first time the "
        "state was outside the controller's bounds (|θ| <= π rad, |θ̇| <= 10 rad/s).\n\n"
    )
    stopped = [(case, r) for case, r in rows if not r["completed"]]
    footer = "".join(f"- {r['name']}: {r['stopped_reason']}\n" for _, r in stopped)
    if footer:
        footer = "\n## Runs that stopped early\n\n" + footer
    files = [
        out_dir / "fault_study.md",
        out_dir / "fault_study.json",
        out_dir / "fault_study_errors.png",
    ]
    write_text_atomic(files[0], header + table + footer)
    metrics.write_metrics_json(files[1], [record for _, record in rows], dt=dt, duration=duration)
    save_png(fault_error_figure(results), files[2], dpi=110)
    return [record for _, record in rows], files
