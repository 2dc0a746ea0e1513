"""What a controller knows of an arm: its size, joint names, limits and dynamics.

An :class:`ArmModel` is the prediction model of the NMPC (and the sizes and
limits of every controller). It is generic over n joints, x = [q; v] (2n),
u = τ (n, in the plant's actuation order):

* ``forward_dynamics(x, u)`` gives ẋ = [v; v̇] on CasADi SX/MX columns (what
  the OCP's RK4 transcription is built from);
* ``inverse_dynamics(q, v, v̇)`` gives the torque that produces v̇, on numpy
  rows (K, n) (the NMPC's feed-forward torque reference, every sample);
* ``gravity_torque(q)`` is the torque that holds the arm still at q.

Two kinds exist: :class:`EquationsArmModel`, the paper's hand-written
two-link equations of :mod:`drake_arm.dynamics` (with its ``"paper"``
Coriolis variant; also generic over Drake's AutoDiffXd and Expression), and
:class:`drake_arm.robot_model.GeneratedArmModel`, generated from Drake's
parse of any fixed-base arm's URDF/SDF.
"""

from __future__ import annotations

import abc
import dataclasses
import math

import numpy as np

from drake_arm import dynamics
from drake_arm.params import ArmParams


def per_joint(owner: str, name: str, value, n: int, *, allow_inf: bool, positive: bool):
    """``value`` as a tuple of n floats: a scalar broadcasts, a sequence must have n entries."""
    try:
        if isinstance(value, bool | str | bytes | dict) or (
            np.ndim(value) == 1 and any(isinstance(v, bool | np.bool_) for v in value)
        ):
            raise TypeError  # True is not 1 N·m, nor '20' twenty
        entries = (
            np.broadcast_to(np.asarray(value, dtype=float), (n,))
            if np.ndim(value) == 0
            else (np.asarray(value, dtype=float))
        )
    except (TypeError, ValueError):
        entries = None
    allowed = ("a number" if allow_inf else "a finite number") + (" > 0" if positive else "")
    if entries is None or entries.shape != (n,):
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: give one number or one per joint "
            f"({n} numbers), each {allowed}"
        )
    for i, entry in enumerate(entries):
        ok = not math.isnan(entry) and (allow_inf or math.isfinite(entry))
        ok = ok and (entry > 0 if positive else True)
        if not ok:
            raise ValueError(
                f"{owner}.{name} = {value!r} is not allowed: entry {i} is {float(entry)!r}; "
                f"each must be {allowed}"
            )
    return tuple(float(e) for e in entries)


def checked_limits(owner: str, n: int, names: tuple[str, str, str, str], values) -> tuple:
    """(lower, upper, velocity, effort), each a tuple of n floats, checked: position bounds
    may be ±inf and lower < upper; velocity and effort finite and > 0. ``names`` are the
    four fields' names in ``owner`` for the messages."""
    rules = ((True, False), (True, False), (False, True), (False, True))  # (inf ok, > 0)
    lower, upper, velocity, effort = (
        per_joint(owner, name, value, n, allow_inf=allow_inf, positive=positive)
        for name, value, (allow_inf, positive) in zip(names, values, rules, strict=True)
    )
    for i, (low, high) in enumerate(zip(lower, upper, strict=True)):
        if not low < high:
            raise ValueError(
                f"{owner}.{names[1]} = {upper!r} is not allowed: entry {i} ({high!r}) must be "
                f"> {names[0]}[{i}] = {low!r}"
            )
    return lower, upper, velocity, effort


@dataclasses.dataclass(frozen=True)
class JointLimits:
    """Per-joint bounds: position [lower, upper] (rad or m), |v| (rad/s or m/s), |τ| (N·m or N).

    Position bounds may be infinite (a continuous joint); velocity and torque
    bounds are finite and > 0. Scalars broadcast to ``num_joints`` entries.
    """

    position_lower: tuple[float, ...]
    position_upper: tuple[float, ...]
    velocity: tuple[float, ...]
    effort: tuple[float, ...]

    def __post_init__(self):
        names = ("position_lower", "position_upper", "velocity", "effort")
        values = checked_limits(
            "JointLimits",
            len(np.atleast_1d(self.effort)),
            names,
            [getattr(self, name) for name in names],
        )
        for name, value in zip(names, values, strict=True):
            object.__setattr__(self, name, value)

    @property
    def num_joints(self) -> int:
        return len(self.effort)


class ArmModel(abc.ABC):
    """The controllers' model of an arm of n joints; see the module docstring."""

    @property
    @abc.abstractmethod
    def joint_names(self) -> tuple[str, ...]:
        """The joints' names, in the order of q, v and u."""

    @property
    def num_joints(self) -> int:
        """n: positions = velocities = actuators."""
        return len(self.joint_names)

    @property
    @abc.abstractmethod
    def limits(self) -> JointLimits:
        """The model's own joint limits (from the URDF, or the paper's)."""

    @property
    @abc.abstractmethod
    def key(self) -> tuple:
        """A hashable value equal for models with the same dynamics (compiled-code caches)."""

    @abc.abstractmethod
    def forward_dynamics(self, x, u):
        """ẋ = [v; v̇] at state x (2n) and torque u (n), on CasADi SX/MX columns."""

    @abc.abstractmethod
    def inverse_dynamics(self, q: np.ndarray, v: np.ndarray, vdot: np.ndarray) -> np.ndarray:
        """τ (K, n) producing v̇ at (q, v); rows (K, n) of floats, N·m."""

    def gravity_torque(self, q) -> np.ndarray:
        """The torque (n) that holds the arm still at q."""
        q = np.asarray(q, dtype=float).reshape(1, self.num_joints)
        zero = np.zeros_like(q)
        return self.inverse_dynamics(q, zero, zero)[0]

    def rk4_step(self, x, u, h: float, substeps: int = 1):
        """x after h (s) with u held: ``substeps`` classical Runge-Kutta steps of h/substeps
        (eq. (20) for one)."""
        step = h / substeps
        for _ in range(substeps):
            k1 = self.forward_dynamics(x, u)
            k2 = self.forward_dynamics(x + (step / 2) * k1, u)
            k3 = self.forward_dynamics(x + (step / 2) * k2, u)
            k4 = self.forward_dynamics(x + step * k3, u)
            x = x + (step / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    def damping_rate(self, q) -> float:
        """The fastest decay rate max|λ(M(q)⁻¹D)| (1/s) of the joint damping D at pose q.

        Explicit RK4 is stable for h·λ up to about 2.8: a light distal link with
        damping (Drake's iiwa: 0.5 N·m·s/rad on 1e-3 kg·m², λ = 520/s) needs
        substeps at h = 0.05 s. 0 without damping.
        """
        return 0.0

    @property
    def supports_drake_scalars(self) -> bool:
        """True if ``forward_dynamics`` also runs on Drake's AutoDiffXd and Expression."""
        return False


# The paper's limits (Sect. 4.1): |θ| <= π (a controller bound: the joints are
# continuous), |θ̇| <= 10 rad/s, |τ| <= 20 N·m, as the URDF's effort and velocity.
PAPER_LIMITS = JointLimits(
    position_lower=(-math.pi, -math.pi),
    position_upper=(math.pi, math.pi),
    velocity=(10.0, 10.0),
    effort=(20.0, 20.0),
)


class EquationsArmModel(ArmModel):
    """The paper's two-link arm from the hand-written equations of :mod:`drake_arm.dynamics`.

    ``coriolis`` is ``"lagrange"`` (energy-consistent, equal to the
    MultibodyPlant) or ``"paper"`` (eq. (11) as printed). Also the test
    oracle of the generated model of ``two_link_arm.urdf``.
    """

    def __init__(self, params: ArmParams = ArmParams(), coriolis: str = "lagrange"):
        if not isinstance(params, ArmParams):
            raise TypeError(f"params must be an ArmParams, got {type(params).__name__}")
        self._params = params
        self._coriolis = dynamics.check_coriolis(coriolis)

    @property
    def params(self) -> ArmParams:
        return self._params

    @property
    def coriolis(self) -> str:
        return self._coriolis

    @property
    def joint_names(self) -> tuple[str, ...]:
        return ("shoulder", "elbow")

    @property
    def limits(self) -> JointLimits:
        return PAPER_LIMITS

    @property
    def key(self) -> tuple:
        return ("equations", self._params, self._coriolis)

    @property
    def supports_drake_scalars(self) -> bool:
        return True

    def forward_dynamics(self, x, u):
        return dynamics.forward_dynamics(x, u, self._params, self._coriolis)

    def inverse_dynamics(self, q, v, vdot) -> np.ndarray:
        # dynamics is vectorised along trailing axes: rows are joints, columns nodes.
        q, v, vdot = (np.asarray(a, dtype=float) for a in (q, v, vdot))
        tau = dynamics.inverse_dynamics(q.T, v.T, vdot.T, self._params, self._coriolis)
        return np.asarray(tau, dtype=float).reshape(2, -1).T

    def rk4_step(self, x, u, h: float, substeps: int = 1):
        if substeps != 1:
            return super().rk4_step(x, u, h, substeps)
        # The same expression as dynamics.rk4_step (bit for bit what the paper's study ran).
        return dynamics.rk4_step(x, u, h, self._params, self._coriolis)
