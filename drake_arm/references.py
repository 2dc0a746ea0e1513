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
import numbers

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem
from pydrake.trajectories import Trajectory


def preview_width(num_joints: int) -> int:
    """Entries per preview node for ``num_joints`` joints: q_ref, v_ref, v̇_ref (n each)."""
    if isinstance(num_joints, bool) or not isinstance(num_joints, (int, np.integer)):
        raise ValueError(f"num_joints = {num_joints!r} is not allowed: it must be an integer >= 1")
    if num_joints < 1:
        raise ValueError(f"num_joints = {num_joints!r} is not allowed: it must be an integer >= 1")
    return 3 * int(num_joints)


def _bounds(num_joints: int, limit, lower, upper) -> tuple[np.ndarray, np.ndarray, bool]:
    """(lower, upper, symmetric) per joint from ``limit`` (|q| <= limit) or ``lower``/``upper``."""
    if limit is not None:
        if lower is not None or upper is not None:
            raise ValueError("check_within: give either limit or lower and upper, not both")
        if isinstance(limit, bool) or not isinstance(limit, numbers.Real) or not limit > 0:
            raise ValueError(
                f"check_within: limit = {limit!r} is not allowed: it must be a number > 0 (rad)"
            )
        bound = np.full(num_joints, float(limit))
        return -bound, bound, True
    if lower is None or upper is None:
        raise ValueError("check_within: give limit, or both lower and upper (rad, one per joint)")
    arrays = []
    for name, value in (("lower", lower), ("upper", upper)):
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            array = None
        if array is not None and array.ndim == 0:
            array = np.full(num_joints, float(array))
        if array is None or array.shape != (num_joints,) or np.any(np.isnan(array)):
            raise ValueError(
                f"check_within: {name} = {value!r} is not allowed: give one number or one per "
                f"joint ({num_joints}), none NaN (rad)"
            )
        arrays.append(array)
    lo, hi = arrays
    for joint in range(num_joints):
        if not lo[joint] < hi[joint]:
            raise ValueError(
                f"check_within: joint {joint + 1} has lower = {float(lo[joint])!r} >= "
                f"upper = {float(hi[joint])!r}: each lower bound must be below its upper bound"
            )
    return lo, hi, False


def _allowed(lower: float, upper: float, symmetric: bool) -> str:
    if symmetric:
        return f"allowed |q_ref| <= {upper:.4g} rad"
    return f"allowed [{lower:.4g}, {upper:.4g}] rad"


class JointReference:
    """Base class: a joint-space reference for ``num_joints`` joints, evaluated at a time t (s)."""

    @property
    def num_joints(self) -> int:
        """n, the number of joints (entries of q_ref, v_ref and v̇_ref)."""
        raise NotImplementedError

    def evaluate(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return (q_ref, v_ref, v̇_ref) at time t, each of size n."""
        raise NotImplementedError

    def evaluate_many(self, times: np.ndarray) -> np.ndarray:
        """Rows [q_ref, v_ref, v̇_ref] (3n) at each of ``times``: shape (len(times), 3n)."""
        rows = [np.concatenate(self.evaluate(float(t))) for t in times]
        return np.array(rows).reshape(len(rows), preview_width(self.num_joints))

    def check_within(
        self, limit=None, t_end=None, samples: int = 2001, *, lower=None, upper=None
    ) -> None:
        """Raise ValueError if q_ref(t) leaves the position bounds for t in [0, t_end].

        Either ``lower`` and ``upper`` (rad, one number or one per joint:
        lower_i <= q_ref,i(t) <= upper_i), or ``limit`` (rad, the symmetric
        |q_ref,i(t)| <= limit of every joint). The error names the joint
        (0-based), the value, the time and the allowed range. This sampled check
        looks at ``samples`` times evenly spread over [0, t_end].
        """
        lo, hi, symmetric = _bounds(self.num_joints, limit, lower, upper)
        if t_end is None:
            raise ValueError("check_within: give t_end (s), the end of the checked interval")
        for t in np.linspace(0.0, t_end, samples):
            q, _, _ = self.evaluate(float(t))
            outside = np.flatnonzero((q < lo) | (q > hi))
            if outside.size:
                joint = int(outside[0])
                value = abs(q[joint]) if symmetric else q[joint]
                name = "|q_ref|" if symmetric else "q_ref"
                allowed = _allowed(lo[joint], hi[joint], symmetric)
                raise ValueError(
                    f"reference leaves the angle bounds: {name} = {value:.4g} rad at "
                    f"t = {t:.4g} s on joint {joint + 1}; {allowed}"
                )


def _per_joint_fields(owner: str, values: dict) -> dict[str, tuple[float, ...]]:
    """Per-joint tuples of one common length n from scalars and sequences.

    The sequences fix n (they must agree); a scalar broadcasts to it.
    """
    arrays, lengths = {}, {}
    for name, value in values.items():
        try:
            array = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(
                f"{owner}.{name} = {value!r}: give one number or one per joint"
            ) from None
        if array.ndim > 1 or (array.ndim == 1 and array.size == 0):
            raise ValueError(
                f"{owner}.{name} = {value!r}: give one number or one per joint (a flat sequence"
                " of at least 1 number)"
            )
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{owner}.{name} = {value!r}: every entry must be finite")
        arrays[name] = array
        if array.ndim == 1:
            lengths[name] = array.size
    if not lengths:
        raise ValueError(
            f"{owner}: every field is one number, so the number of joints is not fixed; give "
            f"at least one of {', '.join(values)} as one number per joint"
        )
    first, n = next(iter(lengths.items()))
    for name, length in lengths.items():
        if length != n:
            given = ", ".join(f"{key} {size}" for key, size in lengths.items())
            raise ValueError(
                f"{owner}.{name} = {values[name]!r}: give one number or one per joint ({n}, as "
                f"{first} has); the sequences have lengths {given} (the defaults are the "
                "2-joint reference: for another n give every field, or a scalar)"
            )
    return {name: tuple(float(v) for v in np.broadcast_to(a, (n,))) for name, a in arrays.items()}


@dataclasses.dataclass(frozen=True)
class Sinusoid(JointReference):
    """Per-joint sinusoids q_ref,i(t) = a_i + A_i·sin(ω_i·t + φ_i), exact derivatives.

    Each field is one number per joint (any common length n) or one number
    broadcast to the n the other fields fix. The default is the project's
    default reference: two sinusoids of different frequencies around the
    upright pose that the 20 N·m limit can hold (n = 2); for another n give
    every field (or a scalar).
    """

    offset: float | tuple[float, ...] = (0.0, 0.0)  # a_i, rad
    amplitude: float | tuple[float, ...] = (0.4, 0.3)  # A_i, rad
    frequency: float | tuple[float, ...] = (0.8, 1.3)  # ω_i, rad/s
    phase: float | tuple[float, ...] = (0.0, 0.0)  # φ_i, rad

    def __post_init__(self):
        names = [field.name for field in dataclasses.fields(self)]
        checked = _per_joint_fields("Sinusoid", {name: getattr(self, name) for name in names})
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    @property
    def num_joints(self) -> int:
        return len(self.offset)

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
        """max_i (|a_i| + |A_i|) over the joints, rad: a bound on |q_ref,i(t)|."""
        return max(abs(a) + abs(A) for a, A in zip(self.offset, self.amplitude, strict=True))

    def _extreme(self, joint: int, sign: float) -> tuple[float, float]:
        """(value, first time t >= 0) of the max (sign = 1) or min (sign = -1) of q_ref,joint."""
        a, A = self.offset[joint], self.amplitude[joint]
        w, phi = self.frequency[joint], self.phase[joint]
        if w == 0.0 or A == 0.0:  # constant
            return a + A * math.sin(phi), 0.0
        target = math.copysign(math.pi / 2, sign * A)  # sin(target) = sign·sign(A)
        period = 2 * math.pi / abs(w)
        return a + sign * abs(A), ((target - phi) / w) % period

    def check_within(
        self, limit=None, t_end=None, samples: int = 0, *, lower=None, upper=None
    ) -> None:
        """Exact over all t >= 0 (``t_end`` and ``samples`` are not needed): see the base class."""
        lo, hi, symmetric = _bounds(self.num_joints, limit, lower, upper)
        for joint in range(self.num_joints):
            for sign, bound in ((1.0, hi[joint]), (-1.0, lo[joint])):
                value, t = self._extreme(joint, sign)
                if sign * value <= sign * bound:
                    continue
                swept = self.frequency[joint] != 0.0 and self.amplitude[joint] != 0.0
                if symmetric and swept:
                    what = (
                        f"|offset| + |amplitude| = {abs(value):.4g} rad; allowed <= "
                        f"{hi[joint]:.4g} rad (q_ref = {value:.4g} rad first at t = {t:.4g} s)"
                    )
                else:
                    name, shown = ("|q_ref|", abs(value)) if symmetric else ("q_ref", value)
                    what = (
                        f"{name} = {shown:.4g} rad at t = {t:.4g} s; "
                        f"{_allowed(lo[joint], hi[joint], symmetric)}"
                    )
                raise ValueError(f"reference leaves the angle bounds on joint {joint + 1}: {what}")


class TrajectoryReference(JointReference):
    """Any Drake ``Trajectory`` with n rows and 1 column (e.g. a ``PiecewisePolynomial``), rad.

    Velocities and accelerations are the trajectory's own derivatives; before
    its start and after its end the trajectory is held (zero velocity).
    """

    def __init__(self, trajectory: Trajectory):
        if trajectory.rows() < 1 or trajectory.cols() != 1:
            raise ValueError(
                f"trajectory has shape ({trajectory.rows()}, {trajectory.cols()}); expected "
                "(n, 1) with n >= 1 joints"
            )
        self._trajectory = trajectory
        self._velocity = trajectory.MakeDerivative(1)
        self._acceleration = trajectory.MakeDerivative(2)

    @property
    def num_joints(self) -> int:
        return self._trajectory.rows()

    def evaluate(self, t: float):
        start, end = self._trajectory.start_time(), self._trajectory.end_time()
        q = self._trajectory.value(min(max(t, start), end)).ravel()
        if t < start or t > end:
            n = self.num_joints
            return q, np.zeros(n), np.zeros(n)
        return q, self._velocity.value(t).ravel(), self._acceleration.value(t).ravel()

    def check_within(
        self, limit=None, t_end=None, samples: int = 2001, *, lower=None, upper=None
    ) -> None:
        """The base class's sampled check; ``t_end`` defaults to the trajectory's end."""
        end = self._trajectory.end_time() if t_end is None else t_end
        super().check_within(limit, end, samples, lower=lower, upper=upper)


class ReferenceSource(LeafSystem):
    """Publishes a :class:`JointReference` of n joints to controllers.

    .. pydrake_system::

        name: ReferenceSource
        output_ports:
        - desired_state
        - preview

    ``desired_state`` (2n) is [q_ref(t); v_ref(t)] in rad and rad/s.
    ``preview`` (3n·(N + 1), see :func:`preview_width`) stacks, for k = 0..N,
    [q_ref; v_ref; v̇_ref] at t + k·h: what an NMPC with horizon N and
    prediction step h needs. With ``horizon_steps = 0`` the preview is the
    current sample only. n is ``reference.num_joints``.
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
        n = reference.num_joints
        self._desired_state = self.DeclareVectorOutputPort(
            "desired_state", 2 * n, self._calc_desired_state, {self.time_ticket()}
        )
        self._preview = self.DeclareVectorOutputPort(
            "preview",
            BasicVector(preview_width(n) * (horizon_steps + 1)),
            self._calc_preview,
            {self.time_ticket()},
        )

    @property
    def reference(self) -> JointReference:
        return self._reference

    @property
    def num_joints(self) -> int:
        """n, the reference's number of joints."""
        return self._reference.num_joints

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


def unpack_preview(
    preview: np.ndarray, num_joints: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Split a ``preview`` of ``num_joints`` joints into q_ref, v_ref, v̇_ref, each (N + 1, n)."""
    n = num_joints
    width = preview_width(n)
    preview = np.asarray(preview, dtype=float)
    if preview.size == 0 or preview.size % width:
        raise ValueError(
            f"preview has {preview.size} entries: for num_joints = {n} it must be a positive "
            f"multiple of 3·n = {width} (one [q_ref; v_ref; v̇_ref] per node)"
        )
    nodes = preview.reshape(-1, width)
    return nodes[:, 0:n], nodes[:, n : 2 * n], nodes[:, 2 * n : 3 * n]
