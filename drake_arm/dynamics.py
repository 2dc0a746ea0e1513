"""The arm's equations of motion: the single copy used everywhere.

Conventions (see README, "Physics conventions"):

* q = [θ1, θ2] in rad, θ = 0 is the arm pointing straight **up**; positive
  angles rotate the arm towards +x. v = q̇, x = [q; v], u = τ = [τ1, τ2] N·m.
* World frame: x horizontal, z vertical (up), gravity along -z. The paper's
  forward kinematics (16)-(17) measure angles from the vertical, so its "x"
  is our z (height) and its "y" is our x (horizontal reach).
* Equations of motion: M(q) v̇ + C(q, v) + G(q) = τ, with G = ∂V/∂q. The static
  holding torque at q is therefore τ = G(q).

Every function is generic over the scalar type: floats, numpy arrays (entries
may be vectorised along trailing axes, e.g. x of shape (4, n)), CasADi SX/MX,
and Drake AutoDiffXd / symbolic Expression.
"""

from __future__ import annotations

import numpy as np
import pydrake.math as _drake_math

from drake_arm.params import ArmParams

try:  # casadi is a dependency, but the maths does not need it to import.
    import casadi as _ca

    _CASADI_TYPES = (_ca.SX, _ca.MX, _ca.DM)
except ImportError:  # pragma: no cover
    _ca = None
    _CASADI_TYPES = ()

# Scalars numpy handles itself; AutoDiffXd and Expression go to pydrake.math.
_NUMERIC_TYPES = (float, int, np.ndarray, np.number)

CORIOLIS_VARIANTS = ("lagrange", "paper")
NUM_POSITIONS = 2
NUM_STATES = 4
NUM_INPUTS = 2


def _is_casadi(value) -> bool:
    return bool(_CASADI_TYPES) and isinstance(value, _CASADI_TYPES)


def _sin(a):
    if isinstance(a, _NUMERIC_TYPES):
        return np.sin(a)
    return _ca.sin(a) if _is_casadi(a) else _drake_math.sin(a)


def _cos(a):
    if isinstance(a, _NUMERIC_TYPES):
        return np.cos(a)
    return _ca.cos(a) if _is_casadi(a) else _drake_math.cos(a)


def _entries(vector, size: int, name: str):
    """The entries of ``vector`` as a tuple, after checking its leading size."""
    if _is_casadi(vector):
        rows, cols = vector.shape
        if cols != 1 or rows != size:
            raise ValueError(
                f"{name} has shape {vector.shape}; expected a column of {size} entries"
            )
        return tuple(vector[i] for i in range(size))
    if not isinstance(vector, np.ndarray):
        vector = np.asarray(vector, dtype=object if _has_objects(vector) else float)
    if vector.ndim == 0 or vector.shape[0] != size:
        raise ValueError(
            f"{name} has shape {vector.shape}; expected {size} entries along its first axis"
        )
    return tuple(vector[i] for i in range(size))


def _has_objects(sequence) -> bool:
    try:
        return any(not isinstance(a, (int, float, np.number)) for a in sequence)
    except TypeError:
        return False


def _vector(*entries):
    """Stack scalars (or equally shaped arrays) into a vector of the same kind."""
    if any(_is_casadi(e) for e in entries):
        return _ca.vertcat(*entries)
    return np.array(entries)


def _matrix(rows):
    if any(_is_casadi(e) for row in rows for e in row):
        return _ca.blockcat(rows)
    return np.array(rows)


def check_coriolis(coriolis: str) -> str:
    """Return ``coriolis`` if it names a known variant, else raise ValueError."""
    if coriolis not in CORIOLIS_VARIANTS:
        raise ValueError(
            f"coriolis = {coriolis!r} is not allowed: choose one of {CORIOLIS_VARIANTS}"
        )
    return coriolis


def _inertia_entries(params: ArmParams, theta2):
    c2 = _cos(theta2)
    m2l1l2 = params.M2 * params.L1 * params.L2
    D1 = (params.M1 + params.M2) * params.L1**2 + params.M2 * params.L2**2 + 2 * m2l1l2 * c2
    D2 = params.M2 * params.L2**2 + m2l1l2 * c2  # eq. (7)
    D4 = params.M2 * params.L2**2 + 0 * c2  # eq. (8); "+ 0·c2" keeps the shape
    return D1, D2, D4


def mass_matrix(q, params: ArmParams = ArmParams()):
    """Inertia matrix M(q) of eqs. (5)-(8), kg·m²."""
    _, theta2 = _entries(q, NUM_POSITIONS, "q")
    D1, D2, D4 = _inertia_entries(params, theta2)
    return _matrix([[D1, D2], [D2, D4]])


def _velocity_entries(params: ArmParams, theta2, v1, v2, coriolis: str):
    h = params.M2 * params.L1 * params.L2 * _sin(theta2)
    C1 = -h * (2 * v1 * v2 + v2**2)  # eq. (10)
    if check_coriolis(coriolis) == "lagrange":
        C2 = h * v1**2  # from the Euler-Lagrange equations of (1)-(2)
    else:
        C2 = -h * v1 * v2  # eq. (11) as printed; not energy-consistent
    return C1, C2


def velocity_terms(q, v, params: ArmParams = ArmParams(), coriolis: str = "lagrange"):
    """Coriolis and centrifugal terms C(q, v) of eqs. (9)-(11), N·m."""
    _, theta2 = _entries(q, NUM_POSITIONS, "q")
    v1, v2 = _entries(v, NUM_POSITIONS, "v")
    return _vector(*_velocity_entries(params, theta2, v1, v2, coriolis))


def _gravity_entries(params: ArmParams, theta1, theta2):
    s12 = _sin(theta1 + theta2)
    G1 = -(params.M1 + params.M2) * params.g * params.L1 * _sin(theta1) - (
        params.M2 * params.g * params.L2 * s12
    )  # eq. (13)
    G2 = -params.M2 * params.g * params.L2 * s12  # eq. (14)
    return G1, G2


def gravity_terms(q, params: ArmParams = ArmParams()):
    """Gravity terms G(q) = ∂V/∂q of eqs. (12)-(14), N·m.

    G is on the left of M v̇ + C + G = τ, so it is also the torque that holds
    the arm still at q: at the horizontal pose q = [π/2, 0], G = [-29.43, -9.81].
    """
    theta1, theta2 = _entries(q, NUM_POSITIONS, "q")
    return _vector(*_gravity_entries(params, theta1, theta2))


def _accelerations(params, theta1, theta2, v1, v2, tau1, tau2, coriolis):
    D1, D2, D4 = _inertia_entries(params, theta2)
    C1, C2 = _velocity_entries(params, theta2, v1, v2, coriolis)
    G1, G2 = _gravity_entries(params, theta1, theta2)
    r1 = tau1 - C1 - G1
    r2 = tau2 - C2 - G2
    # eq. (15) with the 2×2 inverse written out, so that it stays generic.
    det = D1 * D4 - D2 * D2
    return (D4 * r1 - D2 * r2) / det, (D1 * r2 - D2 * r1) / det


def forward_dynamics(x, u, params: ArmParams = ArmParams(), coriolis: str = "lagrange"):
    """State derivative ẋ = f(x, u) = [v; M⁻¹(τ − C − G)] (eqs. (15), (19))."""
    theta1, theta2, v1, v2 = _entries(x, NUM_STATES, "x")
    tau1, tau2 = _entries(u, NUM_INPUTS, "u")
    a1, a2 = _accelerations(params, theta1, theta2, v1, v2, tau1, tau2, coriolis)
    return _vector(v1, v2, a1, a2)


def inverse_dynamics(q, v, vdot, params: ArmParams = ArmParams(), coriolis="lagrange"):
    """Torque τ = M(q) v̇ + C(q, v) + G(q) that produces the acceleration v̇, N·m."""
    theta1, theta2 = _entries(q, NUM_POSITIONS, "q")
    v1, v2 = _entries(v, NUM_POSITIONS, "v")
    a1, a2 = _entries(vdot, NUM_POSITIONS, "vdot")
    D1, D2, D4 = _inertia_entries(params, theta2)
    C1, C2 = _velocity_entries(params, theta2, v1, v2, coriolis)
    G1, G2 = _gravity_entries(params, theta1, theta2)
    return _vector(D1 * a1 + D2 * a2 + C1 + G1, D2 * a1 + D4 * a2 + C2 + G2)


def rk4_step(x, u, h, params: ArmParams = ArmParams(), coriolis: str = "lagrange"):
    """One classical Runge-Kutta step of length h (s) with u held (eq. (20))."""
    k1 = forward_dynamics(x, u, params, coriolis)
    k2 = forward_dynamics(x + (h / 2) * k1, u, params, coriolis)
    k3 = forward_dynamics(x + (h / 2) * k2, u, params, coriolis)
    k4 = forward_dynamics(x + h * k3, u, params, coriolis)
    return x + (h / 6) * (k1 + 2 * k2 + 2 * k3 + k4)


def forward_kinematics(q, params: ArmParams = ArmParams()):
    """Positions of the elbow and the end effector in the world's (x, z), m.

    Returns (elbow, end_effector), each a vector [x, z]. z = L1 cos θ1 +
    L2 cos(θ1 + θ2) is the paper's eq. (16) and x = L1 sin θ1 + L2 sin(θ1 + θ2)
    its eq. (17).
    """
    theta1, theta2 = _entries(q, NUM_POSITIONS, "q")
    elbow_x = params.L1 * _sin(theta1)
    elbow_z = params.L1 * _cos(theta1)
    tip_x = elbow_x + params.L2 * _sin(theta1 + theta2)  # eq. (17)
    tip_z = elbow_z + params.L2 * _cos(theta1 + theta2)  # eq. (16)
    return _vector(elbow_x, elbow_z), _vector(tip_x, tip_z)


def kinetic_energy(x, params: ArmParams = ArmParams()):
    """T = ½ vᵀ M(q) v, J."""
    _, theta2, v1, v2 = _entries(x, NUM_STATES, "x")
    D1, D2, D4 = _inertia_entries(params, theta2)
    return 0.5 * (D1 * v1 * v1 + 2 * D2 * v1 * v2 + D4 * v2 * v2)


def potential_energy(x, params: ArmParams = ArmParams()):
    """V of eq. (2), J, zero at the height of the shoulder."""
    theta1, theta2 = _entries(x, NUM_STATES, "x")[:2]
    return params.g * (
        (params.M1 + params.M2) * params.L1 * _cos(theta1)
        + params.M2 * params.L2 * _cos(theta1 + theta2)
    )
