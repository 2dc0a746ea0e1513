"""Faults to insert in a closed loop: torque pulses, measurement noise, sensor dropouts.

Each is a LeafSystem that sits on a wire of the loop:

- :class:`TorqueDisturbance` between the controller's ``control`` and the
  plant's torque input: adds pulses of torque at given times (an external push,
  a payload picked up);
- :class:`MeasurementNoise` between the plant's state and the controller's
  ``estimated_state``: adds seeded Gaussian noise, held for a sample period;
- :class:`SensorDropout` on the same wire: replaces the measurement by NaN (or
  another value) during given intervals, a sensor that stops answering.

Model mismatch needs no system: build the plant and the controller with
different :class:`~drake_arm.params.ArmParams` (e.g. the plant's ``M2`` 50 %
heavier, a payload the controller does not know about).

None of them keeps randomness or history outside the Context: the noise is a
deterministic function of (seed, sample index), so two runs of the same
diagram, or two Contexts, see exactly the same faults.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from drake_arm.bounds import check_number, check_numbers

# A one-shot timed event is a periodic event whose second firing lies beyond any
# run (Drake has no one-shot timed event in pydrake): 1e9 s is 31 years.
_ONE_SHOT_PERIOD = 1e9


def _finite_vector(owner: str, name: str, value, size: int | None, *, non_negative=False):
    """A scalar (broadcast to ``size``) or a flat sequence of ``size`` entries (any size >= 1
    when ``size`` is None; a scalar then stays a float), each finite (and >= 0)."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        array = None
    if array is not None and size is None and array.ndim == 1 and array.size >= 1:
        entries = array
    elif array is not None and size is None and array.ndim == 0:
        entries = array.reshape(1)
    elif array is not None and size is not None:
        try:
            entries = np.broadcast_to(array, (size,)).copy()
        except ValueError:
            entries = None
    else:
        entries = None
    allowed = "finite and >= 0" if non_negative else "finite"
    if (
        entries is None
        or not np.all(np.isfinite(entries))
        or (non_negative and np.any(entries < 0))
    ):
        count = "one per entry" if size is None else f"{size}"
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: give one number or {count}, each {allowed}"
        )
    if size is None and array.ndim == 0:
        return float(entries[0])
    return tuple(float(v) for v in entries)


def _check_size(owner: str, name: str, value, *, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: it must be an integer >= {minimum}"
        )
    return int(value)


def _check_time(owner: str, name: str, value, *, positive: bool) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (value > 0 if positive else value >= 0)
    if not ok:
        bound = "> 0" if positive else ">= 0"
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: it must be a finite number {bound} (s)"
        )
    return float(value)


@dataclasses.dataclass(frozen=True)
class TorquePulse:
    """A constant torque added on [start, start + duration).

    ``torque`` is one number per joint (stored as a tuple; its length must be
    the disturbance's n) or one number for every joint (stored as a float).
    """

    start: float  # s, >= 0
    duration: float  # s, > 0
    torque: float | tuple[float, ...]  # N·m, added to [τ1, ..., τn] (one number: every joint)

    def __post_init__(self):
        owner = "TorquePulse"
        start = _check_time(owner, "start", self.start, positive=False)
        object.__setattr__(self, "start", check_number(owner, "start", start, "event_time"))
        duration = _check_time(owner, "duration", self.duration, positive=True)
        duration = check_number(owner, "duration", duration, "event_duration")
        object.__setattr__(self, "duration", duration)
        torque = _finite_vector(owner, "torque", self.torque, None)
        check_numbers(owner, "torque", torque if isinstance(torque, tuple) else (torque,), "torque")
        object.__setattr__(self, "torque", torque)

    @property
    def end(self) -> float:
        """s, the first instant the pulse is off again."""
        return self.start + self.duration

    def active(self, t: float) -> bool:
        return self.start <= t < self.end


class TorqueDisturbance(LeafSystem):
    """Adds torque pulses to the controller's torque: τ_plant = τ + Σ active pulses.

    .. pydrake_system::

        name: TorqueDisturbance
        input_ports:
        - control
        output_ports:
        - torque

    ``control`` and ``torque`` are [τ1, ..., τn] (N·m). n is the length of
    the pulses' torques (all must agree; a one-number torque acts on every
    joint) or ``num_joints``, which is needed when no pulse fixes n (no pulses,
    or only one-number torques) and must agree with them otherwise. The disturbance d(t) is
    discrete state, set by a timed event at each pulse's start and end, so
    the integrator stops exactly at the edges and never steps over a pulse
    however short. The output adds it to the input (direct feedthrough).
    The disturbance is outside the controller: it may take the plant's
    torque beyond the controller's limit, as an external push would.
    """

    def __init__(self, pulses: Sequence[TorquePulse] = (), *, num_joints: int | None = None):
        super().__init__()
        pulses = tuple(pulses)
        for index, pulse in enumerate(pulses):
            if not isinstance(pulse, TorquePulse):
                raise TypeError(
                    f"TorqueDisturbance.pulses[{index}] = {pulse!r}: expected a TorquePulse"
                )
        n, fixed_by = None, None
        if num_joints is not None:
            n = _check_size("TorqueDisturbance", "num_joints", num_joints)
            fixed_by = f"num_joints = {n}"
        for index, pulse in enumerate(pulses):
            if isinstance(pulse.torque, float):
                continue
            if n is None:
                n, fixed_by = len(pulse.torque), f"pulses[{index}].torque has {len(pulse.torque)}"
            elif len(pulse.torque) != n:
                raise ValueError(
                    f"TorqueDisturbance.pulses[{index}].torque = {pulse.torque!r} is not allowed:"
                    f" it has {len(pulse.torque)} entries; give one number or one per joint"
                    f" ({n}, as {fixed_by})"
                )
        if n is None:
            raise ValueError(
                "TorqueDisturbance.num_joints = None is not allowed when no pulse has one "
                "torque per joint: give num_joints, an integer >= 1"
            )
        self._num_joints = n
        self._pulses = pulses
        self._control = self.DeclareVectorInputPort("control", n)
        self._disturbance_index = self.DeclareDiscreteState(BasicVector(self.disturbance_at(0.0)))
        self._torque = self.DeclareVectorOutputPort(
            "torque",
            n,
            self._calc_torque,
            {self._control.ticket(), self.discrete_state_ticket(self._disturbance_index)},
        )
        for edge in sorted({t for pulse in pulses for t in (pulse.start, pulse.end)}):
            self.DeclarePeriodicDiscreteUpdateEvent(_ONE_SHOT_PERIOD, edge, self._update)
        if pulses:  # a run that starts at t0 > 0 starts with d(t0)
            self.DeclareInitializationDiscreteUpdateEvent(self._update)

    @property
    def pulses(self) -> tuple[TorquePulse, ...]:
        return self._pulses

    @property
    def num_joints(self) -> int:
        """n, the size of ``control`` and ``torque``."""
        return self._num_joints

    def get_input_port_control(self):
        """The ``control`` input port (n, N·m), the controller's torque."""
        return self._control

    def get_output_port_torque(self):
        """The ``torque`` output port (n, N·m): control plus the active pulses."""
        return self._torque

    def disturbance_at(self, t: float) -> np.ndarray:
        """d(t) = Σ torques of the pulses active at t (n, N·m)."""
        total = np.zeros(self._num_joints)
        for pulse in self._pulses:
            if pulse.active(t):
                total += pulse.torque
        return total

    def _update(self, context, discrete_state):
        discrete_state.set_value(self._disturbance_index, self.disturbance_at(context.get_time()))

    def _calc_torque(self, context, output):
        disturbance = context.get_discrete_state(self._disturbance_index).get_value()
        output.SetFromVector(self._control.Eval(context) + disturbance)


class MeasurementNoise(LeafSystem):
    """Adds seeded Gaussian noise to the state: x̂ = x + n_k on [k·T, (k+1)·T).

    .. pydrake_system::

        name: MeasurementNoise
        input_ports:
        - state
        output_ports:
        - estimated_state

    ``state`` and ``estimated_state`` are [θ1, ..., θn, θ̇1, ..., θ̇n] (rad,
    rad/s): ``std`` has 2n entries, or is one number for all with
    ``num_joints`` = n given. n_k ~ N(0, diag(std²)) is drawn from a
    generator seeded with (seed, k), k = floor(t / period): a pure function
    of the seed and the sample index, so it needs no state, does not depend
    on how often or in which order the output is evaluated, and two runs
    with the same seed are identical. A
    controller sampling at multiples of ``period`` sees one fresh draw per
    sample; ``std`` = 0 entries are noise-free.
    """

    def __init__(self, std, *, seed: int, period: float, num_joints: int | None = None):
        super().__init__()
        owner = "MeasurementNoise"
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"{owner}.seed = {seed!r} is not allowed: it must be an integer >= 0")
        self._seed = check_number(owner, "seed", seed, "seed")
        period = _check_time(owner, "period", period, positive=True)
        self._period = check_number(owner, "period", period, "noise_period")
        if num_joints is not None:
            num_joints = _check_size(owner, "num_joints", num_joints)
        size = None if num_joints is None else 2 * num_joints
        checked = _finite_vector(owner, "std", std, size, non_negative=True)
        check_numbers(
            owner, "std", checked if isinstance(checked, tuple) else (checked,), "noise_std"
        )
        if isinstance(checked, float):  # one number and no num_joints: the size is unknown
            raise ValueError(
                f"{owner}.std = {std!r} is not allowed without num_joints: give one number per "
                "state entry (2n: [θ; θ̇]), each finite and >= 0, or one number and num_joints"
            )
        if len(checked) % 2:
            raise ValueError(
                f"{owner}.std = {std!r} is not allowed: it has {len(checked)} entries; give "
                "2n (one per entry of the state [θ; θ̇] of n joints), each finite and >= 0"
            )
        self._std = np.array(checked)
        num_states = len(checked)
        self._state = self.DeclareVectorInputPort("state", num_states)
        self._estimated_state = self.DeclareVectorOutputPort(
            "estimated_state",
            num_states,
            self._calc_estimated_state,
            {self._state.ticket(), self.time_ticket()},
        )

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def period(self) -> float:
        return self._period

    @property
    def num_joints(self) -> int:
        """n: the state has 2n entries."""
        return self._std.size // 2

    def get_input_port_state(self):
        """The ``state`` input port (2n: rad, rad/s), the true state."""
        return self._state

    def get_output_port_estimated_state(self):
        """The ``estimated_state`` output port (2n: rad, rad/s), state plus noise."""
        return self._estimated_state

    def sample_index(self, t: float) -> int:
        """k = floor(t / period), robust to t = k·period computed in floating point."""
        return math.floor(t / self._period + 1e-9)

    def noise(self, k: int) -> np.ndarray:
        """n_k (2n: rad, rad/s), the noise of sample k."""
        generator = np.random.default_rng((self._seed, k))
        return self._std * generator.standard_normal(self._std.size)

    def _calc_estimated_state(self, context, output):
        k = self.sample_index(context.get_time())
        output.SetFromVector(self._state.Eval(context) + self.noise(k))


class SensorDropout(LeafSystem):
    """Replaces the measurement by ``value`` (NaN by default) during given intervals.

    .. pydrake_system::

        name: SensorDropout
        input_ports:
        - state
        output_ports:
        - estimated_state

    ``state`` and ``estimated_state`` have ``num_states`` entries (2n for an
    arm of n joints). ``intervals`` are (start, duration) pairs in s; on
    [start, start + duration) ``estimated_state`` is ``value`` in every
    entry, elsewhere it is ``state``. It models a sensor that returns garbage; the controllers
    must detect it and hold a safe torque.
    """

    def __init__(
        self,
        intervals: Sequence[tuple[float, float]],
        *,
        num_states: int,
        value: float = math.nan,
    ):
        super().__init__()
        num_states = _check_size("SensorDropout", "num_states", num_states)
        checked = []
        for index, interval in enumerate(intervals):
            try:
                start, duration = interval
            except (TypeError, ValueError):
                raise ValueError(
                    f"SensorDropout.intervals[{index}] = {interval!r} is not allowed: "
                    "give (start, duration) in s"
                ) from None
            start = _check_time("SensorDropout", f"intervals[{index}].start", start, positive=False)
            start = check_number("SensorDropout", f"intervals[{index}].start", start, "event_time")
            duration = _check_time(
                "SensorDropout", f"intervals[{index}].duration", duration, positive=True
            )
            duration = check_number(
                "SensorDropout", f"intervals[{index}].duration", duration, "event_duration"
            )
            checked.append((start, start + duration))
        self._intervals = tuple(checked)
        self._value = float(value)
        self._num_states = num_states
        self._state = self.DeclareVectorInputPort("state", num_states)
        self._estimated_state = self.DeclareVectorOutputPort(
            "estimated_state",
            num_states,
            self._calc_estimated_state,
            {self._state.ticket(), self.time_ticket()},
        )

    def get_input_port_state(self):
        return self._state

    def get_output_port_estimated_state(self):
        return self._estimated_state

    @property
    def num_states(self) -> int:
        """The size of ``state`` and ``estimated_state``."""
        return self._num_states

    def dropped(self, t: float) -> bool:
        """True if the sensor is out at time t."""
        # A 1e-9 s tolerance (as MeasurementNoise.sample_index has): a sample at k·dt computed in
        # floating point must fall on the side of an edge that k·dt is on.
        return any(start - 1e-9 <= t < end - 1e-9 for start, end in self._intervals)

    def _calc_estimated_state(self, context, output):
        if self.dropped(context.get_time()):
            output.SetFromVector(np.full(self._num_states, self._value))
        else:
            output.SetFromVector(self._state.Eval(context))
