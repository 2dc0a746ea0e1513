"""The comparison figures of the paper (Figs. 3-7) and solver timing, as PNG files, for any arm.

Each closed-loop run is a :class:`Trace` of an n-joint arm (states
x = [q; v], 2n columns; torques u, n columns). Every ``*_figure`` function
builds a matplotlib :class:`~matplotlib.figure.Figure` from a list of traces
(so tests and notebooks can read the plotted data back); every ``plot_*``
function writes that figure to one PNG and returns its path. Figures are
drawn with the Agg canvas directly, never through ``pyplot``: no global
figure state, no window, safe on a headless machine.

The time figures (joint angles, tracking errors, torques) have one row per
joint, titled with the joint's name where known (``Trace.joint_names`` or the
``joint_names`` argument); the torque rows draw each joint's own ±limit. The
end-effector figure takes the arm as a
:class:`~drake_arm.robot_model.RobotModel` and a point fixed in one of its
bodies: for a planar arm (every point at one y) it is the paper's Fig. 3, the
path in the world x-z plane; for a spatial arm it is three orthographic
projections of the path (top x-y, front x-z, side y-z), each with equal
scales, so that lengths and small tracking errors read off a still PNG as on
the planar figure (a perspective 3-D axes hides depth and distorts lengths).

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
import functools
import re
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import LogFormatterSciNotation

from drake_arm.params import check_positive_finite
from drake_arm.robot_model import LoadRobotModel, RobotModel

CONTROLLERS = ("nmpc", "pid")

# Stable file names of write_comparison_plots, by figure.
FIGURE_FILES: Mapping[str, str] = {
    "end_effector": "end_effector.png",
    "joint_angles": "joint_angles.png",
    "tracking_errors": "tracking_errors.png",
    "torques": "torques.png",
    "solve_times": "solve_times.png",
}

# The paper's arm (robot = None): its end effector is the point mass M2 at the end of
# link2, 1 m along the link's z axis (drake_arm/models/two_link_arm.urdf).
PAPER_END_EFFECTOR = ("link2", (0.0, 0.0, 1.0))
# An arm is planar (drawn in the x-z plane) when its points' y spread no more than this, m.
PLANAR_TOLERANCE = 1e-9

# Shades per controller, darkest for the smallest dt.
CONTROLLER_COLORS: Mapping[str, tuple[str, ...]] = {
    "nmpc": ("#1f4e9c", "#4fa3e8", "#123061", "#8cc4f0"),
    "pid": ("#c0241c", "#f39c34", "#7a120d", "#f5c542"),
}
CONTROLLER_LABELS: Mapping[str, str] = {"nmpc": "NMPC", "pid": "PID"}
_LINE_STYLES = ("-", "--", ":", "-.")
_REFERENCE_STYLE = dict(color="0.55", linewidth=3.2, alpha=0.55, solid_capstyle="round")
_LIMIT_STYLE = dict(color="black", linewidth=1.0, linestyle=(0, (6, 3)))
# An end-effector task's target path p*(t): thin, over the (wide, grey) reference.
_TARGET_STYLE = dict(color="black", linewidth=0.9, label="target path")
_DPI = 120
# Two references closer than this (rad, at the samples of the coarser one)
# are the same reference, drawn once. Visual only: it absorbs the error of
# linear interpolation of a finely sampled reference (~h²ω²A/8 ≈ 1e-5 rad).
_SAME_REFERENCE_TOL = 1e-3


@dataclasses.dataclass(frozen=True, eq=False)
class Trace:
    """The logged time series of one closed-loop run of an n-joint arm, as the figures need them.

    Arrays are copied to float arrays; shapes are checked in ``__post_init__``
    (n is half the number of columns of ``x``). ``t``, ``x``, ``x_ref`` and ``u``
    share their first (time) axis; ``u`` is the torque applied over
    [t_k, t_k+1) (drawn as steps). ``torque_limit`` is one number (every
    joint) or n numbers; it is stored as a tuple of n.
    """

    name: str  # label in legends, e.g. "NMPC dt=0.01"
    controller: str  # "nmpc" or "pid"
    dt: float  # s, the controller's sampling period (picks the line style)
    t: np.ndarray  # (T,) s, sample times, increasing
    x: np.ndarray  # (T, 2n) [q; v], rad and rad/s (m and m/s for prismatic joints)
    x_ref: np.ndarray  # (T, 2n) desired state
    u: np.ndarray  # (T, n) applied torque (force for prismatic joints), N·m (N)
    torque_limit: float | Sequence[float]  # the bound |u_i| <= torque_limit_i (drawn as lines)
    solve_time: np.ndarray | None = None  # (K,) s, one per control step (NMPC); None for PID
    control_period: float | None = None  # s, drawn on the solve-time plot; None means dt
    joint_names: Sequence[str] | None = None  # n names for the figures' rows; None: numbers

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
        if self.control_period is None:
            object.__setattr__(self, "control_period", float(self.dt))
        check_positive_finite("Trace", "control_period", self.control_period)
        t = np.array(self.t, dtype=float)
        if t.ndim != 1 or t.size < 1:
            raise ValueError(f"Trace.t has shape {t.shape}; expected (T,) with T >= 1")
        if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
            raise ValueError("Trace.t is not allowed: it must be finite and strictly increasing")
        object.__setattr__(self, "t", t)
        x = np.array(self.x, dtype=float)
        if x.ndim != 2 or x.shape[0] != t.size or x.shape[1] < 2 or x.shape[1] % 2:
            raise ValueError(
                f"Trace.x has shape {x.shape}; expected ({t.size}, 2n) (one row per sample "
                "time, [q; v] of the n joints)"
            )
        n = x.shape[1] // 2
        for field, width in (("x", 2 * n), ("x_ref", 2 * n), ("u", n)):
            value = np.array(getattr(self, field), dtype=float)
            if value.shape != (t.size, width):
                raise ValueError(
                    f"Trace.{field} has shape {value.shape}; expected ({t.size}, {width}) "
                    f"(one row per sample time, for the {n} joints of x)"
                )
            object.__setattr__(self, field, value)
        limit = self.torque_limit
        limits = [limit] * n if np.ndim(limit) == 0 else list(limit)
        if len(limits) != n:
            raise ValueError(
                f"Trace.torque_limit = {limit!r} is not allowed: give one number or {n} "
                "(one per joint)"
            )
        for value in limits:
            check_positive_finite("Trace", "torque_limit", value)
        object.__setattr__(self, "torque_limit", tuple(float(value) for value in limits))
        if self.joint_names is not None:
            names = tuple(self.joint_names)
            if len(names) != n or not all(isinstance(s, str) and s for s in names):
                raise ValueError(
                    f"Trace.joint_names = {self.joint_names!r} is not allowed: give {n} "
                    "non-empty names (one per joint) or None"
                )
            object.__setattr__(self, "joint_names", names)
        if self.solve_time is not None:
            solve_time = np.array(self.solve_time, dtype=float)
            if solve_time.ndim != 1:
                raise ValueError(f"Trace.solve_time has shape {solve_time.shape}; expected (K,)")
            object.__setattr__(self, "solve_time", solve_time)

    @property
    def num_joints(self) -> int:
        """n, the number of joints (columns of ``u``, half those of ``x``)."""
        return self.u.shape[1]

    @property
    def q(self) -> np.ndarray:
        """(T, n) joint positions."""
        return self.x[:, : self.num_joints]

    @property
    def q_ref(self) -> np.ndarray:
        """(T, n) desired joint positions."""
        return self.x_ref[:, : self.num_joints]

    @classmethod
    def FromRun(cls, result, name: str | None = None) -> Trace:
        """The trace of a :class:`~drake_arm.diagram.RunResult` (default name: "NMPC dt=…")."""
        scenario = result.scenario
        spec = scenario.controller
        return cls(
            name=f"{spec.kind.upper()} dt={spec.dt:g}" if name is None else name,
            controller=spec.kind,
            dt=spec.dt,
            t=result.t,
            x=result.x,
            x_ref=result.x_ref,
            u=result.u,
            torque_limit=scenario.torque_limit,
            solve_time=result.stat("solve_time") if spec.kind == "nmpc" else None,
            control_period=spec.dt,
            joint_names=scenario.joint_names,
        )

    @property
    def error(self) -> np.ndarray:
        """(T, n) tracking error q − q_ref."""
        return self.q - self.q_ref

    @property
    def solve_step_times(self) -> np.ndarray:
        """(K,) s, the time of each control step k, k·control_period (x axis of solve times)."""
        if self.solve_time is None:
            return np.zeros(0)
        return np.arange(self.solve_time.size) * self.control_period


def _robot_and_point(robot: RobotModel | None, body: str | None, offset):
    """(robot, body, offset) with the defaults filled in (see :func:`end_effector_path`)."""
    if robot is None:
        from drake_arm.resources import PAPER_ARM_URL

        robot = LoadRobotModel(PAPER_ARM_URL)
        default_body, default_offset = PAPER_END_EFFECTOR
    else:
        if not isinstance(robot, RobotModel):
            raise TypeError(f"robot must be a RobotModel or None, got {type(robot).__name__}")
        default_body, default_offset = robot.end_effector_body, (0.0, 0.0, 0.0)
    if body is None:
        body = default_body
        offset = default_offset if offset is None else offset
    elif offset is None:
        offset = (0.0, 0.0, 0.0)
    if body not in robot.body_names():
        raise ValueError(
            f"body = {body!r} is not a body of {robot.name}; its bodies are "
            + ", ".join(robot.body_names())
        )
    offset = np.asarray(offset, dtype=float)
    if offset.shape != (3,) or not np.all(np.isfinite(offset)):
        raise ValueError(f"offset = {offset.tolist()!r} is not allowed: 3 finite numbers (m)")
    return robot, body, offset


def end_effector_path(
    x: np.ndarray,
    robot: RobotModel | None = None,
    *,
    body: str | None = None,
    offset=None,
) -> np.ndarray:
    """(T, 3) world positions [x, y, z] (m) of the end effector for states x (T, 2n) or (T, n).

    The end effector is the point ``offset`` (m, in the body's frame) fixed in
    ``body`` (default: ``robot.end_effector_body``, the body moved by the last
    joint; offset default 0). ``robot`` None is the paper's arm, whose end
    effector is the point mass at the end of link2 (:data:`PAPER_END_EFFECTOR`).
    """
    robot, body, offset = _robot_and_point(robot, body, offset)
    q = np.asarray(x, dtype=float)
    n = robot.num_joints
    if q.ndim != 2 or q.shape[1] not in (n, 2 * n):
        raise ValueError(
            f"x has shape {q.shape}; expected (T, {2 * n}) states or (T, {n}) positions of "
            f"the {n} joints of {robot.name}"
        )
    return robot.end_effector_positions(q[:, :n], body=body, offset=offset)


def _movable_joints(robot: RobotModel) -> list:
    plant = robot.plant
    joints = [plant.GetJointByName(name, robot.model_instance) for name in robot.joint_names]
    return joints


def moving_bodies(robot: RobotModel) -> tuple[str, ...]:
    """The arm's bodies that a joint moves (the links); the others are welded to the world."""
    plant = robot.plant
    joints = [joint.index() for joint in _movable_joints(robot)]
    moved = set(plant.GetBodiesKinematicallyAffectedBy(joints))
    return tuple(
        plant.get_body(b).name() for b in plant.GetBodyIndices(robot.model_instance) if b in moved
    )


def arm_origin(robot: RobotModel) -> np.ndarray:
    """(3,) m, the world position of the first joint (the shoulder) at the default pose."""
    plant = robot.plant
    context = plant.CreateDefaultContext()
    first = _movable_joints(robot)[0]
    return np.asarray(first.frame_on_child().CalcPoseInWorld(context).translation())


def arm_reach(robot: RobotModel) -> float:
    """m, a bound on how far the arm's joints and masses get from its first joint.

    Along the kinematic tree: the distances between successive joints' origins
    (at the default pose), plus each moving body's centre of mass from its own
    joint; the largest such sum over the bodies. For the paper's arm it is
    L1 + L2 (its point masses are at the ends of the links). Prismatic joints'
    travel is not counted.
    """
    plant = robot.plant
    context = plant.CreateDefaultContext()
    inboard = {}  # body index -> its inboard joint (movable or weld)
    for j in plant.GetJointIndices(robot.model_instance):
        joint = plant.get_joint(j)
        inboard[joint.child_body().index()] = joint
    origin = arm_origin(robot)
    moved = set(moving_bodies(robot))
    reach = 0.0
    for b in plant.GetBodyIndices(robot.model_instance):
        body = plant.get_body(b)
        if body.name() not in moved:
            continue
        # The movable joints from this body down to the root, their origins in the world.
        points = []
        index = b
        while index in inboard:
            joint = inboard[index]
            if joint.num_velocities() > 0:
                points.append(joint.frame_on_child().CalcPoseInWorld(context).translation())
            index = joint.parent_body().index()
        points = [origin, *reversed(points)]
        length = sum(
            float(np.linalg.norm(b2 - b1)) for b1, b2 in zip(points, points[1:], strict=False)
        )
        if body.get_mass(context) > 0:
            com = body.EvalPoseInWorld(context) @ body.CalcCenterOfMassInBodyFrame(context)
            if np.all(np.isfinite(com)):
                length += float(np.linalg.norm(com - points[-1]))
        reach = max(reach, length)
    return reach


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
    counts = {trace.name: trace.num_joints for trace in traces}
    if len(set(counts.values())) != 1:
        raise ValueError(f"the traces must be of one arm; their numbers of joints are {counts}")
    return traces


def _joint_names(traces: Sequence[Trace], joint_names) -> tuple[str, ...] | None:
    """The rows' joint names: ``joint_names``, else the traces' (if they agree), else None."""
    n = traces[0].num_joints
    if joint_names is not None:
        names = tuple(joint_names)
        if len(names) != n or not all(isinstance(s, str) and s for s in names):
            raise ValueError(
                f"joint_names = {joint_names!r} is not allowed: give {n} non-empty names "
                "(one per joint of the traces) or None"
            )
        return names
    known = {trace.joint_names for trace in traces if trace.joint_names is not None}
    return known.pop() if len(known) == 1 else None


def _joint_title(j: int, names, suffix: str = "") -> str:
    name = f"Joint {j + 1}" if names is None else f"Joint {j + 1} ({names[j]})"
    return name + suffix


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
                [np.interp(trace.t, other.t, other.q_ref[:, j]) for j in range(trace.num_joints)]
            )
            if np.max(np.abs(interpolated - trace.q_ref)) < _SAME_REFERENCE_TOL:
                same = True
                break
        if not same:
            drawn.append(trace)
    return drawn


def _reference_label(reference: Trace, references: Sequence[Trace]) -> str:
    return "reference" if len(references) == 1 else f"reference ({reference.name})"


def _new_figure(nrows: int, ncols: int = 1, *, size=(10.0, 6.0), sharex=True, layout="constrained"):
    figure = Figure(figsize=size, dpi=_DPI, layout=layout)
    FigureCanvasAgg(figure)
    axes = figure.subplots(nrows, ncols, sharex=sharex, squeeze=False)
    return figure, axes[:, 0] if ncols == 1 else axes


# The margins (in) of the figures of one column of time axes, which have the same parts
# whatever the arm: a title, a title over each row, tick labels of a few characters, a
# y label, the x label and a figure legend below. Laid out once, by these numbers, instead
# of by the constrained layout, which measured every text at every save: a third of the
# paper comparison's drawing time. "between" is the gap between rows, "across" the gap
# between columns (room for the right-hand axes' tick labels and y label).
_MARGINS = {"left": 1.0, "right": 0.3, "top": 0.8, "bottom": 0.95, "between": 0.55, "across": 0.0}
_LEGEND_ROW = 0.25  # in, each further row of the figure legend (5 entries a row)


def _fixed_layout(
    figure: Figure,
    *,
    top: float | None = None,
    bottom: float | None = None,
    margins: Mapping[str, float] = _MARGINS,
):
    """Place the axes of ``figure`` (a grid, one column or more) by ``margins`` (in);
    ``top`` and ``bottom`` replace theirs."""
    width, height = figure.get_size_inches()
    rows, columns = figure.axes[0].get_subplotspec().get_geometry()[:2]
    top = margins["top"] if top is None else top
    bottom = margins["bottom"] if bottom is None else bottom
    axes_height = (height - top - bottom - (rows - 1) * margins["between"]) / rows
    axes_width = (
        width - margins["left"] - margins["right"] - (columns - 1) * margins["across"]
    ) / columns
    figure.subplots_adjust(
        left=margins["left"] / width,
        right=1.0 - margins["right"] / width,
        top=1.0 - top / height,
        bottom=bottom / height,
        hspace=margins["between"] / axes_height,
        wspace=margins["across"] / axes_width,
    )


def _joint_rows(n: int):
    """A figure with one row of axes per joint: 10 × 6 in for the paper's 2, taller for more
    (laid out by :func:`_fixed_layout`)."""
    figure, axes = _new_figure(n, size=(10.0, max(6.0, 1.9 * n + 2.2)), layout=None)
    _fixed_layout(figure)
    return figure, axes


# The PNGs' zlib level (Pillow's compress_level, through savefig's pil_kwargs). Measured
# on the paper comparison's figures (~1 Mpixel each): Pillow's default level 6 took 43 ms a
# figure, level 1 26 ms for 12 % more bytes (most of what is left is Pillow's choice of
# each row's filter, which it does at every level). Plots are mostly flat colour.
_PNG_LEVEL = 1
# The 2-D axes' titles at the top of their axes, given rather than left to matplotlib's
# automatic placement (y=None), which measures every tick label of the axes at each draw
# to clear decorations above the axes; these axes have none there, so the automatic
# placement puts them here too (the same pixels) and a figure draws about 7 % faster.
_TITLE_Y = 1.0


def save_png(figure: Figure, path, *, dpi: float = _DPI) -> Path:
    """Write ``figure`` (a matplotlib Figure, drawn with Agg) as the PNG ``path``,
    atomically (never a truncated PNG under its own name), its folder made; the path.

    Encoded by matplotlib's savefig (Pillow) at zlib level :data:`_PNG_LEVEL`.
    """
    from drake_arm.outputs import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(figure)
    with atomic_path(path) as temporary:
        figure.savefig(
            temporary, format="png", dpi=dpi, pil_kwargs={"compress_level": _PNG_LEVEL}
        )
    return path


_save = save_png


def _finish_time_axes(axes, title: str) -> None:
    axes[0].figure.suptitle(title)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time t [s]")


def _figure_legend(figure: Figure, axes, margins: Mapping[str, float] = _MARGINS) -> None:
    """One legend for the whole figure, below the axes, from the lines of ``axes`` (one
    entry per label, in the order of the first axes that has it). A figure laid out by
    :func:`_fixed_layout` with ``margins`` gets a deeper bottom margin for each further
    row of entries."""
    unique = {}
    for ax in np.atleast_1d(axes).ravel():
        handles, labels = ax.get_legend_handles_labels()
        for label, handle in zip(labels, handles, strict=True):
            unique.setdefault(label, handle)
    fixed = figure.get_layout_engine() is None  # _fixed_layout's bottom margin holds it
    columns = min(len(unique), 5)
    if fixed and len(unique) > columns:  # more rows of entries: a deeper bottom margin
        rows = -(-len(unique) // columns)
        _fixed_layout(figure, bottom=margins["bottom"] + _LEGEND_ROW * (rows - 1), margins=margins)
    figure.legend(
        unique.values(),
        unique.keys(),
        loc="lower center" if fixed else "outside lower center",
        ncols=columns,
        frameon=False,
    )


# The end-effector figures' margins (in), for :func:`_fixed_layout`: room for a title
# (over a spatial arm's panels, a title and the panels' own titles), tick labels of up to
# six characters ("−0.125"), a y label left of each panel and an x label and a legend row
# below. The axes keep equal scales by their data limits (adjustable="datalim"), so the
# boxes fill the space given.
_PLANAR_MARGINS = {**_MARGINS, "left": 0.9, "right": 0.25, "top": 0.45, "bottom": 0.85}
_SPATIAL_MARGINS = {**_MARGINS, "left": 0.9, "right": 0.3, "top": 0.7, "bottom": 0.85,
                    "across": 0.95}  # fmt: skip
# The spatial end-effector figure's panels: (title, horizontal axis, vertical axis).
_PROJECTIONS = (("top view", 0, 1), ("front view", 0, 2), ("side view", 1, 2))
_AXIS_NAMES = ("x", "y", "z")


def is_planar_path(points: np.ndarray) -> bool:
    """True when every point (K, 3) has the same y (to :data:`PLANAR_TOLERANCE`): the arm
    moves in an x-z plane, as the paper's does."""
    points = np.asarray(points, dtype=float)
    return bool(points.size == 0 or np.ptp(points[:, 1]) <= PLANAR_TOLERANCE)


def end_effector_figure(
    traces: Sequence[Trace],
    robot: RobotModel | None = None,
    *,
    body: str | None = None,
    offset=None,
    target=None,
) -> Figure:
    """Fig. 3: the end-effector paths in the world frame against the reference path.

    ``robot`` is the arm of the traces (None: the paper's arm); the end
    effector is the point ``offset`` of ``body`` (see :func:`end_effector_path`).
    If every point of every path has the same y (a planar arm, as the
    paper's), one axes shows the x-z plane, equal scales on x and z, the
    figure's height following the paths' extent so a flat arc near the top of
    the workspace is not a thin line in a square. Otherwise three axes show
    the orthographic projections on x-y (top), x-z (front) and y-z (side),
    equal scales in each. ``target`` (K, 3), m: an end-effector task's path p*(t),
    drawn as a thin black line over the reference; with it a spatial arm's
    figure adds a fourth, perspective 3-D view of the paths and the target.
    """
    traces = _check_traces(traces)
    robot, body, offset = _robot_and_point(robot, body, offset)
    references = _distinct_references(traces)
    reference_paths = [
        end_effector_path(ref.x_ref, robot, body=body, offset=offset) for ref in references
    ]
    paths = [end_effector_path(trace.x, robot, body=body, offset=offset) for trace in traces]
    target = None if target is None else np.asarray(target, dtype=float).reshape(-1, 3)
    points = np.vstack(reference_paths + paths + ([] if target is None else [target]))
    margin = 0.05 * max(arm_reach(robot), float(np.max(np.ptp(points, axis=0))), 1e-3)
    at_origin = bool(np.allclose(arm_origin(robot), 0.0, atol=1e-12))
    if is_planar_path(points):
        extent = np.ptp(points[:, [0, 2]], axis=0) + margin  # m, x and z
        width = 9.0  # in
        axes_height = float(np.clip(0.8 * width * extent[1] / extent[0], 2.5, 8.0))
        figure, axes = _new_figure(1, size=(width, axes_height + 1.8), layout=None)
        margins = _PLANAR_MARGINS
        panels = [(axes[0], 0, 2)]
        title = "End-effector path in the world frame (○ marks the start)"
    else:
        columns = 3 if target is None else 4  # the fourth: room for the 3-D view
        size = (14.0, 5.6) if target is None else (18.0, 5.6)
        figure, grid = _new_figure(1, columns, size=size, sharex=False, layout=None)
        margins = _SPATIAL_MARGINS
        panels = [(ax, h, v) for ax, (_, h, v) in zip(grid[0], _PROJECTIONS, strict=False)]
        title = "End-effector path in the world frame, three projections (○ marks the start)"
    _fixed_layout(figure, margins=margins)
    for ax, h, v in panels:
        for reference, path in zip(references, reference_paths, strict=True):
            ax.plot(
                path[:, h],
                path[:, v],
                label=_reference_label(reference, references),
                **_REFERENCE_STYLE,
            )
        for trace, style, path in zip(traces, _styles(traces), paths, strict=True):
            ax.plot(
                path[:, h],
                path[:, v],
                color=style.color,
                linestyle=style.linestyle,
                linewidth=1.2,
                label=trace.name,
            )
            ax.plot(path[0, h], path[0, v], marker="o", color=style.color, markersize=5)
        if target is not None:
            ax.plot(target[:, h], target[:, v], **_TARGET_STYLE)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
        if len(panels) == 1:
            where = ", shoulder at 0" if at_origin else ""
            ax.set_xlabel(f"x [m] (horizontal{where})")
            ax.set_ylabel(f"z [m] (up{where})")
            ax.set_title(title, y=_TITLE_Y)
        else:
            ax.set_xlabel(f"{_AXIS_NAMES[h]} [m]")
            ax.set_ylabel(f"{_AXIS_NAMES[v]} [m]")
            view = next(name for name, hh, vv in _PROJECTIONS if (hh, vv) == (h, v))
            ax.set_title(
                f"{view} ({_AXIS_NAMES[h]}-{_AXIS_NAMES[v]})", fontsize="medium", y=_TITLE_Y
            )
    if len(panels) > 1 and target is not None:
        _view_3d(figure, grid[0][3], traces, paths, target)
    if len(panels) > 1:
        figure.suptitle(title)
    _figure_legend(figure, panels[0][0], margins)
    return figure


def _view_3d(figure: Figure, placeholder, traces, paths, target) -> None:
    """A perspective 3-D view of the paths and the target, in place of ``placeholder``."""
    spec = placeholder.get_subplotspec()
    placeholder.remove()
    ax = figure.add_subplot(spec, projection="3d")
    ax.plot(*target.T, color="black", linewidth=0.9)
    for style, path in zip(_styles(traces), paths, strict=True):
        ax.plot(*path.T, color=style.color, linestyle=style.linestyle, linewidth=1.2)
    points = np.vstack([target, *paths])
    # Equal scales: a cube around the points (a flat path stays flat, not stretched).
    centre = (points.min(axis=0) + points.max(axis=0)) / 2
    half = max(float(np.max(np.ptp(points, axis=0))) / 2, 1e-3)
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(centre[1] - half, centre[1] + half)
    ax.set_zlim(centre[2] - half, centre[2] + half)
    ax.set_box_aspect((1.0, 1.0, 1.0))
    ax.locator_params(nbins=4)  # the default's 7-8 labels an axis run into each other
    for name, set_label in zip(_AXIS_NAMES, (ax.set_xlabel, ax.set_ylabel, ax.set_zlabel),
                               strict=True):  # fmt: skip
        set_label(f"{name} [m]")
    ax.set_title("3-D view", fontsize="medium")


def joint_angles_figure(traces: Sequence[Trace], joint_names=None) -> Figure:
    """Fig. 4: each joint's angle q_i and reference q_ref,i against time, one row per joint.

    ``joint_names`` (n names) title the rows; None takes the traces'
    ``joint_names`` when they agree, else the rows are numbered only.
    """
    traces = _check_traces(traces)
    names = _joint_names(traces, joint_names)
    figure, axes = _joint_rows(traces[0].num_joints)
    references = _distinct_references(traces)
    for j, ax in enumerate(axes):
        for reference in references:
            ax.plot(
                reference.t,
                reference.q_ref[:, j],
                label=_reference_label(reference, references),
                **_REFERENCE_STYLE,
            )
        for trace, style in zip(traces, _styles(traces), strict=True):
            ax.plot(
                trace.t,
                trace.q[:, j],
                color=style.color,
                linestyle=style.linestyle,
                linewidth=1.1,
                label=trace.name,
            )
        ax.set_ylabel(f"θ{j + 1} [rad]")
        ax.set_title(_joint_title(j, names), loc="left", fontsize="medium", y=_TITLE_Y)
    _finish_time_axes(axes, "Joint angles")
    _figure_legend(figure, axes)
    return figure


def tracking_errors_figure(traces: Sequence[Trace], joint_names=None) -> Figure:
    """Fig. 5: each joint's tracking error q_i − q_ref,i against time, one row per joint."""
    traces = _check_traces(traces)
    names = _joint_names(traces, joint_names)
    figure, axes = _joint_rows(traces[0].num_joints)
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
        ax.set_title(_joint_title(j, names), loc="left", fontsize="medium", y=_TITLE_Y)
    _finish_time_axes(axes, "Tracking errors")
    _figure_legend(figure, axes)
    return figure


def torques_figure(traces: Sequence[Trace], joint_names=None) -> Figure:
    """Figs. 6-7: each joint's applied torque against time, one row per joint, with that
    joint's ±torque_limit drawn (every distinct limit of the traces)."""
    traces = _check_traces(traces)
    names = _joint_names(traces, joint_names)
    n = traces[0].num_joints
    figure, axes = _joint_rows(n)
    per_joint = [sorted({trace.torque_limit[j] for trace in traces}) for j in range(n)]
    same_everywhere = all(limits == per_joint[0] for limits in per_joint)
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
        for limit in per_joint[j]:
            # Limits that differ between joints are named in their rows' titles.
            label = (
                "torque limit ±" + f"{limit:g} N·m"
                if same_everywhere
                else "torque limit (each row's, in its title)"
            )
            ax.axhline(limit, label=label, **_LIMIT_STYLE)
            ax.axhline(-limit, **_LIMIT_STYLE)
        suffix = (
            " torque"
            if same_everywhere
            else (" torque, limit " + ", ".join(f"±{limit:g} N·m" for limit in per_joint[j]))
        )
        ax.set_ylabel(f"τ{j + 1} [N·m]")
        ax.set_title(_joint_title(j, names, suffix), loc="left", fontsize="medium", y=_TITLE_Y)
    _finish_time_axes(axes, "Control torques")
    _figure_legend(figure, axes)
    return figure


_SUPERSCRIPTS = str.maketrans("-0123456789", "⁻⁰¹²³⁴⁵⁶⁷⁸⁹")


class _LogLabels(LogFormatterSciNotation):
    """Matplotlib's labels of a log axis (10⁻³, 2×10⁻³, ...) as plain text, the exponent
    in Unicode superscripts, instead of mathtext: Agg parses mathtext anew for every
    figure (a new renderer, a new parser cache), ~20 ms for a solve-time figure's labels.
    The same ticks are labelled as by matplotlib's own formatter."""

    def __call__(self, x, pos=None):
        label = super().__call__(x, pos)
        if not (label.startswith("$\\mathdefault{") and label.endswith("}$")):
            return label
        body = label[len("$\\mathdefault{") : -len("}$")].replace("\\times", "×")
        body = re.sub(r"\^\{(-?\d+)\}", lambda m: m.group(1).translate(_SUPERSCRIPTS), body)
        return body.replace("-", "−")  # mathtext's minus sign (a superscript's is done)


def solve_times_figure(traces: Sequence[Trace]) -> Figure:
    """The solver time of each control step of the NMPC traces, log scale, with the period.

    A control step whose solve takes longer than the control period (the
    dashed line of its dt) would not be real-time. Traces without solve times
    (PID) are left out; with none left, the axes say so.
    """
    traces = _check_traces(traces)
    timed = [trace for trace in traces if trace.solve_time is not None and trace.solve_time.size]
    figure, (ax,) = _new_figure(1, size=(10.0, 4.5), layout=None)
    _fixed_layout(figure, top=0.45, bottom=0.6)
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
    ax.set_title("NMPC solve time per control step", y=_TITLE_Y)
    ax.grid(True, which="both", alpha=0.3)
    if timed:
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(_LogLabels())
        ax.yaxis.set_minor_formatter(_LogLabels(labelOnlyBase=False))  # as set_yscale's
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


def plot_end_effector_paths(
    path,
    traces: Sequence[Trace],
    robot: RobotModel | None = None,
    *,
    body: str | None = None,
    offset=None,
    target=None,
) -> Path:
    """Write Fig. 3 (end-effector paths, :func:`end_effector_figure`) to the PNG ``path``."""
    return _save(end_effector_figure(traces, robot, body=body, offset=offset, target=target), path)


def plot_joint_angles(path, traces: Sequence[Trace], joint_names=None) -> Path:
    """Write Fig. 4 (joint angles, :func:`joint_angles_figure`) to the PNG ``path``."""
    return _save(joint_angles_figure(traces, joint_names), path)


def plot_tracking_errors(path, traces: Sequence[Trace], joint_names=None) -> Path:
    """Write Fig. 5 (tracking errors, :func:`tracking_errors_figure`) to the PNG ``path``."""
    return _save(tracking_errors_figure(traces, joint_names), path)


def plot_torques(path, traces: Sequence[Trace], joint_names=None) -> Path:
    """Write Figs. 6-7 (torques and limits, :func:`torques_figure`) to the PNG ``path``."""
    return _save(torques_figure(traces, joint_names), path)


def plot_solve_times(path, traces: Sequence[Trace]) -> Path:
    """Write the NMPC solve times (:func:`solve_times_figure`) to the PNG ``path``."""
    return _save(solve_times_figure(traces), path)


def write_comparison_plots(
    out_dir,
    traces: Sequence[Trace],
    robot: RobotModel | None = None,
    *,
    body: str | None = None,
    offset=None,
    joint_names=None,
    target=None,
) -> list[Path]:
    """Write every figure into ``out_dir`` under the names of :data:`FIGURE_FILES`.

    ``robot``, ``body`` and ``offset`` pick the arm and its end effector
    (:func:`end_effector_figure`; None: the paper's arm; ``target`` an end-effector
    task's path), ``joint_names`` the
    rows' titles (None: the traces'). Returns the paths in the order end
    effector, joint angles, tracking errors, torques, solve times.
    """
    return [write() for write in comparison_figure_writers(
        out_dir, traces, robot, body=body, offset=offset, joint_names=joint_names,
        target=target,
    )]  # fmt: skip


def comparison_figure_writers(
    out_dir,
    traces: Sequence[Trace],
    robot: RobotModel | None = None,
    *,
    body: str | None = None,
    offset=None,
    joint_names=None,
    target=None,
) -> list[Callable[[], Path]]:
    """:func:`write_comparison_plots`'s figures as one function each (no argument, returns
    the PNG's path), in its order: independent pieces of work, e.g. for worker processes
    (:mod:`drake_arm.parallel`). The traces are checked now."""
    out_dir = Path(out_dir)
    traces = _check_traces(traces)
    return [
        functools.partial(
            plot_end_effector_paths,
            out_dir / FIGURE_FILES["end_effector"],
            traces,
            robot,
            body=body,
            offset=offset,
            target=target,
        ),  # fmt: skip
        functools.partial(
            plot_joint_angles, out_dir / FIGURE_FILES["joint_angles"], traces, joint_names
        ),
        functools.partial(
            plot_tracking_errors, out_dir / FIGURE_FILES["tracking_errors"], traces, joint_names
        ),
        functools.partial(plot_torques, out_dir / FIGURE_FILES["torques"], traces, joint_names),
        functools.partial(plot_solve_times, out_dir / FIGURE_FILES["solve_times"], traces),
    ]


__all__ = [
    "CONTROLLERS",
    "FIGURE_FILES",
    "PAPER_END_EFFECTOR",
    "PLANAR_TOLERANCE",
    "Trace",
    "arm_origin",
    "arm_reach",
    "end_effector_figure",
    "end_effector_path",
    "is_planar_path",
    "joint_angles_figure",
    "moving_bodies",
    "plot_end_effector_paths",
    "plot_joint_angles",
    "plot_solve_times",
    "plot_torques",
    "plot_tracking_errors",
    "save_png",
    "solve_times_figure",
    "torques_figure",
    "trace_colors",
    "tracking_errors_figure",
    "write_comparison_plots",
]
