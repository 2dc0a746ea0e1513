"""Closed-loop scenarios as typed data, loadable from YAML.

A :class:`Scenario` says everything one closed-loop run needs: the arm, which
plant model simulates it, the controller and its settings, the reference, the
initial state, the duration and the seed. It is loaded with Drake's
``pydrake.common.yaml.yaml_load_typed`` (as Drake's ``hardware_sim``
scenarios are) through :func:`load_scenario`, and saved with
:func:`save_scenario`::

    model: package://drake_arm/iiwa14.urdf   # or a URDF/SDF path relative to this file;
                                             # left out: the paper's two-link arm
    controller: !PidSpec        # the tag picks the controller; no tag means NMPC
      kp: [400.0, 400.0]        # one entry per joint (one number: every joint)
      dt: 0.01
    reference:
      amplitude: [0.4, 0.3]
    duration: 50.0

Sizes come from the model: every per-joint list (gains, R, limits, the
reference's sinusoids, torque pulses) has n entries, Q and ``initial_state``
2n (angles then velocities), ``noise_std`` 2n. Per-joint lists also take a
single number for every joint. Limits left out are the model's (URDF
``lower``/``upper``, ``velocity``, ``effort``; ±π for a continuous joint).

Why these dataclasses rather than the controllers' own configs: the YAML
loader sets fields one by one (so it cannot fill frozen dataclasses), reads
lists but not tuples, and needs real (not postponed, string) annotations.
Each spec here is a plain, mutable mirror that converts to the controller's
frozen config with ``to_config()``, which also runs that config's own checks.
This module therefore must not use ``from __future__ import annotations``.

Why the specs are not the controllers' configs: a spec is what the user wrote,
relative to the model (limits left out are the URDF's, one number stands for
every joint), and ``to_config(limits)`` resolves it against the model's parse
into the controller's complete, frozen config. The default scenario's NMPC keeps
the paper's Table 1 Q = diag(55, 55, 0.1, 0.1), R = diag(1e-3, 1e-3); the
paper's own runs are :func:`drake_arm.studies.paper_2020.paper_scenarios`.
"""

import dataclasses
import functools
import math
import types
import typing
from pathlib import Path

import numpy as np

from drake_arm.arm_model import JointLimits
from drake_arm.bounds import check_number, check_numbers, check_rk4_steps, check_samples
from drake_arm.controllers.ocp import BACKENDS
from drake_arm.end_effector import SHAPES
from drake_arm.params import ArmParams
from drake_arm.references import Sinusoid
from drake_arm.yaml_input import (
    TaggedMapping,
    describe_yaml_error,
    one_line,
    parse_yaml,
    read_yaml_file,
    short_repr,
    short_text,
)

PLANTS = ("multibody", "lagrange", "paper")  # "paper": Lagrangian arm with eq. (11) as printed
# Beyond this many automatic RK4 substeps per prediction step, loading asks for a choice.
MAX_AUTO_SUBSTEPS = 8


class ScenarioError(ValueError):
    """A scenario file or value that cannot be used; the message says why and where."""


def _check_choice(owner: str, name: str, value, allowed) -> None:
    if value not in allowed:
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: choose one of {', '.join(allowed)}"
        )


def _check_finite(owner: str, name: str, value, *, minimum=-math.inf, strict=False) -> None:
    try:
        ok = math.isfinite(value) and (value > minimum if strict else value >= minimum)
    except TypeError:
        ok = False
    if not ok:
        bound = f"{'>' if strict else '>='} {minimum:g}" if math.isfinite(minimum) else "finite"
        raise ValueError(f"{owner}.{name} = {value!r} is not allowed: it must be a number {bound}")


def _check_vector(
    owner: str,
    name: str,
    value,
    size: int | None,
    *,
    minimum=-math.inf,
    strict=False,
    what="",
    key: str | None = None,
):
    """Check a list of ``size`` finite numbers (each >= or > ``minimum``, and in
    ``bounds.LIMITS[key]``); ``size`` None: any non-empty length (checked against the model
    later)."""
    if not isinstance(value, list | tuple) or (len(value) != size if size else not value):
        count = f"{size} numbers" if size else "numbers"
        raise ValueError(f"{owner}.{name} = {value!r} is not allowed: give a list of {count}{what}")
    for i, entry in enumerate(value):
        _check_finite(owner, f"{name}[{i}]", entry, minimum=minimum, strict=strict)
    if key is not None:
        check_numbers(owner, name, value, key)


MAX_NAME_LENGTH = 100  # characters of Scenario.name


def _check_name(owner: str, name) -> None:
    """A run's name goes into table.md, plots, metrics.json and the terminal: 1 to
    MAX_NAME_LENGTH printable characters (Python's str.isprintable: no control characters,
    escapes, line breaks or tabs), not only spaces, and no "|" (a table.md column)."""
    rule = (
        f"a name is 1 to {MAX_NAME_LENGTH} printable characters (letters, digits, spaces, "
        "punctuation; no control characters or '|')"
    )
    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"{owner}.name = {short_repr(name)} is not allowed: {rule}")
    if len(name) > MAX_NAME_LENGTH:
        raise ValueError(
            f"{owner}.name = {short_repr(name)} is not allowed: it has {len(name)} characters; "
            + rule
        )
    bad = next((i for i, c in enumerate(name) if not c.isprintable() or c == "|"), None)
    if bad is not None:
        raise ValueError(
            f"{owner}.name = {short_repr(name)} is not allowed: its character {bad + 1} is "
            f"{name[bad]!r} (U+{ord(name[bad]):04X}); {rule}"
        )


def _listify(spec, names) -> None:
    """One number given for a per-joint field (Python API or YAML) is a one-entry list."""
    for name in names:
        value = getattr(spec, name)
        if isinstance(value, int | float) and not isinstance(value, bool):
            setattr(spec, name, [float(value)])
        elif isinstance(value, tuple):
            setattr(spec, name, list(value))


def _per_joint(owner: str, name: str, value, n: int, *, model: str) -> list[float]:
    """A per-joint list of n entries: one entry applies to every joint."""
    if value is None:
        return None
    if len(value) == 1:
        return [float(value[0])] * n
    if len(value) != n:
        raise ValueError(
            f"{owner}.{name} = {list(value)!r} is not allowed: the model ({model}) has {n} "
            f"joints; give {n} numbers (or one for every joint)"
        )
    return [float(v) for v in value]


def _pair(value) -> list[float]:
    """A per-joint pair as a list, from a scalar or a sequence of two."""
    if isinstance(value, int | float):
        return [float(value), float(value)]
    return [float(entry) for entry in value]


# The NMPC's default guards (NmpcSpec.reference_governor, NmpcSpec.terminal_hold):
# fractions of the torque limit. Measured (README "Robustness"): 0.9 and 0.9 keep the
# paper's arm in its bounds on the 1.5 rad reference for 50 s at dt = 0.01 and 0.1 s.
SAFE_GOVERNOR = 0.9
SAFE_HOLD = 0.9


@dataclasses.dataclass
class ArmSpec:
    """The arm's masses, lengths and gravity (the paper's Table 1); see ArmParams."""

    M1: float = 1.0  # kg, point mass at the elbow
    M2: float = 1.0  # kg, point mass at the end effector
    L1: float = 1.0  # m, shoulder to elbow
    L2: float = 1.0  # m, elbow to end effector
    g: float = 9.81  # m/s², gravity along -z

    def __post_init__(self):
        self.to_params()  # ArmParams names the field and value of a bad entry

    def to_params(self) -> ArmParams:
        """The :class:`ArmParams` of this spec."""
        return ArmParams(M1=self.M1, M2=self.M2, L1=self.L1, L2=self.L2, g=self.g)


@dataclasses.dataclass
class PayloadSpec:
    """A point mass fixed to a body of the arm (see robot_model.Payload)."""

    body: str = ""  # the body (URDF link) it is fixed to
    mass: float = 0.0  # kg, > 0
    position: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])  # m

    # Checked where the scenario uses it (Scenario.__post_init__): Drake's YAML loader first
    # builds this class with its defaults, which are no payload.
    def to_payload(self):
        from drake_arm.robot_model import Payload

        try:
            payload = Payload(body=self.body, mass=self.mass, position=tuple(self.position))
        except (TypeError, ValueError) as error:
            raise ValueError(str(error).replace("Payload.", "PayloadSpec.")) from None
        check_number("PayloadSpec", "mass", self.mass, "payload_mass")
        check_numbers("PayloadSpec", "position", self.position, "position")
        return payload


@dataclasses.dataclass
class PayloadStepSpec:
    """A point mass the plant picks up at ``time`` (s): from then on it carries ``mass`` (kg)
    at ``position`` (m, in the body's frame) on ``body``; the controller is not told."""

    time: float = 0.0  # s, >= 0
    body: str = ""
    mass: float = 0.0  # kg, > 0
    position: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])  # m

    def to_payload(self):
        spec = PayloadSpec(body=self.body, mass=self.mass, position=self.position)
        try:
            return spec.to_payload()
        except ValueError as error:
            raise ValueError(str(error).replace("PayloadSpec.", "PayloadStepSpec.")) from None


@dataclasses.dataclass
class NmpcSpec:
    """Settings of the NMPC (mirrors ``controllers.ocp.NmpcConfig``; defaults: Table 1)."""

    horizon: int = 5  # N, prediction nodes
    dt: float = 0.1  # s, control (sampling) period
    prediction_step: float | None = None  # s, RK4 step h of the prediction; None: h = dt
    # RK4 steps per prediction interval; None: as few as keep h·λ <= 1 per step for the
    # model's fastest joint-damping rate λ (1 for the paper's undamped arm).
    prediction_substeps: int | None = None
    # "rk4" (the paper's eq. (20)) or "implicit_midpoint" (A-stable: for stiff joint damping,
    # e.g. the iiwa's, where RK4 would need more than MAX_AUTO_SUBSTEPS substeps).
    prediction_method: str = "rk4"
    # IPOPT's Hessian (backend casadi, and the fast backend's fallback): "exact" or
    # "gauss-newton" (the cost's constant Hessian: the same optimum, ~4x cheaper at 7 DOF).
    ipopt_hessian: str = "exact"
    Q: list[float] = dataclasses.field(default_factory=lambda: [55.0, 55.0, 0.1, 0.1])  # diag
    R: list[float] = dataclasses.field(default_factory=lambda: [1e-3, 1e-3])  # diag, 1/(N·m)²
    terminal_cost: str = "lqr"  # "lqr" (DARE of the linearisation) or "stage" (Q_N = Q)
    torque_reference: str = "feedforward"  # "feedforward" (inverse dynamics) or "zero"
    # Hard bounds, per joint (one number: every joint); left out: the model's (URDF).
    angle_limit: list[float] | None = None  # rad, |θ_i| <= angle_limit_i (±π: continuous)
    velocity_limit: list[float] | None = None  # rad/s, |θ̇_i| bound
    torque_limit: list[float] | None = None  # N·m, |τ_i| bound
    # The prediction model: "lagrange" generated from the model file (as the plant);
    # "paper" (the paper's arm only) its hand-written equations with eq. (11) as printed.
    coriolis: str = "lagrange"
    # rad (n), the pose at rest of the LQR terminal weight; left out: the reference's
    # centre (a sinusoid's offset; q = 0, upright, for the paper's default).
    terminal_pose: list[float] | None = None
    backend: str = "casadi"  # "casadi" (IPOPT), "fast" (SQP + IPOPT fallback) or "drake"
    max_iter: int = 100  # solver iteration limit per sample
    tolerance: float = 1e-8  # solver convergence tolerance (IPOPT's tol)
    warm_start: bool = True  # start each solve from the shifted previous solution
    # s, cap on one solve's wall time (a failure: fallback torque, flagged); None: no cap.
    max_solve_time: float | None = None
    # The NMPC's two guards against a reference the torque limits cannot follow, on by
    # default (neither acts while the reference needs at most 90 % of the limit, as the
    # paper's does: its runs are unchanged). Measured on the paper's arm: each alone lets
    # the 1.5 rad reference throw the arm out of its bounds, both keep it in (README).
    # A reference governor (NmpcConfig.reference_governor): a reference that needs more
    # than this fraction of the torque limit is tracked scaled towards its centre, so the
    # arm is not led where it cannot be held. None: the reference as given.
    reference_governor: float | None = SAFE_GOVERNOR
    # The terminal hold (NmpcConfig.terminal_hold): on samples whose reference needs more
    # than the torque limit, the plan ends at rest at a pose held within this fraction of
    # the limit. None: off.
    terminal_hold: float | None = SAFE_HOLD

    def __post_init__(self):
        owner = "NmpcSpec"
        for name in ("reference_governor", "terminal_hold"):
            value = getattr(self, name)
            if value is not None:
                try:
                    check_number(owner, name, value, "torque_fraction")
                except ValueError as error:
                    raise ValueError(f"{error}; or null (off)") from None
        _listify(self, ("Q", "R", "angle_limit", "velocity_limit", "torque_limit", "terminal_pose"))
        check_number(owner, "horizon", self.horizon, "horizon")
        check_number(owner, "dt", self.dt, "control_period")
        if self.prediction_step is not None:
            check_number(owner, "prediction_step", self.prediction_step, "prediction_step")
        _check_vector(owner, "Q", self.Q, None, minimum=0.0, key="state_weight")
        _check_vector(owner, "R", self.R, None, minimum=0.0, strict=True, key="torque_weight")
        _check_choice(owner, "terminal_cost", self.terminal_cost, ("lqr", "stage"))
        _check_choice(owner, "torque_reference", self.torque_reference, ("feedforward", "zero"))
        for name in ("angle_limit", "velocity_limit", "torque_limit"):
            value = getattr(self, name)
            if value is not None:
                _check_vector(owner, name, value, None, minimum=0.0, strict=True, key=name)
        if self.terminal_pose is not None:
            _check_vector(owner, "terminal_pose", self.terminal_pose, None, key="angle")
        _check_choice(
            owner, "prediction_method", self.prediction_method, ("rk4", "implicit_midpoint")
        )
        _check_choice(owner, "ipopt_hessian", self.ipopt_hessian, ("exact", "gauss-newton"))
        if self.prediction_substeps is not None:
            try:
                check_number(
                    owner, "prediction_substeps", self.prediction_substeps, "prediction_substeps"
                )
            except ValueError as error:
                raise ValueError(
                    f"{error}; or null (chosen from the model's joint damping)"
                ) from None
        _check_choice(owner, "coriolis", self.coriolis, ("lagrange", "paper"))
        _check_choice(owner, "backend", self.backend, BACKENDS)
        check_number(owner, "max_iter", self.max_iter, "max_iter")
        check_number(owner, "tolerance", self.tolerance, "tolerance")
        if not isinstance(self.warm_start, bool):
            raise ValueError(f"{owner}.warm_start = {self.warm_start!r}: give true or false")
        if self.max_solve_time is not None:
            check_number(owner, "max_solve_time", self.max_solve_time, "max_solve_time")
        check_rk4_steps(owner, self.horizon, self.prediction_substeps or 1)

    @property
    def kind(self) -> str:
        return "nmpc"

    @property
    def h(self) -> float:
        """The prediction step h (s): ``prediction_step``, or ``dt`` when that is None."""
        return self.dt if self.prediction_step is None else self.prediction_step

    @staticmethod
    def from_preset(name: str) -> "NmpcSpec":
        """A spec with the settings of ``controllers.ocp.nmpc_preset(name)`` (its limits left
        to the model: the paper's arm has the presets' ±π, 10 rad/s, 20 N·m; the guards,
        ``reference_governor`` and ``terminal_hold``, the spec's defaults)."""
        from drake_arm.controllers.ocp import nmpc_preset

        config = nmpc_preset(name)
        names = {f.name for f in dataclasses.fields(NmpcSpec)}
        values = {
            k: list(v) if isinstance(v, tuple) else v
            for k, v in dataclasses.asdict(config).items()
            if k in names
            and k
            not in (
                "velocity_limit",
                "torque_limit",
                "terminal_pose",
                "reference_governor",
                "terminal_hold",
            )
        }
        return NmpcSpec(**values)

    def to_config(
        self,
        limits: JointLimits,
        *,
        terminal_pose=None,
        model: str = "the model",
    ):
        """The controller's ``NmpcConfig`` for an arm with the model's ``limits`` (imports
        the NMPC lazily). ``terminal_pose`` is the default of the field of that name; RK4
        substeps left out are 1 here (``Scenario.controller_config`` chooses them from the
        model's damping)."""
        from drake_arm.controllers.ocp import NmpcConfig

        n = limits.num_joints
        owner = "NmpcSpec"
        R = _per_joint(owner, "R", self.R, n, model=model)
        if len(self.Q) != 2 * n:
            raise ValueError(
                f"{owner}.Q = {list(self.Q)!r} is not allowed: it has {len(self.Q)} entries; the "
                f"model ({model}) has {n} joints: give {2 * n} (angles, then velocities)"
            )
        lower, upper = _position_bounds(owner, self.angle_limit, limits, model)
        velocity = _per_joint(owner, "velocity_limit", self.velocity_limit, n, model=model)
        torque = _per_joint(owner, "torque_limit", self.torque_limit, n, model=model)
        pose = _per_joint(owner, "terminal_pose", self.terminal_pose, n, model=model)
        pose = pose if pose is not None else terminal_pose
        return NmpcConfig(
            horizon=self.horizon,
            dt=self.dt,
            prediction_step=self.prediction_step,
            prediction_substeps=1 if self.prediction_substeps is None else self.prediction_substeps,
            prediction_method=self.prediction_method,
            ipopt_hessian=self.ipopt_hessian,
            Q=tuple(self.Q),
            R=tuple(R),
            terminal_cost=self.terminal_cost,
            torque_reference=self.torque_reference,
            position_lower=lower,
            position_upper=upper,
            velocity_limit=tuple(velocity) if velocity else limits.velocity,
            torque_limit=tuple(torque) if torque else limits.effort,
            terminal_pose=None if pose is None else tuple(pose),
            backend=self.backend,
            max_iter=self.max_iter,
            tolerance=self.tolerance,
            warm_start=self.warm_start,
            max_solve_time=self.max_solve_time,
            reference_governor=self.reference_governor,
            terminal_hold=self.terminal_hold,
        )


def _position_bounds(owner: str, angle_limit, limits: JointLimits, model: str):
    """(lower, upper): ±angle_limit_i where given, else the model's bounds."""
    n = limits.num_joints
    symmetric = _per_joint(owner, "angle_limit", angle_limit, n, model=model)
    if symmetric is None:
        return limits.position_lower, limits.position_upper
    return tuple(-a for a in symmetric), tuple(symmetric)


@dataclasses.dataclass
class PidSpec:
    """Settings of the decentralised PID (see ``controllers.pid.PidConfig``).

    Gains are per joint (one number: every joint); the defaults are Table 2's at
    dt = 0.01 s for the paper's two joints.
    """

    kp: list[float] = dataclasses.field(default_factory=lambda: [400.0, 400.0])  # N·m/rad
    ki: list[float] = dataclasses.field(default_factory=lambda: [100.0, 100.0])  # N·m/(rad·s)
    kd: list[float] = dataclasses.field(default_factory=lambda: [20.0, 20.0])  # N·m·s/rad
    dt: float = 0.01  # s, sampling period
    # Per joint (one number: every joint); left out: the model's (URDF).
    torque_limit: list[float] | None = None  # N·m, the output saturation |τ_i|
    anti_windup: str = "none"  # "none" (saturation after the PID, the paper's) or "clamp"
    angle_limit: list[float] | None = None  # rad, θ_ref beyond ±angle_limit_i is clipped
    velocity_limit: list[float] | None = None  # rad/s, |θ̇_ref| beyond it is clipped

    def __post_init__(self):
        owner = "PidSpec"
        _listify(self, ("kp", "ki", "kd", "torque_limit", "angle_limit", "velocity_limit"))
        for name in ("kp", "ki", "kd"):
            _check_vector(owner, name, getattr(self, name), None, minimum=0.0, key="gain")
        check_number(owner, "dt", self.dt, "control_period")
        _check_choice(owner, "anti_windup", self.anti_windup, ("none", "clamp"))
        for name in ("torque_limit", "angle_limit", "velocity_limit"):
            value = getattr(self, name)
            if value is not None:
                _check_vector(owner, name, value, None, minimum=0.0, strict=True, key=name)

    @property
    def kind(self) -> str:
        return "pid"

    @staticmethod
    def from_preset(name: str) -> "PidSpec":
        """A spec with the gains of ``controllers.pid.pid_preset(name)`` (limits: the model's)."""
        from drake_arm.controllers.pid import pid_preset

        config = pid_preset(name)
        return PidSpec(
            kp=list(config.kp),
            ki=list(config.ki),
            kd=list(config.kd),
            dt=float(config.dt),
            anti_windup=str(config.anti_windup),
        )

    def to_config(self, limits: JointLimits, *, model: str = "the model"):
        """The controller's ``PidConfig`` for an arm with the model's ``limits``."""
        from drake_arm.controllers.pid import PidConfig

        n = limits.num_joints
        owner = "PidSpec"
        gains = {
            name: tuple(_per_joint(owner, name, getattr(self, name), n, model=model))
            for name in ("kp", "ki", "kd")
        }
        lower, upper = _position_bounds(owner, self.angle_limit, limits, model)
        velocity = _per_joint(owner, "velocity_limit", self.velocity_limit, n, model=model)
        torque = _per_joint(owner, "torque_limit", self.torque_limit, n, model=model)
        return PidConfig(
            **gains,
            dt=self.dt,
            torque_limit=tuple(torque) if torque else limits.effort,
            anti_windup=self.anti_windup,
            position_lower=lower,
            position_upper=upper,
            velocity_limit=tuple(velocity) if velocity else limits.velocity,
        )


# The bounds (bounds.LIMITS) of SinusoidSpec's fields: a_i and A_i are angles.
_SINUSOID_KEYS = dict(offset="angle", amplitude="angle", frequency="frequency", phase="phase")


@dataclasses.dataclass
class SinusoidSpec:
    """Per-joint sinusoids θ_ref,i(t) = a_i + A_i·sin(ω_i·t + φ_i); see references.Sinusoid.

    The default is the project's default reference: two sinusoids of different
    frequencies around the upright pose (θ = 0) that the 20 N·m limit can hold.
    """

    offset: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0])  # a_i, rad
    amplitude: list[float] = dataclasses.field(default_factory=lambda: [0.4, 0.3])  # A_i, rad
    frequency: list[float] = dataclasses.field(default_factory=lambda: [0.8, 1.3])  # ω_i, rad/s
    phase: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0])  # φ_i, rad

    def __post_init__(self):
        _listify(self, [field.name for field in dataclasses.fields(self)])
        for field in dataclasses.fields(self):
            key = _SINUSOID_KEYS[field.name]
            _check_vector("SinusoidSpec", field.name, getattr(self, field.name), None, key=key)

    def to_reference(self, num_joints: int | None = None, *, model: str = "the model") -> Sinusoid:
        """The :class:`Sinusoid` reference of this spec, for ``num_joints`` joints (one entry
        of a list applies to every joint; None: the lists' own length)."""
        n = num_joints or max(len(getattr(self, f.name)) for f in dataclasses.fields(self))
        values = {
            f.name: tuple(_per_joint("SinusoidSpec", f.name, getattr(self, f.name), n, model=model))
            for f in dataclasses.fields(self)
        }
        return Sinusoid(**values)


def default_reference() -> SinusoidSpec:
    """The default scenario's reference: θ_ref,1 = 0.4·cos(0.8·t), θ_ref,2 = 0.3·cos(1.3·t) rad.

    The amplitudes and frequencies are references.Sinusoid's defaults; the
    phase π/2 makes the reference start at rest (v_ref(0) = 0), so an arm that
    starts at rest on it starts on the reference: the errors then measure
    tracking, not the recovery from a velocity step at t = 0.
    """
    return SinusoidSpec(phase=[math.pi / 2, math.pi / 2])


@dataclasses.dataclass
class EndEffectorPath:
    """A path of a point of the arm in the workspace, tracked through joint references from
    inverse kinematics (``drake_arm.end_effector``); in YAML ``!EndEffectorPath``.

    The point is ``offset`` (m, in the frame) on ``frame``, a body or frame of the
    model (left out: the body moved by the last joint). ``shape`` picks the path:
    ``circle`` and ``figure8`` (``center``, ``radius``, ``normal``, ``period``,
    ``start_angle``), ``line`` (``start`` → ``end`` → ``start`` in ``period``) or
    ``waypoints`` (rows [t, x, y, z] in ``waypoints``, or in the CSV ``file`` with
    columns t, x, y, z). The IK is solved every ``sample_step`` s (or less) from
    ``initial_guess`` (rad, n; left out: q = 0 moved into the bounds). The arm starts
    on the reference (at q_ref(0) with v_ref(0)) unless ``initial_state`` says otherwise.
    """

    frame: str | None = None  # a body or frame of the model; None: the last joint's body
    offset: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])  # m
    shape: str = "circle"  # circle, line, figure8 or waypoints
    center: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])  # m
    radius: float = 0.1  # m (the figure-eight's half width)
    normal: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 1.0])
    period: float = 6.0  # s, one lap, or there and back for a line
    start_angle: float = 0.0  # rad, where on the circle (figure-eight) the lap starts
    start: list[float] = dataclasses.field(default_factory=list)  # m, a line's first end
    end: list[float] = dataclasses.field(default_factory=list)  # m, a line's other end
    waypoints: list[list[float]] = dataclasses.field(default_factory=list)  # [t s, x, y, z m]
    file: str = ""  # CSV of waypoints (t, x, y, z), relative to the scenario file
    sample_step: float = 0.02  # s, at most this between two IK samples
    initial_guess: list[float] = dataclasses.field(default_factory=list)  # rad (n)
    # "ik": joint references from inverse kinematics along the path (any controller);
    # "cost": the NMPC penalises the point's distance to the path in its cost (no IK but
    # for the start pose; Q then regularises the joints towards that pose).
    tracking: str = "ik"
    weight: float = 1e5  # 1/m², the NMPC's end-effector weight W_p (tracking: cost)

    def __post_init__(self):
        owner = "EndEffectorPath"
        _listify(self, ("offset", "initial_guess"))
        _check_choice(owner, "shape", self.shape, SHAPES)
        _check_choice(owner, "tracking", self.tracking, ("ik", "cost"))
        _check_finite(owner, "weight", self.weight, minimum=0.0, strict=True)
        if self.frame is not None and (not isinstance(self.frame, str) or not self.frame):
            raise ValueError(f"{owner}.frame = {self.frame!r} is not allowed: a body's name")
        _check_vector(owner, "offset", self.offset, 3)
        _check_finite(owner, "sample_step", self.sample_step, minimum=0.0, strict=True)
        if self.initial_guess:
            _check_vector(owner, "initial_guess", self.initial_guess, None)
        if self.shape == "waypoints":
            if bool(self.waypoints) == bool(self.file):
                raise ValueError(
                    f"{owner}: shape waypoints takes either waypoints (rows [t, x, y, z]) or "
                    "file (a CSV with columns t, x, y, z), one of the two"
                )
        elif self.waypoints or self.file:
            raise ValueError(
                f"{owner}: waypoints and file are for shape waypoints, not {self.shape!r}"
            )
        self.to_path()  # the path's own checks

    def to_path(self):
        """The :class:`~drake_arm.end_effector.CartesianPath` of this spec."""
        from drake_arm.end_effector import CartesianPath

        waypoints = self.waypoints
        if self.shape == "waypoints" and self.file:
            from drake_arm.references import read_csv_table

            waypoints, _ = read_csv_table(self.file, (4,), ("t", "x", "y", "z"))
        try:
            return CartesianPath(
                shape=self.shape,
                center=tuple(self.center),
                radius=self.radius,
                normal=tuple(self.normal),
                period=self.period,
                start_angle=self.start_angle,
                start=tuple(self.start),
                end=tuple(self.end),
                waypoints=tuple(tuple(row) for row in waypoints),
            )
        except ValueError as error:
            raise ValueError(str(error).replace("CartesianPath.", "EndEffectorPath.")) from None

    def to_reference(self, robot, limits: JointLimits, *, model: str = "the model"):
        """The :class:`~drake_arm.end_effector.EndEffectorPathReference` for ``robot`` within
        ``limits`` (cached: the IK runs once per spec, model and limits)."""
        n = robot.num_joints
        guess = _per_joint("EndEffectorPath", "initial_guess", self.initial_guess or None,
                           n, model=model)  # fmt: skip
        key = (
            _frozen(dataclasses.asdict(self)),
            self._file_stamp(),
            robot.key,
            tuple(limits.position_lower),
            tuple(limits.position_upper),
            tuple(limits.velocity),
            None if guess is None else tuple(guess),
        )
        return _end_effector_reference(key, robot, limits, guess, self)

    def _file_stamp(self):
        if not self.file:
            return None
        try:
            return Path(self.file).stat().st_mtime_ns
        except OSError:
            return None


def _frozen(value):
    if isinstance(value, dict):
        return tuple((k, _frozen(v)) for k, v in value.items())
    if isinstance(value, list | tuple):
        return tuple(_frozen(v) for v in value)
    return value


_EE_CACHE: dict = {}


def _end_effector_reference(key, robot, limits: JointLimits, guess, spec: "EndEffectorPath"):
    """The reference of ``spec`` built once per ``key`` (the Scenario asks for its reference
    often; the IK along a path takes a fraction of a second): the 16 latest are kept."""
    from drake_arm.end_effector import MakeEndEffectorPathReference, MakePathTargetReference

    if key in _EE_CACHE:
        return _EE_CACHE[key]
    common = dict(
        frame=spec.frame,
        offset=tuple(spec.offset),
        lower=limits.position_lower,
        upper=limits.position_upper,
        initial_guess=guess,
    )
    if spec.tracking == "cost":  # the IK of the first point only
        reference = MakePathTargetReference(robot, spec.to_path(), **common)
    else:
        reference = MakeEndEffectorPathReference(
            robot,
            spec.to_path(),
            velocity_limit=limits.velocity,
            sample_step=spec.sample_step,
            **common,
        )
    if len(_EE_CACHE) >= 16:
        _EE_CACHE.pop(next(iter(_EE_CACHE)))
    _EE_CACHE[key] = reference
    return reference


@dataclasses.dataclass
class JointTrajectory:
    """A recorded joint trajectory from a CSV file; in YAML ``!JointTrajectory``.

    Columns: t (s), q_1..q_n (rad), optionally v_1..v_n (rad/s); a header line and
    ``#`` comments are skipped. Positions only: a cubic spline at rest at both ends
    (clamped); with velocities: the cubic Hermite spline; held after the last row
    (``references.LoadJointTrajectoryCsv``). ``file`` is relative to the scenario file.
    """

    file: str = ""  # the CSV file

    def __post_init__(self):
        if not isinstance(self.file, str):
            raise ValueError(
                f"JointTrajectory.file = {self.file!r} is not allowed: a CSV file's path"
            )

    def to_reference(self, robot, limits: JointLimits, *, model: str = "the model"):
        from drake_arm.references import LoadJointTrajectoryCsv

        if not self.file:  # checked here: the YAML loader builds the default first
            raise ValueError("JointTrajectory.file = '' is not allowed: give a CSV file's path")

        return LoadJointTrajectoryCsv(
            self.file,
            robot.num_joints,
            lower=limits.position_lower,
            upper=limits.position_upper,
            velocity_limit=limits.velocity,
        )


@dataclasses.dataclass
class SimulatorSpec:
    """How the continuous plant is integrated (a subset of Drake's SimulatorConfig), and the
    two rules that end a run that cannot progress (``SimulateClosedLoop``)."""

    integration_scheme: str = "runge_kutta3"  # any of Drake's GetIntegrationSchemes()
    max_step_size: float = 0.01  # s
    accuracy: float = 1e-6  # relative, error-controlled; tracking errors are ~1e-3 rad
    # s, the minimum step: when the error control wants a shorter one (dynamics that blow up
    # or are too stiff), the run stops and says so. The shipped studies' smallest such step
    # is 1.8e-4 s (the PID at dt = 0.1 s as the arm falls); a step cut short by a sample
    # time is not counted.
    min_step_size: float = 1e-12
    # s, the run's wall-clock budget: once exceeded, the run stops at its next check (after
    # each chunk of samples, about every 0.1 s; every integrator step once out of its
    # bounds) and says so. None: 600 s + 0.1 s per control sample (1100 s for the paper's
    # 50 s at dt = 0.01 s, which take ~5 s, 60 s on a loaded 2-core machine); inf: none.
    max_wall_time: float | None = None

    def __post_init__(self):
        from pydrake.systems.analysis import GetIntegrationSchemes

        owner = "SimulatorSpec"
        _check_choice(owner, "integration_scheme", self.integration_scheme, GetIntegrationSchemes())
        check_number(owner, "max_step_size", self.max_step_size, "max_step_size")
        check_number(owner, "accuracy", self.accuracy, "accuracy")
        check_number(owner, "min_step_size", self.min_step_size, "min_step_size")
        if self.min_step_size > self.max_step_size:
            raise ValueError(
                f"{owner}.min_step_size = {self.min_step_size!r} s is not allowed: it must be at "
                f"most max_step_size = {self.max_step_size!r} s"
            )
        if self.max_wall_time is not None:
            check_number(owner, "max_wall_time", self.max_wall_time, "max_wall_time")

    def wall_time_budget(self, samples: float) -> float:
        """s, the wall-clock budget of a run of ``samples`` control samples (inf: none)."""
        if self.max_wall_time is not None:
            return self.max_wall_time
        return 600.0 + 0.1 * samples

    def to_config(self):
        """Drake's ``SimulatorConfig`` of this spec (error-controlled), for
        ``ApplySimulatorConfig``."""
        from pydrake.systems.analysis import SimulatorConfig

        return SimulatorConfig(
            integration_scheme=self.integration_scheme,
            max_step_size=self.max_step_size,
            accuracy=self.accuracy,
            use_error_control=True,
        )


@dataclasses.dataclass
class TorquePulseSpec:
    """A torque pulse added to the controller's torque on [start, start + duration)."""

    start: float = 0.0  # s, >= 0
    duration: float = 0.1  # s, > 0
    torque: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0])  # N·m per joint

    def __post_init__(self):
        owner = "TorquePulseSpec"
        _listify(self, ("torque",))
        check_number(owner, "start", self.start, "event_time")
        check_number(owner, "duration", self.duration, "event_duration")
        _check_vector(owner, "torque", self.torque, None, key="torque")

    def to_pulse(self, num_joints: int | None = None, *, model: str = "the model"):
        from drake_arm.faults import TorquePulse

        torque = self.torque
        if num_joints is not None:
            torque = _per_joint("TorquePulseSpec", "torque", torque, num_joints, model=model)
        return TorquePulse(start=self.start, duration=self.duration, torque=tuple(torque))


@dataclasses.dataclass
class FaultSpec:
    """Faults injected into the closed loop (see drake_arm/faults.py); none by default.

    - ``plant_arm``: model mismatch on the paper's arm. The simulated arm has
      these parameters, the controller's model keeps the scenario's ``arm``
      (e.g. ``{M2: 1.5}``: a payload making the end mass 50 % heavier, the
      paper's future work iv).
    - ``plant_payloads``: model mismatch on any arm: point masses the plant
      carries and the controller does not know (on top of the scenario's
      ``payloads``, which both know).
    - ``torque_pulses``: torques added between the controller and the plant.
    - ``noise_std``: Gaussian noise on the measured state [θ1, θ2, θ̇1, θ̇2]
      (rad, rad/s), seeded with the scenario's ``seed``, a fresh draw every
      ``noise_period`` s (None: the controller's dt). All zero: no noise.
    - ``sensor_dropouts``: [start, duration] intervals (s) in which the
      measurement is NaN (a sensor that stops answering).
    """

    plant_arm: ArmSpec | None = None  # None: the plant is the controller's model
    plant_payloads: list[PayloadSpec] = dataclasses.field(default_factory=list)  # plant only
    torque_pulses: list[TorquePulseSpec] = dataclasses.field(default_factory=list)
    # rad, rad/s: one per state entry (2n), or one number for every entry; 0: no noise.
    noise_std: list[float] = dataclasses.field(default_factory=lambda: [0.0])
    noise_period: float | None = None  # s; None: the controller's dt
    sensor_dropouts: list[list[float]] = dataclasses.field(default_factory=list)  # [start, s]
    # Payloads the plant picks up during the run (a step in mass at their time).
    payload_steps: list[PayloadStepSpec] = dataclasses.field(default_factory=list)

    def __post_init__(self):
        owner = "FaultSpec"
        _listify(self, ("noise_std",))
        if self.plant_arm is not None and not isinstance(self.plant_arm, ArmSpec):
            raise ValueError(f"{owner}.plant_arm = {self.plant_arm!r} is not allowed: an ArmSpec")
        for i, pulse in enumerate(self.torque_pulses):
            if not isinstance(pulse, TorquePulseSpec):
                raise ValueError(
                    f"{owner}.torque_pulses[{i}] = {pulse!r} is not allowed: "
                    "a mapping {start, duration, torque}"
                )
        for i, step in enumerate(self.payload_steps):
            if not isinstance(step, PayloadStepSpec):
                raise ValueError(
                    f"{owner}.payload_steps[{i}] = {step!r} is not allowed: a mapping "
                    "{time, body, mass, position}"
                )
            _check_finite(owner, f"payload_steps[{i}].time", step.time, minimum=0.0)
            check_number(owner, f"payload_steps[{i}].time", step.time, "event_time")
            step.to_payload()
        for i, payload in enumerate(self.plant_payloads):
            if not isinstance(payload, PayloadSpec):
                raise ValueError(
                    f"{owner}.plant_payloads[{i}] = {payload!r} is not allowed: a mapping "
                    "{body, mass, position}"
                )
        _check_vector(owner, "noise_std", self.noise_std, None, minimum=0.0, key="noise_std")
        if self.noise_period is not None:
            check_number(owner, "noise_period", self.noise_period, "noise_period")
        for i, interval in enumerate(self.sensor_dropouts):
            _check_vector(owner, f"sensor_dropouts[{i}]", interval, 2, minimum=0.0)
            check_number(owner, f"sensor_dropouts[{i}][0]", interval[0], "event_time")
            check_number(owner, f"sensor_dropouts[{i}][1]", interval[1], "event_duration")

    @property
    def active(self) -> bool:
        """True if any fault is configured."""
        return bool(
            self.plant_arm is not None
            or self.plant_payloads
            or self.torque_pulses
            or any(self.noise_std)
            or self.sensor_dropouts
            or self.payload_steps
        )


@dataclasses.dataclass
class EstimatorSpec:
    """A state estimator between the sensors and the controller (an extended Kalman filter,
    :mod:`drake_arm.estimators`); left out, the controller reads the measured state itself.

    ``measurement``: ``state`` (the measured [q; v], after the faults' noise and dropouts)
    or ``position`` (encoders: q only; the filter estimates v). ``disturbance``: also
    estimate an input-disturbance torque per joint (offset-free MPC). The standard
    deviations (one per joint, or one number for every joint) are EkfConfig's; left out,
    its documented defaults.
    """

    measurement: str = "state"  # "state" or "position"
    disturbance: bool = False
    position_std: list[float] | None = None  # rad: encoder noise (default 5e-4)
    velocity_std: list[float] | None = None  # rad/s: velocity noise, "state" only (5e-3)
    position_process_std: list[float] | None = None  # rad per sample (1e-5)
    velocity_process_std: list[float] | None = None  # rad/s per sample (1e-3)
    disturbance_process_std: list[float] | None = None  # N·m per sample (2.0)
    # Adaptive: estimate the mass (kg, from 0) of a payload at payload_position (m) on
    # payload_body (e.g. a load picked up during the run); None: no mass estimate.
    payload_body: str | None = None
    payload_position: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0])

    _STD_FIELDS = (
        "position_std",
        "velocity_std",
        "position_process_std",
        "velocity_process_std",
        "disturbance_process_std",
    )

    def __post_init__(self):
        from drake_arm.estimators import MEASUREMENTS

        owner = "EstimatorSpec"
        _listify(self, self._STD_FIELDS)
        _check_choice(owner, "measurement", self.measurement, MEASUREMENTS)
        if not isinstance(self.disturbance, bool):
            raise ValueError(
                f"{owner}.disturbance = {self.disturbance!r} is not allowed: true or false"
            )
        for name in self._STD_FIELDS:
            value = getattr(self, name)
            if value is not None:
                positive = name in ("position_std", "velocity_std")
                _check_vector(owner, name, value, None, minimum=0.0, strict=positive)
                key = "torque" if name == "disturbance_process_std" else "noise_std"
                check_numbers(owner, name, value, key)
        if self.payload_body is not None and (
            not isinstance(self.payload_body, str) or not self.payload_body
        ):
            raise ValueError(
                f"{owner}.payload_body = {self.payload_body!r} is not allowed: a body's name"
            )
        _check_vector(owner, "payload_position", self.payload_position, 3)
        check_numbers(owner, "payload_position", self.payload_position, "position")

    def payload_model(self, robot):
        """The controller's arm with 1 kg at the payload's point (None without
        payload_body): the filter's model of the payload's effect."""
        if self.payload_body is None:
            return None
        return _unit_payload_model(robot, self.payload_body, tuple(self.payload_position))

    def to_config(self, n: int, *, period: float, method: str, substeps: int, model: str):
        """The EkfConfig for n joints sampled every ``period`` s, predicting as the NMPC."""
        from drake_arm.estimators import EkfConfig

        given = {
            name: tuple(_per_joint("EstimatorSpec", name, getattr(self, name), n, model=model))
            for name in self._STD_FIELDS
            if getattr(self, name) is not None
        }
        return EkfConfig(
            period=period,
            measurement=self.measurement,
            disturbance=self.disturbance,
            payload_mass=self.payload_body is not None,
            prediction_method=method,
            prediction_substeps=substeps,
            **given,
        )


@dataclasses.dataclass
class Scenario:
    """One closed-loop run: arm, plant model, controller, reference, start, length."""

    name: str = "default"  # label of the run in tables, plots and metrics.json
    # The arm: a URDF/SDF file (a path, relative to the scenario file when loaded from one)
    # or a package://drake_arm/... URI; None (left out): the paper's two-link arm of `arm`.
    model: str | None = None
    arm: ArmSpec = dataclasses.field(default_factory=ArmSpec)  # the paper's arm only
    # Point masses fixed to bodies of the arm, carried by the plant and known to the
    # controller's model (faults.plant_payloads: the plant's alone).
    payloads: list[PayloadSpec] = dataclasses.field(default_factory=list)
    # "multibody" (the model's MultibodyPlant); the paper's arm also "lagrange" or "paper"
    # (its hand-written equations as a LeafSystem, eq. (11) as derived or as printed).
    plant: str = "multibody"
    # The controller; in YAML a `!PidSpec` tag picks the PID, no tag (or `!NmpcSpec`) the NMPC.
    controller: NmpcSpec | PidSpec = dataclasses.field(default_factory=NmpcSpec)
    # The default reference: cosines (phase π/2), so that it starts at rest, as the arm does.
    # In YAML `!EndEffectorPath` picks a path of a point in the workspace (joint references
    # from inverse kinematics), `!JointTrajectory` a recorded trajectory (CSV).
    reference: SinusoidSpec | EndEffectorPath | JointTrajectory = dataclasses.field(
        default_factory=lambda: default_reference()
    )
    # x0 = [q; v] (2n: rad, rad/s); None (the default): at rest at q_ref(0).
    initial_state: list[float] | None = None
    duration: float = 10.0  # s, simulated time
    seed: int = 0  # seeds any randomness of the run (faults.noise_std; none by default)
    # The run stops early (and says why) if any |θ_i| exceeds this or the state is not finite.
    abort_angle: float = 2.0 * math.pi  # rad
    simulator: SimulatorSpec = dataclasses.field(default_factory=SimulatorSpec)
    faults: FaultSpec = dataclasses.field(default_factory=FaultSpec)  # none by default
    # A state estimator between the sensors and the controller; None: the controller reads
    # the measured state (after the faults' noise and dropouts) itself.
    estimator: EstimatorSpec | None = None

    def __post_init__(self):
        owner = "Scenario"
        _check_name(owner, self.name)
        if self.model is not None and (not isinstance(self.model, str) or not self.model):
            raise ValueError(
                f"{owner}.model = {self.model!r} is not allowed: a URDF/SDF path or a "
                "package:// URI"
            )
        _check_choice(owner, "plant", self.plant, PLANTS)
        if self.plant != "multibody" and not self.is_paper_arm:
            raise ValueError(
                f"{owner}.plant = {self.plant!r} is not allowed with model = {self.model!r}: the "
                "hand-written plants are the paper's arm; use plant = multibody"
            )
        for i, payload in enumerate(self.payloads):
            if not isinstance(payload, PayloadSpec):
                raise ValueError(
                    f"{owner}.payloads[{i}] = {payload!r} is not allowed: a mapping "
                    "{body, mass, position}"
                )
        if self.plant != "multibody" and (
            self.payloads or self.faults.plant_payloads or self.faults.payload_steps
        ):
            raise ValueError(
                f"{owner}.plant = {self.plant!r} takes no payloads: use plant = multibody"
            )
        if not isinstance(self.controller, NmpcSpec | PidSpec):
            raise ValueError(
                f"{owner}.controller = {self.controller!r} is not allowed: an NmpcSpec or a PidSpec"
            )
        if not isinstance(self.faults, FaultSpec):
            raise ValueError(f"{owner}.faults = {self.faults!r} is not allowed: a FaultSpec")
        if not isinstance(self.reference, SinusoidSpec | EndEffectorPath | JointTrajectory):
            raise ValueError(
                f"{owner}.reference = {self.reference!r} is not allowed: a SinusoidSpec, an "
                "EndEffectorPath or a JointTrajectory"
            )
        if (
            isinstance(self.reference, EndEffectorPath)
            and self.reference.tracking == "cost"
            and not isinstance(self.controller, NmpcSpec)
        ):
            raise ValueError(
                f"{owner}.reference.tracking = 'cost' is the NMPC's end-effector cost: use "
                "an NmpcSpec controller, or tracking: ik"
            )
        if self.estimator is not None and not isinstance(self.estimator, EstimatorSpec):
            raise ValueError(
                f"{owner}.estimator = {self.estimator!r} is not allowed: a mapping "
                "{measurement, disturbance, ...}"
            )
        if self.faults.plant_arm is not None and not self.is_paper_arm:
            raise ValueError(
                f"{owner}.faults.plant_arm is the paper's arm's parameters; with model = "
                f"{self.model!r} use faults.plant_payloads"
            )
        if (
            isinstance(self.controller, NmpcSpec)
            and self.controller.coriolis == "paper"
            and not self.is_paper_arm
        ):
            raise ValueError(
                f"{owner}.controller.coriolis = 'paper' is the paper's arm's printed eq. (11); "
                f"with model = {self.model!r} use 'lagrange'"
            )
        check_number(owner, "duration", self.duration, "duration")
        if self.duration < self.controller.dt:
            # Not one control sample would be logged: an empty run, not a completed one.
            raise ValueError(
                f"{owner}.duration = {self.duration!r} is not allowed: it must be at least the "
                f"controller's dt = {self.controller.dt!r} s (one control sample)"
            )
        check_samples(owner, self.duration, self.controller.dt)
        if self.faults.noise_period is not None and any(self.faults.noise_std):
            check_samples(owner, self.duration, self.faults.noise_period, "noise draws")
        # numpy's generators take seeds >= 0 (the noise is drawn from (seed, k)).
        check_number(owner, "seed", self.seed, "seed")
        check_number(owner, "abort_angle", self.abort_angle, "abort_angle")
        for name, spec in (("arm", self.arm), ("simulator", self.simulator)):
            wanted = ArmSpec if name == "arm" else SimulatorSpec
            if not isinstance(spec, wanted):
                raise ValueError(f"{owner}.{name} = {spec!r} is not allowed: a {wanted.__name__}")
        # Everything sized by the model: parse it (once per file, cached) and resolve.
        robot = self.robot  # a ModelError names the file and the joint
        n, where = robot.num_joints, self.model_label
        try:
            reference = self.joint_reference()
        except ValueError as e:
            if isinstance(self.reference, SinusoidSpec):
                raise
            raise ValueError(f"{owner}.reference: {e}") from None
        limits = self.limits
        if self.initial_state is not None:
            _check_vector(
                owner,
                "initial_state",
                self.initial_state,
                2 * n,
                what=f" (2n for the model's n = {n} joints: angles, then velocities)",
            )
            x0 = np.array(self.initial_state)
            x_min, x_max = _state_bounds(limits)
            outside = np.flatnonzero((x0 < x_min) | (x0 > x_max))
            if outside.size:
                i = int(outside[0])
                unit = "rad" if i < n else "rad/s"
                raise ValueError(
                    f"{owner}.initial_state = {[float(v) for v in x0]!r} is not allowed: entry "
                    f"{i} ({float(x0[i]):.6g} {unit}) must be inside the controller's bounds, "
                    f"from {x_min[i]:.4g} {unit} to {x_max[i]:.4g} {unit}"
                )
            beyond = np.flatnonzero(np.abs(x0[:n]) > self.abort_angle)
            if beyond.size:
                i = int(beyond[0])
                raise ValueError(
                    f"{owner}.initial_state = {[float(v) for v in x0]!r} is not allowed with "
                    f"{owner}.abort_angle = {self.abort_angle!r} rad: |entry {i}| = "
                    f"{abs(float(x0[i])):.6g} rad is beyond it, so the run would stop at t = 0"
                )
        _per_joint("FaultSpec", "noise_std", self.faults.noise_std, 2 * n, model=where)
        if self.faults.plant_payloads or self.faults.payload_steps:
            self._check_plant_payloads()
        if self.estimator is not None:
            self.estimator_config()  # the per-joint sizes and EkfConfig's own checks
            self.estimator.payload_model(robot)  # the payload's body exists
        for pulse in self.faults.torque_pulses:
            pulse.to_pulse(n, model=where)
        # The reference must stay inside the position bounds of the controller (the NMPC's
        # hard bound; the paper's ±π, Sect. 4.1).
        try:
            _check_reference_within(reference, limits, self.duration)
        except ValueError as e:
            raise ValueError(f"{owner}.reference: {e}") from None
        check_reference_abort_angle(reference, self.abort_angle, self.duration)

    # -- the arm -------------------------------------------------------------------------

    @property
    def is_paper_arm(self) -> bool:
        """True for the paper's two-link arm (``model`` left out)."""
        return self.model is None

    @property
    def model_label(self) -> str:
        """The model's name for messages: its file, or the paper's arm."""
        return "the paper's two-link arm" if self.model is None else str(self.model)

    @property
    def robot(self):
        """The controller's :class:`~drake_arm.robot_model.RobotModel`: the model file with
        ``payloads`` (for the paper's arm, with the masses and lengths of ``arm``)."""
        payloads = tuple(p.to_payload() for p in self.payloads)
        return _robot_model(self.model, self.arm.to_params(), payloads)

    @property
    def plant_robot(self):
        """The simulated arm's RobotModel: ``robot`` with ``faults.plant_arm`` (the paper's
        arm) and ``faults.plant_payloads`` applied."""
        payloads = (*self.payloads, *self.faults.plant_payloads, *self.faults.payload_steps)
        payloads = tuple(p.to_payload() for p in payloads)
        return _robot_model(self.model, self.plant_params, payloads)

    def _check_plant_payloads(self) -> None:
        """The plant's own payloads are on bodies of the model (named by their field)."""
        import re

        try:
            _ = self.plant_robot  # parsed with its payloads (cached)
        except ValueError as error:  # a ModelError naming the combined payloads[i]
            match = re.search(r"payloads\[(\d+)\]\.body", str(error))
            if match is None:
                raise
            i = int(match.group(1)) - len(self.payloads)
            plant = len(self.faults.plant_payloads)
            field = (
                f"FaultSpec.plant_payloads[{i}].body"
                if i < plant
                else f"FaultSpec.payload_steps[{i - plant}].body"
            )
            text = str(error)[match.end() :]
            raise ValueError(f"{field}{text}") from None

    def payload_step_bodies(self) -> list[tuple[float, str, float]]:
        """(time, plant body name, mass) of each ``faults.payload_steps``, by time: the
        plant_robot's payload bodies that carry no mass before their time."""
        first = len(self.payloads) + len(self.faults.plant_payloads)
        steps = [
            (step.time, f"payload_{first + i}_on_{step.body}", float(step.mass))
            for i, step in enumerate(self.faults.payload_steps)
        ]
        return sorted(steps)

    @property
    def num_joints(self) -> int:
        return self.robot.num_joints

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.robot.joint_names

    def controller_model(self):
        """The NMPC's prediction model (an ArmModel): generated from the model file, or for
        ``coriolis: paper`` the paper's hand-written equations."""
        from drake_arm.arm_model import EquationsArmModel

        if isinstance(self.controller, NmpcSpec) and self.controller.coriolis == "paper":
            return EquationsArmModel(self.arm.to_params(), "paper")
        if self._adaptive_nmpc:  # the estimated payload in the prediction: m a parameter
            from drake_arm.arm_model import PayloadArmModel

            robot = self.robot
            return PayloadArmModel(robot.arm_model(), self.estimator.payload_model(robot))
        return self.robot.arm_model()

    @property
    def _adaptive_nmpc(self) -> bool:
        """An NMPC whose estimator estimates a payload's mass: the NMPC then uses it."""
        return (
            isinstance(self.controller, NmpcSpec)
            and self.estimator is not None
            and self.estimator.payload_body is not None
        )

    def controller_config(self):
        """The controller's own config (NmpcConfig or PidConfig), sized and bounded by the
        model (limits the scenario leaves out are the model's). An NMPC with an estimator
        of the disturbance takes it as an input (``disturbance_input``: offset-free)."""
        config = self._spec_config()
        if self.estimator is not None and self.estimator.disturbance:
            if isinstance(self.controller, NmpcSpec):
                config = dataclasses.replace(config, disturbance_input=True)
        if self._adaptive_nmpc:
            config = dataclasses.replace(config, payload_input=True)
        return config

    def _spec_config(self):
        robot = self.robot
        limits = robot.limits  # a ModelError (a ValueError) names a missing limit
        if isinstance(self.controller, NmpcSpec):
            from drake_arm.controllers.ocp import prediction_substeps_for

            spec = self.controller
            # The LQR terminal weight's rest pose, unless the spec gives one: the reference's
            # centre. to_config resolves the spec's own; the substeps then use the same pose.
            config = spec.to_config(
                limits, terminal_pose=self.reference_centre(), model=self.model_label
            )
            if isinstance(self.reference, EndEffectorPath) and self.reference.tracking == "cost":
                reference = self.joint_reference()
                try:
                    config = dataclasses.replace(
                        config,
                        end_effector_weight=self.reference.weight,
                        end_effector_frame=reference.frame,
                        end_effector_offset=reference.offset,
                    )
                except ValueError as error:
                    raise ValueError(f"reference: tracking: cost: {error}") from None
            auto = spec.prediction_substeps is None and spec.prediction_method == "rk4"
            if not auto or spec.coriolis == "paper":
                return config
            pose = config.terminal_pose
            substeps = prediction_substeps_for(robot.arm_model(), spec.h, pose)
            if substeps > MAX_AUTO_SUBSTEPS:
                rate = robot.arm_model().damping_rate(pose)
                raise ValueError(
                    f"NmpcSpec.prediction_step = {spec.h!r} s is too long for RK4 on "
                    f"{self.model_label}: its joint damping decays at {rate:.4g}/s, so RK4 "
                    f"needs {substeps} substeps per step (more than {MAX_AUTO_SUBSTEPS}); "
                    "use prediction_method: implicit_midpoint, a shorter prediction_step, "
                    "or set prediction_substeps"
                )
            return dataclasses.replace(config, prediction_substeps=substeps)
        return self.controller.to_config(limits, model=self.model_label)

    def estimator_config(self):
        """The :class:`~drake_arm.estimators.EkfConfig` of ``estimator`` (None without one):
        sampled with the controller, predicting with the NMPC's discretisation (for a PID,
        RK4 with the model's automatic substeps)."""
        if self.estimator is None:
            return None
        config = self.controller_config()
        if isinstance(self.controller, NmpcSpec):
            method, substeps = config.prediction_method, config.prediction_substeps
            if method == "rk4" and self.controller.h != self.dt:
                # The filter predicts over dt, the NMPC over h: the same substep length.
                substeps = max(1, math.ceil(substeps * self.dt / self.controller.h - 1e-9))
        else:
            from drake_arm.controllers.ocp import prediction_substeps_for

            method = "rk4"
            substeps = prediction_substeps_for(self.controller_model(), self.dt)
            if substeps > MAX_AUTO_SUBSTEPS:
                method, substeps = "implicit_midpoint", 1
        return self.estimator.to_config(
            self.num_joints,
            period=self.dt,
            method=method,
            substeps=substeps,
            model=self.model_label,
        )

    @property
    def limits(self) -> JointLimits:
        """The controller's bounds (position, velocity, torque) per joint."""
        config = self.controller_config()
        return JointLimits(
            position_lower=config.position_lower,
            position_upper=config.position_upper,
            velocity=config.velocity_limit,
            effort=config.torque_limit,
        )

    def joint_reference(self):
        """The reference as a :class:`~drake_arm.references.JointReference` of n joints."""
        if isinstance(self.reference, SinusoidSpec):
            return self.reference.to_reference(self.num_joints, model=self.model_label)
        return self.reference.to_reference(
            self.robot, self._reference_limits(), model=self.model_label
        )

    def _reference_limits(self) -> JointLimits:
        """The controller's bounds, resolved without the reference (which the LQR terminal
        pose of ``controller_config`` needs): what the IK and a recorded trajectory obey."""
        config = self.controller.to_config(self.robot.limits, model=self.model_label)
        return JointLimits(
            position_lower=config.position_lower,
            position_upper=config.position_upper,
            velocity=config.velocity_limit,
            effort=config.torque_limit,
        )

    def reference_centre(self) -> tuple[float, ...]:
        """rad (n): a sinusoid's offset, else the mean of the reference's samples."""
        reference = self.joint_reference()
        if isinstance(reference, Sinusoid):
            return tuple(reference.offset)
        if hasattr(reference, "centre"):
            return tuple(float(q) for q in reference.centre())
        times = np.linspace(0.0, self.duration, 201)
        return tuple(float(q) for q in reference.evaluate_many(times)[:, : self.num_joints].mean(0))

    @property
    def x0(self) -> list[float]:
        """The initial state: ``initial_state``, or at rest at q_ref(0) when that is None."""
        if self.initial_state is not None:
            return list(self.initial_state)
        reference = self.joint_reference()
        if hasattr(reference, "start_state"):  # an end-effector cost: on the path, moving
            return [float(x) for x in reference.start_state]
        q_ref, v_ref, _ = reference.evaluate(0.0)
        if isinstance(self.reference, SinusoidSpec):
            return [float(q) for q in q_ref] + [0.0] * len(q_ref)
        # A path or a recorded trajectory may start moving: the arm starts on it.
        return [float(q) for q in q_ref] + [float(v) for v in v_ref]

    @property
    def plant_params(self) -> ArmParams:
        """The simulated paper arm's parameters: ``faults.plant_arm``, else ``arm``."""
        plant_arm = self.faults.plant_arm
        return (self.arm if plant_arm is None else plant_arm).to_params()

    @property
    def dt(self) -> float:
        """The controller's sampling period (s)."""
        return self.controller.dt

    @property
    def torque_limit(self) -> tuple[float, ...]:
        """The controller's torque bound per joint (N·m)."""
        return self.limits.effort


def _state_bounds(limits: JointLimits) -> tuple[np.ndarray, np.ndarray]:
    velocity = np.array(limits.velocity)
    return (
        np.concatenate([limits.position_lower, -velocity]),
        np.concatenate([limits.position_upper, velocity]),
    )


def _check_reference_within(reference, limits: JointLimits, duration: float) -> None:
    reference.check_within(t_end=duration, lower=limits.position_lower, upper=limits.position_upper)


def check_reference_abort_angle(
    reference, abort_angle: float, duration: float, name: str = "Scenario.reference"
) -> None:
    """A reference that reaches beyond ``abort_angle`` within ``duration`` is an error naming
    both fields (the reference's ``name``): the run would stop as soon as the arm followed
    it."""
    try:
        reference.check_within(abort_angle, t_end=duration)
    except ValueError as e:
        raise ValueError(
            f"{name} is not allowed with Scenario.abort_angle = {abort_angle:.6g} "
            f"rad (the run stops once any |θ_i| exceeds it): {e}; keep the reference within "
            "abort_angle or raise abort_angle"
        ) from None


@functools.lru_cache(maxsize=64)
def _paper_arm_text(params: ArmParams) -> str:
    from drake_arm.plant import urdf_with_params

    return urdf_with_params(params)


@functools.lru_cache(maxsize=64)
@functools.lru_cache(maxsize=32)
def _unit_payload_model(robot, body: str, position: tuple):
    """``robot`` with 1 kg at ``position`` on ``body``, checked observable; one parse and
    one CasADi model per (robot, body, point), however often a scenario asks (loading,
    revalidation, the controller's and the estimator's models)."""
    from drake_arm.robot_model import Payload

    unit = Payload(body=body, mass=1.0, position=position)
    try:
        model = robot.with_payloads((*robot.payloads, unit)).arm_model()
    except ValueError as error:  # ModelError: the body is not the model's
        where = f"payloads[{len(robot.payloads)}].body"
        text = str(error).split(": ", 1)[-1].replace(where, "")
        raise ValueError(f"EstimatorSpec.payload_body{text}") from None
    if not _payload_acts(robot.arm_model(), model):
        raise ValueError(
            f"EstimatorSpec.payload_body = {body!r} with payload_position = "
            f"{list(position)!r} is not allowed: a mass there acts on no joint "
            "(a body fixed to the world, or a point on the axes), so the filter cannot "
            "observe it"
        )
    return model


def _payload_acts(model, with_payload, samples: int = 8) -> bool:
    """Whether 1 kg added in ``with_payload`` changes the forward dynamics at some of a
    few seeded random states (else its mass is unobservable)."""
    import casadi as ca

    n = model.num_joints
    rng = np.random.default_rng(0)
    x, u = ca.SX.sym("x", 2 * n), ca.SX.sym("u", n)
    difference = ca.Function(
        "difference", [x, u], [model.forward_dynamics(x, u) - with_payload.forward_dynamics(x, u)]
    )
    for _ in range(samples):
        value = difference(rng.uniform(-1.0, 1.0, 2 * n), rng.uniform(-1.0, 1.0, n))
        if float(np.max(np.abs(np.array(value)))) > 1e-9:
            return True
    return False


def _robot_model(model: str | None, params: ArmParams, payloads: tuple):
    """The RobotModel of a scenario's arm, parsed once per (file, params, payloads)."""
    from drake_arm.robot_model import LoadRobotModel, RobotModel

    if model is not None:
        return LoadRobotModel(model, payloads=payloads)
    from drake_arm.resources import PAPER_ARM_URL

    if params == ArmParams(g=params.g):
        robot = LoadRobotModel(PAPER_ARM_URL, payloads=payloads, gravity=params.g)
    else:  # other masses or lengths: the URDF rewritten (plant.urdf_with_params)
        robot = RobotModel(
            "the paper's two-link arm with "
            + ", ".join(
                f"{f.name} = {getattr(params, f.name)!r}" for f in dataclasses.fields(params)
            ),
            text=_paper_arm_text(params),
            payloads=payloads,
            gravity=params.g,
        )
    return robot


def _revalidate(value):
    """Rebuild nested dataclasses through their constructors, so __post_init__ runs.

    ``yaml_load_typed`` starts from defaults and sets each field, which skips
    the checks of a field set after construction.
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        fields = {f.name: _revalidate(getattr(value, f.name)) for f in dataclasses.fields(value)}
        return type(value)(**fields)
    if isinstance(value, list):
        return [_revalidate(item) for item in value]
    return value


def check_scenario(scenario: "Scenario") -> None:
    """Check ``scenario`` again, as its constructors did (on a copy): a Scenario changed
    after it was built (``s.controller.dt = -1``) raises a ScenarioError naming the field.
    ``BuildClosedLoop`` and ``SimulateClosedLoop`` call it before building anything."""
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario must be a Scenario, got {type(scenario).__name__}")
    try:
        _revalidate(scenario)
    except (TypeError, ValueError) as error:
        text = one_line(str(error)) or type(error).__name__
        raise ScenarioError(f"scenario {scenario.name!r}: {text}") from None


def _is_number(value, schema) -> bool:
    """Whether YAML ``value`` reads as ``schema`` (float or int) the way yaml_load_typed does."""
    if isinstance(value, bool):
        return False
    if isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return False
    if schema is int:
        return isinstance(value, int) or (isinstance(value, float) and value.is_integer())
    return isinstance(value, int | float)


def _check_yaml_node(node, schema, path: str):
    """Check raw YAML data against a schema type, naming the field of a mismatch; return the
    data as ``yaml_load_typed`` reads it (a variant's tag as its ``_tag`` key, a tag that
    names a field's own type dropped).

    yaml_load_typed checks these too, but its messages do not say where in
    the file the problem is (e.g. "'int' object is not iterable").
    """
    origin, args = typing.get_origin(schema), typing.get_args(schema)
    if schema in (float, int):
        if not _is_number(node, schema):
            wanted = "an integer" if schema is int else "a number"
            raise ValueError(f"{path} = {short_repr(node)} is not allowed: expected {wanted}")
    elif schema is bool:
        if not isinstance(node, bool) and node not in ("true", "false"):
            raise ValueError(f"{path} = {short_repr(node)} is not allowed: expected true or false")
    elif schema is str:
        if not isinstance(node, str):
            raise ValueError(f"{path} = {short_repr(node)} is not allowed: expected a string")
    elif origin is list:
        if not isinstance(node, list):
            raise ValueError(f"{path} = {short_repr(node)} is not allowed: expected a list")
        return [_check_yaml_node(item, args[0], f"{path}[{i}]") for i, item in enumerate(node)]
    elif origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        if node is None and len(options) < len(args):
            return None
        if len(options) == 1:
            return _check_yaml_node(node, options[0], path)
        if not isinstance(node, dict):
            raise ValueError(f"{path} = {short_repr(node)} is not allowed: expected a mapping")
        # The tag, not a key: a key written `_tag` is an unknown key like any other.
        tags = {f"!{option.__name__}": option for option in options}
        tag = node.tag if isinstance(node, TaggedMapping) else f"!{options[0].__name__}"
        if tag not in tags:
            raise ValueError(
                f"{path}: the tag {short_text(tag)} is not allowed: choose one of "
                f"{', '.join(tags)} (no tag: {next(iter(tags))})"
            )
        return {"_tag": tag} | _check_yaml_node(dict(node), tags[tag], path)
    elif dataclasses.is_dataclass(schema):
        where = path or "the document"
        if not isinstance(node, dict):
            raise ValueError(f"{where} = {short_repr(node)} is not allowed: expected a mapping")
        if isinstance(node, TaggedMapping) and node.tag != f"!{schema.__name__}":
            raise ValueError(
                f"{where}: the tag {short_text(node.tag)} is not allowed: {where} takes no tag "
                f"(its type is {schema.__name__})"
            )
        fields = {f.name: f.type for f in dataclasses.fields(schema)}
        checked = {}
        for key, value in node.items():
            key_path = f"{path}.{key}" if path else str(key)
            if key not in fields:
                raise ValueError(
                    f"unknown key {short_repr(key_path)} in {schema.__name__}: allowed keys are "
                    + ", ".join(fields)
                )
            checked[key] = _check_yaml_node(value, fields[key], key_path)
        return checked
    return node


# Fields that take one number for every joint as well as a list: a scalar in the YAML
# becomes a one-entry list (applied to every joint when the model's n is known).
_BROADCAST_FIELDS = {
    "R",
    "kp",
    "ki",
    "kd",
    "angle_limit",
    "velocity_limit",
    "torque_limit",
    "terminal_pose",
    "offset",
    "amplitude",
    "frequency",
    "phase",
    "torque",
    "noise_std",
    "position_std",
    "velocity_std",
    "position_process_std",
    "velocity_process_std",
    "disturbance_process_std",
}


def _scalars_to_lists(node):
    """The raw YAML with a number in a broadcast field turned into a one-entry list."""
    if isinstance(node, dict):
        items = {
            key: [value]
            if key in _BROADCAST_FIELDS
            and isinstance(value, int | float)
            and not isinstance(value, bool)
            else _scalars_to_lists(value)
            for key, value in node.items()
        }
        return TaggedMapping(node.tag, items) if isinstance(node, TaggedMapping) else items
    if isinstance(node, list):
        return [_scalars_to_lists(item) for item in node]
    return node


def _load(text: str, *, folder: Path) -> Scenario:
    from pydrake.common.yaml import yaml_dump, yaml_load_typed

    raw = parse_yaml(text)  # the limits of drake_arm.yaml_input, then what yaml_load reads
    if isinstance(raw, dict):
        raw = _scalars_to_lists(raw)
        model = raw.get("model")
        if isinstance(model, str) and model and "://" not in model:
            # A model path is relative to the scenario file's folder.
            raw["model"] = str((folder / model).resolve())
        reference = raw.get("reference")
        if isinstance(reference, dict):
            file = reference.get("file")
            if isinstance(file, str) and file:  # so is a reference's CSV file
                reference["file"] = str((folder / file).resolve())
    checked = _check_yaml_node(raw, Scenario, "")
    scenario = _revalidate(yaml_load_typed(schema=Scenario, data=yaml_dump(checked)))
    config = scenario.controller_config()  # the controller's own checks
    if scenario.controller.kind == "nmpc" and config.terminal_cost == "lqr":
        from drake_arm.controllers.ocp import terminal_weight

        terminal_weight(config, scenario.controller_model())  # Q_N exists (e.g. not for Q = 0)
    return scenario


def _describe(error: Exception, text: str | None = None) -> str:
    """One line (of bounded length) for a loading error: YAML syntax errors (PyYAML's) say
    where (line, column) and what."""
    import yaml

    if isinstance(error, yaml.YAMLError):
        return describe_yaml_error(error, text)
    return one_line(str(error)) or type(error).__name__


def load_scenario(filename) -> Scenario:
    """Load and check a :class:`Scenario` YAML file.

    Unknown keys, wrong types, impossible values and a file that is missing or cannot be
    read (a directory, not a regular file, unreadable, larger than
    ``yaml_input.MAX_YAML_BYTES``) raise a :class:`ScenarioError` naming the file and the
    field; the controller's own config is built once, so its checks run here too.
    """
    path = Path(filename)
    try:
        text = read_yaml_file(path)
    except ValueError as e:
        raise ScenarioError(str(e)) from None
    try:
        return _load(text, folder=path.resolve().parent)
    except ImportError:
        raise
    except Exception as e:  # yaml errors, RuntimeError/ValueError/TypeError of the loader
        raise ScenarioError(f"{path}: {_describe(e, text)}") from None


def loads_scenario(data: str, *, folder=None, label: str = "scenario") -> Scenario:
    """Load a :class:`Scenario` from a YAML string (as :func:`load_scenario`); a relative
    ``model`` path is relative to ``folder`` (None: the working folder), and errors start
    with ``label``."""
    if not isinstance(data, str):
        raise ScenarioError(f"{label}: {short_repr(data)} is not allowed: give YAML text (a str)")
    try:
        return _load(data, folder=Path.cwd() if folder is None else Path(folder))
    except ImportError:
        raise
    except Exception as e:
        raise ScenarioError(f"{label}: {_describe(e, data)}") from None


def save_scenario(scenario: Scenario, filename=None) -> str | None:
    """Write ``scenario`` as YAML to ``filename``, or return the YAML text if None."""
    from pydrake.common.yaml import yaml_dump_typed

    if filename is None:
        return yaml_dump_typed(scenario, schema=Scenario)
    from drake_arm.outputs import write_text_atomic

    write_text_atomic(filename, yaml_dump_typed(scenario, schema=Scenario))
    return None


def default_scenario(**changes) -> Scenario:
    """The default scenario (NMPC, multibody arm, default sinusoids, 10 s), with ``changes``."""
    return dataclasses.replace(Scenario(), **changes)
