"""Figures of merit of closed-loop runs, the ``metrics.json`` layout, Table-2 tables.

Per joint i, over the K control samples t_k of a run, with e_i,k = θ_i(t_k) − θ_ref,i(t_k)
(the paper's Table 2):

    mean_i = (1/K) Σ_k |e_i,k|,   max_i = max_k |e_i,k|,   rms_i = sqrt((1/K) Σ_k e_i,k²)

Torque: the largest |τ_i| applied, and the samples where |τ_i| exceeds the
limit by more than :data:`TORQUE_TOLERANCE` (count of (sample, joint) pairs
and the largest excess). Solve time (NMPC only): mean, median, 99th
percentile, max over all solves, s. Solver failures: the solves whose
``success`` statistic is 0. Faults (:func:`fault_summary`): what the
controllers detected and handled (counts of samples), and when the state
first left the controller's bounds.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

TORQUE_TOLERANCE = 1e-6  # N·m; a torque within this of the limit is not a violation
METRICS_VERSION = 1


def tracking_errors(x: np.ndarray, x_ref: np.ndarray) -> dict[str, list[float]]:
    """Per-joint mean, max and RMS of |θ − θ_ref| (rad) over the rows of x, x_ref (K, 2n)."""
    x, x_ref = np.asarray(x, dtype=float), np.asarray(x_ref, dtype=float)
    n = x.shape[1] // 2
    if x.shape[0] == 0:
        nan = [math.nan] * n
        return {"mean": nan, "max": list(nan), "rms": list(nan)}
    error = np.abs(x[:, :n] - x_ref[:, :n])
    return {
        "mean": error.mean(axis=0).tolist(),
        "max": error.max(axis=0).tolist(),
        "rms": np.sqrt(np.mean(error**2, axis=0)).tolist(),
    }


def torque_summary(u: np.ndarray, torque_limit) -> dict:
    """Largest |τ_i| per joint (N·m) and the violations of |τ_i| ≤ torque_limit_i.

    ``u`` is (K, n); ``torque_limit`` one number or one per joint (N·m).
    """
    torque_limit = np.atleast_1d(np.asarray(torque_limit, dtype=float))
    n = torque_limit.size if np.ndim(u) < 2 or np.shape(u)[0] == 0 else np.shape(u)[1]
    u = np.abs(np.asarray(u, dtype=float).reshape(-1, n))
    excess = u - torque_limit
    violated = excess > TORQUE_TOLERANCE
    return {
        "torque_abs_max": u.max(axis=0).tolist() if len(u) else [math.nan] * n,
        "torque_violations": int(np.count_nonzero(violated)),
        "torque_violation_max": float(excess[violated].max()) if violated.any() else 0.0,
    }


def timing_summary(solve_time: np.ndarray | None) -> dict | None:
    """Mean, p50, p99, max of the solve times (s), or None (no solver, e.g. the PID)."""
    if solve_time is None:
        return None
    solve_time = np.asarray(solve_time, dtype=float)
    if solve_time.size == 0:
        return {"mean": math.nan, "p50": math.nan, "p99": math.nan, "max": math.nan}
    return {
        "mean": float(np.mean(solve_time)),
        "p50": float(np.percentile(solve_time, 50)),
        "p99": float(np.percentile(solve_time, 99)),
        "max": float(np.max(solve_time)),
    }


def compute_metrics(
    *,
    name: str,
    controller: str,
    backend: str | None,
    dt: float,
    duration: float,
    x: np.ndarray,
    x_ref: np.ndarray,
    u: np.ndarray,
    torque_limit,
    wall_time: float,
    joint_names: Sequence[str] | None = None,
    solve_time: np.ndarray | None = None,
    success: np.ndarray | None = None,
    stopped_reason: str | None = None,
    faults: dict | None = None,
    stopped_by: str | None = None,
) -> dict:
    """One run's entry of ``metrics.json`` (README, "metrics.json") from its sampled logs."""
    record = {
        "name": name,
        "controller": controller,
        "backend": backend,
        "dt": float(dt),
        "duration": float(duration),
        "samples": int(np.asarray(x).shape[0]),
        "joint_names": None if joint_names is None else list(joint_names),
        "completed": stopped_reason is None,
        "stopped_reason": stopped_reason,
        "stopped_by": stopped_by,  # diagram.STOP_CAUSES, e.g. "wall_time"; None: completed
        "error": tracking_errors(x, x_ref),
    }
    record.update(torque_summary(u, torque_limit))
    limit = np.atleast_1d(np.asarray(torque_limit, dtype=float))
    n = len(record["torque_abs_max"])
    record["torque_limit"] = np.broadcast_to(limit, (n,)).tolist()
    record["solve_time"] = timing_summary(solve_time)
    record["solver_failures"] = (
        0 if success is None else int(np.count_nonzero(np.asarray(success) < 0.5))
    )
    record["wall_time"] = float(wall_time)
    record["faults"] = {} if faults is None else dict(faults)
    return record


# Per-sample fault flags of the controllers' statistics, summed over a run.
_FLAG_COUNTS = {
    "fallback": "fallback_samples",  # NMPC: torque from the fallback plan or held
    "measurement_fault": "measurement_faults",  # a non-finite measurement (both)
    "reference_fault": "reference_faults",  # a non-finite reference (both)
    "reference_clipped": "reference_clipped",  # reference beyond the bounds, clipped (both)
    "time_overrun": "time_overruns",  # NMPC: a solve reached max_solve_time
    "infeasible": "infeasible",  # NMPC: the solver reported the OCP infeasible
}


def fault_summary(stats: np.ndarray, stat_names: Sequence[str], **extra) -> dict:
    """Counts of the fault flags in a run's statistics, and their worst values.

    ``stats`` (K, len(stat_names)) are a run's per-sample statistics (NMPC
    ``solver_statistics`` or the PID's ``saturated`` + ``fault``); entries a
    controller does not report are left out. ``extra`` is added as is.
    """
    stats = np.asarray(stats, dtype=float).reshape(-1, len(stat_names))
    column = {name: stats[:, i] for i, name in enumerate(stat_names)}
    summary = {key: int(np.sum(column[name] > 0.5)) for name, key in _FLAG_COUNTS.items()
               if name in column}  # fmt: skip
    if "consecutive_failures" in column:
        summary["max_consecutive_failures"] = int(column["consecutive_failures"].max(initial=0))
    if "torque_reference_excess" in column:
        excess = column["torque_reference_excess"]
        summary["torque_reference_excess_max"] = float(excess.max(initial=0.0))
        summary["unfollowable_reference_samples"] = int(np.sum(excess > 0.0))
    if "held_samples" in column:
        summary["held_samples"] = int(column["held_samples"].max(initial=0))
    saturated = [name for name in stat_names if name.startswith("saturated_")]
    if saturated:
        summary["saturated_fraction"] = [float(np.mean(column[name])) for name in saturated]
    summary.update(extra)
    return summary


def estimation_summary(x: np.ndarray, x_hat: np.ndarray, d_hat: np.ndarray) -> dict:
    """The estimator's error |x̂ − x| per state entry (2n: rad, then rad/s; mean, max, RMS
    over the samples where it gave an estimate) and its last disturbance estimate (N·m
    per joint)."""
    valid = np.all(np.isfinite(x_hat), axis=1)
    error = np.abs(np.asarray(x_hat)[valid] - np.asarray(x)[valid])
    if len(error):
        summary = {
            "mean": error.mean(axis=0).tolist(),
            "max": error.max(axis=0).tolist(),
            "rms": np.sqrt(np.mean(error**2, axis=0)).tolist(),
        }
    else:
        summary = {key: [math.nan] * x.shape[1] for key in ("mean", "max", "rms")}
    summary["samples_without_estimate"] = int(np.count_nonzero(~valid))
    last = d_hat[valid][-1] if valid.any() else np.full(d_hat.shape[1], math.nan)
    summary["final_disturbance"] = [float(v) for v in last]
    return summary


def metrics_from_run(result) -> dict:
    """:func:`compute_metrics` of a :class:`~drake_arm.diagram.RunResult`."""
    spec = result.scenario.controller
    is_nmpc = spec.kind == "nmpc"
    if is_nmpc:
        # Solve times and failures are over the samples where the solver ran: a NaN
        # measurement or reference skips the solve (counted under "faults" instead).
        solved = (result.stat("measurement_fault") < 0.5) & (result.stat("reference_fault") < 0.5)
    metrics = compute_metrics(
        name=result.name,
        controller=spec.kind,
        backend=spec.backend if is_nmpc else None,
        dt=spec.dt,
        duration=result.final_time,
        x=result.x,
        x_ref=result.x_ref,
        u=result.u,
        torque_limit=result.scenario.torque_limit,
        wall_time=result.wall_time,
        joint_names=result.scenario.joint_names,
        solve_time=result.stat("solve_time")[solved] if is_nmpc else None,
        success=result.stat("success")[solved] if is_nmpc else None,
        stopped_reason=result.stopped_reason,
        stopped_by=getattr(result, "stopped_by", None),
        faults=fault_summary(
            result.stats,
            result.stat_names,
            left_bounds_time=getattr(result, "left_bounds_time", None),
            left_bounds=getattr(result, "left_bounds", None),
        ),
    )
    if getattr(result, "has_estimator", False):
        metrics["estimation_error"] = estimation_summary(result.x, result.x_hat, result.d_hat)
    return metrics


def write_metrics_json(path, runs: Sequence[dict], **extra) -> Path:
    """Write ``{"runs": [...], **extra}`` as JSON (NaN written as null)."""
    path = Path(path)
    document = {"version": METRICS_VERSION, **extra, "runs": list(runs)}
    from drake_arm.outputs import write_text_atomic

    return write_text_atomic(path, json.dumps(_nan_to_none(document), indent=2) + "\n")


def _nan_to_none(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_nan_to_none(v) for v in value]
    return value


def improvement(nmpc: float, pid: float) -> float:
    """The paper's improvement (%): 100·(PID − NMPC)/PID."""
    if not (math.isfinite(nmpc) and math.isfinite(pid)) or pid == 0:
        return math.nan
    return 100.0 * (pid - nmpc) / pid


def _number(value, digits=4) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}" if abs(value) >= 10 ** (-digits) or value == 0 else f"{value:.2e}"


def _error_cells(run: dict, n: int) -> list[str]:
    e = run["error"]
    return [_number(e[stat][joint]) for joint in range(n) for stat in ("mean", "max", "rms")]


def _timing_cells(run: dict) -> list[str]:
    timing = run.get("solve_time")
    if timing is None:
        return ["–", "–"]
    return [_number(timing["mean"]), _number(timing["max"])]


def _header(n: int) -> str:
    joints = " ".join(f"| J{i} mean | J{i} max | J{i} RMS" for i in range(1, n + 1))
    columns = 4 + 3 * n
    return (
        f"| dt (s) | run {joints} | solve mean (s) | solve max (s) |\n" + "| --- " * columns + "|"
    )


def table2_markdown(runs: Sequence[dict]) -> str:
    """A table laid out like the paper's Table 2: errors in rad, solve times in s.

    One group of columns per joint (as many as the runs' arm has). Runs are
    grouped by dt; where a dt has one NMPC and one PID run, an
    "improvement (%)" row gives 100·(PID − NMPC)/PID for each error column.
    """
    n = max((len(run["error"]["mean"]) for run in runs), default=2)
    lines = [_header(n)]
    for dt in sorted({run["dt"] for run in runs}):
        group = [run for run in runs if run["dt"] == dt]
        for run in group:
            label = run["name"] + ("" if run.get("completed", True) else " (stopped early)")
            cells = [f"{dt:g}", label, *_error_cells(run, n), *_timing_cells(run)]
            lines.append("| " + " | ".join(cells) + " |")
        nmpc = [run for run in group if run["controller"] == "nmpc"]
        pid = [run for run in group if run["controller"] == "pid"]
        if len(nmpc) == 1 and len(pid) == 1:
            # Errors of a run that stopped early cover a shorter window: no percentage.
            comparable = nmpc[0].get("completed", True) and pid[0].get("completed", True)
            cells = [
                f"{improvement(nmpc[0]['error'][stat][joint], pid[0]['error'][stat][joint]):.2f}"
                if comparable
                else "–"
                for joint in range(n)
                for stat in ("mean", "max", "rms")
            ]
            label = "improvement (%)" if comparable else "improvement (%): n/a, a run stopped"
            lines.append("| " + " | ".join([f"{dt:g}", label, *cells, "–", "–"]) + " |")
    return "\n".join(lines) + "\n"


def print_table(runs: Sequence[dict]) -> str:
    """A plain-text (aligned) rendering of :func:`table2_markdown`, for the terminal."""
    rows = [
        [cell.strip() for cell in line.strip().strip("|").split("|")]
        for line in table2_markdown(runs).splitlines()
        if not line.startswith("| ---")
    ]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join(
        "  ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) for row in rows
    )
