"""Tests of the shared NLP transcription (drake_arm/controllers/transcription.py).

Oracles: the NLP's own constraint expressions (defects, x_0 = x̂), numpy
packing, the node layout of the multipliers, and the backends built on one
Transcription (same objects, no second copy, the same answers).
"""

import casadi as ca
import numpy as np
import pytest

from drake_arm.arm_model import EquationsArmModel
from drake_arm.controllers import ocp
from drake_arm.controllers.casadi_backend import CasadiBackend
from drake_arm.controllers.drake_backend import DrakeBackend
from drake_arm.controllers.fast_backend import FatropBackend, SqpBackend, SqpOptions
from drake_arm.controllers.ocp import NmpcConfig
from drake_arm.controllers.transcription import Multipliers, Transcription, transcription_for
from drake_arm.references import Sinusoid
from tests.conftest import preview_at

CONFIG = NmpcConfig(horizon=4)
NO_JIT = SqpOptions(jit="off")


@pytest.fixture(scope="module")
def transcription():
    return Transcription(CONFIG)


def _problem(config=CONFIG, x0=(0.1, -0.2, 0.3, 0.0)):
    return ocp.make_problem(np.array(x0), preview_at(Sinusoid(), 0.3, config), config)


def test_sizes_bounds_and_packing(transcription, rng):
    N, NX, NU = CONFIG.horizon, CONFIG.nx, CONFIG.nu
    t = transcription
    assert (t.num_x, t.num_u, t.num_w, t.num_g) == (
        NX * (N + 1),
        NU * N,
        NX * (N + 1) + NU * N,
        NX * (N + 1),
    )
    assert t.num_p == NX + NX * (N + 1) + NU * N
    assert t.nlp["x"].size1() == t.num_w and t.nlp["g"].size1() == t.num_g
    assert t.oracle.name_in() == ["x", "p"] and t.oracle.name_out() == ["f", "g"]
    x_min, x_max = CONFIG.state_bounds()
    u_min, u_max = CONFIG.torque_bounds()
    np.testing.assert_array_equal(t.lower[:NX], -np.inf)  # x_0 free, pinned by x_0 = x̂
    np.testing.assert_array_equal(t.upper[NX : 2 * NX], x_max)
    np.testing.assert_array_equal(t.lower[t.num_x :], np.tile(u_min, N))
    np.testing.assert_array_equal(np.asarray(t.lower_dm).ravel(), t.lower)
    np.testing.assert_array_equal(np.asarray(t.g_zero).ravel(), np.zeros(t.num_g))
    assert not t.lower.flags.writeable and not t.upper.flags.writeable
    assert np.all(x_min < x_max)
    X, U = rng.normal(size=(N + 1, NX)), rng.normal(size=(N, NU))
    X2, U2 = t.unpack(t.pack(X, U))
    np.testing.assert_array_equal(X2, X)
    np.testing.assert_array_equal(U2, U)
    problem = _problem()
    p = t.parameters(problem)
    np.testing.assert_array_equal(t.parameters(problem, out=np.zeros(t.num_p)), p)
    np.testing.assert_array_equal(p[:NX], problem.x0)


def test_the_nlp_functions_agree_with_each_other(transcription, rng):
    t = transcription
    N, NX, NU = CONFIG.horizon, CONFIG.nx, CONFIG.nu
    problem = _problem()
    X, U = 0.3 * rng.normal(size=(N + 1, NX)), rng.normal(size=(N, NU))
    w, p = t.pack(X, U), t.parameters(problem)
    cost, g = (np.asarray(v).ravel() for v in t.oracle(w, p))
    # Cost: the backends' objective; g = [x_0 − x̂; x_{k+1} − F(x_k, u_k)].
    assert cost[0] == pytest.approx(
        ocp.plan_cost(problem, X, U, CONFIG.Q, CONFIG.R, t.terminal_weight), rel=1e-12
    )
    np.testing.assert_allclose(g[:NX], X[0] - problem.x0, atol=1e-15)
    for k in range(N):
        expected = X[k + 1] - t.model_step(X[k], U[k])
        np.testing.assert_allclose(g[NX * (k + 1) : NX * (k + 2)], expected, atol=1e-12)
    # The defects' Function: g[2n:] and its Jacobian, with the structural non-zeros.
    function, sparsity = t.defect_function()
    assert t.defect_function()[0] is function  # built once
    d, J = (np.asarray(v) for v in function(w))
    np.testing.assert_array_equal(d.ravel(), g[NX:])
    assert J.shape == (NX * N, t.num_w)
    mask = np.zeros(J.shape, dtype=bool)
    mask[tuple(np.array(sparsity).T)] = True
    assert np.all(J[~mask] == 0)
    step = 1e-7
    column = t.num_x + 1  # u_0[1]
    w_plus = w.copy()
    w_plus[column] += step
    fd = (np.asarray(function(w_plus)[0]).ravel() - d.ravel()) / step
    np.testing.assert_allclose(J[:, column], fd, atol=1e-5)


def test_shift_multipliers_moves_every_block_one_node(transcription):
    t = transcription
    N, NX, NU = CONFIG.horizon, CONFIG.nx, CONFIG.nu
    lam_X = np.arange(N + 1)[:, None] + np.zeros((N + 1, NX))
    lam_U = 10 + np.arange(N)[:, None] + np.zeros((N, NU))
    lam_g = 100 + np.arange(N + 1)[:, None] + np.zeros((N + 1, NX))
    data = Multipliers(np.concatenate([lam_X.ravel(), lam_U.ravel()]), lam_g.ravel())
    with pytest.raises(ValueError):
        data.lam_x[0] = 1.0  # read-only
    shifted = t.shift_multipliers(data)
    X, U = t.unpack(np.array(shifted.lam_x))
    np.testing.assert_array_equal(X[:, 0], [0, 2, 3, 4, 4])  # x_0 has no bounds
    np.testing.assert_array_equal(U[:, 0], [11, 12, 13, 13])
    np.testing.assert_array_equal(shifted.lam_g.reshape(N + 1, NX)[:, 0], [101, 102, 103, 104, 104])


def test_linearised_transcription_steps_with_the_linear_model():
    t = Transcription(CONFIG, linearize_about=[0.2, -0.1])
    A, B, x_rest, u_rest = t.linearization
    x, u = x_rest + 0.1, u_rest - 0.5
    np.testing.assert_allclose(
        t.model_step(x, u), x_rest + A @ (x - x_rest) + B @ (u - u_rest), atol=1e-12
    )
    assert t.linearize_about == (0.2, -0.1)
    assert isinstance(t.step_function, ca.Function)


def test_transcription_for_checks_what_it_is_given(transcription):
    assert transcription_for(CONFIG, transcription=transcription) is transcription
    assert (
        transcription_for(CONFIG, EquationsArmModel(), transcription=transcription) is transcription
    )
    with pytest.raises(ValueError, match="another config"):
        transcription_for(NmpcConfig(horizon=5), transcription=transcription)
    with pytest.raises(ValueError, match="another config"):
        transcription_for(CONFIG, linearize_about=[0.1, 0.0], transcription=transcription)
    with pytest.raises(TypeError, match="must be a Transcription"):
        transcription_for(CONFIG, transcription="nlp")
    with pytest.raises(TypeError, match="must be an NmpcConfig"):
        Transcription("config")
    linear = Transcription(CONFIG, linearize_about=[0.2, -0.1])
    with pytest.raises(ValueError, match="without linearize_about"):
        DrakeBackend(CONFIG, transcription=linear)


def test_backends_share_one_transcription(transcription):
    t = transcription
    ipopt = CasadiBackend(CONFIG, transcription=t)
    sqp = SqpBackend(CONFIG, options=NO_JIT, transcription=t)
    fatrop = FatropBackend(CONFIG, transcription=t)
    drake = DrakeBackend(CONFIG, transcription=t)
    assert not isinstance(sqp, CasadiBackend) and not isinstance(fatrop, CasadiBackend)
    for backend in (ipopt, sqp, fatrop, drake):
        assert backend.transcription is t
        assert backend.model is t.model
        assert backend.terminal_weight is t.terminal_weight
    assert sqp.ipopt.transcription is t
    assert sqp.variable_bounds[0] is t.lower and sqp.variable_bounds[1] is t.upper
    problem = _problem()
    expected = ipopt.solve(problem)
    for backend in (sqp, fatrop, drake):
        solution = backend.solve(problem)
        assert solution.success, solution.status
        np.testing.assert_allclose(solution.u0, expected.u0, atol=1e-4)
    # The warm start of the SQP backend carries multipliers (its own or IPOPT's).
    shifted = sqp.shift(sqp.solve(problem), x0=problem.x0)
    assert isinstance(shifted.warm_start_data, Multipliers)
    assert isinstance(sqp.shift(expected).warm_start_data, Multipliers)


def test_the_ipopt_fallback_is_built_only_when_a_run_can_need_it(transcription):
    never = SqpBackend(
        CONFIG, options=SqpOptions(jit="off", fallback=False), transcription=transcription
    )
    assert never._ipopt is None  # built on first use of .ipopt
    assert never.ipopt is never.ipopt and never._ipopt is not None
    for options in (NO_JIT, SqpOptions(jit="off", mode="rti")):
        backend = SqpBackend(CONFIG, options=options, transcription=transcription)
        assert backend._ipopt is not None
