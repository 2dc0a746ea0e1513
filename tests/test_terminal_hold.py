"""The terminal hold (NmpcConfig.terminal_hold) and the NMPC's default guards."""

import dataclasses

import casadi as ca
import numpy as np
import pytest

from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions
from drake_arm.controllers.ocp import HOLD_VELOCITY_MARGIN, NmpcConfig, make_checked_problem
from drake_arm.params import ArmParams
from drake_arm.references import Sinusoid
from drake_arm.scenario import SAFE_GOVERNOR, SAFE_HOLD, NmpcSpec
from tests.conftest import preview_at

MODEL = EquationsArmModel()
BETA = 0.9


def _hand_holding_torque(q):
    """The paper's point-mass arm at rest (θ = 0 upright): τ = ∂V/∂θ of
    V = M1·g·L1·cos θ1 + M2·g·(L1·cos θ1 + L2·cos(θ1 + θ2)), by hand."""
    p = ArmParams()
    s12 = ca.sin(q[0] + q[1])
    return ca.vertcat(
        -(p.M1 + p.M2) * p.g * p.L1 * ca.sin(q[0]) - p.M2 * p.g * p.L2 * s12,
        -p.M2 * p.g * p.L2 * s12,
    )


def _large_problem(config, t=0.6, x0=None):
    """The 1.5 rad reference's OCP at time t (it needs more than 20 N·m there)."""
    reference = Sinusoid(amplitude=(1.5, 1.5))
    preview = preview_at(reference, t, config)
    x0 = np.asarray(reference.evaluate(t)[0].tolist() + [0.0, 0.0]) if x0 is None else x0
    return make_checked_problem(x0, preview, config, MODEL)


def test_the_hand_holding_torque_is_the_models():
    for q in ([0.7, -0.4], [1.5, 0.0], [-2.0, 1.0]):
        expected = np.asarray(ca.evalf(_hand_holding_torque(ca.DM(q)))).ravel()
        np.testing.assert_allclose(MODEL.gravity_torque(q), expected, rtol=1e-12, atol=1e-12)


def test_a_hold_sample_equals_the_hard_constrained_ocp_built_by_hand():
    """The soft hold (exact L1 penalty, holding torque u_h by the model's forward
    dynamics) has the optimum of the OCP with the hard conditions v_N = 0 and
    |τ_hold(q_N)| <= β·τ_max, τ_hold the hand-derived gravity torque, solved apart."""
    config = NmpcConfig(terminal_hold=BETA)
    problem, report = _large_problem(config)
    assert report.unfollowable and problem.hold
    backend = CasadiBackend(config, MODEL)
    solution = backend.solve(problem)
    assert solution.success, solution.status

    t = backend.transcription
    nlp, n, N = t.nlp, 2, config.horizon
    q_N = nlp["x"][N * 4 : N * 4 + n]
    v_N = nlp["x"][N * 4 + n : N * 4 + 2 * n]
    hard = {**nlp, "g": ca.vertcat(nlp["g"], v_N, _hand_holding_torque(q_N))}
    lower, upper = t.lower.copy(), t.upper.copy()
    for k in range(1, N + 1):  # the same velocity back-off as the hold's
        lower[k * 4 + n : (k + 1) * 4] *= HOLD_VELOCITY_MARGIN
        upper[k * 4 + n : (k + 1) * 4] *= HOLD_VELOCITY_MARGIN
    limit = BETA * np.array(config.torque_limit)
    solver = ca.nlpsol("hard", "ipopt", hard, {"print_time": False, "ipopt": {
        "print_level": 0, "sb": "yes", "tol": 1e-10, "bound_relax_factor": 0.0}})
    result = solver(
        x0=t.pack(problem.x_ref, problem.u_ref),
        p=t.parameters(problem),
        lbx=lower,
        ubx=upper,
        lbg=np.concatenate([np.zeros(t.num_g + n), -limit]),
        ubg=np.concatenate([np.zeros(t.num_g + n), limit]),
    )
    assert solver.stats()["success"]
    X_hard, U_hard = t.unpack(np.asarray(result["x"]).ravel())
    np.testing.assert_allclose(solution.U, U_hard, atol=1e-5)
    np.testing.assert_allclose(solution.X, X_hard, atol=1e-6)
    # The plan ends at rest at a pose the limits hold with margin (the model's torque).
    np.testing.assert_allclose(solution.X[-1, n:], 0.0, atol=1e-7)
    assert np.all(np.abs(MODEL.gravity_torque(solution.X[-1, :n])) <= limit + 1e-6)
    # Without the hold the same OCP's plan ends where the limits cannot hold the arm.
    free = CasadiBackend(NmpcConfig(), MODEL).solve(dataclasses.replace(problem, hold=False))
    assert np.max(np.abs(MODEL.gravity_torque(free.X[-1, :n])) - limit) > 1.0


def test_a_followable_sample_is_solved_as_without_the_hold_bit_for_bit():
    plain_config = NmpcConfig()
    config = NmpcConfig(terminal_hold=BETA)
    small = Sinusoid(amplitude=(0.4, 0.3))
    preview = preview_at(small, 1.3, config)
    x0 = np.array([0.1, -0.05, 0.2, 0.0])
    problem, report = make_checked_problem(x0, preview, config, MODEL)
    plain_problem, _ = make_checked_problem(x0, preview, plain_config, MODEL)
    assert not report.unfollowable and not problem.hold
    first = CasadiBackend(config, MODEL).solve(problem)
    second = CasadiBackend(plain_config, MODEL).solve(plain_problem)
    np.testing.assert_array_equal(first.U, second.U)
    np.testing.assert_array_equal(first.X, second.X)
    assert first.cost == second.cost


def test_the_fast_backend_can_hand_hold_samples_to_its_ipopt():
    config = NmpcConfig(terminal_hold=BETA, backend="fast")
    problem, _ = _large_problem(config)
    fast = SqpBackend(config, MODEL, options=SqpOptions(hold_solver="ipopt")).solve(problem)
    ipopt = CasadiBackend(config, MODEL).solve(problem)
    assert fast.fast_status == "Terminal_Hold" and not fast.fallback
    np.testing.assert_array_equal(fast.U, ipopt.U)


@pytest.mark.parametrize("t", [0.6, 0.8, 1.0])
def test_the_fast_backends_hold_sqp_reaches_ipopts_hold_optimum(t):
    config = NmpcConfig(terminal_hold=BETA, backend="fast")
    problem, _ = _large_problem(config, t=t)
    fast = SqpBackend(config, MODEL).solve(problem)
    ipopt = CasadiBackend(config, MODEL).solve(problem)
    assert ipopt.success and fast.success and not fast.fallback, fast.fast_status
    assert fast.status == "Solve_Succeeded"
    # Both to 1e-8 in their own KKT measures; IPOPT stops inside the bounds (as in
    # test_fast_backend's comparison): 1e-5 N·m.
    np.testing.assert_allclose(fast.U, ipopt.U, rtol=0, atol=1e-5)
    np.testing.assert_allclose(fast.X, ipopt.X, rtol=0, atol=1e-6)
    # The plan ends at rest where the limits hold it (the model's own gravity torque).
    n = config.nu
    assert np.max(np.abs(fast.X[-1, n:])) <= 1e-6
    assert np.all(np.abs(MODEL.gravity_torque(fast.X[-1, :n])) <= BETA * 20.0 + 1e-6)
    # Its multipliers are the hold's, apart, as IPOPT's.
    data, expected = fast.warm_start_data, ipopt.warm_start_data
    assert data.hold_x.shape == expected.hold_x.shape
    assert data.hold_g.shape == expected.hold_g.shape


def test_the_compiled_backend_solves_hold_samples_with_the_hold_sqp():
    from drake_arm.controllers.compiled_backend import CompiledBackend, CompiledOptions

    config = NmpcConfig(terminal_hold=BETA, backend="compiled")
    problem, _ = _large_problem(config)
    ipopt = CasadiBackend(config, MODEL).solve(problem)
    compiled = CompiledBackend(config, MODEL).solve(problem)
    fast = SqpBackend(dataclasses.replace(config, backend="fast"), MODEL).solve(problem)
    assert compiled.success and not compiled.fallback, compiled.fast_status
    np.testing.assert_allclose(compiled.U, ipopt.U, rtol=0, atol=1e-5)
    np.testing.assert_array_equal(compiled.U, fast.U)  # the same SQP from the same guess
    by_ipopt = CompiledBackend(config, MODEL, options=CompiledOptions(hold_solver="ipopt"))
    answer = by_ipopt.solve(problem)
    assert answer.fast_status == "Terminal_Hold"
    np.testing.assert_array_equal(answer.U, ipopt.U)


def test_the_hold_sqp_warm_starts_from_the_shifted_hold():
    config = NmpcConfig(terminal_hold=BETA, backend="fast")
    backend = SqpBackend(config, MODEL)
    problem, _ = _large_problem(config)
    solution = backend.solve(problem)
    later, _ = _large_problem(config, t=0.6 + config.h, x0=solution.X[1])
    warm = backend.solve(later, backend.shift(solution, later.x0))
    cold = backend.solve(later)
    assert warm.success and cold.success and not (warm.fallback or cold.fallback)
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.U, cold.U, rtol=0, atol=1e-6)


def test_a_failed_hold_sqp_is_redone_by_ipopt_and_counted():
    # One SQP iteration cannot converge: IPOPT's hold (its own limit is the same
    # max_iter, so it fails too) answers, flagged as the fallback, within the limits.
    config = NmpcConfig(terminal_hold=BETA, backend="fast", max_iter=1)
    problem, _ = _large_problem(config)
    fast = SqpBackend(config, MODEL).solve(problem)
    ipopt = CasadiBackend(config, MODEL).solve(problem)
    assert fast.fallback and fast.fast_status == "Maximum_Iterations_Exceeded"
    assert (fast.success, fast.status) == (ipopt.success, ipopt.status)
    np.testing.assert_array_equal(fast.U, ipopt.U)
    assert np.all(np.abs(fast.u0) <= 20.0)


def test_a_failed_hold_sqp_without_fallback_is_a_failure_with_an_in_limit_torque():
    config = NmpcConfig(terminal_hold=BETA, backend="fast", max_iter=1)
    problem, _ = _large_problem(config)
    fast = SqpBackend(config, MODEL, options=SqpOptions(fallback=False)).solve(problem)
    assert not fast.success and not fast.fallback
    assert fast.status == fast.fast_status == "Maximum_Iterations_Exceeded"
    assert fast.warm_start_data is None  # nothing of a failed plan is carried on
    assert np.all(np.isfinite(fast.u0)) and np.all(np.abs(fast.u0) <= 20.0)


@pytest.mark.slow
def test_the_fast_guarded_closed_loop_is_ipopts():
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.studies.fall_study import fall_study_scenarios

    (_, _, scenario), = [run for run in fall_study_scenarios(0.01, 2.0, cases=["paper 1.5 rad"])
                         if run[1] == "guarded"]  # fmt: skip
    runs = {}
    for backend in ("casadi", "fast"):
        controller = dataclasses.replace(scenario.controller, backend=backend)
        runs[backend] = SimulateClosedLoop(dataclasses.replace(scenario, controller=controller))
    assert all(run.completed for run in runs.values())
    assert runs["fast"].stat("failures")[-1] == 0
    holds = runs["fast"].stat("torque_reference_excess") > 0
    assert holds.sum() > 50  # the hold acted
    np.testing.assert_allclose(runs["fast"].x, runs["casadi"].x, rtol=0, atol=1e-5)


def test_hold_multipliers_carry_over_and_shift():
    config = NmpcConfig(terminal_hold=BETA)
    backend = CasadiBackend(config, MODEL)
    problem, _ = _large_problem(config)
    solution = backend.solve(problem)
    data = solution.warm_start_data
    assert data.lam_x.size == backend.transcription.num_w
    assert data.hold_x.size == 3 * config.nu and data.hold_g.size == 5 * config.nu
    shifted = backend.shift(solution, problem.x0)
    np.testing.assert_array_equal(shifted.warm_start_data.hold_g, data.hold_g)
    # The next sample from that warm start converges, in fewer iterations than cold.
    later, _ = _large_problem(config, t=0.6 + config.h, x0=solution.X[1])
    warm = backend.solve(later, shifted)
    cold = backend.solve(later)
    assert warm.success and cold.success
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.U, cold.U, atol=1e-5)


@pytest.mark.parametrize("value", [0.0, 1.5, True, "0.9"])
def test_bad_terminal_hold_names_the_field(value):
    with pytest.raises(ValueError, match=r"NmpcConfig.terminal_hold = .* not allowed"):
        NmpcConfig(terminal_hold=value)
    with pytest.raises(ValueError, match=r"NmpcSpec.terminal_hold = .* not allowed"):
        NmpcSpec(terminal_hold=value)


def test_the_drake_backend_hands_hold_samples_to_ipopt():
    from drake_arm.controllers.drake_backend import DrakeBackend

    config = NmpcConfig(terminal_hold=BETA, backend="drake")
    problem, _ = _large_problem(config)
    drake = DrakeBackend(config, MODEL).solve(problem)
    ipopt = CasadiBackend(config, MODEL).solve(problem)
    np.testing.assert_array_equal(drake.U, ipopt.U)


def test_the_guards_are_on_by_default_and_the_paper_presets_get_them():
    for s in (NmpcSpec(), NmpcSpec.from_preset("table2_dt0.01")):
        assert s.reference_governor == SAFE_GOVERNOR
        assert s.terminal_hold == SAFE_HOLD
    assert NmpcConfig().terminal_hold is None  # the Python API: the paper's OCP


def test_the_hold_benchmark_runs_and_prints_its_table(capsys):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "hold_solves.py"
    spec = importlib.util.spec_from_file_location("hold_solves_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    module.main(["--duration", "0.3", "--cases", "paper 1.5 rad"])
    out = capsys.readouterr().out
    assert "paper 1.5 rad (guarded)" in out and "ratio p50 / p99" in out
    assert "every run completed within its bounds: True" in out
