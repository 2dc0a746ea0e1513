"""Tests of the compiled backend (drake_arm/controllers/compiled_backend.py).

Oracles: the IPOPT backend on the same NLP (same optimum, same closed loop), the
uncompiled CasADi graph of the same step (CasADi's virtual machine), discrete LQR
theory (the linear-model variant), the KKT point as a fixed point of a step, the
bounds and the RK4 defects. The compiled libraries are cached on disk (the user's
cache folder, or $DRAKE_ARM_CACHE_DIR), so a test run compiles each at most once.
"""

import dataclasses
import importlib.util
import sys
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator

from drake_arm import dynamics
from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers import compiled_backend, ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.compiled_backend import (
    INFO_NAMES,
    CompiledBackend,
    CompiledOptions,
    cache_folder,
    control_step_function,
)
from drake_arm.controllers.fast_backend import RTI_STATUS, SqpSolution
from drake_arm.controllers.nmpc import STAT_INDEX
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.params import ArmParams
from drake_arm.references import Sinusoid
from tests.conftest import UNCONSTRAINED, preview_at
from tests.test_fast_backend import hard_problems, random_problem, run_closed_loop

INFO = {name: i for i, name in enumerate(INFO_NAMES)}
SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


@pytest.fixture(scope="module")
def converged():
    return CompiledBackend(NmpcConfig())


@pytest.fixture(scope="module")
def rti():
    return CompiledBackend(NmpcConfig(), options=CompiledOptions(mode="rti"))


@pytest.fixture(scope="module")
def ipopt():
    return CasadiBackend(NmpcConfig())


# --- Options and registration ----------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("mode", "fast"),
        ("qpsol", "hpipm"),
        ("stopping", "kkt"),
        ("structure", "sparse"),
        ("flags", "-O3"),
        ("fallback", 1),
        ("bound_tolerance", 0.0),
        ("rti_defect_limit", float("nan")),
        ("cache_dir", " "),
        ("hold_solver", "snopt"),
    ],
)
def test_options_reject_bad_values_naming_field_and_value(field, value):
    with pytest.raises(ValueError, match=rf"CompiledOptions\.{field} = {repr(value)[:4]}"):
        CompiledOptions(**{field: value})


def test_make_backend_builds_it_and_bad_configs_are_refused(converged):
    assert isinstance(ocp.make_backend(NmpcConfig(backend="compiled")), CompiledBackend)
    # The implicit midpoint rule is the Riccati structure's; the condensed step is RK4's.
    midpoint = NmpcConfig(prediction_method="implicit_midpoint")
    assert converged.structure == "condensed"
    assert compiled_backend.structure_for(midpoint, CompiledOptions()) == "riccati"
    with pytest.raises(ValueError, match="prediction_method = 'implicit_midpoint'"):
        CompiledBackend(midpoint, options=CompiledOptions(structure="condensed"))
    with pytest.raises(ValueError, match="needs NmpcConfig.warm_start = True"):
        CompiledBackend(NmpcConfig(warm_start=False), options=CompiledOptions(mode="rti"))
    # The library sits in the cache folder under the hash of its source.
    assert converged.library.parent == cache_folder()
    assert converged.library.exists() and converged.library.suffix == ".so"


def test_cache_folder_follows_the_option_then_the_environment(tmp_path, monkeypatch):
    monkeypatch.setenv(compiled_backend.CACHE_ENV, str(tmp_path / "env"))
    assert cache_folder() == tmp_path / "env"
    assert cache_folder(CompiledOptions(cache_dir=str(tmp_path / "o"))) == tmp_path / "o"
    monkeypatch.delenv(compiled_backend.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_folder() == tmp_path / "xdg" / "drake_arm" / "compiled"


def test_a_second_backend_loads_the_cached_library_without_compiling(converged):
    library = converged.library
    before = library.stat()
    compiled_backend._LOADED.clear()  # as in a new process: only the disk cache is left
    again = CompiledBackend(NmpcConfig())
    assert again.library == library
    after = library.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)


# --- The compiled function against its own uncompiled graph -----------------------------


def test_buffered_calls_give_each_input_its_own_answer(converged, rng):
    # casadi 3.7.2's exported C SQP returned the first call's answer through
    # Function.buffer() on every later call: two inputs must give two answers, each
    # the one CasADi's virtual machine computes from the same graph, uncompiled.
    config = converged.config
    transcription = converged.transcription
    reference = control_step_function(transcription, "converged")
    answers = []
    for _ in range(2):
        problem = random_problem(rng, config, angle=0.5, speed=1.0)
        guess = transcription.pack(*converged.initial_guess(problem, None))
        p = transcription.parameters(problem)
        w, info, code = converged.evaluate(guess, p)
        assert code == 0
        expected_w, expected_info = (np.asarray(v).ravel() for v in reference(guess, p))
        np.testing.assert_allclose(w, expected_w, rtol=0, atol=1e-10)
        np.testing.assert_allclose(info[:2], expected_info[:2])  # iterations, converged
        answers.append(w)
    assert np.max(np.abs(answers[0] - answers[1])) > 1e-2


# --- Same optimum as IPOPT --------------------------------------------------------------


def test_converged_step_finds_the_ipopt_optimum_on_random_problems(converged, ipopt, rng):
    config = converged.config
    for _ in range(15):
        problem = random_problem(rng, config, angle=1.0, speed=3.0)
        expected = ipopt.solve(problem)
        solution = converged.solve(problem)
        assert expected.success, expected.status
        assert isinstance(solution, SqpSolution)
        assert solution.success and not solution.fallback, solution.fast_status
        assert solution.status == "Solve_Succeeded" and 1 <= solution.iterations <= config.max_iter
        # As for the fast SQP backend: IPOPT stops ~1e-6 N·m inside weakly active bounds.
        np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-5)
        np.testing.assert_allclose(solution.X, expected.X, rtol=0, atol=1e-6)
        assert solution.cost == pytest.approx(expected.cost, rel=1e-7)
        for k in range(config.horizon):
            defect = solution.X[k + 1] - dynamics.rk4_step(
                solution.X[k], solution.U[k], config.h, ArmParams()
            )
            assert np.max(np.abs(defect)) <= 1e-8
        np.testing.assert_array_equal(solution.X[0], problem.x0)
        assert np.all(np.abs(solution.U) <= np.array(config.torque_limit) + 1e-9)


def test_unconstrained_linear_ocp_reproduces_lqr(rng):
    config, q_rest = NmpcConfig(**UNCONSTRAINED), (0.4, -0.7)
    backend = CompiledBackend(config, linearize_about=q_rest)
    model = EquationsArmModel()
    x_rest, u_rest = ocp.rest_point(q_rest, model)
    A, B = ocp.linearize_rk4(config, model, x_rest, u_rest)
    K, _ = DiscreteTimeLinearQuadraticRegulator(A, B, np.diag(config.Q), np.diag(config.R))
    preview = preview_at(Sinusoid(offset=q_rest, amplitude=0.0), 0.0, config)
    for _ in range(3):
        x0 = x_rest + rng.normal(scale=[0.2, 0.2, 0.5, 0.5])
        solution = backend.solve(ocp.make_problem(x0, preview, config))
        assert solution.success and not solution.fallback, solution.fast_status
        # Linear model, quadratic cost: the first step is the answer, the second confirms.
        assert solution.iterations == 2
        np.testing.assert_allclose(solution.u0, u_rest - K @ (x0 - x_rest), atol=1e-6)


# --- Real-time iteration ----------------------------------------------------------------


def test_rti_step_from_the_optimum_stays_at_the_optimum(converged, rti, rng):
    config = converged.config
    for _ in range(5):
        problem = random_problem(rng, config, angle=0.5, speed=1.0)
        optimum = converged.solve(problem)
        assert optimum.success and not optimum.fallback
        step = rti.solve(problem, optimum)
        assert step.success and not step.fallback, step.fast_status
        assert step.status == RTI_STATUS and step.iterations == 1
        np.testing.assert_allclose(step.U, optimum.U, rtol=0, atol=1e-7)
        np.testing.assert_array_equal(step.X[0], problem.x0)


def test_rti_without_warm_start_converges_with_ipopt(rti, ipopt):
    config = rti.config
    problem = ocp.make_problem(np.zeros(4), preview_at(Sinusoid(), 0.0, config), config)
    solution = rti.solve(problem)
    expected = ipopt.solve(problem)
    assert solution.success and solution.fast_status == "RTI_Cold_Start"
    np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-9)


# --- Failures: checks and the IPOPT fallback --------------------------------------------


def test_rejected_plans_fall_back_to_ipopt_in_the_same_call(converged, ipopt):
    config = converged.config
    raw = CompiledBackend(config, options=CompiledOptions(fallback=False))
    fallbacks = 0
    for problem in hard_problems(config, 30):
        unchecked = raw.solve(problem)
        solution = converged.solve(problem)
        for answer in (unchecked, solution):
            assert np.all(np.isfinite(answer.u0))
            assert np.all(np.abs(answer.u0) <= np.array(config.torque_limit))
        if unchecked.success:
            assert not solution.fallback
            continue
        fallbacks += 1
        assert solution.fallback and solution.fast_status == unchecked.status
        assert unchecked.status in ("Maximum_Iterations_Exceeded", "Out_Of_Bounds", "QP_Failed",
                                    "NonFinite_Solution", "Defect_Too_Large")  # fmt: skip
        expected = ipopt.solve(problem)
        assert solution.success == expected.success and solution.status == expected.status
        if expected.success:
            np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-9)
    assert fallbacks >= 1, fallbacks


def test_an_rti_plan_beyond_the_defect_limit_is_ipopts(rti, ipopt, rng):
    config = rti.config
    strict = CompiledBackend(config, options=CompiledOptions(mode="rti", rti_defect_limit=1e-14))
    problem = random_problem(rng, config, angle=0.5, speed=1.0)
    nearby = dataclasses.replace(problem, x0=problem.x0 + 0.01)
    guess = ipopt.solve(nearby)  # a plan near the optimum: one step leaves small defects
    solution = strict.solve(problem, guess)
    assert solution.fallback and solution.fast_status == "RTI_Defect"
    np.testing.assert_allclose(solution.U, ipopt.solve(problem, guess).U, rtol=0, atol=1e-12)
    assert rti.solve(problem, guess).fast_status == RTI_STATUS


def test_infeasible_problem_fails_with_in_limit_torque():
    config = NmpcConfig(velocity_limit=0.5)  # 5 rad/s cannot drop to 0.5 within 0.1 s
    problem = ocp.make_problem(
        np.array([0.0, 0.0, 5.0, 5.0]), preview_at(Sinusoid(), 0.0, config), config
    )
    for options in (CompiledOptions(), CompiledOptions(fallback=False)):
        solution = CompiledBackend(config, options=options).solve(problem)
        assert not solution.success
        assert solution.fallback == options.fallback
        assert np.all(np.isfinite(solution.u0))
        assert np.all(np.abs(solution.u0) <= np.array(config.torque_limit))


# --- In the NmpcController, in closed loop -------------------------------------------


def test_converged_mode_gives_the_ipopt_closed_loop(converged, ipopt):
    config = converged.config
    expected = run_closed_loop(config, ipopt, 3.0)
    fast = run_closed_loop(config, converged, 3.0)
    assert np.all(fast["stats"][:, STAT_INDEX["failures"]] == 0.0)
    assert np.all(fast["stats"][:, STAT_INDEX["backend_fallbacks"]] == 0.0)
    np.testing.assert_allclose(fast["x"], expected["x"], rtol=0, atol=1e-8)
    assert np.max(np.abs(fast["torque"])) <= np.max(config.torque_limit)


def test_the_function_has_no_free_inputs(converged):
    # The whole step is one function of (w_guess, p): nothing else is read at run time.
    function = converged.function
    assert function.n_in() == 2 and function.n_out() == 2
    assert function.size1_out(1) == len(INFO_NAMES)
    assert isinstance(function, ca.Function)


# --- The peer benchmark, end to end -----------------------------------------------------


@pytest.mark.slow
def test_peer_benchmark_smoke_run(capsys):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "vs_acados.py"
    spec = importlib.util.spec_from_file_location("vs_acados_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    assert module.main(["--smoke"]) == 0
    out = capsys.readouterr().out
    assert "per-solve wall time" in out and "per-step wall time" in out
    for name in ("IPOPT (casadi backend)", "compiled: one C function, daqp, converged"):
        assert name in out
    # The converged compiled backend keeps IPOPT's closed loop; without acados here (it
    # is never a dependency) the script says why and goes on.
    line = next(x for x in out.splitlines() if "max |q" in x and "compiled" in x)
    assert "same as IPOPT to 1e-8 rad" in line
    assert "acados SQP" in out or "[skip] acados" in out


def test_shift_is_the_shared_shift_with_the_nlps_model(converged, rng):
    problem = random_problem(rng, converged.config, angle=0.5, speed=1.0)
    solution = converged.solve(problem)
    x0 = problem.x0 + 0.01
    expected = ocp.shift_solution(solution, x0=x0, step=converged.transcription.model_step)
    shifted = converged.shift(solution, x0)
    np.testing.assert_array_equal(shifted.X, expected.X)
    np.testing.assert_array_equal(shifted.U, expected.U)
    np.testing.assert_array_equal(shifted.u0, expected.u0)
    assert shifted.warm_start_data is None and isinstance(shifted, SqpSolution)


def test_both_stopping_rules_reach_the_same_optimum(converged, rng):
    # The "step" rule, uncompiled (CasADi's virtual machine), against the compiled default.
    transcription = converged.transcription
    by_step = control_step_function(transcription, "converged", stopping="step")
    for _ in range(3):
        problem = random_problem(rng, converged.config, angle=0.5, speed=1.0)
        guess = transcription.pack(*converged.initial_guess(problem, None))
        p = transcription.parameters(problem)
        w, info, _ = converged.evaluate(guess, p)
        w_step, info_step = (np.asarray(v).ravel() for v in by_step(guess, p))
        assert info[INFO["converged"]] == info_step[INFO["converged"]] == 1.0
        # The contraction rule stops one step earlier at most, within the tolerance.
        assert info_step[INFO["iterations"]] - info[INFO["iterations"]] in (0.0, 1.0)
        np.testing.assert_allclose(w, w_step, rtol=0, atol=1e-7)


def test_buffered_inverse_dynamics_is_the_functions_own_call(rng):
    # GeneratedArmModel's feed-forward torque goes through Function.buffer() (the control
    # step's largest cost after the solve before): bit for bit the Function's own answer,
    # and a new input gives a new answer (no stale buffer).
    from drake_arm.robot_model import GeneratedArmModel
    from drake_arm.studies.paper_2020 import paper_scenarios

    scenario = next(s for s in paper_scenarios(duration=1.0) if s.controller.kind == "nmpc")
    model = scenario.controller_model()
    assert isinstance(model, GeneratedArmModel)
    for count in (1, 5):
        q, v, vdot = (rng.normal(size=(count, 2)) for _ in range(3))
        direct = model._inverse.map(count)(q.T, v.T, vdot.T)
        expected = np.asarray(direct, dtype=float).reshape(-1, count).T
        np.testing.assert_array_equal(model.inverse_dynamics(q, v, vdot), expected)
        other = model.inverse_dynamics(q + 0.1, v, vdot)
        assert np.max(np.abs(other - expected)) > 1e-3


def test_an_unusable_cache_folder_is_a_clear_error_before_anything_runs(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    options = CompiledOptions(cache_dir=str(blocker / "cache"))
    with pytest.raises(ValueError, match=r"cache folder .*a_file/cache' is not a writable"):
        CompiledBackend(NmpcConfig(), options=options)


# --- The Riccati structure: n-DOF arms, the implicit midpoint rule ----------------------


@pytest.fixture(scope="module")
def three_dof():
    """The 3-DOF arm's OCP (RK4, N = 5: 15 QP variables, so "auto" is the Riccati step)."""
    from tests.test_arm_nmpc import _config

    config, model, pose = _config(3)
    return config, model, pose


def _midpoint_3dof(three_dof):
    config, model, pose = three_dof
    return dataclasses.replace(config, prediction_method="implicit_midpoint"), model, pose


def test_midpoint_linearisation_solves_the_linearised_defect(three_dof, rng):
    # Oracle: the defect's own Jacobians (CasADi, on ocp.prediction_defect) and numpy's solve:
    # d + D_x Δx + D_u Δu + D_x⁺ Δx⁺ = 0 gives Δx⁺ = A Δx + B Δu + r.
    config, model, _ = _midpoint_3dof(three_dof)
    linearise = compiled_backend.stage_linearisation(
        compiled_backend.Transcription(config, model)
    )
    nx, nu = config.nx, config.nu
    x, u, x_next = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("x_next", nx)
    d = ocp.prediction_defect(config, model, x, u, x_next)
    jacobians = ca.Function(
        "j", [x, u, x_next],
        [d, ca.jacobian(d, x), ca.jacobian(d, u), ca.jacobian(d, x_next)],
    )  # fmt: skip
    for _ in range(3):
        point = (rng.normal(size=nx), rng.normal(size=nu) * 5, rng.normal(size=nx))
        d0, D_x, D_u, E = (np.asarray(v) for v in jacobians(*point))
        A, B, r, defect = (np.asarray(v) for v in linearise(*point))
        np.testing.assert_allclose(A, -np.linalg.solve(E, D_x), rtol=0, atol=1e-12)
        np.testing.assert_allclose(B, -np.linalg.solve(E, D_u), rtol=0, atol=1e-12)
        np.testing.assert_allclose(r, -np.linalg.solve(E, d0), rtol=0, atol=1e-12)
        np.testing.assert_allclose(defect, d0, rtol=0, atol=1e-13)


def test_compiled_midpoint_model_step_is_the_nlps(three_dof, rng):
    config, model, _ = _midpoint_3dof(three_dof)
    backend = CompiledBackend(config, model)
    transcription = backend.transcription
    assert backend.structure == "riccati"
    for _ in range(3):
        x, u = rng.normal(size=config.nx) * 0.5, rng.normal(size=config.nu) * 3
        x_next = backend.model_step(x, u)
        # The interpreted rootfinder of the NLP's step_function, and the defect itself.
        np.testing.assert_allclose(x_next, transcription.model_step(x, u), rtol=0, atol=1e-12)
        defect = ocp.prediction_defect(config, model, x, u, x_next)
        assert np.max(np.abs(np.asarray(defect, dtype=float))) <= 1e-12


@pytest.mark.parametrize("method", ["rk4", "implicit_midpoint"])
def test_riccati_step_finds_the_ipopt_optimum_at_3_dof(three_dof, method, rng):
    from tests.test_arm_nmpc import _random_problems

    config, model, pose = three_dof
    config = dataclasses.replace(config, prediction_method=method)
    backend = CompiledBackend(config, model)
    assert backend.structure == "riccati"
    ipopt = CasadiBackend(config, model)
    for problem in _random_problems(config, model, pose, rng, 5):
        expected = ipopt.solve(problem)
        solution = backend.solve(problem)
        assert expected.success, expected.status
        assert solution.success and not solution.fallback, solution.fast_status
        np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-6)
        np.testing.assert_allclose(solution.X, expected.X, rtol=0, atol=1e-8)
        assert solution.cost == pytest.approx(expected.cost, rel=1e-8)
        for k in range(config.horizon):
            defect = ocp.prediction_defect(
                config, model, solution.X[k], solution.U[k], solution.X[k + 1]
            )
            assert np.max(np.abs(np.asarray(defect, dtype=float))) <= 1e-8


def test_riccati_step_with_active_torque_bounds_is_the_condensed_one(three_dof, rng):
    # Torque limits at 5 % of the arm's: most inputs of the optimum sit on a bound, so the
    # unbounded Riccati step leaves them and the step is the bounded (daqp) QP. Oracles:
    # the condensed step (every bound in its QP from the first iteration) and IPOPT.
    from tests.test_arm_nmpc import _random_problems

    config, model, pose = three_dof
    config = dataclasses.replace(config, torque_limit=tuple(0.05 * np.array(config.torque_limit)))
    raw = CompiledOptions(fallback=False)
    riccati = CompiledBackend(config, model, options=dataclasses.replace(raw, structure="riccati"))
    condensed = CompiledBackend(
        config, model, options=dataclasses.replace(raw, structure="condensed")
    )
    ipopt = CasadiBackend(config, model)
    u_min, u_max = config.torque_bounds()
    active = 0
    for problem in _random_problems(config, model, pose, rng, 5):
        expected = ipopt.solve(problem)
        solution, other = riccati.solve(problem), condensed.solve(problem)
        assert expected.success and solution.success and other.success, solution.fast_status
        active += np.sum((solution.U <= u_min + 1e-9) | (solution.U >= u_max - 1e-9))
        np.testing.assert_allclose(solution.U, other.U, rtol=0, atol=1e-7)
        # IPOPT stops ~1e-6 N·m inside the active bounds.
        np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-5)
        np.testing.assert_allclose(solution.X, expected.X, rtol=0, atol=1e-6)
        assert np.all(solution.U >= u_min - 1e-9) and np.all(solution.U <= u_max + 1e-9)
    assert active >= 20, active


@pytest.mark.parametrize("structure", ["condensed", "riccati"])
def test_infeasible_problem_fails_in_limit_with_either_structure(structure):
    config = NmpcConfig(velocity_limit=0.5)
    problem = ocp.make_problem(
        np.array([0.0, 0.0, 5.0, 5.0]), preview_at(Sinusoid(), 0.0, config), config
    )
    options = CompiledOptions(structure=structure, fallback=False)
    solution = CompiledBackend(config, options=options).solve(problem)
    assert not solution.success and not solution.fallback
    assert np.all(np.isfinite(solution.u0))
    assert np.all(np.abs(solution.u0) <= np.array(config.torque_limit))


def test_riccati_c_code_does_not_grow_with_the_horizon(three_dof):
    # Every stage Function is generated once and called in a loop: 8x the horizon, less
    # than 3x the C source (what grows is the bounded QP's condensing, O(N²) calls of
    # small products, and its sparsity data; the condensed step, written out, grows as N²
    # in inlined arithmetic).
    config, model, _ = _midpoint_3dof(three_dof)
    sizes = {}
    for horizon in (5, 40):
        transcription = compiled_backend.Transcription(
            dataclasses.replace(config, horizon=horizon), model
        )
        function = control_step_function(transcription, "converged", structure="riccati")
        generator = ca.CodeGenerator("size.c", {"with_header": False})
        generator.add(function)
        sizes[horizon] = len(generator.dump())
    assert sizes[40] < 3 * sizes[5], sizes


def _assert_compiled_closed_loop_is_ipopts(scenario_file: str, **ipopt_changes) -> None:
    """1 s of the scenario with the compiled backend (the Riccati structure) and with
    IPOPT (its config with ``ipopt_changes``): no failure, no fallback, the same states
    to 1e-8."""
    from drake_arm.controllers.nmpc import NmpcController
    from drake_arm.diagram import SimulateClosedLoop
    from drake_arm.scenario import load_scenario

    scenario = dataclasses.replace(load_scenario(SCENARIOS / scenario_file), duration=1.0)
    config, model = scenario.controller_config(), scenario.controller_model()
    ipopt = CasadiBackend(dataclasses.replace(config, **ipopt_changes), model)
    compiled = CompiledBackend(config, model)
    assert compiled.structure == "riccati"
    runs = {}
    for name, backend in (("ipopt", ipopt), ("compiled", compiled)):
        controller = NmpcController(config, model, backend=backend)
        runs[name] = SimulateClosedLoop(scenario, controller=controller)
    compiled_run = runs["compiled"]
    assert compiled_run.completed
    last = compiled_run.stats[-1]
    assert last[STAT_INDEX["failures"]] == 0 and last[STAT_INDEX["backend_fallbacks"]] == 0
    np.testing.assert_allclose(compiled_run.x, runs["ipopt"].x, rtol=0, atol=1e-8)


def test_riccati_closed_loop_is_ipopts_at_3_dof(three_dof):
    _assert_compiled_closed_loop_is_ipopts("three_link_arm.yaml")


@pytest.mark.slow
def test_iiwa_closed_loop_is_ipopts():
    # The scenario of issue 13's 7-DOF target (implicit midpoint, N = 10), 1 s; IPOPT with
    # the Gauss-Newton Hessian (the same KKT point as the exact one, 5x faster here).
    _assert_compiled_closed_loop_is_ipopts("iiwa14.yaml", ipopt_hessian="gauss-newton")


@pytest.mark.parametrize("qpsol", ["daqp", "qrqp"])
def test_riccati_step_on_the_paper_arm_is_the_condensed_one(converged, qpsol, rng):
    # The paper's OCP (N = 5), where "auto" condenses: the Riccati structure with either QP
    # solver for its bounded steps reaches the condensed step's optimum.
    options = CompiledOptions(structure="riccati", qpsol=qpsol, fallback=False)
    riccati = CompiledBackend(NmpcConfig(), options=options)
    limit = np.array(NmpcConfig().torque_limit)
    saturated = 0
    for _ in range(10):
        problem = random_problem(rng, converged.config, angle=1.0, speed=3.0)
        expected, solution = converged.solve(problem), riccati.solve(problem)
        assert expected.success and not expected.fallback
        assert solution.success, solution.fast_status
        saturated += np.sum(np.abs(solution.U) >= limit - 1e-9)
        np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-7)
        np.testing.assert_allclose(solution.X, expected.X, rtol=0, atol=1e-8)
    assert saturated >= 1, saturated


def test_bounded_qp_blockwise_and_by_sweep_are_the_same_step(three_dof, rng):
    # The two ways of condensing the bounded QP (block by block for short horizons, one
    # sweep beyond BLOCKWISE_MAX_HORIZON) on the same stage data, uncompiled (CasADi's
    # virtual machine): the same QP, the same step, with saturated torques.
    from tests.test_arm_nmpc import _random_problems

    config, model, pose = three_dof
    config = dataclasses.replace(config, torque_limit=tuple(0.05 * np.array(config.torque_limit)))
    transcription = compiled_backend.Transcription(config, model)
    N, nx, nu = config.horizon, config.nx, config.nu
    stages = compiled_backend.stage_linearisation(transcription).map(N)
    names = ["w", "p", "A", "B", "r", "w_free"]
    sizes = [(transcription.num_w, 1), (transcription.num_p, 1), (nx, nx * N), (nx, nu * N),
             (nx, N), (transcription.num_w, 1)]  # fmt: skip
    sparsities = [ca.Sparsity.dense(*size) for size in sizes]
    steps = [
        compiled_backend.bounded_qp_step(transcription, names, sparsities, blockwise=blockwise)
        for blockwise in (True, False)
    ]
    saturated = 0
    for problem in _random_problems(config, model, pose, rng, 3):
        X, U = CasadiBackend(config, model).initial_guess(problem, None)
        w, p = transcription.pack(X, U), transcription.parameters(problem)
        A, B, r, _ = stages(X[:-1].T, U.T, X[1:].T)
        blockwise, swept = (np.asarray(step(w, p, A, B, r, w)).ravel() for step in steps)
        np.testing.assert_allclose(swept, blockwise, rtol=0, atol=1e-9)
        U_next = transcription.unpack(blockwise)[1]
        saturated += np.sum(np.abs(U_next) >= np.array(config.torque_limit) - 1e-9)
    assert saturated >= 5, saturated
