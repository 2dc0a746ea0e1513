"""Closed-loop scenarios as typed data, loadable from YAML.

A :class:`Scenario` says everything one closed-loop run needs: the arm, which
plant model simulates it, the controller and its settings, the reference, the
initial state, the duration and the seed. It is loaded with Drake's
``pydrake.common.yaml.yaml_load_typed`` (as Drake's ``hardware_sim``
scenarios are) through :func:`load_scenario`, and saved with
:func:`save_scenario`::

    plant: multibody            # or lagrange / paper (the Lagrangian TwoLinkArm)
    controller: !PidSpec        # the tag picks the controller; no tag means NMPC
      kp: [400.0, 400.0]
      dt: 0.01
    reference:
      amplitude: [0.4, 0.3]
    duration: 50.0

Why these dataclasses rather than the controllers' own configs: the YAML
loader sets fields one by one (so it cannot fill frozen dataclasses), reads
lists but not tuples, and needs real (not postponed, string) annotations.
Each spec here is a plain, mutable mirror that converts to the controller's
frozen config with ``to_config()``, which also runs that config's own checks.
This module therefore must not use ``from __future__ import annotations``.

The paper's runs (:func:`paper_scenarios`): NMPC and PID at each sampling
period dt in {0.01, 0.1} s, 50 s each. Our reading of the paper: both
controllers are *sampled* at dt (the controller updates and the torque is held
for dt); the NMPC *predicts* with the paper's Table 1 step T = 0.1 s over
N = 5 nodes (a 0.5 s look-ahead) at both dt. Each run takes the parameters
Table 2 prints under it: for the NMPC Q = diag(500, 55, 0.1, 0.1) and
R = diag(1e-3, 1e-4) at both dt (the "Q = 500, R = 0.001 | Q = 55,
R = 0.0001" rows read per joint; Sect. 4.3.1: no change between rates), for
the PID 400/100/20 at 0.01 s and 30/15/1.2 at 0.1 s. The default scenario's
NMPC keeps Table 1's Q = diag(55, 55, 0.1, 0.1), R = diag(1e-3, 1e-3).
"""

import dataclasses
import math
import types
import typing
from pathlib import Path

from drake_arm.controllers.ocp import BACKENDS
from drake_arm.params import ArmParams
from drake_arm.references import Sinusoid

PLANTS = ("multibody", "lagrange", "paper")  # "paper": Lagrangian arm with eq. (11) as printed
PAPER_PREDICTION_STEP = 0.1  # s, Table 1's sampling time T, the NMPC's RK4 step h
PAPER_DT_VALUES = (0.01, 0.1)  # s, the two sampling periods of Table 2
PAPER_DURATION = 50.0  # s, Table 1's simulation time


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


def _check_positive(owner: str, name: str, value, *, allow_inf=False) -> None:
    """A number > 0 (and finite unless ``allow_inf``)."""
    ok = isinstance(value, int | float) and not isinstance(value, bool) and value > 0
    ok = ok and (allow_inf or math.isfinite(value))
    if not ok:
        bound = "> 0 (inf allowed)" if allow_inf else "> 0 and finite"
        raise ValueError(f"{owner}.{name} = {value!r} is not allowed: it must be a number {bound}")


def _check_vector(owner: str, name: str, value, size: int, *, minimum=-math.inf, strict=False):
    """Check a list of ``size`` finite numbers (each >= or > ``minimum``)."""
    if not isinstance(value, list | tuple) or len(value) != size:
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: give a list of {size} numbers"
        )
    for i, entry in enumerate(value):
        _check_finite(owner, f"{name}[{i}]", entry, minimum=minimum, strict=strict)


def _pair(value) -> list[float]:
    """A per-joint pair as a list, from a scalar or a sequence of two."""
    if isinstance(value, int | float):
        return [float(value), float(value)]
    return [float(entry) for entry in value]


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
class NmpcSpec:
    """Settings of the NMPC (mirrors ``controllers.ocp.NmpcConfig``; defaults: Table 1)."""

    horizon: int = 5  # N, prediction nodes
    dt: float = 0.1  # s, control (sampling) period
    prediction_step: float | None = None  # s, RK4 step h of the prediction; None: h = dt
    Q: list[float] = dataclasses.field(default_factory=lambda: [55.0, 55.0, 0.1, 0.1])  # diag
    R: list[float] = dataclasses.field(default_factory=lambda: [1e-3, 1e-3])  # diag, 1/(N·m)²
    terminal_cost: str = "lqr"  # "lqr" (DARE of the linearisation) or "stage" (Q_N = Q)
    torque_reference: str = "feedforward"  # "feedforward" (inverse dynamics) or "zero"
    angle_limit: float = math.pi  # rad, hard bound |θ_i|
    velocity_limit: float = 10.0  # rad/s, hard bound |θ̇_i|
    torque_limit: float = 20.0  # N·m, hard bound |τ_i|
    coriolis: str = "lagrange"  # the prediction model's Coriolis term: "lagrange" or "paper"
    backend: str = "casadi"  # "casadi" (IPOPT), "fast" (SQP + IPOPT fallback) or "drake"
    max_iter: int = 100  # solver iteration limit per sample
    tolerance: float = 1e-8  # solver convergence tolerance (IPOPT's tol)
    warm_start: bool = True  # start each solve from the shifted previous solution
    # s, cap on one solve's wall time (a failure: fallback torque, flagged); None: no cap.
    max_solve_time: float | None = None

    def __post_init__(self):
        owner = "NmpcSpec"
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ValueError(f"{owner}.horizon = {self.horizon!r} is not allowed: an integer >= 1")
        _check_finite(owner, "dt", self.dt, minimum=0.0, strict=True)
        if self.prediction_step is not None:
            _check_finite(owner, "prediction_step", self.prediction_step, minimum=0.0, strict=True)
        _check_vector(owner, "Q", self.Q, 4, minimum=0.0)
        _check_vector(owner, "R", self.R, 2, minimum=0.0, strict=True)
        _check_choice(owner, "terminal_cost", self.terminal_cost, ("lqr", "stage"))
        _check_choice(owner, "torque_reference", self.torque_reference, ("feedforward", "zero"))
        for name in ("angle_limit", "velocity_limit", "torque_limit"):
            _check_finite(owner, name, getattr(self, name), minimum=0.0, strict=True)
        _check_choice(owner, "coriolis", self.coriolis, ("lagrange", "paper"))
        _check_choice(owner, "backend", self.backend, BACKENDS)
        if (
            isinstance(self.max_iter, bool)
            or not isinstance(self.max_iter, int)
            or self.max_iter < 1
        ):
            raise ValueError(
                f"{owner}.max_iter = {self.max_iter!r} is not allowed: an integer >= 1"
            )
        _check_finite(owner, "tolerance", self.tolerance, minimum=0.0, strict=True)
        if not isinstance(self.warm_start, bool):
            raise ValueError(f"{owner}.warm_start = {self.warm_start!r}: give true or false")
        if self.max_solve_time is not None:
            _check_positive(owner, "max_solve_time", self.max_solve_time, allow_inf=True)

    @property
    def kind(self) -> str:
        return "nmpc"

    @property
    def h(self) -> float:
        """The prediction step h (s): ``prediction_step``, or ``dt`` when that is None."""
        return self.dt if self.prediction_step is None else self.prediction_step

    @staticmethod
    def from_preset(name: str) -> "NmpcSpec":
        """A spec with the settings of ``controllers.ocp.nmpc_preset(name)``."""
        from drake_arm.controllers.ocp import nmpc_preset

        values = dataclasses.asdict(nmpc_preset(name))
        values["Q"], values["R"] = list(values["Q"]), list(values["R"])
        return NmpcSpec(**values)

    def to_config(self):
        """The controller's ``NmpcConfig`` (imports the NMPC lazily)."""
        from drake_arm.controllers.ocp import NmpcConfig

        values = dataclasses.asdict(self)
        values["Q"], values["R"] = tuple(self.Q), tuple(self.R)
        return NmpcConfig(**values)


@dataclasses.dataclass
class PidSpec:
    """Settings of the decentralised PID (mirrors ``controllers.pid.PidConfig``).

    Gains are per joint [joint 1, joint 2]; the defaults are Table 2's at dt = 0.01 s.
    """

    kp: list[float] = dataclasses.field(default_factory=lambda: [400.0, 400.0])  # N·m/rad
    ki: list[float] = dataclasses.field(default_factory=lambda: [100.0, 100.0])  # N·m/(rad·s)
    kd: list[float] = dataclasses.field(default_factory=lambda: [20.0, 20.0])  # N·m·s/rad
    dt: float = 0.01  # s, sampling period
    torque_limit: float = 20.0  # N·m, the output saturation |τ_i| (both joints)
    anti_windup: str = "none"  # "none" (saturation after the PID, the paper's) or "clamp"
    angle_limit: float = math.pi  # rad, |θ_ref| beyond it is clipped (and flagged)
    velocity_limit: float = 10.0  # rad/s, |θ̇_ref| beyond it is clipped (and flagged)

    def __post_init__(self):
        owner = "PidSpec"
        for name in ("kp", "ki", "kd"):
            _check_vector(owner, name, getattr(self, name), 2, minimum=0.0)
        _check_finite(owner, "dt", self.dt, minimum=0.0, strict=True)
        _check_finite(owner, "torque_limit", self.torque_limit, minimum=0.0, strict=True)
        _check_choice(owner, "anti_windup", self.anti_windup, ("none", "clamp"))
        for name in ("angle_limit", "velocity_limit"):
            _check_finite(owner, name, getattr(self, name), minimum=0.0, strict=True)

    @property
    def kind(self) -> str:
        return "pid"

    @staticmethod
    def from_preset(name: str) -> "PidSpec":
        """A spec with the gains of ``controllers.pid.pid_preset(name)``."""
        from drake_arm.controllers.pid import pid_preset

        config = pid_preset(name)
        if len(set(_pair(config.torque_limit))) != 1:
            raise ValueError(f"PID preset {name!r} has per-joint torque limits; PidSpec has one")
        if (
            len(set(config.velocity_limit)) != 1
            or len(set(config.position_upper)) != 1
            or (config.position_lower != tuple(-upper for upper in config.position_upper))
        ):
            raise ValueError(f"PID preset {name!r} has per-joint bounds; PidSpec has one each")
        return PidSpec(
            kp=_pair(config.kp),
            ki=_pair(config.ki),
            kd=_pair(config.kd),
            dt=float(config.dt),
            torque_limit=_pair(config.torque_limit)[0],
            anti_windup=str(config.anti_windup),
            angle_limit=config.position_upper[0],
            velocity_limit=config.velocity_limit[0],
        )

    def to_config(self):
        """The controller's ``PidConfig`` (imports the PID lazily)."""
        from drake_arm.controllers.pid import PidConfig

        return PidConfig(
            kp=tuple(self.kp),
            ki=tuple(self.ki),
            kd=tuple(self.kd),
            dt=self.dt,
            torque_limit=self.torque_limit,
            anti_windup=self.anti_windup,
            position_lower=-self.angle_limit,
            position_upper=self.angle_limit,
            velocity_limit=self.velocity_limit,
        )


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
        for field in dataclasses.fields(self):
            _check_vector("SinusoidSpec", field.name, getattr(self, field.name), 2)

    def to_reference(self) -> Sinusoid:
        """The :class:`Sinusoid` reference of this spec."""
        return Sinusoid(
            offset=tuple(self.offset),
            amplitude=tuple(self.amplitude),
            frequency=tuple(self.frequency),
            phase=tuple(self.phase),
        )


def default_reference() -> SinusoidSpec:
    """The default scenario's reference: θ_ref,1 = 0.4·cos(0.8·t), θ_ref,2 = 0.3·cos(1.3·t) rad.

    The amplitudes and frequencies are references.Sinusoid's defaults; the
    phase π/2 makes the reference start at rest (v_ref(0) = 0), so an arm that
    starts at rest on it starts on the reference: the errors then measure
    tracking, not the recovery from a velocity step at t = 0.
    """
    return SinusoidSpec(phase=[math.pi / 2, math.pi / 2])


@dataclasses.dataclass
class SimulatorSpec:
    """How the continuous plant is integrated (a subset of Drake's SimulatorConfig)."""

    integration_scheme: str = "runge_kutta3"  # any of Drake's GetIntegrationSchemes()
    max_step_size: float = 0.01  # s
    accuracy: float = 1e-6  # relative, error-controlled; tracking errors are ~1e-3 rad

    def __post_init__(self):
        from pydrake.systems.analysis import GetIntegrationSchemes

        _check_choice(
            "SimulatorSpec", "integration_scheme", self.integration_scheme, GetIntegrationSchemes()
        )
        _check_finite("SimulatorSpec", "max_step_size", self.max_step_size, minimum=0, strict=True)
        _check_finite("SimulatorSpec", "accuracy", self.accuracy, minimum=0, strict=True)


@dataclasses.dataclass
class TorquePulseSpec:
    """A torque pulse added to the controller's torque on [start, start + duration)."""

    start: float = 0.0  # s, >= 0
    duration: float = 0.1  # s, > 0
    torque: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0])  # N·m per joint

    def __post_init__(self):
        owner = "TorquePulseSpec"
        _check_finite(owner, "start", self.start, minimum=0.0)
        _check_finite(owner, "duration", self.duration, minimum=0.0, strict=True)
        _check_vector(owner, "torque", self.torque, 2)

    def to_pulse(self):
        from drake_arm.faults import TorquePulse

        return TorquePulse(start=self.start, duration=self.duration, torque=tuple(self.torque))


@dataclasses.dataclass
class FaultSpec:
    """Faults injected into the closed loop (see drake_arm/faults.py); none by default.

    - ``plant_arm``: model mismatch. The simulated arm has these parameters,
      the controller's model keeps the scenario's ``arm`` (e.g. ``{M2: 1.5}``:
      a payload making the end mass 50 % heavier, the paper's future work iv).
    - ``torque_pulses``: torques added between the controller and the plant.
    - ``noise_std``: Gaussian noise on the measured state [θ1, θ2, θ̇1, θ̇2]
      (rad, rad/s), seeded with the scenario's ``seed``, a fresh draw every
      ``noise_period`` s (None: the controller's dt). All zero: no noise.
    - ``sensor_dropouts``: [start, duration] intervals (s) in which the
      measurement is NaN (a sensor that stops answering).
    """

    plant_arm: ArmSpec | None = None  # None: the plant is the controller's model
    torque_pulses: list[TorquePulseSpec] = dataclasses.field(default_factory=list)
    noise_std: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 0.0, 0.0])
    noise_period: float | None = None  # s; None: the controller's dt
    sensor_dropouts: list[list[float]] = dataclasses.field(default_factory=list)  # [start, s]

    def __post_init__(self):
        owner = "FaultSpec"
        if self.plant_arm is not None and not isinstance(self.plant_arm, ArmSpec):
            raise ValueError(f"{owner}.plant_arm = {self.plant_arm!r} is not allowed: an ArmSpec")
        for i, pulse in enumerate(self.torque_pulses):
            if not isinstance(pulse, TorquePulseSpec):
                raise ValueError(
                    f"{owner}.torque_pulses[{i}] = {pulse!r} is not allowed: "
                    "a mapping {start, duration, torque}"
                )
        _check_vector(owner, "noise_std", self.noise_std, 4, minimum=0.0)
        if self.noise_period is not None:
            _check_positive(owner, "noise_period", self.noise_period)
        for i, interval in enumerate(self.sensor_dropouts):
            _check_vector(owner, f"sensor_dropouts[{i}]", interval, 2, minimum=0.0)
            _check_positive(owner, f"sensor_dropouts[{i}][1]", interval[1])

    @property
    def active(self) -> bool:
        """True if any fault is configured."""
        return bool(
            self.plant_arm is not None
            or self.torque_pulses
            or any(self.noise_std)
            or self.sensor_dropouts
        )


@dataclasses.dataclass
class Scenario:
    """One closed-loop run: arm, plant model, controller, reference, start, length."""

    name: str = "default"  # label of the run in tables, plots and metrics.json
    arm: ArmSpec = dataclasses.field(default_factory=ArmSpec)
    plant: str = "multibody"  # "multibody" (URDF MultibodyPlant), "lagrange" or "paper"
    # The controller; in YAML a `!PidSpec` tag picks the PID, no tag (or `!NmpcSpec`) the NMPC.
    controller: NmpcSpec | PidSpec = dataclasses.field(default_factory=NmpcSpec)
    # The default reference: cosines (phase π/2), so that it starts at rest, as the arm does.
    reference: SinusoidSpec = dataclasses.field(default_factory=lambda: default_reference())
    # x0 = [θ1, θ2, θ̇1, θ̇2] (rad, rad/s); None (the default): at rest at q_ref(0).
    initial_state: list[float] | None = None
    duration: float = 10.0  # s, simulated time
    seed: int = 0  # seeds any randomness of the run (faults.noise_std; none by default)
    # The run stops early (and says why) if any |θ_i| exceeds this or the state is not finite.
    abort_angle: float = 2.0 * math.pi  # rad
    simulator: SimulatorSpec = dataclasses.field(default_factory=SimulatorSpec)
    faults: FaultSpec = dataclasses.field(default_factory=FaultSpec)  # none by default

    def __post_init__(self):
        owner = "Scenario"
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"{owner}.name = {self.name!r} is not allowed: a non-empty string")
        _check_choice(owner, "plant", self.plant, PLANTS)
        if not isinstance(self.controller, NmpcSpec | PidSpec):
            raise ValueError(
                f"{owner}.controller = {self.controller!r} is not allowed: an NmpcSpec or a PidSpec"
            )
        if self.initial_state is not None:
            _check_vector(owner, "initial_state", self.initial_state, 4)
            q_limit, v_limit = self.angle_limit, self.velocity_limit
            if max(map(abs, self.initial_state[:2])) > q_limit or (
                max(map(abs, self.initial_state[2:])) > v_limit
            ):
                raise ValueError(
                    f"{owner}.initial_state = {self.initial_state!r} is not allowed: it must be "
                    f"inside the controller's bounds |θ_i| <= {q_limit:.4g} rad, "
                    f"|θ̇_i| <= {v_limit:.4g} rad/s"
                )
        if not isinstance(self.faults, FaultSpec):
            raise ValueError(f"{owner}.faults = {self.faults!r} is not allowed: a FaultSpec")
        _check_finite(owner, "duration", self.duration, minimum=0.0, strict=True)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"{owner}.seed = {self.seed!r} is not allowed: an integer")
        _check_finite(owner, "abort_angle", self.abort_angle, minimum=0.0, strict=True)
        # The reference must stay inside the angle bounds the controller (the
        # NMPC's hard bound) or the paper (±π, Sect. 4.1) allows.
        try:
            self.reference.to_reference().check_within(self.angle_limit, self.duration)
        except ValueError as e:
            raise ValueError(f"{owner}.reference: {e}") from None

    @property
    def x0(self) -> list[float]:
        """The initial state: ``initial_state``, or at rest at q_ref(0) when that is None."""
        if self.initial_state is not None:
            return list(self.initial_state)
        q_ref, _, _ = self.reference.to_reference().evaluate(0.0)
        return [float(q_ref[0]), float(q_ref[1]), 0.0, 0.0]

    @property
    def angle_limit(self) -> float:
        """The joint-angle bound (rad) the reference must respect."""
        return getattr(self.controller, "angle_limit", math.pi)

    @property
    def velocity_limit(self) -> float:
        """The joint-velocity bound (rad/s) of the controller."""
        return getattr(self.controller, "velocity_limit", 10.0)

    @property
    def plant_params(self) -> ArmParams:
        """The simulated arm's parameters: ``faults.plant_arm``, else ``arm``."""
        plant_arm = self.faults.plant_arm
        return (self.arm if plant_arm is None else plant_arm).to_params()

    @property
    def dt(self) -> float:
        """The controller's sampling period (s)."""
        return self.controller.dt

    @property
    def torque_limit(self) -> float:
        """The controller's torque bound (N·m)."""
        return self.controller.torque_limit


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


def _check_yaml_node(node, schema, path: str) -> None:
    """Check raw YAML data against a schema type, naming the field of a mismatch.

    yaml_load_typed checks these too, but its messages do not say where in
    the file the problem is (e.g. "'int' object is not iterable").
    """
    origin, args = typing.get_origin(schema), typing.get_args(schema)
    if schema in (float, int):
        if not _is_number(node, schema):
            wanted = "an integer" if schema is int else "a number"
            raise ValueError(f"{path} = {node!r} is not allowed: expected {wanted}")
    elif schema is bool:
        if not isinstance(node, bool) and node not in ("true", "false"):
            raise ValueError(f"{path} = {node!r} is not allowed: expected true or false")
    elif schema is str:
        if not isinstance(node, str):
            raise ValueError(f"{path} = {node!r} is not allowed: expected a string")
    elif origin is list:
        if not isinstance(node, list):
            raise ValueError(f"{path} = {node!r} is not allowed: expected a list")
        for i, item in enumerate(node):
            _check_yaml_node(item, args[0], f"{path}[{i}]")
    elif origin in (typing.Union, types.UnionType):
        options = [a for a in args if a is not type(None)]
        if node is None and len(options) < len(args):
            return
        if len(options) == 1:
            _check_yaml_node(node, options[0], path)
            return
        if not isinstance(node, dict):
            raise ValueError(f"{path} = {node!r} is not allowed: expected a mapping")
        tags = {f"!{option.__name__}": option for option in options}
        tag = node.get("_tag", f"!{options[0].__name__}")
        if tag not in tags:
            raise ValueError(
                f"{path}: the tag {tag} is not allowed: choose one of {', '.join(tags)}"
            )
        _check_yaml_node({k: v for k, v in node.items() if k != "_tag"}, tags[tag], path)
    elif dataclasses.is_dataclass(schema):
        if not isinstance(node, dict):
            raise ValueError(
                f"{path or 'the document'} = {node!r} is not allowed: expected a mapping"
            )
        fields = {f.name: f.type for f in dataclasses.fields(schema)}
        for key, value in node.items():
            where = f"{path}.{key}" if path else str(key)
            if key not in fields:
                raise ValueError(
                    f"unknown key {where!r} in {schema.__name__}: allowed keys are "
                    + ", ".join(fields)
                )
            _check_yaml_node(value, fields[key], where)


def _load(*, data=None, filename=None) -> Scenario:
    from pydrake.common.yaml import yaml_load, yaml_load_typed

    _check_yaml_node(yaml_load(data=data, filename=filename), Scenario, "")
    scenario = _revalidate(yaml_load_typed(schema=Scenario, data=data, filename=filename))
    config = scenario.controller.to_config()  # the controller's own checks
    if scenario.controller.kind == "nmpc" and config.terminal_cost == "lqr":
        from drake_arm.controllers.ocp import terminal_weight

        terminal_weight(config, scenario.arm.to_params())  # Q_N exists (e.g. not for Q = 0)
    return scenario


def _first_line(error: Exception) -> str:
    text = str(error).strip()
    return text.splitlines()[0] if text else type(error).__name__


def load_scenario(filename) -> Scenario:
    """Load and check a :class:`Scenario` YAML file.

    Unknown keys, wrong types, impossible values and a missing file raise a
    :class:`ScenarioError` naming the file and the field; the controller's
    own config is built once, so its checks run here too.
    """
    path = Path(filename)
    if not path.is_file():
        raise ScenarioError(f"scenario file {str(path)!r} does not exist")
    try:
        return _load(filename=str(path))
    except ImportError:
        raise
    except Exception as e:  # yaml errors, RuntimeError/ValueError/TypeError of the loader
        raise ScenarioError(f"{path}: {_first_line(e)}") from None


def loads_scenario(data: str) -> Scenario:
    """Load a :class:`Scenario` from a YAML string (as :func:`load_scenario`)."""
    try:
        return _load(data=data)
    except ImportError:
        raise
    except Exception as e:
        raise ScenarioError(f"scenario: {_first_line(e)}") from None


def save_scenario(scenario: Scenario, filename=None) -> str | None:
    """Write ``scenario`` as YAML to ``filename``, or return the YAML text if None."""
    from pydrake.common.yaml import yaml_dump_typed

    if filename is None:
        return yaml_dump_typed(scenario, schema=Scenario)
    yaml_dump_typed(scenario, schema=Scenario, filename=str(filename))
    return None


def default_scenario(**changes) -> Scenario:
    """The default scenario (NMPC, multibody arm, default sinusoids, 10 s), with ``changes``."""
    return dataclasses.replace(Scenario(), **changes)


def _preset_for(dt: float, presets) -> str:
    """Table 2's preset for ``dt`` if the paper has one, else Table 1's."""
    name = f"table2_dt{dt:g}"
    return name if name in presets else "table1"


def paper_scenarios(
    dt_values=PAPER_DT_VALUES,
    duration: float = PAPER_DURATION,
    *,
    backend: str = "casadi",
    prediction_step: float | None = PAPER_PREDICTION_STEP,
    plant: str = "multibody",
) -> list[Scenario]:
    """The paper's runs: for each dt, NMPC then PID, on the default scenario.

    Both controllers are sampled at dt and take the parameters Table 2 prints
    for their dt (presets ``table2_dt0.01`` and ``table2_dt0.1`` of
    ``nmpc_preset`` and ``pid_preset``; Table 1's for any other dt). The NMPC
    predicts with the step ``prediction_step`` (Table 1's T = 0.1 s; None
    means h = dt) over Table 1's N = 5 nodes.
    """
    from drake_arm.controllers.ocp import NMPC_PRESETS
    from drake_arm.controllers.pid import PID_PRESETS

    runs = []
    for dt in dt_values:
        dt = float(dt)
        nmpc = dataclasses.replace(
            NmpcSpec.from_preset(_preset_for(dt, NMPC_PRESETS)),
            dt=dt,
            prediction_step=prediction_step,
            backend=backend,
        )
        pid = dataclasses.replace(PidSpec.from_preset(_preset_for(dt, PID_PRESETS)), dt=dt)
        for spec in (nmpc, pid):
            runs.append(
                Scenario(
                    name=f"{spec.kind}_dt{dt:g}",
                    plant=plant,
                    controller=spec,
                    duration=float(duration),
                )
            )
    return runs
