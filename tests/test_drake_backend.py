"""Tests of the Drake MathematicalProgram backend, against the CasADi/IPOPT backend.

Oracle: two independent transcriptions and solvers of the same OCP (CasADi's
exact-Hessian IPOPT and Drake's SNOPT/IPOPT with the defects as a Python
constraint, CasADi-differentiated or AutoDiffXd, or as symbolic RK4 slopes)
must find the same optimum. Both run with a tight tolerance (TIGHT) so that
their difference is far below the tolerances asserted: u0 1e-4 N·m, cost 1e-6
relative, planned states 1e-5, closed-loop angles 1e-4 rad. Also checked:
the RK4 defects and bounds of the Drake plan themselves, the active torque
bounds, the failure statuses, and that solving does not grow the program.
"""

import dataclasses

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import VectorLogSink

from drake_arm import dynamics
from drake_arm.controllers import ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.drake_backend import DrakeBackend
from drake_arm.controllers.nmpc import STAT_INDEX, NmpcController, status_code
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.params import ArmParams
from drake_arm.plant import TwoLinkArm
from drake_arm.references import ReferenceSource, Sinusoid
from tests.conftest import preview_at, random_states

# Both solvers converge well below the asserted agreement with this tolerance
# (measured over the random problems: u0 within 9e-6 N·m, states within 4e-7,
# costs within 2e-11 relative). The default 1e-8 is not enough at dt = 0.01 s:
# SNOPT's optimality tolerance is relative to the multipliers and the torques
# barely move the states over 0.01 s, so u0 was 3e-4 N·m off there. At 1e-10
# SNOPT sometimes stops with "current point cannot be improved".
TIGHT = dict(tolerance=1e-9, max_iter=500)


def random_problems(config, rng, count):
    """``count`` problems: states and sinusoidal references inside the bounds."""
    problems = []
    for x0 in random_states(rng, count, angle=1.0, speed=3.0):
        reference = Sinusoid(
            offset=rng.uniform(-0.5, 0.5, 2),
            amplitude=rng.uniform(0.0, 0.4, 2),
            phase=rng.uniform(0.0, 2 * np.pi, 2),
        )
        preview = preview_at(reference, rng.uniform(0.0, 10.0), config)
        problems.append(ocp.make_problem(x0, preview, config))
    return problems


def assert_solutions_agree(drake, casadi):
    assert casadi.success, casadi.status
    assert drake.success, drake.status
    assert drake.status == "kSolutionFound"
    np.testing.assert_allclose(drake.u0, casadi.u0, rtol=0, atol=1e-4)
    assert drake.cost == pytest.approx(casadi.cost, rel=1e-6)
    np.testing.assert_allclose(drake.X, casadi.X, rtol=0, atol=1e-5)


def assert_feasible(config, problem, solution, tolerance=1e-7):
    """The plan starts at x̂, obeys the RK4 model and the bounds (to ``tolerance``)."""
    X, U = solution.X, solution.U
    np.testing.assert_allclose(X[0], problem.x0, rtol=0, atol=tolerance)
    for k in range(config.horizon):
        defect = X[k + 1] - dynamics.rk4_step(X[k], U[k], config.h, ArmParams())
        assert np.max(np.abs(defect)) <= tolerance
    x_min, x_max = config.state_bounds()
    assert np.all(X[1:] >= x_min - tolerance) and np.all(X[1:] <= x_max + tolerance)
    assert np.all(np.abs(U) <= np.array(config.torque_limit) + tolerance)
    assert np.all(np.abs(solution.u0) <= np.array(config.torque_limit))


def test_make_backend_builds_the_drake_backend():
    backend = ocp.make_backend(NmpcConfig(horizon=3, backend="drake"))
    assert isinstance(backend, DrakeBackend)


def test_unknown_solver_and_gradients_are_clear_errors():
    with pytest.raises(ValueError, match="solver = 'gurobi'"):
        DrakeBackend(NmpcConfig(), solver="gurobi")
    with pytest.raises(ValueError, match="gradients = 'numeric'"):
        DrakeBackend(NmpcConfig(), gradients="numeric")


@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_random_problems_agree_with_casadi(dt, rng):
    config = NmpcConfig(dt=dt, **TIGHT)
    drake, casadi = DrakeBackend(config), CasadiBackend(config)
    program = drake.program
    size = (program.num_vars(), len(program.GetAllConstraints()), len(program.GetAllCosts()))
    for problem in random_problems(config, rng, 20):
        expected = casadi.solve(problem)
        solution = drake.solve(problem)
        assert_solutions_agree(solution, expected)
        assert_feasible(config, problem, solution)
        assert solution.cost == pytest.approx(
            drake.plan_cost(problem, solution.X, solution.U), rel=1e-12
        )
        assert solution.iterations > 0 and solution.solve_time > 0
    # Built once: solving only updated coefficients, bounds and the guess.
    assert (
        program.num_vars(),
        len(program.GetAllConstraints()),
        len(program.GetAllCosts()),
    ) == size


def test_warm_started_solve_agrees_with_casadi(rng):
    config = NmpcConfig(dt=0.1, **TIGHT)
    drake, casadi = DrakeBackend(config), CasadiBackend(config)
    reference = Sinusoid()
    x0 = np.array([0.3, -0.2, 1.0, -1.0])
    problem = ocp.make_problem(x0, preview_at(reference, 0.0, config), config)
    first = casadi.solve(problem)
    next_problem = ocp.make_problem(first.X[1], preview_at(reference, config.h, config), config)
    assert_solutions_agree(
        drake.solve(next_problem, drake.shift(first, first.X[1])),
        casadi.solve(next_problem, casadi.shift(first, first.X[1])),
    )


def test_active_torque_bounds_agree_with_casadi():
    # Hanging 1.2 rad off upright, 2 rad/s further away, reference upright: the
    # torques must saturate at the start of the horizon.
    config = NmpcConfig(dt=0.1, **TIGHT)
    x0 = np.array([1.2, -0.6, 2.0, -1.0])
    problem = ocp.make_problem(x0, preview_at(Sinusoid(amplitude=0.0), 0.0, config), config)
    expected = CasadiBackend(config).solve(problem)
    solution = DrakeBackend(config).solve(problem)
    assert_solutions_agree(solution, expected)
    assert_feasible(config, problem, solution)

    def active_set(U):
        # Multipliers of size 1e2 make a bound either clearly active or clearly not:
        # 1e-6 N·m separates the two for both solvers.
        return np.sign(U) * (np.abs(U) >= np.array(config.torque_limit) - 1e-6)

    active = active_set(solution.U)
    assert np.count_nonzero(active) >= 2  # the test has teeth
    np.testing.assert_array_equal(active, active_set(expected.U))


@pytest.mark.parametrize(
    "solver, gradients, count",
    [("ipopt", "casadi", 3), ("snopt", "autodiff", 3), ("snopt", "symbolic", 2)],
)
def test_other_solvers_and_gradient_paths_agree_with_casadi(solver, gradients, count, rng):
    # Drake's IPOPT uses a limited-memory Hessian: give it room to converge tightly.
    config = NmpcConfig(dt=0.1, tolerance=1e-9, max_iter=3000)
    drake = DrakeBackend(config, solver=solver, gradients=gradients)
    casadi = CasadiBackend(config)
    for problem in random_problems(config, rng, count):
        solution = drake.solve(problem)
        assert_solutions_agree(solution, casadi.solve(problem))
        assert_feasible(config, problem, solution, tolerance=1e-6)


# --- Forced failures: same handling as the CasADi backend -------------------------------


def test_iteration_limit_is_reported_as_failure():
    config = NmpcConfig(max_iter=1, backend="drake")
    x0 = np.array([0.5, -0.5, 2.0, -2.0])
    solution = DrakeBackend(config).solve(
        ocp.make_problem(x0, preview_at(Sinusoid(), 0.3, config), config)
    )
    assert not solution.success
    assert solution.status == "kIterationLimit"
    assert np.all(np.isfinite(solution.u0))
    assert np.all(np.abs(solution.u0) <= np.array(config.torque_limit))


@pytest.mark.parametrize("solver", ["snopt", "ipopt"])
def test_infeasible_problem_is_reported_as_failure(solver):
    # Joint speeds of 5 rad/s cannot drop below 0.5 rad/s within one 0.1 s step at 20 N·m.
    config = NmpcConfig(velocity_limit=0.5, backend="drake")
    x0 = np.array([0.0, 0.0, 5.0, 5.0])
    solution = DrakeBackend(config, solver=solver).solve(
        ocp.make_problem(x0, preview_at(Sinusoid(), 0.0, config), config)
    )
    assert not solution.success
    assert solution.status != "kSolutionFound"
    assert np.all(np.isfinite(solution.u0))
    assert np.all(np.abs(solution.u0) <= np.array(config.torque_limit))


# --- Closed loops: the two backends drive the arm along the same path -------------------


def closed_loop(config, duration):
    """(sample times, plant states at k·dt, statistics rows) for Sinusoid tracking."""
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    controller = builder.AddSystem(NmpcController(config))
    source = builder.AddSystem(
        ReferenceSource(Sinusoid(), horizon_steps=config.horizon, step=config.h)
    )
    builder.Connect(arm.get_output_port(0), controller.get_input_port_estimated_state())
    builder.Connect(source.get_output_port_preview(), controller.get_input_port_reference_preview())
    builder.Connect(controller.get_output_port_control(), arm.get_input_port(0))
    loggers = []
    for port in (arm.get_output_port(0), controller.get_output_port_solver_statistics()):
        loggers.append(builder.AddSystem(VectorLogSink(port.size(), config.dt)))
        builder.Connect(port, loggers[-1].get_input_port())
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    arm.GetMyMutableContextFromRoot(context).SetContinuousState([0.3, -0.2, 0.0, 0.0])
    simulator = Simulator(diagram, context)
    simulator.AdvanceTo(duration)
    x_log, stats_log = (logger.FindLog(simulator.get_context()) for logger in loggers)
    return x_log.sample_times(), x_log.data().T, stats_log.data().T[1:]


@pytest.mark.slow
@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_closed_loops_agree_with_casadi(dt):
    # The default tolerance: the controller as shipped. (Measured: the angles agree
    # to 1e-7 rad; TIGHT made SNOPT stop a few warm starts with "current point
    # cannot be improved", i.e. fall back, which still agreed to 2e-6 rad.)
    config = NmpcConfig(dt=dt)
    times, x_casadi, stats_casadi = closed_loop(config, 2.0)
    times_drake, x_drake, stats_drake = closed_loop(
        dataclasses.replace(config, backend="drake"), 2.0
    )
    np.testing.assert_array_equal(times_drake, times)
    assert times.size >= round(2.0 / dt)
    for stats, status in ((stats_casadi, "Solve_Succeeded"), (stats_drake, "kSolutionFound")):
        assert stats[-1, STAT_INDEX["failures"]] == 0
        assert np.all(stats[:, STAT_INDEX["success"]] == 1.0)
        assert np.all(stats[:, STAT_INDEX["status"]] == status_code(status))
        assert np.all(stats[:, STAT_INDEX["iterations"]] > 0)
    np.testing.assert_allclose(x_drake[:, :2], x_casadi[:, :2], rtol=0, atol=1e-4)
