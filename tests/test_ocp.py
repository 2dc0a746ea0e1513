"""Tests of the backend-neutral OCP pieces: config, problem, Q_N, references, shift."""

import dataclasses
import math

import numpy as np
import pytest

from drake_arm import dynamics
from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers import ocp
from drake_arm.controllers.ocp import NmpcConfig, OcpProblem, OcpSolution
from drake_arm.params import ArmParams
from drake_arm.references import Sinusoid
from tests.conftest import preview_at


def test_config_defaults_are_table_1():
    config = NmpcConfig()
    assert config.horizon == 5 and config.dt == 0.1 and config.h == 0.1
    assert config.Q == (55.0, 55.0, 0.1, 0.1) and config.R == (1e-3, 1e-3)
    assert config.position_lower == (-math.pi, -math.pi)
    assert config.position_upper == (math.pi, math.pi)
    assert (config.velocity_limit, config.torque_limit) == ((10, 10), (20, 20))
    assert config.preview_size == 36


def test_config_prediction_step_resolves_h():
    assert NmpcConfig(dt=0.01).h == 0.01
    assert NmpcConfig(dt=0.01, prediction_step=0.1).h == 0.1


def test_config_accepts_lists_and_stores_tuples():
    config = NmpcConfig(Q=[1, 2, 3, 0], R=[1, 2])
    assert config.Q == (1.0, 2.0, 3.0, 0.0) and config.R == (1.0, 2.0)
    hash(config)  # frozen and hashable


@pytest.mark.parametrize(
    "field, value",
    [
        ("horizon", 0),
        ("horizon", 2.0),
        ("horizon", True),
        ("dt", 0.0),
        ("dt", math.nan),
        ("prediction_step", -0.1),
        ("Q", (1, 1, 1)),
        ("Q", (1, 1, -1, 1)),
        ("Q", (1, 1, math.inf, 1)),
        ("R", (1e-3, 0.0)),
        ("R", 1e-3),
        ("terminal_cost", "riccati"),
        ("torque_reference", "gravity"),
        ("position_upper", -4.0),
        ("velocity_limit", math.inf),
        ("torque_limit", -20.0),
        ("terminal_pose", (0.0, math.nan)),
        ("backend", "acados"),
        ("max_iter", 0),
        ("tolerance", 0.0),
        ("warm_start", 1),
    ],
)
def test_config_rejects_bad_values_naming_field_and_value(field, value):
    with pytest.raises(ValueError, match=f"NmpcConfig.{field} = ") as error:
        NmpcConfig(**{field: value})
    assert repr(value) in str(error.value)


def test_make_backend_unknown_name_is_a_clear_error():
    # NmpcConfig already refuses it; make_backend must also refuse a bypassed config.
    config = NmpcConfig()
    object.__setattr__(config, "backend", "acados")
    with pytest.raises(ValueError, match="unknown NMPC backend 'acados'"):
        ocp.make_backend(config)


def test_problem_checks_shapes_and_finiteness():
    N = 3
    good = dict(x0=np.zeros(4), x_ref=np.zeros((N + 1, 4)), u_ref=np.zeros((N, 2)))
    problem = OcpProblem(**good)
    assert problem.horizon == N
    with pytest.raises(ValueError):
        problem.x0[0] = 1.0  # read-only
    with pytest.raises(ValueError, match="u_ref has shape"):
        OcpProblem(**{**good, "u_ref": np.zeros((N + 1, 2))})
    with pytest.raises(ValueError, match="x0 has shape"):
        OcpProblem(**{**good, "x0": np.zeros(2)})
    with pytest.raises(ValueError, match="non-finite"):
        OcpProblem(**{**good, "x0": [0, np.nan, 0, 0]})


def test_linearize_rk4_matches_central_differences(rng):
    config, params = NmpcConfig(), ArmParams(M1=1.3, L2=0.8)
    x, u = rng.uniform(-1, 1, 4), rng.uniform(-5, 5, 2)
    A, B = ocp.linearize_rk4(config, EquationsArmModel(params), x, u)
    eps = 1e-6

    def f(x_, u_):
        return dynamics.rk4_step(x_, u_, config.h, params)

    A_fd = np.column_stack([(f(x + e, u) - f(x - e, u)) / (2 * eps) for e in eps * np.eye(4)])
    B_fd = np.column_stack([(f(x, u + e) - f(x, u - e)) / (2 * eps) for e in eps * np.eye(2)])
    # Central differences: error O(eps²·f''') plus round-off O(1e-16/eps) ≈ 1e-9.
    np.testing.assert_allclose(A, A_fd, atol=1e-7)
    np.testing.assert_allclose(B, B_fd, atol=1e-7)


@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_lqr_terminal_weight_solves_the_dare(dt):
    config = NmpcConfig(dt=dt)
    P = ocp.terminal_weight(config)
    A, B = ocp.linearize_rk4(config, EquationsArmModel(), np.zeros(4), np.zeros(2))
    Q, R = np.diag(config.Q), np.diag(config.R)
    # Independent oracle: the Riccati identity, written out with numpy.
    gain = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    residual = A.T @ P @ A - A.T @ P @ B @ gain + Q - P
    assert np.max(np.abs(residual)) <= 1e-8 * np.max(np.abs(P))
    assert np.all(np.linalg.eigvalsh(P - Q) >= -1e-9)  # cost-to-go ≥ one stage
    assert np.max(np.abs(np.linalg.eigvals(A - B @ gain))) < 1  # the LQR stabilises upright


def test_stage_terminal_weight_is_q():
    config = NmpcConfig(terminal_cost="stage")
    np.testing.assert_array_equal(ocp.terminal_weight(config), np.diag(config.Q))


def test_rest_point_holds_the_arm():
    params = ArmParams()
    x_rest, u_rest = ocp.rest_point((0.3, -0.5), EquationsArmModel(params))
    xdot = dynamics.forward_dynamics(x_rest, u_rest, params)
    np.testing.assert_allclose(xdot, 0.0, atol=1e-12)


def test_feedforward_reference_is_inverse_dynamics_per_node():
    config, params = NmpcConfig(dt=0.05, prediction_step=0.1), ArmParams()
    reference = Sinusoid()
    x_ref, u_ref = ocp.reference_from_preview(
        preview_at(reference, 1.7, config), config, EquationsArmModel(params)
    )
    assert x_ref.shape == (6, 4) and u_ref.shape == (5, 2)
    for k in range(config.horizon + 1):
        q, v, vdot = reference.evaluate(1.7 + k * config.h)
        np.testing.assert_allclose(x_ref[k], np.concatenate([q, v]), atol=1e-14)
        if k < config.horizon:
            # Oracle: the node's torque makes forward dynamics reproduce v̇_ref.
            accel = dynamics.forward_dynamics(x_ref[k], u_ref[k], params)[2:]
            np.testing.assert_allclose(accel, vdot, atol=1e-10)


def test_feedforward_reference_is_clipped_and_zero_variant_is_zero():
    config = NmpcConfig(torque_limit=5.0)
    reference = Sinusoid(offset=(1.2, 0.0), amplitude=(0.1, 0.1))  # needs ~25 N·m at joint 1
    preview = preview_at(reference, 0.0, config)
    _, u_ref = ocp.reference_from_preview(preview, config)
    assert np.max(np.abs(u_ref)) == 5.0
    _, u_zero = ocp.reference_from_preview(
        preview, dataclasses.replace(config, torque_reference="zero")
    )
    np.testing.assert_array_equal(u_zero, 0.0)
    with pytest.raises(ValueError, match="expected 3n·\\(N \\+ 1\\) = 36"):
        ocp.reference_from_preview(preview[:-6], config)


def _solution(rng, N=4):
    U, X = rng.normal(size=(N, 2)), rng.normal(size=(N + 1, 4))
    return OcpSolution(
        u0=U[0], U=U, X=X, cost=1.0, success=True, status="ok", iterations=3, solve_time=0.0
    )


def test_shift_solution_advances_one_node(rng):
    params, h = ArmParams(), 0.05
    solution = _solution(rng)
    X_before = solution.X.copy()
    x0 = rng.normal(size=4)

    def step(x, u):
        return dynamics.rk4_step(x, u, h, params)

    shifted = ocp.shift_solution(solution, x0=x0, step=step)
    np.testing.assert_array_equal(shifted.U[:-1], solution.U[1:])
    np.testing.assert_array_equal(shifted.U[-1], solution.U[-1])
    np.testing.assert_array_equal(shifted.u0, solution.U[1])
    np.testing.assert_array_equal(shifted.X[0], x0)
    np.testing.assert_array_equal(shifted.X[1:-1], solution.X[2:])
    np.testing.assert_allclose(shifted.X[-1], step(solution.X[-1], solution.U[-1]))
    np.testing.assert_array_equal(solution.X, X_before)  # the input is not modified
    held = ocp.shift_solution(solution)
    np.testing.assert_array_equal(held.X[-1], solution.X[-1])
    np.testing.assert_array_equal(held.X[0], solution.X[1])


def test_plan_cost_matches_the_written_out_sum(rng):
    N = 4
    problem = OcpProblem(
        x0=np.zeros(4), x_ref=rng.normal(size=(N + 1, 4)), u_ref=rng.normal(size=(N, 2))
    )
    X, U = rng.normal(size=(N + 1, 4)), rng.normal(size=(N, 2))
    Q, R = np.array([1.0, 2, 3, 4]), np.array([0.5, 0.25])
    Q_N = np.diag([5.0, 6, 7, 8]) + 0.1
    expected = sum(
        np.sum(Q * (X[k] - problem.x_ref[k]) ** 2) + np.sum(R * (U[k] - problem.u_ref[k]) ** 2)
        for k in range(N)
    ) + (X[N] - problem.x_ref[N]) @ Q_N @ (X[N] - problem.x_ref[N])
    assert ocp.plan_cost(problem, X, U, Q, R, Q_N) == pytest.approx(expected, rel=1e-13)


def test_presets_are_the_paper_tables():
    assert ocp.nmpc_preset("table1") == NmpcConfig(dt=0.1)
    config = ocp.nmpc_preset("table2_dt0.01")
    assert config.dt == 0.01 and config.Q == (500, 55, 0.1, 0.1) and config.R == (1e-3, 1e-4)
    assert ocp.nmpc_preset("table2_dt0.1", horizon=8).horizon == 8
    for name in ocp.NMPC_PRESETS:
        assert np.all(np.isfinite(ocp.terminal_weight(ocp.nmpc_preset(name))))
    with pytest.raises(ValueError, match="unknown NMPC preset 'table3'"):
        ocp.nmpc_preset("table3")


class _EchoBackend(ocp.OcpBackend):
    """A minimal backend: returns the reference as its plan."""

    def solve(self, problem, warm_start=None):
        return OcpSolution(
            u0=problem.u_ref[0],
            U=problem.u_ref,
            X=problem.x_ref,
            cost=self.plan_cost(problem, problem.x_ref, problem.u_ref),
            success=True,
            status="echo",
            iterations=0,
            solve_time=0.0,
        )


def test_backend_base_class_provides_q_n_cost_and_shift(rng):
    with pytest.raises(TypeError):
        ocp.OcpBackend(NmpcConfig())  # abstract
    with pytest.raises(TypeError, match="config must be an NmpcConfig"):
        _EchoBackend({"horizon": 5})
    config = NmpcConfig(horizon=3)
    backend = _EchoBackend(config)
    np.testing.assert_array_equal(backend.terminal_weight, ocp.terminal_weight(config))
    problem = OcpProblem(x0=np.zeros(4), x_ref=rng.normal(size=(4, 4)), u_ref=np.ones((3, 2)))
    solution = backend.solve(problem)
    assert solution.cost == 0.0
    dx = problem.x_ref  # the cost of X = 0
    expected = np.sum(np.array(config.Q) * dx[:-1] ** 2) + dx[-1] @ backend.terminal_weight @ dx[-1]
    assert backend.plan_cost(problem, np.zeros((4, 4)), problem.u_ref) == pytest.approx(expected)
    shifted = backend.shift(solution, x0=np.ones(4))
    np.testing.assert_allclose(
        shifted.X[-1], dynamics.rk4_step(problem.x_ref[-1], np.ones(2), config.h)
    )
    with pytest.raises(ValueError):
        solution.U[0, 0] = 1.0  # solutions are read-only values


@pytest.mark.parametrize("torque_reference", ["feedforward", "zero"])
def test_checked_problem_equals_check_then_make(rng, torque_reference):
    # The NMPC's one-pass path against the two public steps it fuses.
    config = ocp.NmpcConfig(
        torque_reference=torque_reference, position_lower=-1.0, position_upper=1.0
    )
    for t in rng.uniform(0, 20, size=10):
        reference = Sinusoid(amplitude=rng.uniform(0.2, 1.5, 2), frequency=rng.uniform(0.5, 3, 2))
        preview = preview_at(reference, t, config)
        x0 = rng.uniform(-1, 1, 4)
        problem, report = ocp.make_checked_problem(x0, preview, config)
        clipped, expected_report = ocp.check_reference(preview, config)
        expected = ocp.make_problem(x0, clipped, config)
        assert report == expected_report
        np.testing.assert_array_equal(problem.x_ref, expected.x_ref)
        np.testing.assert_array_equal(problem.u_ref, expected.u_ref)
    nan_preview = np.full(config.preview_size, np.nan)
    assert ocp.make_checked_problem(np.zeros(4), nan_preview, config) == (
        None,
        ocp.check_reference(nan_preview, config)[1],
    )


def test_numpy_integers_are_integers():
    config = NmpcConfig(horizon=np.int64(7), max_iter=np.int32(50))
    assert config.horizon == 7 and type(config.horizon) is int
    assert config.max_iter == 50 and type(config.max_iter) is int
