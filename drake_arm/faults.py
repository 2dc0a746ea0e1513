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

NUM_JOINTS = 2
NUM_STATES = 4

# A one-shot timed event is a periodic event whose second firing lies beyond any
# run (Drake has no one-shot timed event in pydrake): 1e9 s is 31 years.
_ONE_SHOT_PERIOD = 1e9


def _finite_vector(owner: str, name: str, value, size: int, *, non_negative=False):
    try:
        entries = np.broadcast_to(np.asarray(value, dtype=float), (size,)).copy()
    except (TypeError, ValueError):
        entries = None
    allowed = "finite and >= 0" if non_negative else "finite"
    if (
        entries is None
        or not np.all(np.isfinite(entries))
        or (non_negative and np.any(entries < 0))
    ):
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: give one number or {size}, each {allowed}"
        )
    return tuple(float(v) for v in entries)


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
    """A constant torque added on [start, start + duration)."""

    start: float  # s, >= 0
    duration: float  # s, > 0
    torque: tuple[float, float]  # N·m, added to [τ1, τ2] (one number: both joints)

    def __post_init__(self):
        object.__setattr__(
            self, "start", _check_time("TorquePulse", "start", self.start, positive=False)
        )
        object.__setattr__(
            self, "duration", _check_time("TorquePulse", "duration", self.duration, positive=True)
        )
        object.__setattr__(
            self, "torque", _finite_vector("TorquePulse", "torque", self.torque, NUM_JOINTS)
        )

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

    ``control`` and ``torque`` are [τ1, τ2] (N·m). The disturbance d(t) is
    discrete state, set by a timed event at each pulse's start and end, so
    the integrator stops exactly at the edges and never steps over a pulse
    however short. The output adds it to the input (direct feedthrough).
    The disturbance is outside the controller: it may take the plant's
    torque beyond the controller's limit, as an external push would.
    """

    def __init__(self, pulses: Sequence[TorquePulse] = ()):
        super().__init__()
        pulses = tuple(pulses)
        for index, pulse in enumerate(pulses):
            if not isinstance(pulse, TorquePulse):
                raise TypeError(
                    f"TorqueDisturbance.pulses[{index}] = {pulse!r}: expected a TorquePulse"
                )
        self._pulses = pulses
        self._control = self.DeclareVectorInputPort("control", NUM_JOINTS)
        self._disturbance_index = self.DeclareDiscreteState(BasicVector(self.disturbance_at(0.0)))
        self._torque = self.DeclareVectorOutputPort(
            "torque",
            NUM_JOINTS,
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

    def get_input_port_control(self):
        """The ``control`` input port (2, N·m), the controller's torque."""
        return self._control

    def get_output_port_torque(self):
        """The ``torque`` output port (2, N·m): control plus the active pulses."""
        return self._torque

    def disturbance_at(self, t: float) -> np.ndarray:
        """d(t) = Σ torques of the pulses active at t (2, N·m)."""
        total = np.zeros(NUM_JOINTS)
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

    ``state`` and ``estimated_state`` are [θ1, θ2, θ̇1, θ̇2] (rad, rad/s).
    n_k ~ N(0, diag(std²)) is drawn from a generator seeded with (seed, k),
    k = floor(t / period): a pure function of the seed and the sample index,
    so it needs no state, does not depend on how often or in which order the
    output is evaluated, and two runs with the same seed are identical. A
    controller sampling at multiples of ``period`` sees one fresh draw per
    sample; ``std`` = 0 entries are noise-free.
    """

    def __init__(self, std, *, seed: int, period: float):
        super().__init__()
        self._std = np.array(
            _finite_vector("MeasurementNoise", "std", std, NUM_STATES, non_negative=True)
        )
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(
                f"MeasurementNoise.seed = {seed!r} is not allowed: it must be an integer >= 0"
            )
        self._seed = int(seed)
        self._period = _check_time("MeasurementNoise", "period", period, positive=True)
        self._state = self.DeclareVectorInputPort("state", NUM_STATES)
        self._estimated_state = self.DeclareVectorOutputPort(
            "estimated_state",
            NUM_STATES,
            self._calc_estimated_state,
            {self._state.ticket(), self.time_ticket()},
        )

    @property
    def seed(self) -> int:
        return self._seed

    @property
    def period(self) -> float:
        return self._period

    def get_input_port_state(self):
        """The ``state`` input port (4: rad, rad/s), the true state."""
        return self._state

    def get_output_port_estimated_state(self):
        """The ``estimated_state`` output port (4: rad, rad/s), state plus noise."""
        return self._estimated_state

    def sample_index(self, t: float) -> int:
        """k = floor(t / period), robust to t = k·period computed in floating point."""
        return math.floor(t / self._period + 1e-9)

    def noise(self, k: int) -> np.ndarray:
        """n_k (4: rad, rad/s), the noise of sample k."""
        generator = np.random.default_rng((self._seed, k))
        return self._std * generator.standard_normal(NUM_STATES)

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

    ``intervals`` are (start, duration) pairs in s; on [start, start +
    duration) ``estimated_state`` is ``value`` in every entry, elsewhere it
    is ``state``. It models a sensor that returns garbage; the controllers
    must detect it and hold a safe torque.
    """

    def __init__(self, intervals: Sequence[tuple[float, float]], *, value: float = math.nan):
        super().__init__()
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
            duration = _check_time(
                "SensorDropout", f"intervals[{index}].duration", duration, positive=True
            )
            checked.append((start, start + duration))
        self._intervals = tuple(checked)
        self._value = float(value)
        self._state = self.DeclareVectorInputPort("state", NUM_STATES)
        self._estimated_state = self.DeclareVectorOutputPort(
            "estimated_state",
            NUM_STATES,
            self._calc_estimated_state,
            {self._state.ticket(), self.time_ticket()},
        )

    def get_input_port_state(self):
        return self._state

    def get_output_port_estimated_state(self):
        return self._estimated_state

    def dropped(self, t: float) -> bool:
        """True if the sensor is out at time t."""
        # A 1e-9 s tolerance (as MeasurementNoise.sample_index has): a sample at k·dt computed in
        # floating point must fall on the side of an edge that k·dt is on.
        return any(start - 1e-9 <= t < end - 1e-9 for start, end in self._intervals)

    def _calc_estimated_state(self, context, output):
        if self.dropped(context.get_time()):
            output.SetFromVector(np.full(NUM_STATES, self._value))
        else:
            output.SetFromVector(self._state.Eval(context))
