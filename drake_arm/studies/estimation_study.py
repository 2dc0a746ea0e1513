"""The estimation study: the NMPC with an extended Kalman filter (and its disturbance
estimate: offset-free MPC) against the NMPC that reads the state, and the PID, per fault.

Each case changes the paper's runs at one dt (Table 2's settings,
:func:`~drake_arm.studies.paper_2020.paper_scenarios`) by one fault; each is run with:

- ``NMPC``: the measured state, as the paper (and `drake-arm compare`);
- ``NMPC + EKF``: encoders only (``estimator: {measurement: position}``), the
  velocities from the filter (in ``payload picked up``, adaptive: the filter also
  estimates the payload's mass, ``payload_body: link2``, and the NMPC predicts with it);
- ``offset-free NMPC``: encoders and the filter's input-disturbance torque in the
  NMPC's prediction (``estimator: {measurement: position, disturbance: true}``);
- ``PID``: the paper's PID on the measured state.

Cases: ``encoders`` (0.5 mrad encoder noise, no mismatch), ``mass +50 %`` (the
plant's M2 is 1.5 kg, the model's 1 kg) and ``torque pulses`` (+10 N·m at the
shoulder at 0.3·T and −10 N·m at the elbow at 0.6·T, 0.2 s each) and ``payload
picked up`` (0.3 kg at the forearm's tip from T/2 on).

:func:`run_estimation_study` writes ``estimation_study.md`` (the table),
``estimation_study.json`` (the metrics records) and ``estimation_study.png``
(estimate against truth with ±2σ bands and the disturbance estimate, for the
offset-free NMPC under the heavier forearm) and ``estimation_study_mass.png``
(the adaptive mass estimate against the plant's step).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np

from drake_arm import metrics
from drake_arm.outputs import write_text_atomic
from drake_arm.scenario import (
    ArmSpec,
    EstimatorSpec,
    FaultSpec,
    PayloadStepSpec,
    TorquePulseSpec,
)
from drake_arm.studies.paper_2020 import paper_scenarios

ENCODER_STD = 5e-4  # rad


def _encoders(duration: float) -> FaultSpec:
    return FaultSpec(noise_std=[ENCODER_STD, ENCODER_STD, 0.0, 0.0])


def _mass(duration: float) -> FaultSpec:
    return FaultSpec(plant_arm=ArmSpec(M2=1.5))


def _pulses(duration: float) -> FaultSpec:
    return FaultSpec(
        torque_pulses=[
            TorquePulseSpec(start=0.3 * duration, duration=0.2, torque=[10.0, 0.0]),
            TorquePulseSpec(start=0.6 * duration, duration=0.2, torque=[0.0, -10.0]),
        ]
    )


TIP = [0.0, 0.0, 1.0]  # m: the forearm's tip in link2's frame
PAYLOAD_MASS = 0.3  # kg


def _pick_up(duration: float) -> FaultSpec:
    step = PayloadStepSpec(time=0.5 * duration, body="link2", mass=PAYLOAD_MASS, position=TIP)
    return FaultSpec(payload_steps=[step])


ESTIMATION_CASES: dict[str, Callable[[float], FaultSpec]] = {
    "encoders": _encoders,
    "mass +50 %": _mass,
    "torque pulses": _pulses,
    "payload picked up": _pick_up,
}
CONTROLLERS = {
    "NMPC": None,
    "NMPC + EKF": EstimatorSpec(measurement="position"),
    "offset-free NMPC": EstimatorSpec(measurement="position", disturbance=True),
    "PID": None,
}


def estimation_study_scenarios(dt: float = 0.01, duration: float = 10.0, cases=None):
    """(case, controller label, scenario) for each case and controller."""
    cases = list(ESTIMATION_CASES) if cases is None else list(cases)
    unknown = [case for case in cases if case not in ESTIMATION_CASES]
    if unknown:
        raise ValueError(f"unknown case(s) {unknown}: choose from {list(ESTIMATION_CASES)}")
    nmpc, pid = paper_scenarios([dt], duration)
    runs = []
    for case in cases:
        faults = ESTIMATION_CASES[case](duration)
        for label, estimator in CONTROLLERS.items():
            base = pid if label == "PID" else nmpc
            if case == "payload picked up" and label == "NMPC + EKF":
                # Adaptive: the filter also estimates the payload's mass at the tip.
                estimator = dataclasses.replace(
                    estimator, payload_body="link2", payload_position=list(TIP)
                )
            slug = f"{label}_{case}".replace(" ", "_").replace("%", "pct").replace("+", "")
            scenario = dataclasses.replace(
                base, name=slug.lower(), faults=faults, estimator=estimator
            )
            runs.append((case, label, scenario))
    return runs


def _cell(value, digits=4) -> str:
    return "–" if value is None else f"{value:.{digits}g}"


def estimation_table_markdown(rows) -> str:
    """One row per (case, controller): RMS and max error per joint, estimation RMS,
    the final disturbance estimate and whether the run completed."""
    lines = [
        "| case | controller | RMS θ1 (mrad) | RMS θ2 (mrad) | max θ1 (mrad) | max θ2 (mrad) "
        "| estimate RMS θ / θ̇ (mrad, mrad/s) | d̂ at the end (N·m) | completed |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for case, label, record in rows:
        rms = [1e3 * v for v in record["error"]["rms"]]
        peak = [1e3 * v for v in record["error"]["max"]]
        estimate = record.get("estimation_error")
        if estimate is None:
            est_cell, d_cell = "–", "–"
        else:
            n = len(rms)
            e = [1e3 * v for v in estimate["rms"]]
            est_cell = f"{max(e[:n]):.3g} / {max(e[n:]):.3g}"
            d_cell = ", ".join(f"{v:.3g}" for v in estimate["final_disturbance"])
        lines.append(
            f"| {case} | {label} | {_cell(rms[0])} | {_cell(rms[1])} | {_cell(peak[0])} "
            f"| {_cell(peak[1])} | {est_cell} | {d_cell} | "
            f"{'yes' if record['completed'] else 'no'} |"
        )
    return "\n".join(lines) + "\n"


def estimate_figure(result):
    """Estimate against truth per state entry with ±2σ bands, and the disturbance estimate."""
    from matplotlib.figure import Figure

    n = result.u.shape[1]
    figure = Figure(figsize=(11, 2.2 * (n + 1)), layout="constrained")
    axes = figure.subplots(n + 1, 2, squeeze=False)
    sigma = np.sqrt(np.maximum(result.variance, 0.0))
    names = [f"θ{i + 1} (rad)" for i in range(n)] + [f"θ̇{i + 1} (rad/s)" for i in range(n)]
    for entry in range(2 * n):
        ax = axes[entry % n][entry // n]
        truth, estimate = result.x[:, entry], result.x_hat[:, entry]
        ax.plot(result.t, truth, color="black", lw=1.0, label="truth")
        ax.plot(result.t, estimate, color="tab:blue", lw=0.8, ls="--", label="estimate")
        band = 2 * sigma[:, entry]
        ax.fill_between(result.t, estimate - band, estimate + band, color="tab:blue", alpha=0.2)
        ax.set_ylabel(names[entry])
        if entry == 0:
            ax.legend(fontsize=8)
    ax = axes[n][0]
    for i in range(n):
        ax.plot(result.t, result.d_hat[:, i], label=f"d̂{i + 1}")
        if result.variance.shape[1] == 3 * n:
            band = 2 * sigma[:, 2 * n + i]
            ax.fill_between(
                result.t, result.d_hat[:, i] - band, result.d_hat[:, i] + band, alpha=0.2
            )
    ax.set_ylabel("disturbance (N·m)")
    ax.legend(fontsize=8)
    ax = axes[n][1]
    ax.semilogy(result.t, np.abs(result.x_hat[:, :n] - result.x[:, :n]) + 1e-12)
    ax.set_ylabel("|θ̂ − θ| (rad)")
    for ax in axes[-1]:
        ax.set_xlabel("t (s)")
    figure.suptitle(f"{result.name}: estimate vs truth (±2σ)")
    return figure


def mass_figure(result, true_mass: float, step_time: float):
    """The payload mass estimate against the plant's (a step at ``step_time``), ±2σ."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(8, 3.2), layout="constrained")
    ax = figure.subplots()
    sigma = np.sqrt(np.maximum(result.variance[:, -1], 0.0))
    ax.plot(result.t, np.where(result.t >= step_time, true_mass, 0.0), color="black", label="plant")
    ax.plot(result.t, result.mass_hat, color="tab:blue", ls="--", label="estimate")
    ax.fill_between(
        result.t, result.mass_hat - 2 * sigma, result.mass_hat + 2 * sigma, alpha=0.2
    )
    ax.axhspan(0.9 * true_mass, 1.1 * true_mass, color="tab:green", alpha=0.1, label="±10 %")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("payload mass (kg)")
    ax.legend(fontsize=8)
    ax.set_title(f"{result.name}: adaptive payload estimate")
    return figure


def convergence_time(result, true_mass: float, step_time: float, tolerance=0.1):
    """s after the step until the estimate is within ``tolerance`` of the mass for good."""
    outside = np.abs(result.mass_hat - true_mass) > tolerance * true_mass
    after = result.t >= step_time
    late = np.flatnonzero(outside & after)
    if late.size and late[-1] == len(result.t) - 1:
        return None  # not there at the end
    last = result.t[late[-1] + 1] if late.size else step_time
    return float(last - step_time)


def run_estimation_study(
    out_dir,
    *,
    dt: float = 0.01,
    duration: float = 10.0,
    cases=None,
    progress: Callable[[str], None] | None = None,
) -> tuple[list[dict], list[Path]]:
    """Run every case with every controller; write the table, the records and the plot."""
    from drake_arm.diagram import SimulateClosedLoop

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, shown, adaptive = [], None, None
    for case, label, scenario in estimation_study_scenarios(dt, duration, cases):
        result = SimulateClosedLoop(scenario)
        record = metrics.metrics_from_run(result)
        record.update(case=case, controller_label=label)
        if scenario.estimator is not None and scenario.estimator.payload_body is not None:
            adaptive = result
            record["payload_mass_final"] = float(result.mass_hat[-1])
            record["payload_convergence_time"] = convergence_time(
                result, PAYLOAD_MASS, 0.5 * duration
            )
        rows.append((case, label, record))
        if result.has_estimator and (shown is None or case == "mass +50 %"):
            if shown is None or label == "offset-free NMPC":
                shown = result
        if progress is not None:
            progress(f"{scenario.name}: {result.stopped_reason or 'completed'}")
    header = (
        f"# Estimation study: the paper's arm at dt = {dt:g} s, {duration:g} s per run\n\n"
        "See drake_arm/studies/estimation_study.py for the cases and controllers. Errors "
        "are |θ − θ_ref| at the control samples; the estimate's error is against the "
        "plant's true state.\n\n"
    )
    files = [
        out_dir / "estimation_study.md",
        out_dir / "estimation_study.json",
        out_dir / "estimation_study.png",
    ]
    footer = ""
    for _, _, record in rows:
        if "payload_convergence_time" in record:
            took = record["payload_convergence_time"]
            footer += (
                f"\nAdaptive ({record['controller_label']}, {record['case']}): the payload's "
                f"mass estimate ends at {record['payload_mass_final']:.4g} kg (plant "
                f"{PAYLOAD_MASS:g} kg from t = {0.5 * duration:g} s), within 10 % "
                + ("never" if took is None else f"{took:.3g} s after the step")
                + ".\n"
            )
    write_text_atomic(files[0], header + estimation_table_markdown(rows) + footer)
    metrics.write_metrics_json(files[1], [r for _, _, r in rows], dt=dt, duration=duration)
    if shown is not None:
        save_png(estimate_figure(shown), files[2])
    else:
        files.pop()
    if adaptive is not None:
        files.append(out_dir / "estimation_study_mass.png")
        save_png(mass_figure(adaptive, PAYLOAD_MASS, 0.5 * duration), files[-1])
    return [r for _, _, r in rows], files


def save_png(figure, path) -> Path:
    """Write ``figure`` as a PNG at this study's 100 dpi (:func:`drake_arm.plotting.save_png`)."""
    from drake_arm.plotting import save_png as save

    return save(figure, path, dpi=100)


__all__ = [
    "ESTIMATION_CASES",
    "estimation_study_scenarios",
    "estimation_table_markdown",
    "run_estimation_study",
]
