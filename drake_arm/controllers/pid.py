"""The paper's baseline: a sampled, saturated, decentralized PID (Sections 3.5.1-3.5.2).

Each joint i has its own loop, τ_i = Kp_i·e_i + Ki_i·∫e_i + Kd_i·ė_i with
e = θ_ref − θ (eq. of Section 3.5.1), sampled every dt, saturated at the
torque limit (±20 N·m in the paper, Section 4.1) and held between samples.
Drake's own ``pydrake.systems.controllers.PidController`` is continuous-time
with neither saturation nor anti-windup, so it cannot be this baseline; it is
the test oracle for the unsaturated, fast-sampled limit.

The paper's gains are inconsistent. Table 1 lists one set, Kp, Ki, Kd =
500, 100, 20, while Section 3.5.2 says the PID was re-tuned for each sampling
period and Table 2 lists 400, 100, 20 at dt = 0.01 s and 30, 15, 1.2 at
dt = 0.1 s. All three are presets here (:data:`PID_PRESETS`):

- ``"table1"``: 500, 100, 20 at dt = 0.01 s (Table 1 gives no dt for the
  PID; of the paper's two periods, 0.01 s is the one at which they hold the arm);
- ``"table2_dt0.01"``: 400, 100, 20 at dt = 0.01 s;
- ``"table2_dt0.1"``: 30, 15, 1.2 at dt = 0.1 s.

Table 1's gains cannot be the ones used at dt = 0.1 s: Kp = 500 sampled at
0.1 s does not hold the arm. Measured with ``benchmarks/pid_presets.py``
(default Sinusoid reference, from rest at q_ref(0), TwoLinkArm, 20 N·m):

- Kp, Ki, Kd = 500, 100, 20 at dt = 0.1 s: saturated at 94 % of the samples,
  the arm falls over (|θ1| > π) at t = 1.79 s, with either anti-windup. The
  arm linearized upright under this sampled PID has spectral radius 24.8
  (1.43 already at dt = 0.02 s); at dt = 0.01 s it is 0.998 and the loop
  tracks with max |e| = 0.041 / 0.018 rad (joints 1 / 2) over 20 s.
- Table 2's own dt = 0.1 s gains, 30, 15, 1.2, do not hold this arm either:
  Kp1 = 30 barely exceeds the 29.4 N·m/rad gravity stiffness of the upright
  arm, the linearized loop is unstable even in continuous time (eigenvalues
  0.69 ± 1.06j rad/s) and sampled at 0.1 s (spectral radius 1.09); the arm
  falls at t = 2.14 s. The paper's dt = 0.1 s PID figures cannot be
  reproduced with θ = 0 upright (the paper's eq. (2)).

The presets reproduce the paper's controller, whose torque limit is an
external saturation after the PID ("none" anti-windup, Section 4.3.1); use
``pid_preset(name, anti_windup="clamp")`` for the conditional-integration
variant.
"""

from __future__ import annotations

import dataclasses
import math
import numbers

import numpy as np
from pydrake.systems.framework import LeafSystem

from drake_arm.bounds import check_number, check_numbers

ANTI_WINDUP_MODES = ("clamp", "none")

# Layout of the ``fault`` output, one entry per name (append new names at the end).
FAULT_NAMES = (
    "measurement_fault",  # 1.0 if estimated_state was non-finite at the last sample
    "reference_fault",  # 1.0 if desired_state was non-finite at the last sample
    "reference_clipped",  # 1.0 if desired_state was outside the limits and was clipped
    "held_samples",  # samples so far at which a fault held the previous torque
    "samples",  # updates so far
    "numerical_fault",  # 1.0 if finite inputs still gave a non-finite torque (overflow): held
)
FAULT_INDEX = {name: i for i, name in enumerate(FAULT_NAMES)}
(
    _MEASUREMENT_FAULT, _REFERENCE_FAULT, _REFERENCE_CLIPPED, _HELD_SAMPLES, _SAMPLES,
    _NUMERICAL_FAULT,
) = range(len(FAULT_NAMES))  # fmt: skip

# The per-joint fields, in the order in which the first sequence among them fixes n.
_PER_JOINT_FIELDS = (
    "kp",
    "ki",
    "kd",
    "torque_limit",
    "velocity_limit",
    "position_lower",
    "position_upper",
)
_DEFAULT_NUM_JOINTS = 2  # the paper's arm: the number of joints when every field is one number


def _is_real(value) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def _sequence_length(value) -> int | None:
    """len(value) if ``value`` is a non-empty sequence (not a string), else None."""
    if isinstance(value, str | bytes) or _is_real(value):
        return None
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return None
    try:
        length = len(tuple(value))
    except TypeError:
        return None
    return length or None


def _per_joint(field: str, value, num_joints: int, fixed_by: str | None, allowed: str, ok):
    """Broadcast a scalar to ``num_joints`` or check a sequence of that length;
    ``ok(entry)`` must hold for each entry (``allowed`` says what that is)."""
    source = f", as {fixed_by} has" if fixed_by and fixed_by != field else ""

    def error(reason: str) -> ValueError:
        return ValueError(
            f"PidConfig.{field} = {value!r} is not allowed: {reason}; give one number or "
            f"one per joint ({num_joints} numbers{source}), each {allowed}"
        )

    if isinstance(value, np.ndarray) and value.ndim == 0:
        value = value.item()
    if _is_real(value):
        entries = (value,) * num_joints
    else:
        try:
            entries = tuple(value)
        except TypeError:
            raise error("it is neither a number nor a sequence of numbers") from None
        if len(entries) != num_joints:
            raise error(f"it has {len(entries)} entries")
        if not all(_is_real(entry) for entry in entries):
            raise error("an entry is not a real number")
    result = tuple(float(entry) for entry in entries)
    for joint, entry in enumerate(result, start=1):
        if not ok(entry, joint - 1):
            raise error(f"joint {joint} has {entry!r}")
    return result


@dataclasses.dataclass(frozen=True)
class PidConfig:
    """Gains, sample period, limits and anti-windup of :class:`PidController` for n joints.

    Every per-joint field (gains, ``torque_limit``, ``velocity_limit``,
    ``position_lower``, ``position_upper``) takes one number (used for every
    joint) or one per joint; they are stored as n-tuples. n is the length of
    the first of them, in that order, given as a sequence (n = len(kp) when kp
    is one), and every other sequence must have n entries; when all are single
    numbers n = 2, the paper's arm. ``anti_windup`` is ``"clamp"``
    (conditional integration: a joint's integrator does not integrate at a
    sample where its torque is saturated and its error has the sign of the
    torque, i.e. where integrating would deepen the saturation) or ``"none"``
    (the integrator always integrates, the saturation acts after the PID, as
    in the paper). A reference outside [position_lower, position_upper] or
    ±velocity_limit is clipped into them (and flagged).
    """

    kp: float | tuple[float, ...]  # Kp, N·m/rad, >= 0
    ki: float | tuple[float, ...]  # Ki, N·m/(rad·s), >= 0
    kd: float | tuple[float, ...]  # Kd, N·m·s/rad, >= 0
    dt: float  # s, sample period of the periodic update (> 0)
    torque_limit: float | tuple[float, ...] = 20.0  # N·m, |τ_i| <= limit (paper §4.1)
    anti_windup: str = "clamp"  # "clamp" (conditional integration) or "none"
    position_lower: float | tuple[float, ...] = -math.pi  # rad, θ_ref,i below it is clipped
    position_upper: float | tuple[float, ...] = math.pi  # rad, θ_ref,i above it is clipped
    velocity_limit: float | tuple[float, ...] = 10.0  # rad/s, |θ̇_ref,i| beyond it is clipped

    def __post_init__(self):
        num_joints, fixed_by = _DEFAULT_NUM_JOINTS, None
        for name in _PER_JOINT_FIELDS:
            length = _sequence_length(getattr(self, name))
            if length is not None:
                num_joints, fixed_by = length, name
                break

        def check(name, allowed, ok):
            value = _per_joint(name, getattr(self, name), num_joints, fixed_by, allowed, ok)
            object.__setattr__(self, name, value)

        def non_negative(entry, _):
            return math.isfinite(entry) and entry >= 0

        def positive(entry, _):
            return math.isfinite(entry) and entry > 0

        for name in ("kp", "ki", "kd"):
            check(name, "finite and >= 0", non_negative)
            check_numbers("PidConfig", name, getattr(self, name), "gain")
        check("torque_limit", "finite and > 0", positive)
        check_numbers("PidConfig", "torque_limit", self.torque_limit, "torque_limit")
        if not (_is_real(self.dt) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(
                f"PidConfig.dt = {self.dt!r} is not allowed: it must be a finite number > 0 (s)"
            )
        object.__setattr__(self, "dt", check_number("PidConfig", "dt", self.dt, "control_period"))
        if self.anti_windup not in ANTI_WINDUP_MODES:
            raise ValueError(
                f"PidConfig.anti_windup = {self.anti_windup!r} is not allowed: "
                f"choose one of {ANTI_WINDUP_MODES}"
            )
        check("position_lower", "finite (rad)", lambda entry, _: math.isfinite(entry))
        lower = self.position_lower
        check(
            "position_upper",
            "finite and > position_lower of its joint (rad)",
            lambda entry, joint: math.isfinite(entry) and entry > lower[joint],
        )
        check("velocity_limit", "a finite number > 0 (rad/s)", positive)
        check_numbers("PidConfig", "position_lower", self.position_lower, "angle")
        check_numbers("PidConfig", "position_upper", self.position_upper, "angle")
        check_numbers("PidConfig", "velocity_limit", self.velocity_limit, "velocity_limit")

    @property
    def num_joints(self) -> int:
        """n, the number of joints (the length of every per-joint field)."""
        return len(self.kp)


class PidController(LeafSystem):
    """A sampled per-joint PID with saturation and anti-windup, zero-order held.

    .. pydrake_system::

        name: PidController
        input_ports:
        - estimated_state
        - desired_state
        output_ports:
        - control
        - saturated
        - fault

    For n = ``config.num_joints`` joints, ``estimated_state`` is x = [θ; θ̇]
    (2n) and ``desired_state`` is [θ_ref; θ̇_ref] (2n, rad, rad/s), as for
    Drake's ``PidController``. ``control`` is τ (n, N·m); ``saturated`` (n) is
    1.0 for a joint whose
    torque was clipped at the last sample, else 0.0 (its mean over a run is
    the fraction of samples in saturation). ``fault`` is laid out by
    :data:`FAULT_NAMES` (flags of the last sample and counters).

    A periodic discrete update at t_k = k·dt, k = 0, 1, ... (the first at
    t = 0) computes, per joint and in this order::

        e_k  = θ_ref(t_k) − θ(t_k)                  (rad)
        ė_k  = θ̇_ref(t_k) − θ̇(t_k)                  (rad/s)
        u_k  = Kp·e_k + Ki·I_k + Kd·ė_k              (N·m, unsaturated)
        τ_k  = clip(u_k, −τ_max, τ_max)
        s_k  = 1 if |u_k| > τ_max else 0
        I_k+1 = I_k + e_k·dt                         ("none"; "clamp" skips this
                                                      when s_k = 1 and e_k·u_k > 0)

    with I_0 = 0, so I_k = dt·Σ_{j<k} e_j (forward Euler) and the integral
    grows by exactly e_k·dt per sample. The derivative term uses the velocity
    error θ̇_ref − θ̇ rather than a finite difference of e, as Drake's
    ``PidController`` does: it is exact and needs no filter. τ_k and s_k are
    stored in the Context and the output ports read them, so ``control``
    holds τ_k on [t_k, t_k+1) (zero-order hold) and has no direct
    feedthrough; before the first update it is 0. The integrator, the held
    torque and the flags all live in the Context.

    Faults never produce a NaN or an out-of-limit torque. A sample whose
    ``estimated_state`` or ``desired_state`` has a NaN or an infinity holds
    the previous torque (already within the limit; 0 before any good
    sample), leaves the integrator unchanged, and raises its flag in
    ``fault``. A finite ``desired_state`` outside [position_lower,
    position_upper], ±velocity_limit is clipped into them before use and
    flagged ``reference_clipped``. Finite inputs so large that the law
    overflows hold the torque too (``numerical_fault``).
    """

    def __init__(self, config: PidConfig):
        super().__init__()
        if not isinstance(config, PidConfig):
            raise TypeError(f"config must be a PidConfig, got {type(config).__name__}")
        self._config = config
        self._kp = np.array(config.kp)
        self._ki = np.array(config.ki)
        self._kd = np.array(config.kd)
        self._torque_limit = np.array(config.torque_limit)
        self._clamp = config.anti_windup == "clamp"
        n = self._num_joints = config.num_joints

        self._estimated_state = self.DeclareVectorInputPort("estimated_state", 2 * n)
        self._desired_state = self.DeclareVectorInputPort("desired_state", 2 * n)
        self._integral_index = self.DeclareDiscreteState(n)  # I, rad·s
        self._control_index = self.DeclareDiscreteState(n)  # held τ, N·m
        self._saturated_index = self.DeclareDiscreteState(n)  # s, 0.0 or 1.0
        self._control = self.DeclareStateOutputPort("control", self._control_index)
        self._saturated = self.DeclareStateOutputPort("saturated", self._saturated_index)
        self._fault_index = self.DeclareDiscreteState(len(FAULT_NAMES))
        self._fault = self.DeclareStateOutputPort("fault", self._fault_index)
        velocity_limit = np.array(config.velocity_limit)
        self._reference_lower = np.concatenate([config.position_lower, -velocity_limit])
        self._reference_upper = np.concatenate([config.position_upper, velocity_limit])
        # The same numbers as Python floats, for _update.
        self._lower = self._reference_lower.tolist()
        self._upper = self._reference_upper.tolist()
        self._gains = list(
            zip(
                np.broadcast_to(self._kp, n).tolist(), np.broadcast_to(self._ki, n).tolist(),
                np.broadcast_to(self._kd, n).tolist(),
                np.broadcast_to(self._torque_limit, n).tolist(), strict=True,
            )
        )  # fmt: skip
        self.DeclarePeriodicDiscreteUpdateEvent(config.dt, 0.0, self._update)

    @property
    def config(self) -> PidConfig:
        """The configuration this controller was built with."""
        return self._config

    @property
    def num_joints(self) -> int:
        """n, the number of joints (``config.num_joints``)."""
        return self._num_joints

    def get_input_port_estimated_state(self):
        """The ``estimated_state`` input port (2n: rad, rad/s)."""
        return self._estimated_state

    def get_input_port_desired_state(self):
        """The ``desired_state`` input port (2n: θ_ref in rad, θ̇_ref in rad/s)."""
        return self._desired_state

    def get_output_port_control(self):
        """The ``control`` output port (n, N·m), held between samples."""
        return self._control

    def get_output_port_saturated(self):
        """The ``saturated`` output port (n: 1.0 where clipped at the last sample)."""
        return self._saturated

    def get_output_port_fault(self):
        """The ``fault`` output port (laid out by :data:`FAULT_NAMES`)."""
        return self._fault

    def get_integral(self, context) -> np.ndarray:
        """The integrator state I = dt·Σ e (n, rad·s) in ``context``."""
        return context.get_discrete_state(self._integral_index).CopyToVector()

    def set_integral(self, context, integral) -> None:
        """Set the integrator state I (n, rad·s) in ``context``, e.g. to start warm."""
        integral = np.asarray(integral, dtype=float)
        n = self._num_joints
        if integral.shape != (n,) or not np.all(np.isfinite(integral)):
            raise ValueError(
                f"integral = {integral!r} is not allowed: it must be {n} finite numbers"
                " (one per joint, rad·s)"
            )
        context.SetDiscreteState(self._integral_index, integral)

    def _update(self, context, discrete_state):
        # Per joint in Python floats: the same IEEE operations, in the same order, as the
        # numpy expressions of the class docstring (np.clip's max-then-min written as its
        # comparisons), without a numpy call per term (tests/test_pid.py holds them equal).
        n = self._num_joints
        x = self._estimated_state.Eval(context).tolist()
        x_ref = self._desired_state.Eval(context).tolist()
        fault = context.get_discrete_state(self._fault_index).get_value().tolist()
        fault[_SAMPLES] += 1.0
        measurement_fault = not all(map(math.isfinite, x))
        reference_fault = not all(map(math.isfinite, x_ref))
        fault[_MEASUREMENT_FAULT] = float(measurement_fault)
        fault[_REFERENCE_FAULT] = float(reference_fault)
        fault[_REFERENCE_CLIPPED] = 0.0
        fault[_NUMERICAL_FAULT] = 0.0
        if measurement_fault or reference_fault:
            # Hold the torque of the last good sample (within the limit by construction)
            # and the integrator: a NaN must reach neither the torque nor the memory.
            fault[_HELD_SAMPLES] += 1.0
            discrete_state.set_value(self._fault_index, np.array(fault))
            discrete_state.set_value(self._saturated_index, np.zeros(n))  # none clipped
            return
        clipped = []
        for value, lower, upper in zip(x_ref, self._lower, self._upper, strict=True):
            value = value if value > lower else lower
            clipped.append(value if value < upper else upper)
        if clipped != x_ref:
            fault[_REFERENCE_CLIPPED] = 1.0
            x_ref = clipped
        integral = context.get_discrete_state(self._integral_index).get_value().tolist()
        dt = self._config.dt
        torque, saturated, new_integral = [0.0] * n, [0.0] * n, [0.0] * n
        finite = True
        for i, (kp, ki, kd, limit) in enumerate(self._gains):
            error = x_ref[i] - x[i]
            unsaturated = kp * error + ki * integral[i] + kd * (x_ref[n + i] - x[n + i])
            held = unsaturated if unsaturated > -limit else -limit
            torque[i] = held if held < limit else limit
            is_saturated = abs(unsaturated) > limit
            saturated[i] = float(is_saturated)
            # Ki >= 0, so integrating e moves u towards sign(e): with "clamp" skip it when
            # that deepens a saturation, and only then (conditional integration).
            integrate = not (self._clamp and is_saturated and error * unsaturated > 0)
            new_integral[i] = integral[i] + (error * dt if integrate else 0.0)
            finite = finite and math.isfinite(unsaturated) and math.isfinite(new_integral[i])
        if not finite:
            # Finite but absurd inputs (e.g. 1e308 rad) overflow: hold, as for a NaN.
            fault[_NUMERICAL_FAULT] = 1.0
            fault[_HELD_SAMPLES] += 1.0
            discrete_state.set_value(self._fault_index, np.array(fault))
            discrete_state.set_value(self._saturated_index, np.zeros(n))
            return
        discrete_state.set_value(self._fault_index, np.array(fault))
        discrete_state.set_value(self._integral_index, np.array(new_integral))
        discrete_state.set_value(self._control_index, np.array(torque))
        discrete_state.set_value(self._saturated_index, np.array(saturated))


_PRESETS = {
    # Table 1 (dt not stated for the PID; the only period at which it holds the arm).
    "table1": PidConfig(kp=500.0, ki=100.0, kd=20.0, dt=0.01, anti_windup="none"),
    # Table 2, re-tuned per sampling period (Section 3.5.2).
    "table2_dt0.01": PidConfig(kp=400.0, ki=100.0, kd=20.0, dt=0.01, anti_windup="none"),
    "table2_dt0.1": PidConfig(kp=30.0, ki=15.0, kd=1.2, dt=0.1, anti_windup="none"),
}

PID_PRESETS: tuple[str, ...] = tuple(_PRESETS)
"""Names of the paper's gain sets, for :func:`pid_preset`."""


def pid_preset(name: str, **changes) -> PidConfig:
    """The paper's PID configuration ``name`` (see :data:`PID_PRESETS`).

    Keyword ``changes`` replace fields (validated again), e.g.
    ``pid_preset("table1", dt=0.1)`` or ``pid_preset("table1", anti_windup="clamp")``.
    """
    if name not in _PRESETS:
        raise ValueError(f"unknown PID preset {name!r}: choose one of {PID_PRESETS}")
    return dataclasses.replace(_PRESETS[name], **changes)
