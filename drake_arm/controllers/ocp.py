"""The NMPC's optimal control problem, independent of the solver that solves it.

At every control sample the NMPC solves (paper eqs. (18)-(20), with the
choices the paper leaves open made explicit):

    min  Σ_{k=0}^{N-1} [ (x_k − x_ref,k)ᵀ Q (x_k − x_ref,k) + (u_k − u_ref,k)ᵀ R (u_k − u_ref,k) ]
         + (x_N − x_ref,N)ᵀ Q_N (x_N − x_ref,N)
    s.t. x_0 = x̂ (the measured state),  x_{k+1} = RK4(x_k, u_k, h)   k = 0..N-1,
         |θ_k| ≤ angle_limit, |θ̇_k| ≤ velocity_limit                k = 1..N,
         |u_k| ≤ torque_limit                                          k = 0..N-1,

by direct multiple shooting (every x_k is a decision variable). The state
bounds start at k = 1: x_0 is the measurement, and a measurement slightly
outside the bounds must not make the problem infeasible.

This module holds what every backend shares: the configuration
(:class:`NmpcConfig`), one problem instance (:class:`OcpProblem`), its
solution (:class:`OcpSolution`), the backend interface (:class:`OcpBackend`,
:func:`make_backend`), the terminal weight Q_N (:func:`terminal_weight`), the
map from a reference preview to (x_ref, u_ref) (:func:`make_problem`) and the
shifted warm start (:func:`shift_solution`).
"""

import abc
import dataclasses
import importlib
import math
import numbers
from collections.abc import Callable, Sequence

import numpy as np

from drake_arm.arm_model import ArmModel, EquationsArmModel, checked_limits, per_joint
from drake_arm.bounds import check_number, check_numbers, check_rk4_steps
from drake_arm.params import check_positive_finite
from drake_arm.references import preview_width

TERMINAL_COSTS = ("lqr", "stage")
# The prediction over one interval of length h with u held: "rk4", x⁺ = RK4(x, u, h) in
# prediction_substeps steps (explicit, 4th order; the paper's eq. (20)); "implicit_midpoint",
# x⁺ = x + h·f((x + x⁺)/2, u) (A-stable, 2nd order, one dynamics evaluation per interval:
# for stiff joint damping, where RK4 would need many substeps).
PREDICTION_METHODS = ("rk4", "implicit_midpoint")
IPOPT_HESSIANS = ("exact", "gauss-newton")
TORQUE_REFERENCES = ("feedforward", "zero")
BACKENDS = ("casadi", "drake", "fast", "compiled")

# Lazily imported backend classes, by name: (module, class).
_BACKEND_CLASSES = {
    "casadi": ("drake_arm.controllers.casadi_backend", "CasadiBackend"),
    "drake": ("drake_arm.controllers.drake_backend", "DrakeBackend"),
    "fast": ("drake_arm.controllers.fast_backend", "SqpBackend"),  # SQP, IPOPT fallback
    # One generated, compiled C function per step (SQP, daqp), IPOPT fallback.
    "compiled": ("drake_arm.controllers.compiled_backend", "CompiledBackend"),
}


def _check_choice(name: str, value, choices: Sequence[str]) -> None:
    if value not in choices:
        raise ValueError(
            f"NmpcConfig.{name} = {value!r} is not allowed: choose one of {tuple(choices)}"
        )


def _check_int(name: str, value, minimum: int) -> None:
    # numbers.Integral: numpy's integers too (np.int64(5) is an integer >= 1).
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(
            f"NmpcConfig.{name} = {value!r} is not allowed: it must be an integer >= {minimum}"
        )


def _diagonal(name: str, value, size: int, strictly_positive: bool) -> tuple[float, ...]:
    """The diagonal of a weight matrix: PSD (>= 0) or PD (> 0) means each entry is."""
    bound = "> 0" if strictly_positive else ">= 0"
    definite = "positive definite" if strictly_positive else "positive semi-definite"
    try:
        if isinstance(value, str | bytes | dict) or any(isinstance(v, bool) for v in value):
            raise TypeError  # '1234' is not (1, 2, 3, 4), nor a dict its keys
        entries = tuple(float(v) for v in value)
        reason = f"it has {len(entries)} entries"
    except (TypeError, ValueError):
        entries, reason = (), "it is not a sequence of numbers"
    if len(entries) == size:
        bad = [
            (i, v)
            for i, v in enumerate(entries)
            if not (math.isfinite(v) and (v > 0 if strictly_positive else v >= 0))
        ]
        if not bad:
            return entries
        reason = f"entry {bad[0][0]} is {bad[0][1]!r}, so {name} is not {definite}"
    raise ValueError(
        f"NmpcConfig.{name} = {value!r} is not allowed: {reason}; give the {size} diagonal "
        f"entries, each finite and {bound}"
    )


@dataclasses.dataclass(frozen=True)
class NmpcConfig:
    """Everything that defines the NMPC, with the paper's Table 1 as defaults.

    Sizes follow the arm: n = len(R) joints, Q has 2n entries (angles then
    velocities), and each limit one entry per joint (a scalar broadcasts to n).
    The defaults are the paper's two-link arm; :func:`nmpc_config_for` fills
    the limits from a model's URDF instead.

    Three time steps are kept apart: ``dt`` is the control period (how often
    the controller solves and holds u_0), ``prediction_step`` h the RK4 step
    and node spacing inside the OCP (None: h = dt), and the plant's own
    simulation step is not the controller's business.

    The defaults track where the paper's literal cost does not. With
    ``terminal_cost="stage"``, ``torque_reference="zero"`` and h = dt = 0.01 s
    the 0.05 s horizon cannot see the upright arm fall: measured over 5 s on the
    default sinusoid, mean errors of 1.35 / 0.48 rad, and infeasible OCPs once
    the arm swings past the angle bounds. At h = 0.1 s the literal cost holds
    the arm with 0.014 / 0.006 rad; the defaults give 0.0022 / 0.0009 rad at
    dt = 0.01 s and 0.0025 / 0.0012 rad at dt = 0.1 s (tests/test_nmpc.py).
    """

    horizon: int = 5  # N, number of shooting intervals
    dt: float = 0.1  # s, control period (zero-order hold of u_0)
    prediction_step: float | None = None  # s, RK4 step h inside the OCP; None means dt
    # RK4 steps per prediction interval (each h / substeps long): more for stiff joint
    # damping (see ArmModel.damping_rate and prediction_substeps_for).
    prediction_substeps: int = 1
    prediction_method: str = "rk4"  # "rk4" or "implicit_midpoint" (PREDICTION_METHODS)
    # The IPOPT backend's Hessian of the Lagrangian: "exact" (CasADi's second derivatives)
    # or "gauss-newton" (the cost's constant Hessian; the same optimum, cheaper at 7 DOF).
    ipopt_hessian: str = "exact"
    Q: tuple[float, ...] = (55.0, 55.0, 0.1, 0.1)  # diag (2n), 1/rad², s²/rad²
    R: tuple[float, ...] = (1e-3, 1e-3)  # diag (n), 1/(N·m)²
    terminal_cost: str = "lqr"  # "lqr": Q_N = DARE at rest at terminal_pose; "stage": Q_N = Q
    torque_reference: str = "feedforward"  # u_ref: "feedforward" inverse dynamics, or "zero"
    position_lower: tuple[float, ...] = (-math.pi, -math.pi)  # rad, θ_i bound at nodes 1..N
    position_upper: tuple[float, ...] = (math.pi, math.pi)  # rad (±inf: no bound)
    velocity_limit: tuple[float, ...] = (10.0, 10.0)  # rad/s, |θ̇_i| bound at nodes 1..N
    torque_limit: tuple[float, ...] = (20.0, 20.0)  # N·m, |τ_i| bound
    # rad (n), the rest pose q* of the LQR terminal weight (linearised at [q*, 0] with its
    # holding torque); None: q* = 0 (the paper's upright arm).
    terminal_pose: tuple[float, ...] | None = None
    # "casadi" (IPOPT), "drake" (MathematicalProgram), "fast" (SQP), "compiled" (C SQP step)
    backend: str = "casadi"
    max_iter: int = 100  # solver iteration limit per sample
    tolerance: float = 1e-8  # solver convergence tolerance (IPOPT's tol)
    warm_start: bool = True  # start each solve from the shifted previous solution
    # s, cap on one solve's wall time; None or inf: no cap. A solve that reaches it is a
    # failure (fallback torque, flagged). IPOPT stops itself (max_wall_time); other
    # backends are judged after the fact. A binding cap makes runs depend on the machine.
    max_solve_time: float | None = None
    # The prediction takes an input-disturbance torque d (n, N·m; OcpProblem.disturbance,
    # e.g. an estimator's): x⁺ = F(x, u + d), and u_ref = τ_ID − d, so that a constant d
    # leaves no steady-state error (offset-free MPC). d is an NLP parameter: no rebuild.
    disturbance_input: bool = False
    # The prediction model is a PayloadArmModel whose payload mass m (kg; OcpProblem's
    # payload_mass, e.g. an estimator's) is an NLP parameter: adaptive NMPC, no rebuild.
    payload_input: bool = False
    # A reference governor: when the reference over the horizon needs more torque than
    # this fraction of torque_limit, the NMPC tracks it scaled towards its centre
    # (terminal_pose, at rest) by the largest factor that the fraction can follow, so it
    # is not led into a pose it cannot hold. None: the reference as given (the paper).
    reference_governor: float | None = None
    # A terminal hold (a fraction β in (0, 1]): on a sample whose reference needs more
    # torque than torque_limit (ReferenceReport.unfollowable, the samples reported; with
    # disturbance_input, where τ_ID − d does), the OCP also asks that the plan end at
    # rest, v_N = 0, at a pose the limits hold with margin, |τ_hold(q_N)| ≤ β·torque_limit
    # (τ_hold the model's holding torque, less d). Held poses are invariant (apply the
    # holding torque), so the plan never ends where the arm must fall. Both conditions are
    # soft, with an exact L1 penalty (HOLD_PENALTY), so the OCP stays feasible; the plan's
    # velocity bounds are backed off by HOLD_VELOCITY_MARGIN (the plant between nodes).
    # Other samples solve the OCP of eq. (18)-(20) unchanged, by the same solver. IPOPT
    # solves it (backend "casadi"; "fast", "compiled" and "drake" hand those samples to an
    # IPOPT backend on their transcription). None: off (the paper's OCP).
    terminal_hold: float | None = None
    # An end-effector task tracked in the cost (no inverse kinematics): with a weight
    # W_p > 0 (1/m²) the cost adds Σ_{k=1..N} W_p‖p(q_k) − p*_k‖², p(q) the world position
    # of the point end_effector_offset (m) of end_effector_frame (a body) by the model's
    # CasADi kinematics, p*_k the targets (OcpProblem.p_ref); Q then acts as the
    # joint-space regulariser (for a redundant arm). 0 (the default): the cost of eq. (18)
    # exactly. Backend "casadi" with ipopt_hessian "exact" only.
    end_effector_weight: float = 0.0
    end_effector_frame: str | None = None
    end_effector_offset: tuple[float, ...] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        self._check_end_effector()
        _check_int("horizon", self.horizon, 1)
        for name in ("reference_governor", "terminal_hold"):  # the guards' fractions
            value = getattr(self, name)
            number = isinstance(value, int | float) and not isinstance(value, bool)
            if value is not None and not (number and 0.0 < value <= 1.0):
                raise ValueError(
                    f"NmpcConfig.{name} = {value!r} is not allowed: a fraction of the torque "
                    "limit in (0, 1], or None"
                )
        if not isinstance(self.disturbance_input, bool):
            raise ValueError(
                f"NmpcConfig.disturbance_input = {self.disturbance_input!r} is not allowed: "
                "True or False"
            )
        if not isinstance(self.payload_input, bool):
            raise ValueError(
                f"NmpcConfig.payload_input = {self.payload_input!r} is not allowed: True or False"
            )
        if self.payload_input and self.backend not in ("casadi", "fast"):
            raise ValueError(
                f"NmpcConfig.backend = {self.backend!r} is not allowed with payload_input = "
                "True: the payload's mass enters backends 'casadi' and 'fast'"
            )
        if self.disturbance_input and self.backend not in ("casadi", "fast"):
            # drake's defects and compiled's linearisation take no parameters but x̂, refs.
            raise ValueError(
                f"NmpcConfig.backend = {self.backend!r} is not allowed with "
                "disturbance_input = True: the disturbance enters backends 'casadi' and 'fast'"
            )
        object.__setattr__(
            self, "horizon", check_number("NmpcConfig", "horizon", self.horizon, "horizon")
        )
        _check_int("prediction_substeps", self.prediction_substeps, 1)
        substeps = self.prediction_substeps
        substeps = check_number(
            "NmpcConfig", "prediction_substeps", substeps, "prediction_substeps"
        )
        object.__setattr__(self, "prediction_substeps", substeps)
        check_rk4_steps("NmpcConfig", self.horizon, self.prediction_substeps)
        _check_choice("prediction_method", self.prediction_method, PREDICTION_METHODS)
        _check_choice("ipopt_hessian", self.ipopt_hessian, IPOPT_HESSIANS)
        if self.prediction_method != "rk4" and self.prediction_substeps != 1:
            raise ValueError(
                f"NmpcConfig.prediction_substeps = {self.prediction_substeps!r} is not allowed "
                f"with prediction_method = {self.prediction_method!r}: substeps are RK4's; give 1"
            )
        check_positive_finite("NmpcConfig", "dt", self.dt)
        check_number("NmpcConfig", "dt", self.dt, "control_period")
        if self.prediction_step is not None:
            check_positive_finite("NmpcConfig", "prediction_step", self.prediction_step)
            check_number("NmpcConfig", "prediction_step", self.prediction_step, "prediction_step")
        try:
            n = len(self.R)
        except TypeError:
            n = 0
        if n < 1:
            raise ValueError(
                f"NmpcConfig.R = {self.R!r} is not allowed: give its diagonal, one entry per "
                "joint, each finite and > 0"
            )
        object.__setattr__(self, "R", _diagonal("R", self.R, n, strictly_positive=True))
        object.__setattr__(self, "Q", _diagonal("Q", self.Q, 2 * n, strictly_positive=False))
        check_numbers("NmpcConfig", "R", self.R, "torque_weight")
        check_numbers("NmpcConfig", "Q", self.Q, "state_weight")
        _check_choice("terminal_cost", self.terminal_cost, TERMINAL_COSTS)
        _check_choice("torque_reference", self.torque_reference, TORQUE_REFERENCES)
        names = ("position_lower", "position_upper", "velocity_limit", "torque_limit")
        values = checked_limits("NmpcConfig", n, names, [getattr(self, name) for name in names])
        for name, value in zip(names, values, strict=True):
            object.__setattr__(self, name, value)
        keys = ("angle", "angle", "velocity_limit", "torque_limit")
        for name, key in zip(names, keys, strict=True):
            check_numbers("NmpcConfig", name, getattr(self, name), key, allow_inf=key == "angle")
        if self.terminal_pose is not None:
            pose = per_joint(
                "NmpcConfig",
                "terminal_pose",
                self.terminal_pose,
                n,
                allow_inf=False,
                positive=False,
            )
            object.__setattr__(self, "terminal_pose", pose)
            check_numbers("NmpcConfig", "terminal_pose", pose, "angle")
        _check_choice("backend", self.backend, BACKENDS)
        _check_int("max_iter", self.max_iter, 1)
        object.__setattr__(
            self, "max_iter", check_number("NmpcConfig", "max_iter", self.max_iter, "max_iter")
        )
        check_positive_finite("NmpcConfig", "tolerance", self.tolerance)
        check_number("NmpcConfig", "tolerance", self.tolerance, "tolerance")
        if not isinstance(self.warm_start, bool):
            raise ValueError(
                f"NmpcConfig.warm_start = {self.warm_start!r} is not allowed: give True or False"
            )
        if self.max_solve_time is not None:
            value = self.max_solve_time
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(
                    f"NmpcConfig.max_solve_time = {value!r} is not allowed: it must be a number "
                    "> 0 (s; inf for no cap) or None (no cap)"
                )
            check_number("NmpcConfig", "max_solve_time", value, "max_solve_time")
            object.__setattr__(self, "max_solve_time", float(value))

    @property
    def num_joints(self) -> int:
        """n, the number of joints (= len(R))."""
        return len(self.R)

    @property
    def nx(self) -> int:
        """2n, the size of the state x = [q; v]."""
        return 2 * len(self.R)

    @property
    def nu(self) -> int:
        """n, the size of the input u = τ."""
        return len(self.R)

    @property
    def tracks_end_effector(self) -> bool:
        """True when the cost has the end-effector term (``end_effector_weight`` > 0)."""
        return self.end_effector_weight > 0.0

    def _check_end_effector(self) -> None:
        weight = self.end_effector_weight
        if isinstance(weight, bool) or not isinstance(weight, int | float) or not (
            math.isfinite(weight) and weight >= 0
        ):
            raise ValueError(
                f"NmpcConfig.end_effector_weight = {weight!r} is not allowed: a finite number "
                ">= 0 (1/m²)"
            )
        object.__setattr__(self, "end_effector_weight", float(weight))
        offset = tuple(float(v) for v in self.end_effector_offset)
        if len(offset) != 3 or not all(math.isfinite(v) for v in offset):
            raise ValueError(
                f"NmpcConfig.end_effector_offset = {self.end_effector_offset!r} is not "
                "allowed: 3 finite numbers (m)"
            )
        object.__setattr__(self, "end_effector_offset", offset)
        if weight == 0:
            return
        if not isinstance(self.end_effector_frame, str) or not self.end_effector_frame:
            raise ValueError(
                f"NmpcConfig.end_effector_frame = {self.end_effector_frame!r} is not allowed "
                "with end_effector_weight > 0: the name of the body that carries the point"
            )
        if self.backend != "casadi" or self.ipopt_hessian != "exact":
            raise ValueError(
                f"NmpcConfig.backend = {self.backend!r} (ipopt_hessian {self.ipopt_hessian!r}) "
                "is not allowed with end_effector_weight > 0: the end-effector cost is solved "
                "by backend 'casadi' with ipopt_hessian 'exact'"
            )

    @property
    def solve_time_cap(self) -> float | None:
        """The cap on one solve's wall time (s), or None when there is none."""
        cap = self.max_solve_time
        return None if cap is None or math.isinf(cap) else cap

    @property
    def h(self) -> float:
        """The prediction step h (s): ``prediction_step``, or ``dt`` when that is None."""
        return self.dt if self.prediction_step is None else self.prediction_step

    @property
    def preview_size(self) -> int:
        """Size of the reference preview the controller reads: 3n·(N + 1)."""
        return preview_width(self.num_joints) * (self.horizon + 1)

    def state_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(x_min, x_max) for nodes 1..N, rad and rad/s (position bounds may be ±inf)."""
        velocity = np.array(self.velocity_limit)
        x_min = np.concatenate([self.position_lower, -velocity])
        x_max = np.concatenate([self.position_upper, velocity])
        return x_min, x_max

    def torque_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(u_min, u_max), N·m."""
        u_max = np.array(self.torque_limit)
        return -u_max, u_max


def nmpc_config_for(model: ArmModel, **fields) -> NmpcConfig:
    """An :class:`NmpcConfig` for ``model``: its limits unless ``fields`` give them.

    Q and R must be given for a model that is not two-jointed (their
    defaults are the paper's 2-joint weights).
    """
    limits = model.limits
    defaults = dict(
        position_lower=limits.position_lower,
        position_upper=limits.position_upper,
        velocity_limit=limits.velocity,
        torque_limit=limits.effort,
    )
    return NmpcConfig(**{**defaults, **fields})


# The paper's weight sets. Table 1 gives Q = diag(55, 55, 0.1, 0.1), R = diag(1e-3, 1e-3)
# at T = 0.1 s. Table 2's "Parameters" rows print, under the Joint 1 columns,
# "Q = 500, R = 0.001" and, under Joint 2, "Q = 55, R = 0.0001", for both dt; we read
# them as per-joint angle and torque weights (velocity weights as in Table 1).
_PRESETS = {
    "table1": dict(dt=0.1),
    "table2_dt0.01": dict(dt=0.01, Q=(500.0, 55.0, 0.1, 0.1), R=(1e-3, 1e-4)),
    "table2_dt0.1": dict(dt=0.1, Q=(500.0, 55.0, 0.1, 0.1), R=(1e-3, 1e-4)),
}
NMPC_PRESETS = tuple(_PRESETS)


def nmpc_preset(name: str, **overrides) -> NmpcConfig:
    """The :class:`NmpcConfig` of a paper table (see ``NMPC_PRESETS``), with overrides."""
    if name not in _PRESETS:
        raise ValueError(f"unknown NMPC preset {name!r}: choose one of {NMPC_PRESETS}")
    return NmpcConfig(**{**_PRESETS[name], **overrides})


def _frozen_array(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    array = np.array(value, dtype=float)  # a copy, so callers cannot alias it
    if array.shape != shape:
        raise ValueError(f"{name} has shape {array.shape}; expected {shape}")
    array.setflags(write=False)
    return array


@dataclasses.dataclass(frozen=True, eq=False)
class OcpProblem:
    """One instance of the OCP: the measured state and the reference over the horizon.

    ``x0`` (2n,) is x̂ (rad, rad/s); ``x_ref`` (N + 1, 2n) the reference state at
    the nodes t + k·h, k = 0..N; ``u_ref`` (N, n) the torque reference (N·m).
    """

    x0: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    # N·m (n): the input disturbance of NmpcConfig.disturbance_input (None: zero).
    disturbance: np.ndarray | None = None
    # kg: the payload's mass of NmpcConfig.payload_input (None: zero).
    payload_mass: float | None = None
    # (N + 1, 3) m: the end-effector targets p*(t + k·h) of an end-effector cost
    # (NmpcConfig.end_effector_weight > 0); None otherwise.
    p_ref: np.ndarray | None = None
    # Solve this instance with the terminal hold of NmpcConfig.terminal_hold (set by the
    # NMPC on samples whose reference is unfollowable); False: the OCP of eq. (18)-(20).
    hold: bool = False

    def __post_init__(self):
        x_ref = np.asarray(self.x_ref, dtype=float)
        if x_ref.ndim != 2 or x_ref.shape[0] < 2 or x_ref.shape[1] % 2:
            raise ValueError(f"x_ref has shape {x_ref.shape}; expected (N + 1, 2n), N >= 1")
        horizon, nx = x_ref.shape[0] - 1, x_ref.shape[1]
        object.__setattr__(self, "x0", _frozen_array("x0", self.x0, (nx,)))
        object.__setattr__(self, "x_ref", _frozen_array("x_ref", x_ref, (horizon + 1, nx)))
        object.__setattr__(self, "u_ref", _frozen_array("u_ref", self.u_ref, (horizon, nx // 2)))
        if self.disturbance is not None:
            d = _frozen_array("disturbance", self.disturbance, (nx // 2,))
            object.__setattr__(self, "disturbance", d)
        if self.p_ref is not None:
            object.__setattr__(self, "p_ref", _frozen_array("p_ref", self.p_ref, (horizon + 1, 3)))
        for name in ("x0", "x_ref", "u_ref", "disturbance", "p_ref"):
            value = getattr(self, name)
            if value is not None and not np.all(np.isfinite(value)):
                raise ValueError(f"{name} has non-finite entries: {value}")

    @property
    def horizon(self) -> int:
        """N, the number of shooting intervals."""
        return self.u_ref.shape[0]

    @classmethod
    def _owning(cls, x0, x_ref: np.ndarray, u_ref: np.ndarray, disturbance=None, hold=False):
        """The problem of ``__init__``, taking ownership of x_ref (N + 1, 2n) and u_ref
        (N, n): new finite float arrays that nothing else holds (made read-only here,
        not copied). x0 and the disturbance are checked as ``__init__`` checks them."""
        horizon, nx = x_ref.shape[0] - 1, x_ref.shape[1]
        if horizon < 1 or nx % 2 or u_ref.shape != (horizon, nx // 2):
            return cls(x0=x0, x_ref=x_ref, u_ref=u_ref, disturbance=disturbance, hold=hold)
        x0 = _frozen_array("x0", x0, (nx,))
        if not np.isfinite(x0).all():
            raise ValueError(f"x0 has non-finite entries: {x0}")
        if disturbance is not None:
            disturbance = _frozen_array("disturbance", disturbance, (nx // 2,))
            if not np.isfinite(disturbance).all():
                raise ValueError(f"disturbance has non-finite entries: {disturbance}")
        x_ref.setflags(write=False)
        u_ref.setflags(write=False)
        problem = object.__new__(cls)
        fields = dict(
            x0=x0,
            x_ref=x_ref,
            u_ref=u_ref,
            disturbance=disturbance,
            payload_mass=None,
            p_ref=None,
            hold=hold,
        )
        problem.__dict__.update(fields)
        return problem

    def with_p_ref(self, p_ref) -> "OcpProblem":
        """``dataclasses.replace(self, p_ref=p_ref)`` without re-copying the other arrays
        (they are read-only): the same value, checked the same way."""
        if type(self) is not OcpProblem:
            return dataclasses.replace(self, p_ref=p_ref)
        p_ref = _frozen_array("p_ref", p_ref, (self.horizon + 1, 3))
        if not np.isfinite(p_ref).all():
            raise ValueError(f"p_ref has non-finite entries: {p_ref}")
        problem = object.__new__(OcpProblem)
        problem.__dict__.update(self.__dict__)
        problem.__dict__["p_ref"] = p_ref
        return problem


@dataclasses.dataclass(frozen=True, eq=False)
class OcpSolution:
    """What a backend returns: the plan, its cost, and how the solve went.

    ``U`` (N, n) N·m and ``X`` (N + 1, 2n) are the planned torques and states,
    ``u0`` = U[0] clipped into the torque bounds (what the controller applies).
    ``status`` is the solver's own word (e.g. IPOPT's "Solve_Succeeded");
    ``success`` is True only for a converged, finite solution. ``solve_time``
    is the solver's wall time in s. ``warm_start_data`` is an opaque payload
    (e.g. the multipliers) that only the backend that made it interprets.
    ``fallback`` is True when the backend rejected its primary solver's answer
    and this plan comes from its fallback solver (the fast SQP backend's IPOPT
    re-solve); the controller counts these.
    """

    u0: np.ndarray
    U: np.ndarray
    X: np.ndarray
    cost: float
    success: bool
    status: str
    iterations: int
    solve_time: float
    warm_start_data: object = None
    fallback: bool = False

    def __post_init__(self):
        # Read-only copies: a solution is a value, shared freely (e.g. in a Context).
        N, nu = np.shape(self.U)
        object.__setattr__(self, "u0", _frozen_array("u0", self.u0, (nu,)))
        object.__setattr__(self, "U", _frozen_array("U", self.U, (N, nu)))
        object.__setattr__(self, "X", _frozen_array("X", self.X, (N + 1, 2 * nu)))
        object.__setattr__(self, "cost", float(self.cost))

    @property
    def horizon(self) -> int:
        return self.U.shape[0]

    # replace_plan may skip __init__ for this class (not for subclasses that do not say so):
    # its __post_init__ only copies the arrays read-only and makes the cost a float.
    _replace_plan_skips_init = True

    def is_finite(self) -> bool:
        """True if the plan and the cost contain no NaN or infinity."""
        cost = self.cost  # a float (math.isfinite: the same answer, without numpy's call)
        finite_cost = math.isfinite(cost) if type(cost) is float else np.isfinite(cost)
        return bool(np.isfinite(self.U).all() and np.isfinite(self.X).all() and finite_cost)


def replace_plan(solution: OcpSolution, **fields) -> OcpSolution:
    """``dataclasses.replace(solution, **fields)`` for a new plan: ``u0``, ``U`` and ``X``
    given as new float arrays of the fields' shapes that nothing else holds (made
    read-only here, not copied), ``warm_start_data`` None. The same value as
    ``dataclasses.replace``, without its copies, for the classes that allow it; any
    other field, class or array goes through ``dataclasses.replace``."""
    cls = type(solution)
    if cls.__dict__.get("_replace_plan_skips_init") and all(
        (name in ("u0", "U", "X") and isinstance(value, np.ndarray)
         and value.dtype == np.float64 and value.shape == getattr(solution, name).shape)
        or (name == "warm_start_data" and value is None)
        for name, value in fields.items()
    ):  # fmt: skip
        new = object.__new__(cls)
        new.__dict__.update(solution.__dict__)
        for value in fields.values():
            if value is not None:
                value.setflags(write=False)
        new.__dict__.update(fields)
        return new
    return dataclasses.replace(solution, **fields)


class OcpBackend(abc.ABC):
    """A solver for :class:`OcpProblem` instances of one :class:`NmpcConfig` and arm model.

    Subclasses are built once per controller (``Backend(config, model)``)
    and then called every sample; they may keep compiled solver objects, but
    no per-run memory (the controller keeps the warm start in its Context).
    ``model`` is the prediction model (an :class:`~drake_arm.arm_model.ArmModel`;
    default: the paper's equations).
    """

    def __init__(self, config: NmpcConfig, model: ArmModel | None = None):
        self._config = config
        self._model = checked_model(config, model)
        self._Q_N = None  # computed on first use; a subclass may set its own

    @property
    def config(self) -> NmpcConfig:
        return self._config

    @property
    def model(self) -> ArmModel:
        """The prediction model."""
        return self._model

    @property
    def terminal_weight(self) -> np.ndarray:
        """Q_N (2n×2n) of this backend's objective (default: :func:`terminal_weight`)."""
        if self._Q_N is None:
            self._Q_N = terminal_weight(self._config, self._model)
        return self._Q_N

    def plan_cost(self, problem: OcpProblem, X, U) -> float:
        """This backend's objective at the plan (X, U), feasible or not."""
        return plan_cost(problem, X, U, self._config.Q, self._config.R, self.terminal_weight)

    def initial_guess(
        self, problem: OcpProblem, warm_start: OcpSolution | None
    ) -> tuple[np.ndarray, np.ndarray]:
        """(X, U) to start the solver from: the warm start's plan, or when there is
        none (or ``config.warm_start`` is off) the reference with x_0 = x̂ and u_ref."""
        if warm_start is None or not self._config.warm_start:
            X_guess = np.array(problem.x_ref)
            X_guess[0] = problem.x0
            return X_guess, problem.u_ref
        return warm_start.X, warm_start.U

    @abc.abstractmethod
    def solve(self, problem: OcpProblem, warm_start: OcpSolution | None = None) -> OcpSolution:
        """Solve ``problem``, starting from ``warm_start`` (used as is) if given.

        Never raises for a numerical failure: report it with ``success=False``.
        """

    def shift(self, solution: OcpSolution, x0: np.ndarray | None = None) -> OcpSolution:
        """The warm start for the next sample: ``solution`` advanced by one node.

        The default shifts the primal plan with the RK4 model (see
        :func:`shift_solution`) and drops ``warm_start_data``; a backend whose
        payload can be shifted (multipliers per node) overrides this.
        """
        return shift_solution(solution, x0=x0, step=self.model_step)

    def model_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The prediction model x_{k+1} = F(x_k, u_k) over one interval h, in floats."""
        if self._step_function is None:
            self._step_function = prediction_function(self._config, self._model)
        return np.asarray(self._step_function(x, u)).ravel()

    _step_function = None


def prediction_defect(config: NmpcConfig, model: ArmModel, x, u, x_next):
    """The OCP's dynamics constraint over one interval, zero when x_next follows (x, u):
    x⁺ − RK4(x, u, h) for ``"rk4"`` (eq. (20)), x⁺ − x − h·f((x + x⁺)/2, u) for
    ``"implicit_midpoint"``. CasADi SX/MX (and, for rk4, whatever the model takes)."""
    h = config.h
    if config.prediction_method == "rk4":
        return x_next - model.rk4_step(x, u, h, config.prediction_substeps)
    return x_next - x - h * model.forward_dynamics(0.5 * (x + x_next), u)


def prediction_function(config: NmpcConfig, model: ArmModel):
    """The prediction x⁺ = F(x, u) over one interval as a CasADi Function ("model_step"):
    RK4 written out, or for the implicit method Newton's method on its defect (from x⁺ = x)."""
    import casadi as ca

    x = ca.SX.sym("x", config.nx)
    u = ca.SX.sym("u", config.nu)
    if config.prediction_method == "rk4":
        return ca.Function("model_step", [x, u], [-prediction_defect(config, model, x, u, 0)])
    x_next = ca.SX.sym("x_next", config.nx)
    residual = ca.Function(
        "defect", [x_next, ca.vertcat(x, u)], [prediction_defect(config, model, x, u, x_next)]
    )
    solver = ca.rootfinder("midpoint", "newton", residual, {"abstol": 1e-12, "max_iter": 50})
    xm, um = ca.MX.sym("x", config.nx), ca.MX.sym("u", config.nu)
    return ca.Function("model_step", [xm, um], [solver(xm, ca.vertcat(xm, um))])


# RK4 substeps are chosen so that (h / substeps)·λ <= this, λ the fastest damping rate:
# inside RK4's real-axis stability limit (2.79) with a margin for accuracy.
SUBSTEP_RATE_LIMIT = 1.0


def prediction_substeps_for(model: ArmModel, h: float, q=None) -> int:
    """The RK4 substeps per interval of length h (s) that keep (h/m)·λ <= 1, with λ the
    model's fastest joint-damping rate at pose q (default q = 0); 1 without damping."""
    q = np.zeros(model.num_joints) if q is None else q
    rate = model.damping_rate(q)
    return max(1, math.ceil(h * rate / SUBSTEP_RATE_LIMIT - 1e-12))


def checked_model(config: NmpcConfig, model: ArmModel | None) -> ArmModel:
    """``model`` (None: the paper's equations) after checking it and ``config``: a TypeError
    unless they are an ArmModel and an NmpcConfig, a ValueError unless their sizes agree."""
    if not isinstance(config, NmpcConfig):
        raise TypeError(f"config must be an NmpcConfig, got {type(config).__name__}")
    model = EquationsArmModel() if model is None else model
    check_model(config, model)
    return model


def check_model(config: NmpcConfig, model: ArmModel) -> None:
    """Raise ValueError unless ``model`` is an ArmModel with the config's number of joints."""
    if not isinstance(model, ArmModel):
        raise TypeError(f"model must be an ArmModel, got {type(model).__name__}")
    if model.num_joints != config.num_joints:
        raise ValueError(
            f"the model has {model.num_joints} joints ({', '.join(model.joint_names)}) but "
            f"NmpcConfig.R has {config.num_joints} entries: give Q (2n) and R (n) for n = "
            f"{model.num_joints}"
        )


def make_backend(config: NmpcConfig, model: ArmModel | None = None) -> OcpBackend:
    """Build the backend ``config.backend`` names, importing its module only now."""
    try:
        module_name, class_name = _BACKEND_CLASSES[config.backend]
    except KeyError:
        raise ValueError(
            f"unknown NMPC backend {config.backend!r}: choose one of {tuple(_BACKEND_CLASSES)}"
        ) from None
    module = importlib.import_module(module_name)
    return getattr(module, class_name)(config, model)


def rest_point(q_rest, model: ArmModel):
    """The rest state x* = [q*, 0] and its holding torque u* = G(q*), N·m."""
    q_rest = np.asarray(q_rest, dtype=float).reshape(model.num_joints)
    x_rest = np.concatenate([q_rest, np.zeros(model.num_joints)])
    u_rest = np.asarray(model.gravity_torque(q_rest), dtype=float)
    return x_rest, u_rest


def linearize_rk4(
    config: NmpcConfig, model: ArmModel, x_lin, u_lin
) -> tuple[np.ndarray, np.ndarray]:
    """(A, B) = ∂RK4/∂(x, u) at (x_lin, u_lin), with CasADi's exact derivatives."""
    import casadi as ca

    if config.prediction_method == "rk4":
        x = ca.SX.sym("x", config.nx)
        u = ca.SX.sym("u", config.nu)
        x_next = -prediction_defect(config, model, x, u, 0)
    else:  # the implicit map's derivatives (implicit function theorem, through CasADi)
        x, u = ca.MX.sym("x", config.nx), ca.MX.sym("u", config.nu)
        x_next = prediction_function(config, model)(x, u)
    jacobians = ca.Function(
        "rk4_jacobians", [x, u], [ca.jacobian(x_next, x), ca.jacobian(x_next, u)]
    )
    A, B = jacobians(np.asarray(x_lin, dtype=float), np.asarray(u_lin, dtype=float))
    return np.array(A), np.array(B)


def terminal_pose(config: NmpcConfig) -> tuple[float, ...]:
    """q* of the LQR terminal weight: ``config.terminal_pose``, or q = 0."""
    if config.terminal_pose is None:
        return (0.0,) * config.num_joints
    return config.terminal_pose


def terminal_weight(config: NmpcConfig, model: ArmModel | None = None, q_rest=None) -> np.ndarray:
    """Q_N (2n×2n): the discrete LQR cost-to-go, or Q itself for ``"stage"``.

    For ``"lqr"``, Q_N = P solves the DARE P = AᵀPA − AᵀPB(R + BᵀPB)⁻¹BᵀPA + Q
    for the RK4 model (step h) linearised at the rest state [q*, 0] with
    its holding torque G(q*), q* = ``q_rest`` or :func:`terminal_pose`
    (default: q = 0, the paper's upright arm). Then the finite-horizon cost
    approximates the infinite-horizon one near that rest state, which is
    what keeps the arm up with a horizon as short as 5 × 0.01 s.
    """
    Q = np.diag(config.Q)
    if config.terminal_cost == "stage":
        return Q
    from pydrake.math import DiscreteAlgebraicRiccatiEquation

    model = EquationsArmModel() if model is None else model
    q_rest = terminal_pose(config) if q_rest is None else q_rest
    x_rest, u_rest = rest_point(q_rest, model)
    A, B = linearize_rk4(config, model, x_rest, u_rest)
    try:
        P = DiscreteAlgebraicRiccatiEquation(A, B, Q, np.diag(config.R))
    except (RuntimeError, ValueError, SystemExit) as error:
        # pydrake reports a failed DRAKE_THROW_UNLESS (e.g. (A, Q) not detectable, as
        # for Q = 0) as SystemExit, which would end the program: turn it into a
        # configuration error.
        raise ValueError(
            f"NmpcConfig.terminal_cost = 'lqr' is not allowed with Q = {config.Q}, "
            f"R = {config.R}: the DARE has no stabilising solution "
            f"({' '.join(str(error).split())}); use terminal_cost = 'stage' or weight the "
            "angles in Q (> 0)"
        ) from None
    return 0.5 * (P + P.T)  # symmetric to round-off


def _preview_nodes(preview, config: NmpcConfig) -> np.ndarray:
    """The preview as an (N + 1, 3n) float array, after checking its size."""
    preview = np.asarray(preview, dtype=float).ravel()
    if preview.size != config.preview_size:
        raise ValueError(
            f"reference preview has {preview.size} entries; expected 3n·(N + 1) = "
            f"{config.preview_size} for n = {config.num_joints} joints and horizon "
            f"N = {config.horizon}"
        )
    return preview.reshape(config.horizon + 1, -1)


def _feedforward(nodes: np.ndarray, config: NmpcConfig, model: ArmModel) -> np.ndarray:
    """(N, n) inverse-dynamics torque M(q)v̇ + C(q, v) + G(q) of the reference, unclipped."""
    n, N = config.num_joints, config.horizon
    q_ref, v_ref, vdot_ref = nodes[:N, :n], nodes[:N, n : 2 * n], nodes[:N, 2 * n :]
    return model.inverse_dynamics(q_ref, v_ref, vdot_ref)


def _x_u_ref(nodes: np.ndarray, feedforward: np.ndarray, config: NmpcConfig, disturbance=None):
    x_ref = np.ascontiguousarray(nodes[:, : config.nx])
    if config.torque_reference == "zero":
        return x_ref, np.zeros((config.horizon, config.nu))
    limit = np.array(config.torque_limit)
    if disturbance is not None:  # the actuator's share: u + d = τ_ID
        feedforward = feedforward - disturbance
    return x_ref, np.clip(feedforward, -limit, limit)


def reference_from_preview(
    preview, config: NmpcConfig, model: ArmModel | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(x_ref (N + 1, 2n), u_ref (N, n)) from a ``ReferenceSource`` preview vector.

    u_ref,k is the inverse-dynamics torque M(q)v̇ + C(q, v) + G(q) of the
    reference at node k (``"feedforward"``), clipped to the torque limit so
    the reference is admissible, or zero (``"zero"``, eq. (18) as printed).
    """
    model = EquationsArmModel() if model is None else model
    nodes = _preview_nodes(preview, config)
    feedforward = _feedforward(nodes, config, model) if config.torque_reference != "zero" else None
    return _x_u_ref(nodes, feedforward, config)


@dataclasses.dataclass(frozen=True)
class ReferenceReport:
    """What :func:`check_reference` found in a reference preview."""

    finite: bool  # the preview (and, for the feed-forward, its torque) is finite: usable
    clipped: bool  # some q_ref or v_ref was outside the state bounds and was clipped
    torque_excess: float  # N·m, max over nodes and joints of |u_ff,i| − torque_limit_i, >= 0

    @property
    def unfollowable(self) -> bool:
        """True if the reference needs more torque than the limit allows somewhere."""
        return self.torque_excess > 0.0


def _checked_nodes(nodes: np.ndarray, config: NmpcConfig, model: ArmModel):
    """(clipped nodes, report, unclipped feedforward) of a finite preview."""
    x_min, x_max = config.state_bounds()
    nx = config.nx
    checked = nodes.copy()
    checked[:, :nx] = np.clip(nodes[:, :nx], x_min, x_max)
    with np.errstate(invalid="ignore", over="ignore"):
        feedforward = _feedforward(checked, config, model)
        # A finite reference can still need an infinite torque (overflow; +inf − inf is
        # NaN): no torque follows it.
        excess = float(np.max(np.abs(feedforward) - np.array(config.torque_limit)))
    if not math.isfinite(excess):
        excess = math.inf
    report = ReferenceReport(
        finite=True, clipped=bool(np.any(checked != nodes)), torque_excess=max(excess, 0.0)
    )
    return checked, report, feedforward


_NON_FINITE = ReferenceReport(finite=False, clipped=False, torque_excess=0.0)
_FOLLOWABLE = ReferenceReport(finite=True, clipped=False, torque_excess=0.0)


def check_reference(
    preview, config: NmpcConfig, model: ArmModel | None = None
) -> tuple[np.ndarray, ReferenceReport]:
    """The preview with q_ref, v_ref clipped into the state bounds, and a report.

    The report says whether the preview was finite, whether it had to be
    clipped, and by how much the reference's inverse-dynamics torque
    M(q)v̇ + C + G at nodes 0..N−1 exceeds the torque limit (after clipping):
    a positive excess means no admissible torque can follow it. A non-finite
    preview is returned unchanged (there is nothing sound to clip it to).
    """
    model = EquationsArmModel() if model is None else model
    nodes = _preview_nodes(preview, config)
    if not np.all(np.isfinite(nodes)):
        return nodes.ravel(), _NON_FINITE
    checked, report, _ = _checked_nodes(nodes, config, model)
    return checked.ravel(), report


def make_problem(x0, preview, config: NmpcConfig, model: ArmModel | None = None) -> OcpProblem:
    """The :class:`OcpProblem` for measured state ``x0`` and a reference preview."""
    x_ref, u_ref = reference_from_preview(preview, config, model)
    return OcpProblem(x0=x0, x_ref=x_ref, u_ref=u_ref)


# The terminal hold (NmpcConfig.terminal_hold): the L1 penalty per unit of violation
# (per rad/s of v_N, per N·m of holding torque beyond the bound; exact, i.e. the
# hard-constrained optimum, wherever it exceeds the conditions' multipliers: up to ~430
# on the paper arm's 1.5 rad reference), and the plan's velocity bounds' factor.
HOLD_PENALTY = 1e3
HOLD_VELOCITY_MARGIN = 0.98

GOVERNOR_BISECTIONS = 12  # the scale factor to 2^-12


def _governed(nodes, feedforward, config: NmpcConfig, model: ArmModel, disturbance=None):
    """The preview nodes scaled towards the centre c = [q*, 0, 0] (q*: terminal_pose) by
    the largest α in [0, 1] whose inverse-dynamics torque (less d) stays within
    ``reference_governor``·torque_limit, with that torque; the nodes unchanged if they
    already do. Positions, velocities and accelerations all scale by α about c."""
    limit = config.reference_governor * np.array(config.torque_limit)
    d = 0.0 if disturbance is None else np.asarray(disturbance, dtype=float)

    def excess(torque):
        return float(np.max(np.abs(torque - d) - limit))

    if excess(feedforward) <= 0.0:
        return nodes, feedforward
    n = config.num_joints
    centre = np.zeros(nodes.shape[1])
    if config.terminal_pose is not None:
        centre[:n] = config.terminal_pose

    def scaled(alpha):
        governed = centre + alpha * (nodes - centre)
        with np.errstate(invalid="ignore", over="ignore"):
            return governed, _feedforward(governed, config, model)

    low, high = 0.0, 1.0
    best = scaled(0.0)
    if excess(best[1]) > 0.0:
        return best  # not even the centre can be held: track the centre
    for _ in range(GOVERNOR_BISECTIONS):
        middle = 0.5 * (low + high)
        candidate = scaled(middle)
        if np.all(np.isfinite(candidate[1])) and excess(candidate[1]) <= 0.0:
            low, best = middle, candidate
        else:
            high = middle
    return best


def make_checked_problem(
    x0, preview, config: NmpcConfig, model: ArmModel | None = None, disturbance=None
) -> tuple[OcpProblem | None, ReferenceReport]:
    """:func:`check_reference` and :func:`make_problem` of its clipped preview in one pass.

    What the NMPC calls every sample: the reference's inverse dynamics is
    evaluated once. The problem is None (and the report not ``finite``) when
    the preview is not finite, or its feed-forward torque is not (overflow).
    ``disturbance`` (n, N·m; with ``config.disturbance_input``) goes into the problem
    and is taken off the torque reference.
    """
    return CheckedProblemMaker(config, model)(x0, preview, disturbance)


class CheckedProblemMaker:
    """:func:`make_checked_problem` for one (config, model), with the bounds and limits
    made once: the NmpcController calls it every sample. The same arithmetic in the same
    order as :func:`_checked_nodes` and :func:`_x_u_ref`, so the same problems and
    reports, bit for bit."""

    def __init__(self, config: NmpcConfig, model: ArmModel | None = None):
        self._config = config
        self._model = EquationsArmModel() if model is None else model
        self._x_min, self._x_max = config.state_bounds()
        self._limit = np.array(config.torque_limit)
        self._minus_limit = -self._limit
        self._n, self._N, self._nx = config.num_joints, config.horizon, config.nx
        self._preview_size = config.preview_size
        self._governor = config.reference_governor is not None
        self._feedforward_reference = config.torque_reference == "feedforward"
        self._zero_reference = config.torque_reference == "zero"
        self._hold = config.terminal_hold is not None
        # One buffered CasADi call for the clip, the feed-forward, its excess and the clip
        # flag where the model's inverse dynamics is a CasADi Function (a parsed arm) and
        # nothing else enters the torque reference (no disturbance; a governor only on the
        # samples it leaves alone, which the call tells: the others take the numpy path).
        inverse = getattr(self._model, "inverse_dynamics_function", None)
        self._fused = (
            _FusedReference(config, inverse)
            if inverse is not None and not config.disturbance_input
            else None
        )

    def __call__(self, x0, preview, disturbance=None, *, model: ArmModel | None = None):
        """(problem, report) as make_checked_problem's; ``model`` (None: the maker's) for
        this sample's feed-forward, e.g. the adaptive NMPC's arm carrying m̂."""
        config = self._config
        n, N, nx = self._n, self._N, self._nx
        preview = np.asarray(preview, dtype=float).ravel()
        if preview.size != self._preview_size:
            _preview_nodes(preview, config)  # raises its ValueError
        if not np.isfinite(preview).all():
            return None, _NON_FINITE
        if self._fused is not None and (model is None or model is self._model):
            answer = self._fused_problem(x0, preview)
            if answer is not None:
                return answer
        model = self._model if model is None else model
        nodes = preview.reshape(N + 1, -1)
        checked = nodes.copy()
        # ndarray methods: what np.clip and np.max call, without their wrappers.
        checked[:, :nx] = nodes[:, :nx].clip(self._x_min, self._x_max)
        with np.errstate(invalid="ignore", over="ignore"):
            feedforward = model.inverse_dynamics(
                checked[:N, :n], checked[:N, n : 2 * n], checked[:N, 2 * n :]
            )
            excess = float((np.abs(feedforward) - self._limit).max())
        if not math.isfinite(excess):
            excess = math.inf
        report = ReferenceReport(
            finite=True, clipped=bool((checked != nodes).any()), torque_excess=max(excess, 0.0)
        )
        hold = False
        if self._hold:  # the terminal hold, where the actuators' share exceeds the limit
            if config.disturbance_input and disturbance is not None:
                with np.errstate(invalid="ignore", over="ignore"):
                    share = np.abs(feedforward - np.asarray(disturbance, dtype=float))
                    hold = not float((share - self._limit).max()) <= 0.0
            else:
                hold = report.torque_excess > 0.0
        if self._governor and np.isfinite(feedforward).all():
            checked, feedforward = _governed(checked, feedforward, config, model, disturbance)
        if self._feedforward_reference and not np.isfinite(feedforward).all():
            # No finite torque reference: a reference the controller cannot use, reported
            # (as a non-finite one) rather than raised inside the simulation.
            return None, dataclasses.replace(report, finite=False)
        d = None
        if config.disturbance_input:
            d = np.zeros(config.nu) if disturbance is None else np.asarray(disturbance, dtype=float)
        x_ref = np.ascontiguousarray(checked[:, :nx])
        if self._zero_reference:
            u_ref = np.zeros((N, config.nu))
        else:
            if d is not None:  # the actuator's share: u + d = τ_ID
                feedforward = feedforward - d
            u_ref = feedforward.clip(self._minus_limit, self._limit)
        return OcpProblem._owning(x0, x_ref, u_ref, d, hold), report

    def _fused_problem(self, x0, preview: np.ndarray):
        """``__call__``'s answer for a finite preview through :class:`_FusedReference`: the
        same numbers, bit for bit (tests/test_control_step.py)."""
        fused = self._fused
        x_ref, feedforward, u_ref, excess, clipped, governed = fused(preview)
        finite = bool(np.isfinite(feedforward).all())
        if self._governor and finite and not governed <= 0.0:
            return None  # the governor scales this preview: __call__'s numpy path
        # With a non-finite torque numpy's max is NaN or inf (then inf); CasADi's would
        # skip a NaN: the excess of a finite torque only.
        if finite and excess < 0.0 and clipped == 0.0:
            report = _FOLLOWABLE  # the usual sample's report (a value: shared)
        else:
            excess = max(excess, 0.0) if finite else math.inf
            report = ReferenceReport(finite=True, clipped=clipped != 0.0, torque_excess=excess)
        if self._zero_reference:
            u_ref = np.zeros((self._N, self._config.nu))
        elif not finite:
            return None, dataclasses.replace(report, finite=False)
        hold = self._hold and report.torque_excess > 0.0
        return OcpProblem._owning(x0, x_ref, u_ref, None, hold), report


class _FusedReference:
    """The reference check and feed-forward of :class:`CheckedProblemMaker` as one CasADi
    Function called through ``Function.buffer()``: from the preview nodes (column k the
    node k, i.e. the preview vector as it is), the state reference clipped into the
    bounds, the inverse-dynamics torque of the clipped nodes (the model's own Function,
    mapped over the nodes as ``GeneratedArmModel.inverse_dynamics`` maps it), that torque
    clipped to the limit, max(|τ| − limit), whether the clip changed the reference and
    the governor's test max(|τ| − reference_governor·limit).
    The same operations on the same numbers as the numpy path (clip is max then min, max
    is exact), so the same bits for a finite preview."""

    def __init__(self, config: NmpcConfig, inverse):
        import casadi as ca

        n, N, nx = config.num_joints, config.horizon, config.nx
        nodes = ca.MX.sym("nodes", preview_width(n), N + 1)
        x_min, x_max = config.state_bounds()
        x = nodes[:nx, :]
        checked = ca.fmin(
            ca.fmax(x, ca.repmat(ca.DM(x_min), 1, N + 1)), ca.repmat(ca.DM(x_max), 1, N + 1)
        )
        torque = inverse.map(N)(checked[:n, :N], checked[n:nx, :N], nodes[nx:, :N])
        limit = ca.repmat(ca.DM(np.array(config.torque_limit)), 1, N)
        u_ref = ca.fmin(ca.fmax(torque, -limit), limit)
        # The governor's test (_governed's excess with d = 0): |τ| − fraction·limit.
        fraction = 1.0 if config.reference_governor is None else config.reference_governor
        share = ca.repmat(ca.DM(fraction * np.array(config.torque_limit)), 1, N)
        governed = ca.mmax(ca.fabs(torque) - share)
        flags = ca.vertcat(ca.mmax(ca.fabs(torque) - limit), ca.mmax(checked != x), governed)
        self._function = ca.Function("checked_reference", [nodes], [checked, torque, u_ref, flags])
        self._input = np.zeros(preview_width(n) * (N + 1))
        self._outputs = (np.zeros((N + 1, nx)), np.zeros((N, n)), np.zeros((N, n)), np.zeros(3))
        self._buffer, self._evaluate = self._function.buffer()
        self._buffer.set_arg(0, memoryview(self._input))
        for i, array in enumerate(self._outputs):
            self._buffer.set_res(i, memoryview(array))

    @property
    def function(self):
        """The CasADi Function nodes (3n, N + 1) -> (x_ref (2n, N + 1), τ (n, N),
        u_ref (n, N), [excess, clipped, governed])."""
        return self._function

    def __call__(self, preview: np.ndarray):
        """(x_ref (N + 1, 2n), τ (N, n), u_ref (N, n), excess, clipped, governed) of a finite
        preview (governed: max(|τ| − reference_governor·limit), > 0 where the governor acts);
        x_ref and u_ref new arrays, τ the buffer's (read it before the next call)."""
        self._input[:] = preview
        self._evaluate()
        if self._buffer.ret() != 0:  # never seen for these SX maps; never read a stale answer
            raise RuntimeError("checked_reference failed to evaluate")
        x_ref, torque, u_ref, flags = self._outputs
        return (
            x_ref.copy(), torque, u_ref.copy(), float(flags[0]), float(flags[1]), float(flags[2])
        )


def plan_cost(problem: OcpProblem, X, U, Q, R, Q_N) -> float:
    """The OCP's objective for the plan (X, U), whatever its feasibility."""
    dx = np.asarray(X, dtype=float) - problem.x_ref
    du = np.asarray(U, dtype=float) - problem.u_ref
    Q, R, Q_N = (np.diag(W) if np.ndim(W) == 1 else np.asarray(W) for W in (Q, R, Q_N))
    stage = np.einsum("ki,ij,kj->", dx[:-1], Q, dx[:-1]) + np.einsum("ki,ij,kj->", du, R, du)
    return float(stage + dx[-1] @ Q_N @ dx[-1])


def shift_solution(
    solution: OcpSolution,
    *,
    x0=None,
    step: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> OcpSolution:
    """The plan advanced by one node, as the next sample's initial guess.

    U' = [U_1, ..., U_{N-1}, U_{N-1}] and X' = [X_1, ..., X_N, step(X_N, U_{N-1})]
    (X_N repeated without ``step``). If ``x0`` is given it replaces X'_0, the
    new measurement. When x0 = X_1 and the model is exact, (X', U') is
    feasible for the next problem, so its cost bounds the next optimum.
    ``warm_start_data`` is dropped; ``success`` and the statistics are kept.
    """
    U = np.vstack([solution.U[1:], solution.U[-1:]])
    tail = solution.X[-1] if step is None else np.asarray(step(solution.X[-1], solution.U[-1]))
    nx = solution.X.shape[1]
    X = np.vstack([solution.X[1:], tail.reshape(1, nx)])
    if x0 is not None:
        X[0] = np.asarray(x0, dtype=float).reshape(nx)
    return replace_plan(solution, u0=U[0].copy(), U=U, X=X, warm_start_data=None)
