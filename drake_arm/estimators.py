"""State estimation between the plant's sensors and the controllers.

:class:`ExtendedKalmanFilter` estimates the state x = [q; v] of an arm from
its measurements, on the controllers' own :class:`~drake_arm.arm_model.ArmModel`,
and optionally an input-disturbance torque d per joint (offset-free MPC: the
torque the model misses, from a heavier link, friction or a push, as a
random walk), and optionally the mass m of a payload at a point of a body (adaptive:
the arm's dynamics are linear in it, :class:`~drake_arm.arm_model.PayloadArmModel`).
The augmented state is z = [q; v; d; m] (d and m when estimated):

* prediction over one period T with the torque u held (the controller's
  command): x⁺ = Φ(x, u + d) (the NMPC's discretisation: RK4 with substeps,
  or the implicit midpoint rule), d⁺ = d, m⁺ = m; P⁺ = A P Aᵀ + W, A = ∂z⁺/∂z by
  CasADi's automatic differentiation;
* correction with y = H z + e: the joint positions (``measurement:
  position``, encoders) or the whole state (``measurement: state``), e ~
  N(0, V); Joseph's form keeps P symmetric and positive.

On a linear model (f(x, u) = A x + B u) this is the Kalman filter of the
discretised system, and its gain converges to the steady-state gain of the
discrete Riccati equation (tested against Drake's
``DiscreteAlgebraicRiccatiEquation``).

The filter samples with the controllers: its output at t_k is the posterior
x̂_{k|k} from the measurement at t_k (a direct feedthrough from the
``measurement`` port), so a controller updating at t_k reads the estimate of
t_k, not of t_{k−1}; between samples the output holds the last posterior. A
measurement with a NaN (a sensor dropout) skips the correction (prediction
only). A filter that diverges (a non-finite estimate, or a variance beyond
:attr:`EkfConfig.max_variance`) outputs NaN for that sample, which the
controllers handle as a dropout (they hold their torque or fall back), counts
a reset and starts again from the next finite measurement.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from drake_arm.arm_model import ArmModel, PayloadArmModel

MEASUREMENTS = ("state", "position")
METHODS = ("rk4", "implicit_midpoint")
# The statistics port: [initialized, resets, dropouts, innovation_norm].
ESTIMATOR_STAT_NAMES = ("initialized", "resets", "skipped_corrections", "innovation_norm")


def _positive(owner: str, name: str, value, *, allow_zero: bool) -> float:
    ok = isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool)
    ok = ok and math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: it must be a finite number {bound}"
        )
    return float(value)


def _stds(owner: str, name: str, value, n: int, *, allow_zero: bool) -> tuple[float, ...]:
    """One std per joint (a scalar applies to every joint)."""
    if isinstance(value, int | float | np.floating | np.integer) and not isinstance(value, bool):
        value = (value,) * n
    if not isinstance(value, list | tuple | np.ndarray) or len(value) != n:
        raise ValueError(
            f"{owner}.{name} = {value!r} is not allowed: give {n} numbers (one per joint) "
            "or one number for every joint"
        )
    return tuple(
        _positive(owner, f"{name}[{i}]", v, allow_zero=allow_zero) for i, v in enumerate(value)
    )


@dataclasses.dataclass(frozen=True)
class EkfConfig:
    """How :class:`ExtendedKalmanFilter` estimates; standard deviations per joint (a scalar
    applies to every joint), in the joints' units (rad, rad/s, N·m; m, m/s, N for a
    prismatic joint).

    The defaults suit the shipped arms sampled at 0.01-0.1 s with encoders of about
    0.5 mrad: they trust the model's position prediction and let velocity and
    disturbance move within a few samples.
    """

    period: float  # s: the filter's sample period (the controller's dt)
    measurement: str = "state"  # "state": [q; v] measured; "position": q only (encoders)
    disturbance: bool = False  # also estimate an input-disturbance torque per joint
    position_std: float | tuple = 5e-4  # measurement noise of q (rad)
    velocity_std: float | tuple = 5e-3  # measurement noise of v (rad/s), "state" only
    # Process noise per period: what the model misses between samples.
    position_process_std: float | tuple = 1e-5  # rad
    velocity_process_std: float | tuple = 1e-3  # rad/s
    disturbance_process_std: float | tuple = 2.0  # N·m (random-walk step per period)
    # The initial uncertainty (the mean starts at the first measurement, v = 0, d = 0).
    initial_velocity_std: float | tuple = 0.1  # rad/s, when v is not measured
    initial_disturbance_std: float | tuple = 2.0  # N·m
    # Adaptive: also estimate the mass of a payload (kg) at a point of a body, as a random
    # walk from 0 kg (the filter is then given the arm with 1 kg there: payload_model).
    payload_mass: bool = False
    mass_process_std: float = 0.01  # kg per period
    initial_mass_std: float = 1.0  # kg
    max_variance: float = 1e8  # a variance beyond this is divergence: reset
    prediction_method: str = "rk4"  # "rk4" or "implicit_midpoint", as NmpcConfig
    prediction_substeps: int = 1  # RK4 substeps per period

    def __post_init__(self):
        from drake_arm.bounds import check_number

        owner = "EkfConfig"
        _positive(owner, "period", self.period, allow_zero=False)
        check_number(owner, "period", self.period, "control_period")
        for name, allowed in (("measurement", MEASUREMENTS), ("prediction_method", METHODS)):
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"{owner}.{name} = {getattr(self, name)!r} is not allowed: choose one of "
                    + ", ".join(allowed)
                )
        if not isinstance(self.disturbance, bool):
            raise ValueError(f"{owner}.disturbance = {self.disturbance!r}: true or false")
        _positive(owner, "max_variance", self.max_variance, allow_zero=False)
        if not isinstance(self.payload_mass, bool):
            raise ValueError(f"{owner}.payload_mass = {self.payload_mass!r}: true or false")
        _positive(owner, "mass_process_std", self.mass_process_std, allow_zero=True)
        _positive(owner, "initial_mass_std", self.initial_mass_std, allow_zero=False)
        substeps = self.prediction_substeps
        if isinstance(substeps, bool) or not isinstance(substeps, int | np.integer) or not (
            1 <= substeps <= 1000
        ):
            raise ValueError(
                f"{owner}.prediction_substeps = {substeps!r} is not allowed: an integer in "
                "[1, 1000]"
            )

    def stds(self, n: int) -> dict[str, np.ndarray]:
        """Every standard deviation as an array of n entries, checked."""
        owner = "EkfConfig"
        names = (
            ("position_std", False),
            ("velocity_std", False),
            ("position_process_std", True),
            ("velocity_process_std", True),
            ("disturbance_process_std", True),
            ("initial_velocity_std", True),
            ("initial_disturbance_std", True),
        )
        return {
            name: np.array(_stds(owner, name, getattr(self, name), n, allow_zero=zero))
            for name, zero in names
        }


class _Filter:
    """The filter's numbers for one (config, model): sizes, H, W, V, P0 and the compiled
    prediction z⁺ = F(z, u) with its Jacobian."""

    def __init__(self, config: EkfConfig, model: ArmModel, payload_model: ArmModel | None = None):
        import casadi as ca

        n = model.num_joints
        self.n = n
        self.nd = n if config.disturbance else 0
        self.nm = 1 if config.payload_mass else 0
        self.nz = 2 * n + self.nd + self.nm
        if config.payload_mass:
            if payload_model is None:
                raise ValueError(
                    "EkfConfig.payload_mass needs payload_model: the same arm with 1 kg at "
                    "the payload's point"
                )
            model = PayloadArmModel(model, payload_model)
        stds = config.stds(n)
        measured = n if config.measurement == "position" else 2 * n
        self.H = np.eye(measured, self.nz)
        noise = stds["position_std"]
        if config.measurement == "state":
            noise = np.concatenate([noise, stds["velocity_std"]])
        self.V = np.diag(noise**2)
        process = [stds["position_process_std"], stds["velocity_process_std"]]
        if self.nd:
            process.append(stds["disturbance_process_std"])
        if self.nm:
            process.append([config.mass_process_std])
        self.W = np.diag(np.concatenate(process) ** 2)
        initial = [stds["position_std"]]
        initial.append(stds["velocity_std"] if measured == 2 * n else stds["initial_velocity_std"])
        if self.nd:
            initial.append(stds["initial_disturbance_std"])
        if self.nm:
            initial.append([config.initial_mass_std])
        self.P0 = np.diag(np.concatenate(initial) ** 2)
        self.max_variance = config.max_variance

        z = ca.SX.sym("z", self.nz)
        u = ca.SX.sym("u", n)
        x = z[: 2 * n]
        torque = u + z[2 * n : 2 * n + n] if self.nd else u
        if self.nm:
            mass = z[self.nz - 1]
            model.mass = mass  # f(x, u) of the arm with this payload mass (symbolic)
        T = config.period
        if config.prediction_method == "rk4":
            x_next = model.rk4_step(x, torque, T, config.prediction_substeps)
            z_next = ca.vertcat(x_next, z[2 * n :])
            self._predict = ca.Function(
                "ekf_predict", [z, u], [z_next, ca.jacobian(z_next, z)], ["z", "u"], ["zn", "A"]
            )
        else:
            # x⁺ = x + T·f((x + x⁺)/2, u + d): Newton's method, derivatives by the
            # implicit-function theorem (CasADi's rootfinder).
            xn = ca.SX.sym("xn", 2 * n)
            residual = xn - x - T * model.forward_dynamics(0.5 * (x + xn), torque)
            g = ca.Function("defect", [xn, ca.vertcat(z, u)], [residual])
            solver = ca.rootfinder("ekf_midpoint", "newton", g, {"abstol": 1e-12})
            zm, um = ca.MX.sym("z", self.nz), ca.MX.sym("u", n)
            x_next = solver(zm[: 2 * n], ca.vertcat(zm, um))
            z_next = ca.vertcat(x_next, zm[2 * n :])
            self._predict = ca.Function(
                "ekf_predict", [zm, um], [z_next, ca.jacobian(z_next, zm)], ["z", "u"], ["zn", "A"]
            )

    def predict(self, z: np.ndarray, P: np.ndarray, u: np.ndarray):
        z_next, A = self._predict(z, u)
        A = np.array(A)
        return np.array(z_next).ravel(), A @ P @ A.T + self.W

    def correct(self, z: np.ndarray, P: np.ndarray, y: np.ndarray):
        """The posterior and the innovation's norm."""
        H = self.H
        innovation = y - H @ z
        S = H @ P @ H.T + self.V
        K = np.linalg.solve(S, H @ P).T  # P Hᵀ S⁻¹ (S and P symmetric)
        IKH = np.eye(self.nz) - K @ H
        return z + K @ innovation, IKH @ P @ IKH.T + K @ self.V @ K.T, float(
            np.linalg.norm(innovation)
        )

    def initial(self, y: np.ndarray):
        """The estimate from a first measurement: measured entries from y, the rest 0."""
        z = np.zeros(self.nz)
        z[: y.size] = y
        return z, self.P0.copy()

    def healthy(self, z: np.ndarray, P: np.ndarray) -> bool:
        return bool(
            np.all(np.isfinite(z))
            and np.all(np.isfinite(P))
            and np.max(np.diag(P)) <= self.max_variance
        )


@dataclasses.dataclass
class _Posterior:
    """What the filter knows after a sample: its time, mean, covariance and counters."""

    time: float = -math.inf  # -inf: not initialized
    z: np.ndarray | None = None
    P: np.ndarray | None = None
    resets: int = 0
    skipped: int = 0
    innovation: float = math.nan


class ExtendedKalmanFilter(LeafSystem):
    """An extended Kalman filter on an :class:`~drake_arm.arm_model.ArmModel`; see the
    module docstring.

    .. pydrake_system::

        name: ExtendedKalmanFilter
        input_ports:
        - measurement
        - control
        output_ports:
        - estimated_state
        - disturbance
        - payload_mass
        - variance
        - estimator_statistics

    ``measurement`` is [q; v] (2n) or q (n) as :attr:`EkfConfig.measurement`
    says; ``control`` the controller's torque command (n), held over each
    period. ``estimated_state`` is x̂ (2n), ``disturbance`` d̂ (n; zeros
    without a disturbance model), ``payload_mass`` m̂ (1, kg; 0 unless
    ``payload_mass``), ``variance`` the diagonal of P (2n, + n with the
    disturbance, + 1 with the payload mass), ``estimator_statistics`` the entries of
    :data:`ESTIMATOR_STAT_NAMES`.
    """

    def __init__(self, config: EkfConfig, model: ArmModel, payload_model: ArmModel | None = None):
        super().__init__()
        if not isinstance(config, EkfConfig):
            raise TypeError(f"config must be an EkfConfig, got {type(config).__name__}")
        if not isinstance(model, ArmModel):
            raise TypeError(f"model must be an ArmModel, got {type(model).__name__}")
        self._config = config
        self._model = model
        self._filter = _Filter(config, model, payload_model)
        n = model.num_joints
        measured = self._filter.H.shape[0]
        self._measurement = self.DeclareVectorInputPort("measurement", measured)
        self._control = self.DeclareVectorInputPort("control", n)
        self._memory_index = self.DeclareAbstractState(AbstractValue.Make(_Posterior()))
        ticket = {
            self._measurement.ticket(),
            self._control.ticket(),
            self.abstract_state_ticket(self._memory_index),
            self.time_ticket(),
        }
        self._posterior = self.DeclareAbstractOutputPort(
            "posterior", lambda: AbstractValue.Make(_Posterior()), self._calc_posterior, ticket
        )
        posterior_ticket = {self._posterior.cache_entry().ticket()}
        self._estimated_state = self.DeclareVectorOutputPort(
            "estimated_state", 2 * n, self._calc_estimated_state, posterior_ticket
        )
        self._disturbance = self.DeclareVectorOutputPort(
            "disturbance", n, self._calc_disturbance, posterior_ticket
        )
        self._payload_mass = self.DeclareVectorOutputPort(
            "payload_mass", 1, self._calc_payload_mass, posterior_ticket
        )
        self._variance = self.DeclareVectorOutputPort(
            "variance", self._filter.nz, self._calc_variance, posterior_ticket
        )
        self._statistics = self.DeclareVectorOutputPort(
            "estimator_statistics",
            BasicVector(len(ESTIMATOR_STAT_NAMES)),
            self._calc_statistics,
            posterior_ticket,
        )
        self.DeclarePeriodicUnrestrictedUpdateEvent(config.period, 0.0, self._update)

    @property
    def config(self) -> EkfConfig:
        return self._config

    @property
    def model(self) -> ArmModel:
        return self._model

    def get_input_port_measurement(self):
        return self._measurement

    def get_input_port_control(self):
        return self._control

    def get_output_port_estimated_state(self):
        return self._estimated_state

    def get_output_port_disturbance(self):
        return self._disturbance

    def get_output_port_payload_mass(self):
        """The ``payload_mass`` output port (1, kg): the estimate, 0 without payload_mass."""
        return self._payload_mass

    def get_output_port_variance(self):
        return self._variance

    def get_output_port_estimator_statistics(self):
        return self._statistics

    def _is_sample_after(self, t: float, last: float) -> bool:
        """Whether t is the next sample after the posterior of time ``last``."""
        return t >= last + 0.5 * self._config.period

    def _calc_posterior(self, context, output):
        last: _Posterior = context.get_abstract_state(self._memory_index).get_value()
        t = context.get_time()
        if not self._is_sample_after(t, last.time):
            output.set_value(last)  # between samples (or after this sample's update): hold
            return
        y = self._measurement.Eval(context)
        result = dataclasses.replace(last, time=t)
        finite = bool(np.all(np.isfinite(y)))
        if last.z is None:
            if finite:
                result.z, result.P = self._filter.initial(y)
                result.innovation = 0.0
            else:
                result.skipped += 1
            output.set_value(result)
            return
        u = self._control.Eval(context)
        z, P = self._filter.predict(last.z, last.P, u if np.all(np.isfinite(u)) else 0 * u)
        innovation = math.nan
        if finite:
            z, P, innovation = self._filter.correct(z, P, y)
        else:
            result.skipped += 1
        if self._filter.healthy(z, P):
            result.z, result.P, result.innovation = z, P, innovation
        else:
            result.z, result.P, result.innovation = None, None, math.nan
            result.resets += 1
        output.set_value(result)

    def _update(self, context, state):
        posterior = self._posterior.Eval(context)
        state.get_mutable_abstract_state(self._memory_index).set_value(posterior)

    def _current(self, context) -> _Posterior:
        return self._posterior.Eval(context)

    def _calc_estimated_state(self, context, output):
        post = self._current(context)
        n2 = 2 * self._filter.n
        output.SetFromVector(np.full(n2, math.nan) if post.z is None else post.z[:n2])

    def _calc_disturbance(self, context, output):
        post = self._current(context)
        n, nd = self._filter.n, self._filter.nd
        if post.z is None:
            output.SetFromVector(np.full(n, math.nan))
        else:
            output.SetFromVector(post.z[2 * n : 2 * n + nd] if nd else np.zeros(n))

    def _calc_payload_mass(self, context, output):
        post = self._current(context)
        if post.z is None:
            output.SetFromVector([math.nan])
        else:
            output.SetFromVector([post.z[-1] if self._filter.nm else 0.0])

    def _calc_variance(self, context, output):
        post = self._current(context)
        nz = self._filter.nz
        output.SetFromVector(np.full(nz, math.nan) if post.P is None else np.diag(post.P))

    def _calc_statistics(self, context, output):
        post = self._current(context)
        output.SetFromVector(
            [float(post.z is not None), post.resets, post.skipped, post.innovation]
        )
