"""The comparison figures of the paper (Figs. 3-7) and solver timing, as PNG files.

Each closed-loop run is a :class:`Trace`. Every ``*_figure`` function builds a
matplotlib :class:`~matplotlib.figure.Figure` from a list of traces (so tests
and notebooks can read the plotted data back); every ``plot_*`` function
writes that figure to one PNG and returns its path. Figures are drawn with
the Agg canvas directly, never through ``pyplot``: no global figure state,
no window, safe on a headless machine.

Styles: with one trace per (controller, dt), the hue names the controller
(NMPC blues, PID reds/oranges) and the shade and line style name the sampling
period (dark and solid for the smallest dt, light and dashed for the next,
...), so the paper's four runs stay readable in one figure even where long,
dense lines hide their dashes. Otherwise (e.g. a horizon study of several NMPC runs at
one dt) each trace gets its own colour. The reference is a wide grey line
under the traces.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from drake_arm import dynamics
from drake_arm.params import ArmParams, check_positive_finite

CONTROLLERS = ("nmpc", "pid")

# Stable file names of write_comparison_plots, by figure.
FIGURE_FILES: Mapping[str, str] = {
    "end_effector": "end_effector.png",
    "joint_angles": "joint_angles.png",
    "tracking_errors": "tracking_errors.png",
    "torques": "torques.png",
    "solve_times": "solve_times.png",
}

# Shades per controller, darkest for the smallest dt.
CONTROLLER_COLORS: Mapping[str, tuple[str, ...]] = {
    "nmpc": ("#1f4e9c", "#4fa3e8", "#123061", "#8cc4f0"),
    "pid": ("#c0241c", "#f39c34", "#7a120d", "#f5c542"),
}
CONTROLLER_LABELS: Mapping[str, str] = {"nmpc": "NMPC", "pid": "PID"}
_LINE_STYLES = ("-", "--", ":", "-.")
_REFERENCE_STYLE = dict(color="0.55", linewidth=3.2, alpha=0.55, solid_capstyle="round")
_LIMIT_STYLE = dict(color="black", linewidth=1.0, linestyle=(0, (6, 3)))
_DPI = 120
# Two references closer than this (rad, at the samples of the coarser one)
# are the same reference, drawn once. Visual only: it absorbs the error of
# linear interpolation of a finely sampled reference (~h²ω²A/8 ≈ 1e-5 rad).
_SAME_REFERENCE_TOL = 1e-3


@dataclasses.dataclass(frozen=True, eq=False)
class Trace:
    """The logged time series of one closed-loop run, as the figures need them.

    Arrays are copied to float arrays; shapes are checked in ``__post_init__``.
    ``t``, ``x``, ``x_ref`` and ``u`` share their first (time) axis; ``u`` is
    the torque applied over [t_k, t_k+1) (drawn as steps).
    """

    name: str  # label in legends, e.g. "NMPC dt=0.01"
    controller: str  # "nmpc" or "pid"
    dt: float  # s, the controller's sampling period (picks the line style)
    t: np.ndarray  # (T,) s, sample times, increasing
    x: np.ndarray  # (T, 4) [θ1, θ2, θ̇1, θ̇2], rad and rad/s
    x_ref: np.ndarray  # (T, 4) desired state, rad and rad/s
    u: np.ndarray  # (T, 2) applied torque [τ1, τ2], N·m
    torque_limit: float  # N·m, the bound |τ_i| <= torque_limit (drawn as lines)
    solve_time: np.ndarray | None = None  # (K,) s, one per control step (NMPC); None for PID
    control_period: float | None = None  # s, drawn on the solve-time plot; None means dt

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(
                f"Trace.name = {self.name!r} is not allowed: it must be a non-empty str"
            )
        if self.controller not in CONTROLLERS:
            raise ValueError(
                f"Trace.controller = {self.controller!r} is not allowed: "
                f"choose one of {CONTROLLERS}"
            )
        check_positive_finite("Trace", "dt", self.dt)
        check_positive_finite("Trace", "torque_limit", self.torque_limit)
        if self.control_period is None:
            object.__setattr__(self, "control_period", float(self.dt))
        check_positive_finite("Trace", "control_period", self.control_period)
        t = np.array(self.t, dtype=float)
        if t.ndim != 1 or t.size < 1:
            raise ValueError(f"Trace.t has shape {t.shape}; expected (T,) with T >= 1")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError("Trace.t is not allowed: it must be finite and strictly increasing")
        object.__setattr__(self, "t", t)
        for field, width in (("x", 4), ("x_ref", 4), ("u", 2)):
            value = np.array(getattr(self, field), dtype=float)
            if value.shape != (t.size, width):
                raise ValueError(
                    f"Trace.{field} has shape {value.shape}; expected ({t.size}, {width}) "
                    f"(one row per sample time)"
                )
            object.__setattr__(self, field, value)
        if self.solve_time is not None:
            solve_time = np.array(self.solve_time, dtype=float)
            if solve_time.ndim != 1:
                raise ValueError(f"Trace.solve_time has shape {solve_time.shape}; expected (K,)")
            object.__setattr__(self, "solve_time", solve_time)

    @property
    def error(self) -> np.ndarray:
        """(T, 2) tracking error θ − θ_ref, rad."""
        return self.x[:, :2] - self.x_ref[:, :2]

    @property
    def solve_step_times(self) -> np.ndarray:
        """(K,) s, the time of each control step k, k·control_period (x axis of solve times)."""
        if self.solve_time is None:
            return np.zeros(0)
        return np.arange(self.solve_time.size) * self.control_period


def end_effector_path(x: np.ndarray, params: ArmParams = ArmParams()) -> np.ndarray:
    """(T, 2) end-effector positions [x, z] (m, world frame) of states x (T, 4) or (T, 2)."""
    q = np.asarray(x, dtype=float)
    if q.ndim != 2 or q.shape[1] < 2:
        raise ValueError(f"x has shape {q.shape}; expected (T, 4) states or (T, 2) angles")
    _, tip = dynamics.forward_kinematics(q[:, :2].T, params)  # vectorised over T
    return np.asarray(tip).T


@dataclasses.dataclass(frozen=True)
class _Style:
    color: str
    linestyle: str | tuple


def _styles(traces: Sequence[Trace]) -> list[_Style]:
    keys = [(trace.controller, trace.dt) for trace in traces]
    if len(set(keys)) == len(keys):
        dts = sorted({trace.dt for trace in traces})
        styles = []
        for controller, dt in keys:
            shades = CONTROLLER_COLORS[controller]
            rank = dts.index(dt)
            styles.append(
                _Style(shades[rank % len(shades)], _LINE_STYLES[rank % len(_LINE_STYLES)])
            )
        return styles
    colors = [f"C{i % 10}" for i in range(len(traces))]
    return [_Style(color, "-") for color in colors]


def trace_colors(traces: Sequence[Trace]) -> dict[str, str]:
    """Trace name -> the colour (hex) its lines get in these figures, e.g. for the replay."""
    traces = _check_traces(traces)
    return {trace.name: style.color for trace, style in zip(traces, _styles(traces), strict=True)}


def _check_traces(traces: Sequence[Trace]) -> list[Trace]:
    traces = list(traces)
    if not traces:
        raise ValueError("traces is empty: give at least one Trace")
    for trace in traces:
        if not isinstance(trace, Trace):
            raise TypeError(f"traces must hold Trace objects, got {type(trace).__name__}")
    names = [trace.name for trace in traces]
    if len(set(names)) != len(names):
        raise ValueError(f"trace names must be unique, got {names}")
    return traces


def _distinct_references(traces: Sequence[Trace]) -> list[Trace]:
    """The traces whose references differ, the most finely sampled first.

    Usually all runs track the same reference: it is drawn once, from the
    trace with the most samples, and labelled "reference".
    """
    drawn: list[Trace] = []
    for trace in sorted(traces, key=lambda tr: -tr.t.size):
        same = False
        for other in drawn:
            inside = (trace.t >= other.t[0]) & (trace.t <= other.t[-1])
            if not np.all(inside):
                continue
            interpolated = np.column_stack(
                [np.interp(trace.t, other.t, other.x_ref[:, j]) for j in range(2)]
            )
            if np.max(np.abs(interpolated - trace.x_ref[:, :2])) < _SAME_REFERENCE_TOL:
                same = True
                break
        if not same:
            drawn.append(trace)
    return drawn


def _reference_label(reference: Trace, references: Sequence[Trace]) -> str:
    return "reference" if len(references) == 1 else f"reference ({reference.name})"


def _new_figure(nrows: int, ncols: int = 1, *, size=(10.0, 6.0), sharex=True):
    figure = Figure(figsize=size, dpi=_DPI, layout="constrained")
    FigureCanvasAgg(figure)
    axes = figure.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return figure, axes[:, 0] if ncols == 1 else axes


def _save(figure: Figure, path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, format="png", dpi=_DPI)
    return path


def _finish_time_axes(axes, title: str) -> None:
    axes[0].figure.suptitle(title)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time t [s]")


def _figure_legend(figure: Figure, ax) -> None:
    """One legend for the whole figure, below the axes, from ``ax``'s lines."""
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    figure.legend(
        unique.values(),
        unique.keys(),
        loc="outside lower center",
        ncols=min(len(unique), 5),
        frameon=False,
    )


def end_effector_figure(traces: Sequence[Trace], params: ArmParams = ArmParams()) -> Figure:
    """Fig. 3: the end-effector paths in the world (x, z) plane against the reference path.

    Equal scales on x and z; the figure's height follows the paths' extent so
    a flat arc near the top of the workspace is not a thin line in a square.
    """
    traces = _check_traces(traces)
    references = _distinct_references(traces)
    reference_paths = [end_effector_path(ref.x_ref, params) for ref in references]
    paths = [end_effector_path(trace.x, params) for trace in traces]
    points = np.vstack(reference_paths + paths)
    extent = np.ptp(points, axis=0) + 0.05 * (params.L1 + params.L2)  # m, x and z
    width = 9.0  # in
    axes_height = float(np.clip(0.8 * width * extent[1] / extent[0], 2.5, 8.0))
    figure, (ax,) = _new_figure(1, size=(width, axes_height + 1.8))
    for reference, path in zip(references, reference_paths, strict=True):
        ax.plot(
            path[:, 0],
            path[:, 1],
            label=_reference_label(reference, references),
            **_REFERENCE_STYLE,
        )
    for trace, style, path in zip(traces, _styles(traces), paths, strict=True):
        ax.plot(
            path[:, 0],
            path[:, 1],
            color=style.color,
            linestyle=style.linestyle,
            linewidth=1.2,
            label=trace.name,
        )
        ax.plot(path[0, 0], path[0, 1], marker="o", color=style.color, markersize=5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m] (horizontal, shoulder at 0)")
    ax.set_ylabel("z [m] (up, shoulder at 0)")
    ax.set_title("End-effector path in the world frame (○ marks the start)")
    ax.grid(True, alpha=0.3)
    _figure_legend(figure, ax)
    return figure


def joint_angles_figure(traces: Sequence[Trace]) -> Figure:
    """Fig. 4: each joint's angle θ_i and reference θ_ref,i against time."""
    traces = _check_traces(traces)
    figure, axes = _new_figure(2)
    references = _distinct_references(traces)
    for j, ax in enumerate(axes):
        for reference in references:
            ax.plot(
                reference.t,
                reference.x_ref[:, j],
                label=_reference_label(reference, references),
                **_REFERENCE_STYLE,
            )
        for trace, style in zip(traces, _styles(traces), strict=True):
            ax.plot(
                trace.t,
                trace.x[:, j],
                color=style.color,
                linestyle=style.linestyle,
                linewidth=1.1,
                label=trace.name,
            )
        ax.set_ylabel(f"θ{j + 1} [rad]")
        ax.set_title(f"Joint {j + 1}", loc="left", fontsize="medium")
    _finish_time_axes(axes, "Joint angles")
    _figure_legend(figure, axes[0])
    return figure


def tracking_errors_figure(traces: Sequence[Trace]) -> Figure:
    """Fig. 5: each joint's tracking error θ_i − θ_ref,i against time."""
    traces = _check_traces(traces)
    figure, axes = _new_figure(2)
    for j, ax in enumerate(axes):
        ax.axhline(0.0, color="0.4", linewidth=0.8)
        for trace, style in zip(traces, _styles(traces), strict=True):
            ax.plot(
                trace.t,
                trace.error[:, j],
                color=style.color,
                linestyle=style.linestyle,
                linewidth=1.1,
                label=trace.name,
            )
        ax.set_ylabel(f"θ{j + 1} − θ{j + 1},ref [rad]")
        ax.set_title(f"Joint {j + 1}", loc="left", fontsize="medium")
    _finish_time_axes(axes, "Tracking errors")
    _figure_legend(figure, axes[0])
    return figure


def torques_figure(traces: Sequence[Trace]) -> Figure:
    """Figs. 6-7: each joint's applied torque against time, with ±torque_limit drawn."""
    traces = _check_traces(traces)
    figure, axes = _new_figure(2)
    limits = sorted({trace.torque_limit for trace in traces})
    for j, ax in enumerate(axes):
        for trace, style in zip(traces, _styles(traces), strict=True):
            ax.plot(
                trace.t,
                trace.u[:, j],
                color=style.color,
                linestyle=style.linestyle,
                linewidth=1.0,
                drawstyle="steps-post",
                label=trace.name,
            )
        for limit in limits:
            label = "torque limit ±" + f"{limit:g} N·m"
            ax.axhline(limit, label=label, **_LIMIT_STYLE)
            ax.axhline(-limit, **_LIMIT_STYLE)
        ax.set_ylabel(f"τ{j + 1} [N·m]")
        ax.set_title(f"Joint {j + 1} torque", loc="left", fontsize="medium")
    _finish_time_axes(axes, "Control torques")
    _figure_legend(figure, axes[0])
    return figure


def solve_times_figure(traces: Sequence[Trace]) -> Figure:
    """The solver time of each control step of the NMPC traces, log scale, with the period.

    A control step whose solve takes longer than the control period (the
    dashed line of its dt) would not be real-time. Traces without solve times
    (PID) are left out; with none left, the axes say so.
    """
    traces = _check_traces(traces)
    timed = [trace for trace in traces if trace.solve_time is not None and trace.solve_time.size]
    figure, (ax,) = _new_figure(1, size=(10.0, 4.5))
    styles = dict(zip((tr.name for tr in traces), _styles(traces), strict=True))
    periods = sorted({trace.control_period for trace in timed})
    for trace in timed:
        style = styles[trace.name]
        positive = np.where(trace.solve_time > 0, trace.solve_time, np.nan)  # log axis
        # Points, not a line: thousands of noisy samples joined by a line are a blob.
        ax.plot(
            trace.solve_step_times,
            positive,
            color=style.color,
            linestyle="none",
            marker=".",
            markersize=2.5,
            alpha=0.7,
            label=trace.name,
        )
    for i, period in enumerate(periods):
        ax.axhline(
            period,
            color="black",
            linewidth=1.2,
            label=f"control period {period:g} s",
            linestyle=_LINE_STYLES[(i + 1) % len(_LINE_STYLES)],
        )
    ax.set_xlabel("time of the control step [s]")
    ax.set_ylabel("solve time [s]")
    ax.set_title("NMPC solve time per control step")
    ax.grid(True, which="both", alpha=0.3)
    if timed:
        ax.set_yscale("log")
        ax.legend(loc="best", fontsize="small", markerscale=4)
    else:
        ax.text(
            0.5,
            0.5,
            "no NMPC traces (no solve times to draw)",
            ha="center",
            va="center",
            transform=ax.transAxes,
        )
    return figure


def plot_end_effector_paths(path, traces: Sequence[Trace], params: ArmParams = ArmParams()) -> Path:
    """Write Fig. 3 (end-effector paths, :func:`end_effector_figure`) to the PNG ``path``."""
    return _save(end_effector_figure(traces, params), path)


def plot_joint_angles(path, traces: Sequence[Trace]) -> Path:
    """Write Fig. 4 (joint angles, :func:`joint_angles_figure`) to the PNG ``path``."""
    return _save(joint_angles_figure(traces), path)


def plot_tracking_errors(path, traces: Sequence[Trace]) -> Path:
    """Write Fig. 5 (tracking errors, :func:`tracking_errors_figure`) to the PNG ``path``."""
    return _save(tracking_errors_figure(traces), path)


def plot_torques(path, traces: Sequence[Trace]) -> Path:
    """Write Figs. 6-7 (torques and limits, :func:`torques_figure`) to the PNG ``path``."""
    return _save(torques_figure(traces), path)


def plot_solve_times(path, traces: Sequence[Trace]) -> Path:
    """Write the NMPC solve times (:func:`solve_times_figure`) to the PNG ``path``."""
    return _save(solve_times_figure(traces), path)


def write_comparison_plots(
    out_dir, traces: Sequence[Trace], params: ArmParams = ArmParams()
) -> list[Path]:
    """Write every figure into ``out_dir`` under the names of :data:`FIGURE_FILES`.

    Returns the paths in the order end effector, joint angles, tracking
    errors, torques, solve times.
    """
    out_dir = Path(out_dir)
    traces = _check_traces(traces)
    return [
        plot_end_effector_paths(out_dir / FIGURE_FILES["end_effector"], traces, params),
        plot_joint_angles(out_dir / FIGURE_FILES["joint_angles"], traces),
        plot_tracking_errors(out_dir / FIGURE_FILES["tracking_errors"], traces),
        plot_torques(out_dir / FIGURE_FILES["torques"], traces),
        plot_solve_times(out_dir / FIGURE_FILES["solve_times"], traces),
    ]


__all__ = [
    "CONTROLLERS",
    "FIGURE_FILES",
    "Trace",
    "end_effector_figure",
    "end_effector_path",
    "joint_angles_figure",
    "plot_end_effector_paths",
    "plot_joint_angles",
    "plot_solve_times",
    "plot_torques",
    "plot_tracking_errors",
    "solve_times_figure",
    "torques_figure",
    "trace_colors",
    "tracking_errors_figure",
    "write_comparison_plots",
]
