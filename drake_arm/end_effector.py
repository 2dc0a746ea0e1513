"""Tasks in the workspace: Cartesian paths of a point on the arm, and joint references for them.

A :class:`CartesianPath` gives the world position p*(t) (m) that a point fixed on
a body (or frame) of the arm should follow: a circle, a line segment back and
forth, a figure-eight (Gerono's lemniscate), or timed waypoints. With u, w an
orthonormal pair in the plane normal to n (u the world axis least aligned with n,
projected on the plane, first of x, y, z on ties; w = n × u) and φ = 2π t/T + φ₀:

    circle     p*(t) = c + r (cos φ u + sin φ w)          (counter-clockwise about n)
    figure8    p*(t) = c + r (sin φ u + sin φ cos φ w)    (width 2r along u, r along w)
    line       p*(t) = a + (b − a)(1 − cos(2π t/T))/2      (a → b → a, at rest at a and b)
    waypoints  a cubic spline through (t_i, p_i), at rest at the first and last (clamped),
               held after the last

:func:`SolvePathIk` turns a path into joint positions with Drake's
``InverseKinematics`` at evenly spaced samples (the point on the target; the
controller's position bounds; a quadratic cost ‖q − q₀‖² towards the first
sample's solution q₀, which for a redundant arm picks the solution nearest q₀, a
function of the point, so that a closed path closes in joint space; each solve
warm-started from the previous sample's solution), then polishes each solution
(when within :data:`POLISH_RADIUS`) by Gauss-Newton steps on the point's
translational Jacobian to :data:`POSITION_TOLERANCE`. The first sample also tries
the guess moved by ±0.5 rad (q = 0 is often singular). A point the arm cannot
reach, a singular point (the Jacobian's smallest singular value below
:data:`SINGULAR_TOLERANCE`) and a jump between samples that the velocity limit
forbids are each a :class:`ValueError` naming the time and the point.

:class:`EndEffectorPathReference` is the joint reference: a cubic spline with
continuous second derivatives through the IK samples (periodic end conditions
for the closed shapes, which repeat every period; zero velocity at both ends for
waypoints), so that v_ref and v̇_ref (the NMPC's feed-forward) are its exact
derivatives. It also keeps the path, the frame and the offset, for the
end-effector metrics and plots.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.solvers import Solve
from pydrake.trajectories import PiecewisePolynomial

from drake_arm.references import JointReference, TrajectoryReference

SHAPES = ("circle", "line", "figure8", "waypoints")
POSITION_TOLERANCE = 1e-9  # m, |p(q_k) − p*(t_k)| after polishing each IK sample
# m/rad: below this smallest singular value of the point's translational Jacobian the
# arm is (near) singular there: the joint speeds the path needs grow as 1/σ.
SINGULAR_TOLERANCE = 1e-3
_POLISH_STEPS = 8
POLISH_RADIUS = 1e-3  # m: a solver's answer this close to the target is polished


def _vector3(owner: str, name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float) if _is_sequence(value) else None
    if array is None or array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{owner}.{name} = {value!r} is not allowed: 3 finite numbers (m)")
    return array


def _is_sequence(value) -> bool:
    try:
        return all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
    except TypeError:
        return False


def _positive(owner: str, name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
        math.isfinite(value) and value > 0
    ):
        raise ValueError(f"{owner}.{name} = {value!r} is not allowed: a finite number > 0")
    return float(value)


def plane_axes(normal) -> tuple[np.ndarray, np.ndarray]:
    """(u, w): the orthonormal pair of the plane normal to ``normal`` (module docstring)."""
    n = np.asarray(normal, dtype=float)
    n = n / np.linalg.norm(n)
    axis = int(np.argmin(np.abs(n)))  # argmin returns the first of equal entries
    e = np.zeros(3)
    e[axis] = 1.0
    u = e - (e @ n) * n
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


@dataclasses.dataclass(frozen=True)
class CartesianPath:
    """A path p*(t) in the world frame (m); see the module docstring for the shapes.

    Give ``center``, ``radius``, ``normal``, ``period`` and ``start_angle`` for a
    circle or a figure-eight, ``start``, ``end`` and ``period`` for a line, and
    ``waypoints`` (rows t, x, y, z: strictly increasing times from 0 s, at least 2)
    for waypoints.
    """

    shape: str = "circle"
    center: tuple[float, ...] = (0.0, 0.0, 0.0)  # m
    radius: float = 0.1  # m
    normal: tuple[float, ...] = (0.0, 0.0, 1.0)  # the plane's normal (any length > 0)
    period: float = 1.0  # s, one lap (circle, figure8) or there and back (line)
    start_angle: float = 0.0  # rad, φ₀
    start: tuple[float, ...] = (0.0, 0.0, 0.0)  # m, the line's a
    end: tuple[float, ...] = (0.0, 0.0, 0.0)  # m, the line's b
    waypoints: tuple[tuple[float, ...], ...] = ()  # rows (t s, x m, y m, z m)

    def __post_init__(self):
        owner = "CartesianPath"
        if self.shape not in SHAPES:
            raise ValueError(
                f"{owner}.shape = {self.shape!r} is not allowed: one of {', '.join(SHAPES)}"
            )
        if self.shape in ("circle", "figure8"):
            object.__setattr__(self, "center", tuple(_vector3(owner, "center", self.center)))
            normal = _vector3(owner, "normal", self.normal)
            if not np.linalg.norm(normal) > 1e-9:
                raise ValueError(f"{owner}.normal = {self.normal!r} is not allowed: not zero")
            object.__setattr__(self, "normal", tuple(normal))
            object.__setattr__(self, "radius", _positive(owner, "radius", self.radius))
            if isinstance(self.start_angle, bool) or not (
                isinstance(self.start_angle, int | float) and math.isfinite(self.start_angle)
            ):
                raise ValueError(
                    f"{owner}.start_angle = {self.start_angle!r} is not allowed: a finite "
                    "number (rad)"
                )
        if self.shape == "line":
            a = _vector3(owner, "start", self.start)
            b = _vector3(owner, "end", self.end)
            if not np.linalg.norm(b - a) > 0:
                raise ValueError(
                    f"{owner}.end = {self.end!r} is not allowed: it must differ from start"
                )
            object.__setattr__(self, "start", tuple(a))
            object.__setattr__(self, "end", tuple(b))
        if self.shape != "waypoints":
            object.__setattr__(self, "period", _positive(owner, "period", self.period))
            return
        rows = [tuple(float(v) for v in row) for row in self.waypoints]
        if len(rows) < 2:
            raise ValueError(
                f"{owner}.waypoints has {len(rows)} rows: give at least 2 rows [t, x, y, z]"
            )
        for i, row in enumerate(rows):
            if len(row) != 4 or not all(math.isfinite(v) for v in row):
                raise ValueError(
                    f"{owner}.waypoints[{i}] = {list(row)!r} is not allowed: 4 finite numbers "
                    "[t (s), x, y, z (m)]"
                )
            if i == 0 and row[0] != 0.0:
                raise ValueError(
                    f"{owner}.waypoints[0] has t = {row[0]!r} s: the first waypoint is at t = 0"
                )
            if i > 0 and not row[0] > rows[i - 1][0]:
                raise ValueError(
                    f"{owner}.waypoints[{i}] has t = {row[0]!r} s: the times must increase "
                    f"strictly (the row before has {rows[i - 1][0]!r} s)"
                )
        object.__setattr__(self, "waypoints", tuple(rows))

    @property
    def periodic(self) -> bool:
        """True for the closed shapes (circle, figure8, line), which repeat every period."""
        return self.shape != "waypoints"

    @property
    def end_time(self) -> float:
        """s: one period, or the last waypoint's time."""
        return self.waypoints[-1][0] if self.shape == "waypoints" else self.period

    def _waypoint_spline(self) -> PiecewisePolynomial:
        table = np.array(self.waypoints)
        zero = np.zeros((3, 1))
        return PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
            table[:, 0], table[:, 1:].T, zero, zero
        )

    def positions(self, times) -> np.ndarray:
        """p*(t) at each of ``times`` (s): shape (len(times), 3), m."""
        t = np.atleast_1d(np.asarray(times, dtype=float))
        if self.shape == "waypoints":
            spline = self._waypoint_spline()
            clipped = np.clip(t, 0.0, self.end_time)
            return np.array(spline.vector_values(list(clipped))).T.reshape(-1, 3)
        if self.shape == "line":
            a, b = np.array(self.start), np.array(self.end)
            s = (1.0 - np.cos(2.0 * np.pi * t / self.period)) / 2.0
            return a + s[:, None] * (b - a)
        u, w = plane_axes(self.normal)
        phi = 2.0 * np.pi * t / self.period + self.start_angle
        c = np.array(self.center)
        if self.shape == "circle":
            along_u, along_w = np.cos(phi), np.sin(phi)
        else:
            along_u, along_w = np.sin(phi), np.sin(phi) * np.cos(phi)
        return c + self.radius * (along_u[:, None] * u + along_w[:, None] * w)


def _point(point) -> str:
    return "[" + ", ".join(f"{p:.4g}" for p in point) + "] m"


def ResolveFrame(robot, frame: str | None):
    """The Drake frame named ``frame`` (a body's or a frame's) of ``robot``; None: the body
    moved by the last joint. A name the model lacks is a ValueError listing its bodies."""
    plant = robot.plant
    name = robot.end_effector_body if frame is None else frame
    if not isinstance(name, str) or not plant.HasFrameNamed(name, robot.model_instance):
        raise ValueError(
            f"frame = {frame!r} is not a body or frame of {robot.source}; its bodies are "
            + ", ".join(robot.body_names())
        )
    return plant.GetFrameByName(name, robot.model_instance)


def SolvePathIk(
    robot,
    targets: np.ndarray,
    times: np.ndarray,
    *,
    frame: str | None,
    offset=(0.0, 0.0, 0.0),
    lower,
    upper,
    initial_guess=None,
    velocity_limit=None,
) -> np.ndarray:
    """Joint positions (K, n) that put the point ``offset`` (m, in ``frame``) of ``robot``
    on ``targets`` (K, 3), m, at ``times`` (K), s; see the module docstring.

    ``lower``/``upper`` (rad, n) bound q; ``initial_guess`` (n, default: 0 moved into the
    bounds) starts the first sample; with ``velocity_limit`` (rad/s, n) a step between two
    samples faster than the limit is an error (a branch change or a singularity).
    """
    plant = robot.plant
    n = robot.num_joints
    drake_frame = ResolveFrame(robot, frame)
    offset = np.asarray(offset, dtype=float).reshape(3)
    lower, upper = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    if initial_guess is None or len(initial_guess) == 0:
        q = np.clip(np.zeros(n), lower, upper)
    else:
        q = np.asarray(initial_guess, dtype=float).reshape(n)
    context = plant.CreateDefaultContext()
    world = plant.world_frame()
    solutions = np.empty((len(times), n))

    def position(q_k):
        plant.SetPositions(context, robot.model_instance, q_k)
        return plant.CalcPointsPositions(context, drake_frame, offset, world).ravel()

    def jacobian(q_k):
        plant.SetPositions(context, robot.model_instance, q_k)
        J = plant.CalcJacobianTranslationalVelocity(
            context, JacobianWrtVariable.kQDot, drake_frame, offset, world, world
        )
        return J  # the plant holds only this arm: its q is the arm's

    for k, (t, target) in enumerate(zip(times, targets, strict=True)):
        where = f"the point {_point(target)} at t = {t:.4g} s"
        # The first sample may start from a singular guess (q = 0 is often the arm
        # stretched out): then from the guess moved by ±0.5 rad, alternating per joint.
        shift = 0.5 * (-1.0) ** np.arange(n)
        starts = [q]
        if k == 0:
            starts += [np.clip(q + shift, lower, upper), np.clip(q - shift, lower, upper)]
        for start in starts:
            q_new = _solve_ik(plant, drake_frame, offset, target, lower, upper,
                              nominal=start if k == 0 else solutions[0], start=start)  # fmt: skip
            miss = float(np.linalg.norm(target - position(q_new)))
            for _ in range(_POLISH_STEPS if miss <= POLISH_RADIUS else 0):
                # Gauss-Newton on the residual, minimal-norm steps
                residual = target - position(q_new)
                if np.linalg.norm(residual) <= POSITION_TOLERANCE * 1e-3:
                    break
                q_new = q_new + np.linalg.lstsq(jacobian(q_new), residual, rcond=None)[0]
            miss = float(np.linalg.norm(target - position(q_new)))
            inside = np.all(q_new >= lower - 1e-9) and np.all(q_new <= upper + 1e-9)
            if miss <= POSITION_TOLERANCE and inside:
                break
        if not miss <= POSITION_TOLERANCE:
            raise ValueError(
                f"{where} is out of reach of {drake_frame.name()} (offset {_point(offset)}): "
                f"inverse kinematics within the joint bounds misses it by {miss:.3g} m"
            )
        if np.any(q_new < lower - 1e-9) or np.any(q_new > upper + 1e-9):
            joint = int(np.flatnonzero((q_new < lower - 1e-9) | (q_new > upper + 1e-9))[0])
            raise ValueError(
                f"{where} needs joint {joint + 1} at {q_new[joint]:.4g} rad, outside its "
                f"bounds [{lower[joint]:.4g}, {upper[joint]:.4g}] rad"
            )
        q_new = np.clip(q_new, lower, upper)
        sigma = np.linalg.svd(jacobian(q_new), compute_uv=False)[: min(3, n)]
        if sigma[-1] < SINGULAR_TOLERANCE:
            raise ValueError(
                f"{where} is singular for {drake_frame.name()}: the smallest singular value "
                f"of its Jacobian is {sigma[-1]:.3g} m/rad (< {SINGULAR_TOLERANCE:g})"
            )
        if k > 0 and velocity_limit is not None:
            speed = np.abs(q_new - q) / (t - times[k - 1])
            too_fast = np.flatnonzero(speed > np.asarray(velocity_limit))
            if too_fast.size:
                joint = int(too_fast[0])
                raise ValueError(
                    f"{where}: joint {joint + 1} must move at {speed[joint]:.4g} rad/s from the "
                    f"sample before (limit {np.asarray(velocity_limit)[joint]:.4g} rad/s): a "
                    "singularity or a jump to another inverse-kinematics branch"
                )
        solutions[k] = q = q_new
    return solutions


def _solve_ik(plant, frame, offset, target, lower, upper, *, nominal, start) -> np.ndarray:
    """One InverseKinematics solve: the point on ``target``, q in the bounds, nearest
    ``nominal`` (for a redundant arm, a function of the point: a closed path closes in
    joint space), started from ``start``. The solver's answer, which may miss."""
    ik = InverseKinematics(plant, with_joint_limits=False)
    q_var = ik.q()
    ik.AddPositionConstraint(frame, offset, plant.world_frame(), target, target)
    program = ik.get_mutable_prog()
    program.AddBoundingBoxConstraint(lower, upper, q_var)
    program.AddQuadraticErrorCost(np.eye(len(start)), nominal, q_var)
    program.SetInitialGuess(q_var, start)
    return Solve(program).GetSolution(q_var)


class EndEffectorPathReference(TrajectoryReference):
    """The joint reference of a :class:`CartesianPath` (module docstring), with the task.

    ``frame`` and ``offset`` name the tracked point; :meth:`target_positions` is p*(t).
    ``times`` and ``samples`` are the IK samples the spline passes through.
    """

    def __init__(self, path: CartesianPath, trajectory, *, frame: str, offset, times, samples):
        super().__init__(trajectory, period=path.period if path.periodic else None)
        self.path = path
        self.frame = frame
        self.offset = tuple(float(v) for v in offset)
        self.sample_times = np.array(times)
        self.samples = np.array(samples)

    def target_positions(self, times) -> np.ndarray:
        """p*(t) (K, 3), m, at ``times``; a periodic path repeats, waypoints are held."""
        return self.path.positions(times)

    def centre(self) -> np.ndarray:
        """rad (n): the mean of the IK samples (the LQR terminal weight's rest pose)."""
        return self.samples[:-1].mean(axis=0) if self.path.periodic else self.samples.mean(0)


class PathTargetReference(JointReference):
    """An end-effector path tracked in the NMPC's cost, without inverse kinematics along it.

    The joint reference is the constant pose q₀ (rad), the joint-space regulariser of the
    cost (the arm's redundancy), with v_ref = v̇_ref = 0; the task is the path itself
    (:meth:`target_positions`), as for :class:`EndEffectorPathReference`. ``start_state``
    is [q₀; v₀] with q₀ the inverse kinematics of p*(0) (the one IK solve) and v₀ = J⁺ṗ*(0),
    so that the arm starts on the path, moving along it.
    """

    def __init__(self, path: CartesianPath, *, frame: str, offset, q0, v0):
        self.path = path
        self.frame = frame
        self.offset = tuple(float(v) for v in offset)
        self._q0 = np.array(q0, dtype=float)
        self.start_state = np.concatenate([self._q0, np.asarray(v0, dtype=float)])

    @property
    def num_joints(self) -> int:
        return self._q0.size

    def evaluate(self, t: float):
        n = self.num_joints
        return self._q0.copy(), np.zeros(n), np.zeros(n)

    def evaluate_many(self, times: np.ndarray) -> np.ndarray:
        n, count = self.num_joints, len(np.atleast_1d(times))
        return np.hstack([np.tile(self._q0, (count, 1)), np.zeros((count, 2 * n))])

    def target_positions(self, times) -> np.ndarray:
        """p*(t) (K, 3), m."""
        return self.path.positions(times)

    def centre(self) -> np.ndarray:
        return self._q0.copy()


def MakePathTargetReference(
    robot, path: CartesianPath, *, frame=None, offset=(0.0, 0.0, 0.0), lower, upper,
    initial_guess=None,
) -> PathTargetReference:  # fmt: skip
    """The :class:`PathTargetReference` of ``path``: IK of its first point only."""
    offset = np.asarray(offset, dtype=float).reshape(3)
    (q0,) = SolvePathIk(
        robot, path.positions([0.0]), np.array([0.0]), frame=frame, offset=offset,
        lower=lower, upper=upper, initial_guess=initial_guess,
    )  # fmt: skip
    drake_frame = ResolveFrame(robot, frame)
    plant = robot.plant
    context = plant.CreateDefaultContext()
    plant.SetPositions(context, robot.model_instance, q0)
    J = plant.CalcJacobianTranslationalVelocity(
        context, JacobianWrtVariable.kQDot, drake_frame, offset, plant.world_frame(),
        plant.world_frame(),
    )  # fmt: skip
    h = 1e-6 * path.end_time  # ṗ*(0) by a central difference (a periodic path: exact enough)
    p_dot = (path.positions([h]) - path.positions([-h]))[0] / (2 * h)
    if not path.periodic:
        p_dot = (path.positions([h]) - path.positions([0.0]))[0] / h
    v0 = np.linalg.lstsq(J, p_dot, rcond=None)[0]
    return PathTargetReference(path, frame=drake_frame.name(), offset=offset, q0=q0, v0=v0)


def MakeEndEffectorPathReference(
    robot,
    path: CartesianPath,
    *,
    frame: str | None = None,
    offset=(0.0, 0.0, 0.0),
    lower,
    upper,
    velocity_limit=None,
    initial_guess=None,
    sample_step: float = 0.02,
) -> EndEffectorPathReference:
    """IK along ``path`` every ``sample_step`` s or less (:func:`SolvePathIk`), splined.

    A closed path is solved over one period and must come back to its first sample
    (else a ValueError: e.g. a continuous joint wound by a turn).
    """
    sample_step = _positive("EndEffectorPath", "sample_step", sample_step)
    end = path.end_time
    count = max(int(math.ceil(end / sample_step)), 3 if path.periodic else 2)
    times = np.linspace(0.0, end, count + 1)
    targets = path.positions(times)
    name = ResolveFrame(robot, frame).name()
    samples = SolvePathIk(
        robot,
        targets,
        times,
        frame=frame,
        offset=offset,
        lower=lower,
        upper=upper,
        initial_guess=initial_guess,
        velocity_limit=velocity_limit,
    )
    if path.periodic:
        gap = float(np.max(np.abs(samples[-1] - samples[0])))
        if gap > 1e-6:
            raise ValueError(
                f"EndEffectorPath: the joint solution after one period (t = {end:.4g} s) is "
                f"{gap:.3g} rad away from its start: the path does not close in joint space "
                "(give initial_guess, or another path)"
            )
        samples[-1] = samples[0]
        trajectory = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
            times, samples.T, periodic_end_condition=True
        )
    else:
        zero = np.zeros((robot.num_joints, 1))
        trajectory = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
            times, samples.T, zero, zero
        )
    return EndEffectorPathReference(
        path, trajectory, frame=name, offset=offset, times=times, samples=samples
    )
