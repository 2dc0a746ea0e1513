"""Tests of the fast SQP backend (drake_arm/controllers/fast_backend.py).

Oracles: the IPOPT backend on the same NLP (same optimum, same closed loop),
discrete LQR theory (the shared linear-model variant), the KKT point as a
fixed point of an SQP step (RTI), the bounds, and the RK4 defects.
"""

import dataclasses
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
from pydrake.systems.analysis import Simulator
from pydrake.systems.controllers import DiscreteTimeLinearQuadraticRegulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import VectorLogSink

from drake_arm import dynamics
from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers import fast_backend, ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.fast_backend import (
    RTI_STATUS,
    FatropBackend,
    SqpBackend,
    SqpOptions,
    SqpSolution,
)
from drake_arm.controllers.nmpc import STAT_INDEX, STAT_NAMES, NmpcController
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.params import ArmParams
from drake_arm.plant import TwoLinkArm
from drake_arm.references import ReferenceSource, Sinusoid
from tests.conftest import UNCONSTRAINED, preview_at, random_states


def random_problem(rng, config, angle, speed):
    reference = Sinusoid(
        offset=rng.uniform(-0.5, 0.5, 2),
        amplitude=rng.uniform(0.0, 0.4, 2),
        phase=rng.uniform(0.0, 2 * np.pi, 2),
    )
    x0 = random_states(rng, 1, angle=angle, speed=speed)[0]
    preview = preview_at(reference, rng.uniform(0.0, 10.0), config)
    return ocp.make_problem(x0, preview, config)


# --- Options and registration ----------------------------------------------------------


@pytest.mark.parametrize(
    "field, value",
    [
        ("mode", "fast"),
        ("hessian", "bfgs"),
        ("qpsol", "gurobi"),
        ("oracle", "mx"),
        ("mapped_min_horizon", 2.5),
        ("jit", True),
        ("jit_flags", "-O1"),
        ("jit_max_horizon", -1),
        ("fallback", 1),
        ("hold_solver", "snopt"),
        ("bound_tolerance", 0.0),
        ("rti_defect_limit", float("nan")),
    ],
)
def test_options_reject_bad_values_naming_field_and_value(field, value):
    with pytest.raises(ValueError, match=f"SqpOptions.{field} = {value!r}"):
        SqpOptions(**{field: value})


def test_make_backend_builds_the_fast_backend_and_rti_needs_warm_start():
    backend = ocp.make_backend(NmpcConfig(backend="fast"))
    assert isinstance(backend, SqpBackend)
    assert backend.options == SqpOptions()
    with pytest.raises(ValueError, match="warm_start"):
        SqpBackend(NmpcConfig(warm_start=False), options=SqpOptions(mode="rti"))
    # "auto" compiles the inline NLP only for short horizons (its build time grows with N).
    assert not SqpBackend(NmpcConfig(horizon=11), options=SqpOptions(oracle="inline")).jit_enabled
    assert backend.oracle == "inline"  # N = 5
    with pytest.raises(ValueError, match="SqpOptions.oracle = 'inline' is not allowed with"):
        SqpOptions(qpsol="hpipm", oracle="inline")


def test_auto_maps_long_horizons_where_the_jit_compiles():
    from drake_arm.controllers.fast_backend import _c_compiler, _oracle_and_jit

    auto, long = SqpOptions(), NmpcConfig(horizon=SqpOptions().mapped_min_horizon)
    if _c_compiler() is not None:
        assert _oracle_and_jit(long, auto) == ("mapped", "auto")
    assert _oracle_and_jit(NmpcConfig(horizon=auto.mapped_min_horizon - 1), auto)[0] == "inline"
    # No JIT, no point in mapping (the same NLP, evaluated by CasADi's virtual machine) ...
    assert _oracle_and_jit(long, SqpOptions(jit="off")) == ("inline", "off")
    # ... except for HPIPM, which needs the stage-wise layout; forced choices are kept.
    assert _oracle_and_jit(long, SqpOptions(qpsol="hpipm", jit="off")) == ("mapped", "off")
    assert _oracle_and_jit(long, SqpOptions(oracle="inline", jit="on")) == ("inline", "on")
    assert _oracle_and_jit(NmpcConfig(), SqpOptions(oracle="mapped"))[0] == "mapped"


# --- Same optimum as IPOPT --------------------------------------------------------------


@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_converged_sqp_finds_ipopt_optimum_on_random_problems(dt, rng):
    config = NmpcConfig(dt=dt)
    fast, reference = SqpBackend(config), CasadiBackend(config)
    for _ in range(15):
        problem = random_problem(rng, config, angle=1.0, speed=3.0)
        expected = reference.solve(problem)
        solution = fast.solve(problem)
        assert expected.success, expected.status
        assert solution.success and not solution.fallback, solution.fast_status
        assert solution.status == "Solve_Succeeded"
        # Both converge to 1e-8 in their own KKT measures; IPOPT, an interior-point
        # method, stops up to ~1e-6 N·m inside a weakly active torque bound (seen:
        # -19.9999989 against SQP's -20), so 1e-5: far below the closed loop's 1e-4 rad.
        np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-5)
        np.testing.assert_allclose(solution.X, expected.X, rtol=0, atol=1e-6)
        for k in range(config.horizon):
            defect = solution.X[k + 1] - dynamics.rk4_step(
                solution.X[k], solution.U[k], config.h, ArmParams()
            )
            assert np.max(np.abs(defect)) <= 1e-8
        assert np.all(np.abs(solution.U) <= np.array(config.torque_limit) + 1e-9)


def test_exact_hessian_and_no_jit_reach_the_same_optimum(rng):
    config = NmpcConfig()
    default = SqpBackend(config)
    variants = [
        SqpBackend(config, options=SqpOptions(hessian="exact", jit="off")),  # JIT: 5 s
        SqpBackend(config, options=SqpOptions(jit="off")),
        SqpBackend(config, options=SqpOptions(qpsol="daqp")),
    ]
    assert not variants[1].jit_enabled
    for _ in range(5):
        problem = random_problem(rng, config, angle=0.5, speed=1.0)
        expected = default.solve(problem)
        assert expected.success and not expected.fallback
        for backend in variants:
            solution = backend.solve(problem)
            assert solution.success and not solution.fallback, solution.fast_status
            np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-7)


def test_fatrop_finds_the_ipopt_optimum(rng):
    config = NmpcConfig()
    fatrop, reference = FatropBackend(config), CasadiBackend(config)
    for _ in range(5):
        problem = random_problem(rng, config, angle=1.0, speed=3.0)
        solution, expected = fatrop.solve(problem), reference.solve(problem)
        assert solution.success and expected.success, (solution.status, expected.status)
        # fatrop lets active torque bounds relax by ~2e-7 N·m (as IPOPT's default does).
        np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-5)
        np.testing.assert_allclose(solution.u0, np.clip(solution.U[0], -20, 20))


def test_unconstrained_linear_ocp_reproduces_lqr(rng):
    # The shared linear-model variant: u_0 = u* − K (x_0 − x*) exactly (see test_nmpc).
    config, q_rest = NmpcConfig(**UNCONSTRAINED), (0.4, -0.7)
    backend = SqpBackend(config, linearize_about=q_rest)
    model = EquationsArmModel()
    x_rest, u_rest = ocp.rest_point(q_rest, model)
    A, B = ocp.linearize_rk4(config, model, x_rest, u_rest)
    K, _ = DiscreteTimeLinearQuadraticRegulator(A, B, np.diag(config.Q), np.diag(config.R))
    preview = preview_at(Sinusoid(offset=q_rest, amplitude=0.0), 0.0, config)
    for _ in range(3):
        x0 = x_rest + rng.normal(scale=[0.2, 0.2, 0.5, 0.5])
        solution = backend.solve(ocp.make_problem(x0, preview, config))
        assert solution.success and not solution.fallback, solution.fast_status
        # A linear model and quadratic cost: Gauss-Newton SQP solves the QP in one step.
        assert solution.iterations <= 2
        np.testing.assert_allclose(solution.u0, u_rest - K @ (x0 - x_rest), atol=1e-6)


# --- Long horizons: the mapped NLP and the stage-wise QP -------------------------------


def _payload_config():
    from drake_arm.arm_model import PayloadArmModel
    from drake_arm.resources import THREE_LINK_ARM_URL
    from drake_arm.robot_model import LoadRobotModel, Payload

    robot = LoadRobotModel(THREE_LINK_ARM_URL)
    unit = robot.with_payloads([Payload("forearm", 1.0, (0.05, -0.02, 0.3))]).arm_model()
    model = PayloadArmModel(robot.arm_model(), unit)
    n = robot.num_joints
    config = ocp.nmpc_config_for(
        model, horizon=3, Q=(100.0,) * n + (1.0,) * n, R=(1e-3,) * n, payload_input=True
    )
    return config, model


MAPPED_CASES = {
    "rk4": lambda: (NmpcConfig(horizon=7), None, None),
    "implicit midpoint": lambda: (
        NmpcConfig(horizon=7, prediction_method="implicit_midpoint"),
        None,
        None,
    ),
    "linearised": lambda: (NmpcConfig(horizon=7), None, (0.4, -0.7)),
    "disturbance": lambda: (NmpcConfig(horizon=7, disturbance_input=True), None, None),
    "payload, 3 joints": lambda: (*_payload_config(), None),
}


@pytest.mark.parametrize("case", list(MAPPED_CASES))
@pytest.mark.parametrize("stagewise", [False, True])
def test_mapped_nlp_is_the_transcriptions_nlp(case, stagewise, rng):
    # Oracle: the Transcription's own SX NLP. f, g and g's Jacobian at random points,
    # in the mapped layout (z = w[w_order], rows g[g_order]); the same up to rounding.
    import casadi as ca

    from drake_arm.controllers.fast_backend import mapped_nlp
    from drake_arm.controllers.transcription import Transcription

    config, model, linearize_about = MAPPED_CASES[case]()
    transcription = Transcription(config, model, linearize_about=linearize_about)
    mapped = mapped_nlp(transcription, stagewise=stagewise)
    w_order = np.arange(transcription.num_w) if mapped.w_order is None else mapped.w_order
    g_order = np.arange(transcription.num_g) if mapped.g_order is None else mapped.g_order
    assert sorted(w_order) == list(range(transcription.num_w))
    assert sorted(g_order) == list(range(transcription.num_g))
    if stagewise:  # x_k starts stage k: z = [x_0; u_0; x_1; ...; x_N]
        k, NX, NU = 1, config.nx, config.nu
        stage = w_order[k * (NX + NU) : k * (NX + NU) + NX + NU]
        u_k = transcription.num_x + NU * k
        np.testing.assert_array_equal(stage, [*range(NX * k, NX * (k + 1)), *range(u_k, u_k + NU)])
    jacobian = {
        name: function.factory("nlp_jacobian", ["x", "p"], ["f", "g", "jac:g:x"])
        for name, function in (("reference", transcription.oracle), ("mapped", mapped.oracle))
    }
    for _ in range(3):
        w = rng.uniform(-1.0, 1.0, transcription.num_w)
        p = rng.uniform(0.0, 1.0, transcription.num_p)
        f, g, J = (np.array(ca.densify(v)) for v in jacobian["reference"](w, p))
        f_m, g_m, J_m = (np.array(ca.densify(v)) for v in jacobian["mapped"](w[w_order], p))
        assert np.all(np.isfinite(J))
        np.testing.assert_allclose(f_m, f, rtol=1e-13, atol=0)
        np.testing.assert_allclose(g_m.ravel(), g.ravel()[g_order], rtol=0, atol=1e-12)
        np.testing.assert_allclose(J_m, J[np.ix_(g_order, w_order)], rtol=0, atol=1e-10)


def test_long_horizon_sparse_qp_finds_the_qrqp_and_ipopt_optimum(rng):
    # At a long horizon (N = 40) the stage-wise HPIPM SQP and the mapped qrqp SQP reach
    # the inline qrqp SQP's optimum, and IPOPT's (no JIT: the build is what costs here).
    config = NmpcConfig(horizon=40)
    inline = SqpBackend(config, options=SqpOptions(oracle="inline", jit="off"))
    transcription = inline.transcription
    variants = {
        "mapped qrqp": SqpOptions(oracle="mapped", jit="off"),
        "mapped hpipm": SqpOptions(qpsol="hpipm", jit="off"),
    }
    backends = {
        name: SqpBackend(config, options=options, transcription=transcription)
        for name, options in variants.items()
    }
    assert all(backend.oracle == "mapped" for backend in backends.values())
    ipopt = CasadiBackend(config, transcription=transcription)
    for _ in range(3):
        problem = random_problem(rng, config, angle=0.5, speed=1.0)
        expected = inline.solve(problem)
        reference = ipopt.solve(problem)
        assert expected.success and not expected.fallback, expected.fast_status
        assert reference.success, reference.status
        np.testing.assert_allclose(expected.U, reference.U, rtol=0, atol=1e-5)
        for name, backend in backends.items():
            solution = backend.solve(problem)
            assert solution.success and not solution.fallback, (name, solution.fast_status)
            # Measured: mapped qrqp within 1e-13 N·m of inline qrqp (the same iterates up
            # to rounding), HPIPM within 1.3e-7 (an interior-point QP, solved to ~1e-8).
            tolerance = 1e-9 if name == "mapped qrqp" else 1e-6
            np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=tolerance)
            np.testing.assert_allclose(solution.X, expected.X, rtol=0, atol=tolerance)
            assert abs(solution.cost - expected.cost) <= 1e-9 * (1.0 + expected.cost)
            # The multipliers come back in w's and g's own layouts: warm-started with
            # them, the inline SQP is at its optimum before taking a step.
            again = inline.solve(problem, solution)
            assert again.success and again.iterations == 0, (name, again.iterations)


def test_stagewise_rti_step_from_the_optimum_stays_at_the_optimum(rng):
    # The KKT fixed point (see the RTI test below) through HPIPM's permuted layout.
    config = NmpcConfig(horizon=20)
    converged = SqpBackend(config, options=SqpOptions(qpsol="hpipm", jit="off"))
    rti = SqpBackend(
        config,
        options=SqpOptions(qpsol="hpipm", mode="rti", jit="off"),
        transcription=converged.transcription,
    )
    for _ in range(3):
        problem = random_problem(rng, config, angle=0.5, speed=1.0)
        optimum = converged.solve(problem)
        assert optimum.success and not optimum.fallback, optimum.fast_status
        step = rti.solve(problem, optimum)
        assert step.success and not step.fallback, step.fast_status
        np.testing.assert_allclose(step.U, optimum.U, rtol=0, atol=1e-7)
        np.testing.assert_allclose(step.X[0], problem.x0, rtol=0, atol=1e-9)


def test_stagewise_failures_fall_back_to_ipopt_with_in_limit_torques():
    config = NmpcConfig()
    raw = SqpBackend(config, options=SqpOptions(qpsol="hpipm", jit="off", fallback=False))
    safe = SqpBackend(
        config, options=SqpOptions(qpsol="hpipm", jit="off"), transcription=raw.transcription
    )
    reference = CasadiBackend(config, transcription=raw.transcription)
    fallbacks = 0
    for problem in hard_problems(config, 8):
        unchecked, solution = raw.solve(problem), safe.solve(problem)
        for answer in (unchecked, solution):
            assert np.all(np.isfinite(answer.u0))
            assert np.all(np.abs(answer.u0) <= np.array(config.torque_limit))
        assert solution.fallback == (not unchecked.success)
        if solution.fallback:
            fallbacks += 1
            expected = reference.solve(problem)
            assert solution.status == expected.status
            if expected.success:
                np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-9)
    # Measured: HPIPM's SQP fails on 5 of these 8 cold starts (12 of the first 30, where
    # qrqp's fails on 12 too, see below).
    assert fallbacks >= 1, fallbacks


def plant_loop(backend, steps):
    """The benchmarks' closed loop: x0 = 0, the default sinusoid, the plant being the
    prediction model (one RK4 step per sample), the shifted warm start."""
    config = backend.config
    source = ReferenceSource(Sinusoid(), horizon_steps=config.horizon, step=config.h)
    context = source.CreateDefaultContext()
    x, plan, states, fallbacks = np.zeros(4), None, [np.zeros(4)], 0
    for k in range(steps):
        context.SetTime(k * config.dt)
        preview = source.get_output_port_preview().Eval(context)
        problem = ocp.make_problem(x, preview, config)
        solution = backend.solve(problem, None if plan is None else backend.shift(plan, x))
        assert solution.success, solution.status
        fallbacks += int(solution.fallback)
        plan = solution
        x = np.asarray(backend.model.rk4_step(x, solution.u0, config.dt), dtype=float)
        states.append(x)
    return np.array(states), fallbacks


@pytest.mark.slow
def test_long_horizon_default_gives_the_ipopt_closed_loop():
    # The benchmark's loop at N = 30 with the default options (mapped, compiled):
    # IPOPT's closed loop to 1e-8 rad (benchmarks/horizons.py: 3e-10 up to N = 100).
    config = NmpcConfig(horizon=30)
    fast = SqpBackend(config)
    assert fast.oracle == "mapped"
    expected, _ = plant_loop(CasadiBackend(config, transcription=fast.transcription), 15)
    states, fallbacks = plant_loop(fast, 15)
    assert fallbacks == 0
    np.testing.assert_allclose(states[:, :2], expected[:, :2], rtol=0, atol=1e-8)


# --- Real-time iteration ----------------------------------------------------------------


def test_rti_step_from_the_optimum_stays_at_the_optimum(rng):
    # A KKT point is a fixed point of the SQP step: one RTI step from the converged
    # primal-dual solution of the same problem returns it.
    config = NmpcConfig()
    converged = SqpBackend(config)
    rti = SqpBackend(config, options=SqpOptions(mode="rti"))
    for _ in range(5):
        problem = random_problem(rng, config, angle=0.5, speed=1.0)
        optimum = converged.solve(problem)
        assert optimum.success and not optimum.fallback
        step = rti.solve(problem, optimum)
        assert step.success and not step.fallback, step.fast_status
        # sqpmethod checks convergence before stepping: 0 iterations at the optimum.
        assert step.status == RTI_STATUS and step.iterations <= 1
        np.testing.assert_allclose(step.U, optimum.U, rtol=0, atol=1e-7)
        np.testing.assert_array_equal(step.X[0], problem.x0)


def test_rti_without_warm_start_converges_with_ipopt():
    config = NmpcConfig()
    problem = ocp.make_problem(np.zeros(4), preview_at(Sinusoid(), 0.0, config), config)
    solution = SqpBackend(config, options=SqpOptions(mode="rti")).solve(problem)
    expected = CasadiBackend(config).solve(problem)
    assert solution.success and solution.fast_status == "RTI_Cold_Start"
    np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-9)


# --- Failures: checks and the IPOPT fallback --------------------------------------------


def hard_problems(config, count):
    """Cold starts far from the reference, where SQP sometimes diverges (seeded)."""
    rng = np.random.default_rng(1)
    for _ in range(count):
        x0 = rng.uniform([-3, -3, -8, -8], [3, 3, 8, 8])
        reference = Sinusoid(
            offset=rng.uniform(-1, 1, 2),
            amplitude=rng.uniform(0, 1, 2),
            phase=rng.uniform(0, 6, 2),
        )
        yield ocp.make_problem(x0, preview_at(reference, rng.uniform(0, 10), config), config)


def test_failed_fast_solves_fall_back_to_ipopt_in_the_same_call():
    config = NmpcConfig()
    raw = SqpBackend(config, options=SqpOptions(fallback=False))
    safe, reference = SqpBackend(config), CasadiBackend(config)
    recovered, out_of_bounds = 0, 0
    for problem in hard_problems(config, 60):
        unchecked = raw.solve(problem)
        solution = safe.solve(problem)
        assert isinstance(solution, SqpSolution)
        # The applied torque is within the limits whatever happened.
        for answer in (unchecked, solution):
            assert np.all(np.isfinite(answer.u0))
            assert np.all(np.abs(answer.u0) <= np.array(config.torque_limit))
        if unchecked.success:
            assert not solution.fallback
            continue
        out_of_bounds += int(np.max(np.abs(unchecked.U)) > np.max(config.torque_limit))
        assert solution.fallback and solution.fast_status == unchecked.status
        assert solution.solve_time >= solution.fast_solve_time
        expected = reference.solve(problem)
        assert solution.success == expected.success and solution.status == expected.status
        if expected.success:
            recovered += 1
            np.testing.assert_allclose(solution.U, expected.U, rtol=0, atol=1e-9)
    # Measured on these 60 cold starts: SQP fails on 19 (IPOPT solves 7 of them), and
    # 13 raw SQP plans have torques beyond the bounds, up to 1e11 N·m.
    assert recovered >= 3, recovered
    assert out_of_bounds >= 1, out_of_bounds


def test_infeasible_problem_fails_with_in_limit_torque():
    config = NmpcConfig(velocity_limit=0.5)  # 5 rad/s cannot drop to 0.5 within 0.1 s
    problem = ocp.make_problem(
        np.array([0.0, 0.0, 5.0, 5.0]), preview_at(Sinusoid(), 0.0, config), config
    )
    for options in (SqpOptions(), SqpOptions(fallback=False)):
        solution = SqpBackend(config, options=options).solve(problem)
        assert not solution.success
        assert solution.fallback == options.fallback
        assert np.all(np.abs(solution.u0) <= np.array(config.torque_limit))


# --- In the NmpcController, in closed loop -------------------------------------------


def run_closed_loop(config, backend, duration, reference=Sinusoid()):
    """Lagrangian arm + NmpcController(backend) + reference; logs at dt."""
    builder = DiagramBuilder()
    arm = builder.AddSystem(TwoLinkArm())
    controller = builder.AddSystem(NmpcController(config, backend=backend))
    source = builder.AddSystem(
        ReferenceSource(reference, horizon_steps=config.horizon, step=config.h)
    )
    builder.Connect(arm.get_output_port(0), controller.get_input_port_estimated_state())
    builder.Connect(source.get_output_port_preview(), controller.get_input_port_reference_preview())
    builder.Connect(controller.get_output_port_control(), arm.get_input_port(0))
    ports = {
        "x": arm.get_output_port(0),
        "ref": source.get_output_port_desired_state(),
        "torque": controller.get_output_port_control(),
        "stats": controller.get_output_port_solver_statistics(),
    }
    loggers = {}
    for name, port in ports.items():
        loggers[name] = builder.AddSystem(VectorLogSink(port.size(), config.dt))
        builder.Connect(port, loggers[name].get_input_port())
    simulator = Simulator(builder.Build())
    simulator.AdvanceTo(duration)
    context = simulator.get_context()
    logs = {name: logger.FindLog(context).data().T for name, logger in loggers.items()}
    controller_context = controller.GetMyContextFromRoot(context)
    logs["last_solution"] = controller.get_last_solution(controller_context)
    return logs


@pytest.mark.slow
@pytest.mark.parametrize("dt", [0.01, 0.1])
def test_converged_mode_gives_the_ipopt_closed_loop(dt):
    config = NmpcConfig(dt=dt)
    expected = run_closed_loop(config, CasadiBackend(config), 2.0)
    fast = run_closed_loop(config, SqpBackend(config), 2.0)
    assert isinstance(fast["last_solution"], SqpSolution)
    assert np.all(fast["stats"][:, STAT_INDEX["failures"]] == 0.0)
    assert fast["stats"].shape[1] == len(STAT_NAMES)
    # Measured: 1e-9 rad at dt = 0.01 and 3e-10 rad at dt = 0.1.
    np.testing.assert_allclose(fast["x"][:, :2], expected["x"][:, :2], rtol=0, atol=1e-4)
    assert np.max(np.abs(fast["torque"])) <= np.max(config.torque_limit)


def tracking_cost(logs, config):
    """Σ_k (x_k − x_ref,k)ᵀ Q (x_k − x_ref,k) · dt over the run: the closed loop's cost."""
    dx = logs["x"] - logs["ref"]
    return float(np.einsum("ki,i,ki->", dx, np.array(config.Q), dx) * config.dt)


@pytest.mark.slow
def test_rti_mode_tracks_like_the_converged_mode():
    # A faster reference than the default, so that one step per sample has work to do.
    config = NmpcConfig(dt=0.1)
    reference = Sinusoid(frequency=(1.6, 2.6))
    converged = run_closed_loop(config, SqpBackend(config), 3.0, reference)
    rti = run_closed_loop(
        config, SqpBackend(config, options=SqpOptions(mode="rti")), 3.0, reference
    )
    assert np.all(rti["stats"][:, STAT_INDEX["failures"]] == 0.0)
    assert np.max(np.abs(rti["torque"])) <= np.max(config.torque_limit)
    costs = tracking_cost(converged, config), tracking_cost(rti, config)
    # Measured: RTI's closed-loop cost within 0.1 % of the converged one here
    # (benchmarks/fast_nmpc.py prints it for more references and dt = 0.01).
    assert costs[1] <= 1.01 * costs[0], costs
    assert dataclasses.is_dataclass(rti["last_solution"])


# --- The benchmark script, end to end ---------------------------------------------------


@pytest.mark.slow
def test_benchmark_script_smoke_run(capsys):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "fast_nmpc.py"
    spec = importlib.util.spec_from_file_location("fast_nmpc_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    assert module.main(["--smoke"]) == 0
    out = capsys.readouterr().out
    for heading in ("per-step wall time", "RTI tracking cost", "against the horizon N"):
        assert heading in out
    assert "overhead = controller's share - solve" in out
    # do-mpc is never a dependency: without it the script says so and goes on.
    assert ("do-mpc" in out) and (module.do_mpc_available() or "[skip] do-mpc" in out)


@pytest.mark.slow
def test_horizons_benchmark_smoke_run(capsys):
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "horizons.py"
    spec = importlib.util.spec_from_file_location("horizons_benchmark", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    assert module.main(["--smoke", "--solvers", "fast (auto)", "mapped hpipm", "ipopt"]) == 0
    out = capsys.readouterr().out
    assert "N = 12: per-step wall time" in out and "per-step CPU time p50" in out
    assert "mapped hpipm faster than mapped qrqp" not in out  # mapped qrqp did not run
    assert "fast (auto), converged: N = 12 at" in out


def test_controller_counts_the_backends_fallbacks():
    # Hard cold starts through the controller: where SQP fails and IPOPT re-solves,
    # the statistics count the backend's fallback; elsewhere they count none.
    config = NmpcConfig()
    controller = NmpcController(config, backend=SqpBackend(config))
    seen = set()
    for problem in hard_problems(config, 60):
        simulator = Simulator(controller)
        context = simulator.get_mutable_context()
        controller.get_input_port_estimated_state().FixValue(context, problem.x0)
        nodes = np.column_stack([problem.x_ref, np.zeros((config.horizon + 1, 2))])
        controller.get_input_port_reference_preview().FixValue(context, nodes.ravel())
        simulator.AdvanceTo(0.5 * config.dt)  # exactly one update, at t = 0
        stats = controller.get_output_port_solver_statistics().Eval(context)
        solution = controller.get_last_solution(context)
        assert stats[STAT_INDEX["samples"]] == 1.0
        assert stats[STAT_INDEX["backend_fallbacks"]] == float(solution.fallback)
        assert np.all(np.abs(controller.get_output_port_control().Eval(context)) <= 20.0)
        seen.add(solution.fallback)
        if seen == {True, False}:
            break
    assert seen == {True, False}


def test_a_jit_solver_is_saved_on_disk_and_the_next_build_loads_it_bit_for_bit(
    tmp_path, monkeypatch, rng
):
    # A process of its own would find only the file: this one forgets its in-memory cache.
    monkeypatch.setenv("DRAKE_ARM_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(fast_backend, "_SOLVER_CACHE", {})
    config = NmpcConfig(dt=0.05)
    built = SqpBackend(config, options=SqpOptions(jit="on", fallback=False))
    assert built.jit_enabled and not built.jit_loaded
    saved = sorted(tmp_path.glob("nmpc_sqp_*.casadi"))
    assert len(saved) == 1
    monkeypatch.setattr(fast_backend, "_SOLVER_CACHE", {})
    loaded = SqpBackend(config, options=SqpOptions(jit="on", fallback=False))
    assert loaded.jit_enabled and loaded.jit_loaded
    assert sorted(tmp_path.glob("nmpc_sqp_*.casadi")) == saved
    for _ in range(5):
        problem = random_problem(rng, config, angle=1.0, speed=3.0)
        a, b = built.solve(problem), loaded.solve(problem)
        assert a.success and not a.fallback, a.fast_status
        assert np.array_equal(a.U, b.U) and np.array_equal(a.X, b.X)
        assert a.iterations == b.iterations
    # Another NLP (other weights) is another file; a damaged file is built again.
    other = SqpBackend(
        dataclasses.replace(config, Q=(100.0, 10.0, 1.0, 1.0)),
        options=SqpOptions(jit="on", fallback=False),
    )
    assert not other.jit_loaded and len(list(tmp_path.glob("nmpc_sqp_*.casadi"))) == 2
    saved[0].write_bytes(saved[0].read_bytes()[:1000])
    monkeypatch.setattr(fast_backend, "_SOLVER_CACHE", {})
    rebuilt = SqpBackend(config, options=SqpOptions(jit="on", fallback=False))
    assert rebuilt.jit_enabled and not rebuilt.jit_loaded
    problem = random_problem(rng, config, angle=1.0, speed=3.0)
    assert np.array_equal(rebuilt.solve(problem).U, built.solve(problem).U)


_BUILD_IN_ANOTHER_PROCESS = """
import json, sys
import numpy as np
from drake_arm.controllers.fast_backend import SqpBackend, SqpOptions
from drake_arm.controllers.ocp import NmpcConfig
from tests.test_fast_backend import random_problem
backend = SqpBackend(NmpcConfig(dt=0.05), options=SqpOptions(jit="on", fallback=False))
problem = random_problem(np.random.default_rng(7), NmpcConfig(dt=0.05), angle=1.0, speed=3.0)
solution = backend.solve(problem)
print(json.dumps({"loaded": backend.jit_loaded, "U": solution.U.tobytes().hex()}))
"""


def test_a_solver_built_by_another_process_loads_from_its_files_alone(tmp_path, monkeypatch):
    import json
    import subprocess

    root = Path(__file__).resolve().parents[1]
    env = {**__import__("os").environ, "DRAKE_ARM_CACHE_DIR": str(tmp_path),
           "PYTHONPATH": str(root)}  # fmt: skip
    built = subprocess.run([sys.executable, "-c", _BUILD_IN_ANOTHER_PROCESS], env=env,
                           capture_output=True, text=True, check=True, timeout=300)  # fmt: skip
    first = json.loads(built.stdout.strip().splitlines()[-1])
    assert first["loaded"] is False
    files = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))
    # The builder is gone (its temporary folder with it): this process loads the cache.
    monkeypatch.setenv("DRAKE_ARM_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(fast_backend, "_SOLVER_CACHE", {})
    config = NmpcConfig(dt=0.05)
    loaded = SqpBackend(config, options=SqpOptions(jit="on", fallback=False))
    assert loaded.jit_loaded
    problem = random_problem(np.random.default_rng(7), config, angle=1.0, speed=3.0)
    assert loaded.solve(problem).U.tobytes().hex() == first["U"]
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == files  # no writes
    # Without its library the saved solver does not load (in a new process: this one has
    # the library open): built again, not a crash.
    for library in tmp_path.rglob("*.so"):
        library.unlink()
    rebuilt = subprocess.run([sys.executable, "-c", _BUILD_IN_ANOTHER_PROCESS], env=env,
                             capture_output=True, text=True, check=True, timeout=300)  # fmt: skip
    again = json.loads(rebuilt.stdout.strip().splitlines()[-1])
    assert again == first  # not loaded, and the same answer
