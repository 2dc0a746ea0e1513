"""Tests of the CasADi/IPOPT backend and the NmpcController LeafSystem.

Oracles: discrete LQR theory (unconstrained, linear model, DARE terminal
cost), the RK4 model itself (defects), the bounds, the shifted warm start as
a feasible point (an upper bound on the optimum), and closed loops on the
Lagrangian plant.
"""

import dataclasses

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import VectorLogSink

from drake_arm import dynamics
from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers import ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.nmpc import STAT_INDEX, STAT_NAMES, STATUSES, NmpcController
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.plant import TwoLinkArm
from drake_arm.references import ReferenceSource, Sinusoid
from tests.conftest import UNCONSTRAINED, preview_at, random_states


def within_bounds(config, X, U):
    """True if nodes 1..N and all torques satisfy the bounds exactly (no tolerance)."""
    x_min, x_max = config.state_bounds()
    u_min, u_max = config.torque_bounds()
    return bool(
        np.all(X[1:] >= x_min)
        and np.all(X[1:] <= x_max)
        and np.all(U >= u_min)
        and np.all(U <= u_max)
    )


def test_make_backend_builds_the_casadi_backend():
    backend = ocp.make_backend(NmpcConfig(horizon=3))
    assert isinstance(backend, CasadiBackend)


# --- Oracle: the unconstrained OCP with a linear model is LQR ---------------------------
#
# With x_{k+1} − x* = A (x_k − x*) + B (u_k − u*), the reference at rest (x_ref = x*,
# u_ref = u* = G(q*)) and Q_N = P from the DARE of (A, B, Q, R), the Riccati recursion
# run backwards from P stays at P (P is its fixed point), so the finite-horizon optimum
# has u_0 = u* − K (x_0 − x*) with the infinite-horizon gain K, for any horizon N and
# any size of x_0 − x*. With the nonlinear RK4 model this holds only to first order:
# at the rest point the multipliers vanish, so the OCP's sensitivity is exactly the LQR
# and the difference is o(|x_0 − x*|). About upright it is even O(|x_0 − x*|³): the arm
# is mirror-symmetric there (x → −x, u → −u maps solutions to solutions), so the
# optimal u_0(x_0) is odd and has no second-order term. The second test checks that
# order by halving the deviation.


@pytest.mark.parametrize("dt", [0.01, 0.1])
@pytest.mark.parametrize("q_rest", [(0.0, 0.0), (0.4, -0.7)])
def test_unconstrained_linear_ocp_reproduces_lqr(dt, q_rest, rng):
    config, params = NmpcConfig(dt=dt, **UNCONSTRAINED), EquationsArmModel()
    backend = CasadiBackend(config, params, linearize_about=q_rest)
    x_rest, u_rest = ocp.rest_point(q_rest, params)
    A, B = ocp.linearize_rk4(config, params, x_rest, u_rest)
    K, _ = DiscreteTimeLinearQuadraticRegulator(A, B, np.diag(config.Q), np.diag(config.R))
    preview = preview_at(Sinusoid(offset=q_rest, amplitude=0.0), 0.0, config)
    for _ in range(3):
        x0 = x_rest + rng.normal(scale=[0.2, 0.2, 0.5, 0.5])
        solution = backend.solve(ocp.make_problem(x0, preview, config, params))
        assert solution.success, solution.status
        np.testing.assert_allclose(solution.u0, u_rest - K @ (x0 - x_rest), atol=1e-4)


def test_unconstrained_nonlinear_ocp_matches_lqr_to_second_order(rng):
    config = NmpcConfig(dt=0.1, **UNCONSTRAINED)
    backend = CasadiBackend(config)  # RK4 model; Q_N at upright rest
    A, B = ocp.linearize_rk4(config, EquationsArmModel(), np.zeros(4), np.zeros(2))
    K, _ = DiscreteTimeLinearQuadraticRegulator(A, B, np.diag(config.Q), np.diag(config.R))
    preview = preview_at(Sinusoid(amplitude=0.0), 0.0, config)
    direction = rng.normal(size=4)
    direction /= np.linalg.norm(direction)
    errors = []
    for size in (0.04, 0.02, 0.01):
        x0 = size * direction
        solution = backend.solve(ocp.make_problem(x0, preview, config))
        assert solution.success, solution.status
        errors.append(np.linalg.norm(solution.u0 + K @ x0))
    # Halving the deviation divides the error by 2³ = 8 (measured 7.9999); 7 and 9
    # leave room for fifth-order terms and the solver tolerance (errors ≥ 1e-7 here).
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 7) & (ratios < 9)), (errors, ratios)


# --- Feasibility, bounds and the warm start as an upper bound -----------------------------


@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_random_problems_are_feasible_and_beat_their_shifted_warm_start(dt, rng):
    config, model = NmpcConfig(dt=dt), EquationsArmModel()
    backend = CasadiBackend(config, model)
    active, compared = 0, 0
    for x0 in random_states(rng, 20, angle=1.0, speed=3.0):
        reference = Sinusoid(
            offset=rng.uniform(-0.5, 0.5, 2),
            amplitude=rng.uniform(0.0, 0.4, 2),
            phase=rng.uniform(0.0, 2 * np.pi, 2),
        )
        t = rng.uniform(0.0, 10.0)
        problem = ocp.make_problem(x0, preview_at(reference, t, config), config, model)
        solution = backend.solve(problem)
        assert solution.success, solution.status
        X, U = solution.X, solution.U
        np.testing.assert_allclose(X[0], x0, rtol=0, atol=1e-8)
        for k in range(config.horizon):
            defect = X[k + 1] - dynamics.rk4_step(X[k], U[k], config.h)
            assert np.max(np.abs(defect)) <= 1e-8
        assert within_bounds(config, X, U)
        assert solution.cost == pytest.approx(backend.plan_cost(problem, X, U), rel=1e-9)
        active += int(np.sum(np.abs(U) > 0.999 * np.array(config.torque_limit)))

        # The next problem, if the plant did exactly as planned: the shifted plan is
        # feasible there, so the optimum cannot cost more than it.
        next_problem = ocp.make_problem(X[1], preview_at(reference, t + config.h, config), config)
        warm = backend.shift(solution, X[1])
        if not within_bounds(config, warm.X, warm.U):
            continue  # the extrapolated last node left the bounds: no upper bound
        compared += 1
        warm_cost = backend.plan_cost(next_problem, warm.X, warm.U)
        next_solution = backend.solve(next_problem, warm)
        assert next_solution.success, next_solution.status
        assert next_solution.cost <= warm_cost * (1 + 1e-9) + 1e-12
    assert active > 0  # the torque bound was active somewhere: the bound check has teeth
    assert compared >= 15


# --- Forced failures -------------------------------------------------------------------


def test_iteration_limit_is_reported_as_failure():
    config = NmpcConfig(max_iter=1)
    backend = CasadiBackend(config)
    x0 = np.array([0.5, -0.5, 2.0, -2.0])
    solution = backend.solve(ocp.make_problem(x0, preview_at(Sinusoid(), 0.3, config), config))
    assert not solution.success
    assert solution.status == "Maximum_Iterations_Exceeded"
    assert solution.iterations == 1
    assert np.all(np.abs(solution.u0) <= np.array(config.torque_limit))


def test_infeasible_problem_is_reported_as_failure():
    # Joint speeds of 5 rad/s cannot drop below 0.5 rad/s within one 0.1 s step at 20 N·m.
    config = NmpcConfig(velocity_limit=0.5)
    backend = CasadiBackend(config)
    x0 = np.array([0.0, 0.0, 5.0, 5.0])
    solution = backend.solve(ocp.make_problem(x0, preview_at(Sinusoid(), 0.0, config), config))
    assert not solution.success
    assert solution.status in STATUSES and solution.status != "Solve_Succeeded"


class _ControllerAlone:
    """An NmpcController in a Simulator of its own, inputs fixed by the test."""

    def __init__(self, config, reference=None):
        self.controller = NmpcController(config)
        self.simulator = Simulator(self.controller)
        self.context = self.simulator.get_mutable_context()
        self.config = config
        self.reference = Sinusoid(amplitude=0.0) if reference is None else reference

    def step(self, k, x_hat):
        """Fix the inputs, run the update at k·dt, return (torque, statistics)."""
        self.controller.get_input_port_estimated_state().FixValue(self.context, x_hat)
        preview = preview_at(self.reference, k * self.config.dt, self.config)
        self.controller.get_input_port_reference_preview().FixValue(self.context, preview)
        self.simulator.AdvanceTo((k + 0.5) * self.config.dt)
        torque = self.controller.get_output_port_control().Eval(self.context)
        stats = self.controller.get_output_port_solver_statistics().Eval(self.context)
        return torque, dict(zip(STAT_NAMES, stats, strict=True))


def test_controller_falls_back_to_the_shifted_plan_then_the_last_torque():
    config = NmpcConfig(velocity_limit=0.5)
    alone = _ControllerAlone(config, reference=Sinusoid(offset=(0.3, 0.0), amplitude=0.0))
    x_start = np.array([0.2, 0.1, 0.0, 0.0])  # off the reference, feasible
    torque, stats = alone.step(0, x_start)
    assert stats["success"] == 1.0 and stats["failures"] == 0
    plan = alone.controller.get_last_solution(alone.context)
    np.testing.assert_array_equal(torque, plan.u0)

    x_infeasible = np.array([0.0, 0.0, 5.0, 5.0])
    for k in range(1, config.horizon + 3):
        torque, stats = alone.step(k, x_infeasible)
        assert stats["success"] == 0.0 and stats["fallback"] == 1.0
        assert stats["failures"] == k and stats["samples"] == k + 1
        assert np.isnan(stats["cost"])
        # The plan computed at t = 0 gives the input for k·dt while it lasts; then hold.
        expected = plan.U[min(k, config.horizon - 1)]
        np.testing.assert_array_equal(torque, np.clip(expected, -20, 20))


def test_controller_iteration_limit_and_nan_measurement_give_finite_in_limit_torque():
    alone = _ControllerAlone(NmpcConfig(max_iter=1), reference=Sinusoid())
    torques = []
    for k in range(3):
        torque, stats = alone.step(k, np.array([0.3, -0.2, 1.0, 0.5]))
        torques.append(torque)
        assert stats["failures"] == k + 1
        assert stats["status"] == STATUSES.index("Maximum_Iterations_Exceeded")
        # No good plan yet: the reference's feed-forward torque M(q)v̇ + C + G at t_k,
        # by hand from the dynamics, within the limits (zero would let the arm fall).
        q, v, vdot = Sinusoid().evaluate(k * alone.config.dt)
        feedforward = dynamics.inverse_dynamics(q, v, vdot)
        np.testing.assert_allclose(torque, np.clip(feedforward, -20, 20), rtol=0, atol=1e-12)
    nan_torque, stats = alone.step(3, np.array([np.nan, 0.0, 0.0, 0.0]))
    assert stats["status"] == STATUSES.index("NonFinite_Measurement")
    assert stats["failures"] == 4
    for torque in [*torques, nan_torque]:
        assert np.all(np.isfinite(torque)) and np.all(np.abs(torque) <= 20.0)


def test_controller_ports_and_statistics_layout():
    config = NmpcConfig(horizon=4)
    controller = NmpcController(config)
    assert controller.get_input_port_estimated_state().size() == 4
    assert controller.get_input_port_reference_preview().size() == 6 * 5
    assert controller.get_output_port_control().size() == 2
    assert controller.get_output_port_solver_statistics().size() == len(STAT_NAMES)
    context = controller.CreateDefaultContext()
    np.testing.assert_array_equal(controller.get_output_port_control().Eval(context), 0.0)
    with pytest.raises(ValueError, match="horizon"):
        NmpcController(config, backend=CasadiBackend(NmpcConfig(horizon=3)))


# --- Closed loops on the Lagrangian plant -----------------------------------------------


@dataclasses.dataclass
class ClosedLoopLogs:
    times: np.ndarray  # s, at the log period
    q: np.ndarray  # (n, 2) rad, plant
    q_ref: np.ndarray  # (n, 2) rad
    x: np.ndarray  # (n, 4) plant state
    torque: np.ndarray  # (n, 2) N·m, the controller's output
    stats: np.ndarray  # (samples, len(STAT_NAMES)), one row per update


def run_closed_loop(config, duration, *, log_period=None, reference=Sinusoid()):
    """Plant + NMPC + reference for ``duration`` s; logs at ``log_period`` (default dt)."""
    log_period = config.dt if log_period is None else log_period
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    controller = builder.AddSystem(NmpcController(config))
    source = builder.AddSystem(
        ReferenceSource(reference, horizon_steps=config.horizon, step=config.h)
    )
    builder.Connect(arm.get_output_port(0), controller.get_input_port_estimated_state())
    builder.Connect(source.get_output_port_preview(), controller.get_input_port_reference_preview())
    builder.Connect(controller.get_output_port_control(), arm.get_input_port(0))
    loggers = {}
    for name, port, period in [
        ("x", arm.get_output_port(0), log_period),
        ("ref", source.get_output_port_desired_state(), log_period),
        ("torque", controller.get_output_port_control(), log_period),
        ("stats", controller.get_output_port_solver_statistics(), config.dt),
    ]:
        loggers[name] = builder.AddSystem(VectorLogSink(port.size(), period))
        builder.Connect(port, loggers[name].get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.AdvanceTo(duration)
    context = simulator.get_context()
    logs = {name: logger.FindLog(context) for name, logger in loggers.items()}
    x = logs["x"].data().T
    return ClosedLoopLogs(
        times=logs["x"].sample_times(),
        q=x[:, :2],
        q_ref=logs["ref"].data().T[:, :2],
        x=x,
        torque=logs["torque"].data().T,
        # A log at k·dt sees the statistics of the update at (k-1)·dt (published
        # before that instant's update): drop the initial row.
        stats=logs["stats"].data().T[1:],
    )


def test_output_is_held_between_samples_and_is_the_ocp_answer():
    config, substeps = NmpcConfig(dt=0.1), 4
    logs = run_closed_loop(config, 1.0, log_period=config.dt / substeps)
    # Sample j is at j·dt/4; a log at k·dt is published before that instant's update,
    # so samples 4m+1 .. 4m+4 all show the torque computed at m·dt.
    held = logs.torque[1:].reshape(-1, substeps, 2)
    np.testing.assert_array_equal(held, np.repeat(held[:, :1], substeps, axis=1))
    assert np.all(np.any(held[1:, 0] != held[:-1, 0], axis=1))  # and changes at every k·dt
    # Each held torque is the OCP's answer for the state measured at m·dt (a fresh
    # cold solve; warm and cold agree to the solver tolerance).
    backend = CasadiBackend(config)
    for m in (0, 3, 7):
        x_hat = logs.x[substeps * m]
        problem = ocp.make_problem(x_hat, preview_at(Sinusoid(), m * config.dt, config), config)
        np.testing.assert_allclose(held[m, 0], backend.solve(problem).u0, atol=1e-5)


def test_simulating_twice_gives_the_same_torques():
    config = NmpcConfig(dt=0.1)
    first = run_closed_loop(config, 1.0)
    second = run_closed_loop(config, 1.0)
    np.testing.assert_array_equal(first.torque, second.torque)


@pytest.mark.slow
def test_warm_start_lowers_mean_iterations():
    iterations = {}
    for warm_start in (True, False):
        config = NmpcConfig(dt=0.1, warm_start=warm_start)
        logs = run_closed_loop(config, 5.0)
        assert np.all(logs.stats[:, STAT_INDEX["success"]] == 1.0)
        iterations[warm_start] = logs.stats[1:, STAT_INDEX["iterations"]].mean()
    # Measured: about 3.1 warm against 5.5 cold iterations per solve.
    assert iterations[True] < iterations[False] - 1.0, iterations


def tracking_error(logs):
    """Mean |q − q_ref| per joint, rad."""
    return np.mean(np.abs(logs.q - logs.q_ref), axis=0)


@pytest.mark.slow
@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_default_nmpc_tracks_the_default_sinusoid(dt):
    config = NmpcConfig(dt=dt)
    logs = run_closed_loop(config, 5.0, log_period=0.01)
    assert np.all(logs.stats[:, STAT_INDEX["failures"]] == 0.0)
    assert logs.stats.shape[0] == round(5.0 / dt)
    assert np.max(np.abs(logs.torque)) <= np.max(config.torque_limit)
    # Measured: about (0.0022, 0.0009) rad at dt = 0.01 and (0.0025, 0.0012) at dt = 0.1.
    assert np.all(tracking_error(logs) < 0.02), tracking_error(logs)


@pytest.mark.slow
def test_literal_paper_variant_at_dt_001_lets_the_arm_fall():
    """u_ref = 0 and Q_N = Q with h = 0.01 s: the 0.05 s horizon cannot see the fall.

    Measured over 5 s on the default sinusoid: mean errors of 1.35 and 0.48 rad;
    from t = 2.4 s the arm swings past the angle bounds and 100 of the 500 OCPs
    are infeasible (fallback torques). With h = 0.1 s the same literal cost holds
    the arm (0.0144 and 0.0061 rad, against 0.0025 and 0.0012 with the defaults).
    """
    config = NmpcConfig(dt=0.01, terminal_cost="stage", torque_reference="zero")
    logs = run_closed_loop(config, 5.0, log_period=0.01)
    assert np.max(np.abs(logs.torque)) <= np.max(config.torque_limit)
    assert np.all(np.isfinite(logs.torque))
    assert np.max(tracking_error(logs)) > 0.5, tracking_error(logs)
