"""Joint-space references and the Drake system that publishes them.

A reference gives, at any time t, the desired joint angles q_ref(t) (rad),
velocities v_ref(t) (rad/s) and accelerations v̇_ref(t) (rad/s²); the
accelerations feed the NMPC's inverse-dynamics torque reference.
:class:`ReferenceSource` publishes ``desired_state`` = [q_ref; v_ref] for
controllers such as the PID, and a ``preview`` of the reference at the N + 1
prediction nodes t + k·h for the NMPC.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem
from pydrake.trajectories import Trajectory

PREVIEW_WIDTH = 6  # per node: q_ref (2), v_ref (2), v̇_ref (2)


class JointReference:
    """Base class: a joint-space reference, evaluated at a time t (s)."""

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (q_ref, v_ref, v̇_ref) at time t, each of size 2."""
        raise NotImplementedError

    def evaluate_many(self, times: np.ndarray) -> np.ndarray:
        """Rows [q_ref, v_ref, v̇_ref] (6) at each of ``times``: shape (len(times), 6)."""
        return np.array([np.concatenate(self.evaluate(float(t))) for t in times])

    def check_within(self, angle_limit: float, t_end: float, samples: int = 2001) -> None:
        """Raise ValueError if |q_ref(t)| exceeds ``angle_limit`` for t in [0, t_end]."""
        for t in np.linspace(0.0, t_end, samples):
            q, _, _ = self.evaluate(float(t))
            worst = float(np.max(np.abs(q)))
            if worst > angle_limit:
                raise ValueError(
                    f"reference leaves the angle bounds: |q_ref| = {worst:.4g} rad at "
                    f"t = {t:.4g} s; allowed |q_ref| <= {angle_limit:.4g} rad"
                )


def _pair(name: str, value) -> tuple[float, float]:
    """A per-joint pair from a scalar (broadcast) or a sequence of two finite numbers."""
    values = np.broadcast_to(np.asarray(value, dtype=float), (2,)) if np.ndim(value) == 0 else None
    if values is None:
        values = np.asarray(value, dtype=float)
        if values.shape != (2,):
            raise ValueError(f"Sinusoid.{name} = {value!r}: give one number or one per joint (2)")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"Sinusoid.{name} = {value!r}: every entry must be finite")
    return float(values[0]), float(values[1])


@dataclasses.dataclass(frozen=True)
class Sinusoid(JointReference):
    """Per-joint sinusoids q_ref,i(t) = a_i + A_i·sin(ω_i·t + φ_i), exact derivatives.

    The default is the project's default reference: two sinusoids of different
    frequencies around the upright pose that the 20 N·m limit can hold.
    """

    offset: tuple[float, float] = (0.0, 0.0)  # a_i, rad
    amplitude: tuple[float, float] = (0.4, 0.3)  # A_i, rad
    frequency: tuple[float, float] = (0.8, 1.3)  # ω_i, rad/s
    phase: tuple[float, float] = (0.0, 0.0)  # φ_i, rad

    def __post_init__(self):
        for field in dataclasses.fields(self):
            object.__setattr__(self, field.name, _pair(field.name, getattr(self, field.name)))

    def evaluate(self, t: float):
        a, A = np.array(self.offset), np.array(self.amplitude)
        w, phi = np.array(self.frequency), np.array(self.phase)
        s, c = np.sin(w * t + phi), np.cos(w * t + phi)
        return a + A * s, A * w * c, -A * w**2 * s

    def evaluate_many(self, times: np.ndarray) -> np.ndarray:
        # Vectorised over the times: the NMPC's preview asks for N + 1 of them per sample.
        q, v, vdot = self.evaluate(np.asarray(times, dtype=float)[:, np.newaxis])
        return np.hstack([q, v, vdot])

    def max_angle(self) -> float:
        """max_t |q_ref,i(t)| over both joints, rad (exact for a sinusoid)."""
        return max(abs(a) + abs(A) for a, A in zip(self.offset, self.amplitude, strict=True))

    def check_within(self, angle_limit: float, t_end: float = math.inf, samples: int = 0) -> None:
        worst = self.max_angle()
        if worst > angle_limit:
            raise ValueError(
                f"reference leaves the angle bounds: |offset| + |amplitude| = {worst:.4g} rad;"
                f" allowed <= {angle_limit:.4g} rad"
            )


class TrajectoryReference(JointReference):
    """Any Drake ``Trajectory`` with 2 rows (e.g. a ``PiecewisePolynomial``), rad.

    Velocities and accelerations are the trajectory's own derivatives; before
    its start and after its end the trajectory is held (zero velocity).
    """

    def __init__(self, trajectory: Trajectory):
        if trajectory.rows() != 2 or trajectory.cols() != 1:
            raise ValueError(
                f"trajectory has shape ({trajectory.rows()}, {trajectory.cols()}); expected (2, 1)"
            )
        self._trajectory = trajectory
        self._velocity = trajectory.MakeDerivative(1)
        self._acceleration = trajectory.MakeDerivative(2)

    def evaluate(self, t: float):
        start, end = self._trajectory.start_time(), self._trajectory.end_time()
        q = self._trajectory.value(min(max(t, start), end)).ravel()
        if t < start or t > end:
            return q, np.zeros(2), np.zeros(2)
        return q, self._velocity.value(t).ravel(), self._acceleration.value(t).ravel()

    def check_within(self, angle_limit: float, t_end: float | None = None, samples=2001):
        end = self._trajectory.end_time() if t_end is None else t_end
        super().check_within(angle_limit, end, samples)


class ReferenceSource(LeafSystem):
    """Publishes a :class:`JointReference` to controllers.

    .. pydrake_system::

        name: ReferenceSource
        output_ports:
        - desired_state
        - preview

    ``desired_state`` (4) is [q_ref(t); v_ref(t)] in rad and rad/s.
    ``preview`` (6·(N + 1)) stacks, for k = 0..N, [q_ref; v_ref; v̇_ref] at
    t + k·h: what an NMPC with horizon N and prediction step h needs. With
    ``horizon_steps = 0`` the preview is the current sample only.
    """

    def __init__(self, reference: JointReference, *, horizon_steps: int = 0, step: float = 0.1):
        super().__init__()
        if not isinstance(reference, JointReference):
            raise TypeError(f"reference must be a JointReference, got {type(reference).__name__}")
        if not isinstance(horizon_steps, int) or horizon_steps < 0:
            raise ValueError(f"horizon_steps = {horizon_steps!r}: must be an integer >= 0")
        if not (math.isfinite(step) and step > 0):
            raise ValueError(f"step = {step!r}: must be a finite number > 0 (s)")
        self._reference = reference
        self._horizon_steps = horizon_steps
        self._step = step
        self._desired_state = self.DeclareVectorOutputPort(
            "desired_state", 4, self._calc_desired_state, {self.time_ticket()}
        )
        self._preview = self.DeclareVectorOutputPort(
            "preview",
            BasicVector(PREVIEW_WIDTH * (horizon_steps + 1)),
            self._calc_preview,
            {self.time_ticket()},
        )

    @property
    def reference(self) -> JointReference:
        return self._reference

    def get_output_port_desired_state(self):
        return self._desired_state

    def get_output_port_preview(self):
        return self._preview

    def _calc_desired_state(self, context, output):
        q, v, _ = self._reference.evaluate(context.get_time())
        output.SetFromVector(np.concatenate([q, v]))

    def _calc_preview(self, context, output):
        times = context.get_time() + self._step * np.arange(self._horizon_steps + 1)
        output.SetFromVector(self._reference.evaluate_many(times).ravel())


def unpack_preview(preview: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a ``preview`` vector into q_ref, v_ref, v̇_ref arrays of shape (N + 1, 2)."""
    nodes = np.asarray(preview, dtype=float).reshape(-1, PREVIEW_WIDTH)
    return nodes[:, 0:2], nodes[:, 2:4], nodes[:, 4:6]
