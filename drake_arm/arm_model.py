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


class PayloadArmModel(ArmModel):
    """An arm carrying a payload of mass ``mass`` (kg; a number or a CasADi symbol) at a
    fixed point, from the arm without it (``base``) and with 1 kg there (``unit``).

    M(q) and the bias torques h(q, v) (Coriolis, gravity, damping) are linear in the
    payload's mass, so M(q; m) = M₀ + m (M₁ − M₀), h(q, v; m) = h₀ + m (h₁ − h₀) and
    v̇ = M(q; m)⁻¹ (u − h(q, v; m)), exactly; each M and h from the models' own forward
    dynamics (v̇(u) = M⁻¹(u − h): the columns of M⁻¹ are v̇(e_i) − v̇(0), h = −M v̇(0)),
    and the inverse dynamics τ(m) = τ₀ + m (τ₁ − τ₀). The mass is a parameter, not part
    of ``key``: the NMPC's NLP takes it symbolically (NmpcConfig.payload_input), the
    estimator as a state.
    """

    def __init__(self, base: ArmModel, unit: ArmModel, mass=0.0):
        if not isinstance(base, ArmModel) or not isinstance(unit, ArmModel):
            raise TypeError("PayloadArmModel takes two ArmModels: the arm without and with 1 kg")
        if unit.num_joints != base.num_joints:
            raise ValueError(
                f"PayloadArmModel: base has {base.num_joints} joints, unit {unit.num_joints}"
            )
        self.base, self.unit, self.mass = base, unit, mass

    def with_mass(self, mass) -> PayloadArmModel:
        """The same arm carrying ``mass``."""
        return PayloadArmModel(self.base, self.unit, mass)

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.base.joint_names

    @property
    def limits(self) -> JointLimits:
        return self.base.limits

    @property
    def key(self) -> tuple:
        return ("payload", self.base.key, self.unit.key)

    def damping_rate(self, q) -> float:
        return self.base.damping_rate(q)

    @staticmethod
    def _mass_and_bias(model: ArmModel, q, v):
        import casadi as ca

        n = model.num_joints
        x = ca.vertcat(q, v)
        accel = lambda u: model.forward_dynamics(x, u)[n:]  # noqa: E731
        a0 = accel(ca.DM.zeros(n))
        inverse_mass = ca.horzcat(*[accel(ca.DM(np.eye(n)[:, i])) - a0 for i in range(n)])
        M = ca.inv(inverse_mass)
        return M, -M @ a0

    def forward_dynamics(self, x, u):
        import casadi as ca

        n = self.num_joints
        q, v = x[:n], x[n:]
        M0, h0 = self._mass_and_bias(self.base, q, v)
        M1, h1 = self._mass_and_bias(self.unit, q, v)
        M = M0 + self.mass * (M1 - M0)
        h = h0 + self.mass * (h1 - h0)
        return ca.vertcat(v, ca.solve(M, u - h))

    def inverse_dynamics(self, q, v, vdot) -> np.ndarray:
        tau0 = self.base.inverse_dynamics(q, v, vdot)
        return tau0 + float(self.mass) * (self.unit.inverse_dynamics(q, v, vdot) - tau0)
