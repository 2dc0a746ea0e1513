"""The equations of motion against identities, hand computations and other tools."""

import casadi as ca
import numpy as np
import pytest
from pydrake.autodiffutils import AutoDiffXd, ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.symbolic import Evaluate, Expression, Variable
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator

from drake_arm import ArmParams, TwoLinkArm
from drake_arm import dynamics as d
from tests.conftest import random_states

PARAMS = ArmParams()


def test_mass_matrix_is_symmetric_positive_definite(rng):
    for x in random_states(rng, 100):
        M = d.mass_matrix(x[:2])
        np.testing.assert_array_equal(M, M.T)
        assert np.all(np.linalg.eigvalsh(M) > 0)


def test_mass_matrix_hand_values():
    # θ2 = 0: D1 = 2·1 + 1 + 2 = 5, D2 = 2, D4 = 1 (eqs. (6)-(8), Table 1).
    np.testing.assert_allclose(d.mass_matrix([0.4, 0.0]), [[5.0, 2.0], [2.0, 1.0]])
    # θ2 = π/2: the cos terms vanish.
    np.testing.assert_allclose(d.mass_matrix([0.4, np.pi / 2]), [[3.0, 1.0], [1.0, 1.0]])


def test_gravity_at_horizontal_pose():
    # q = [π/2, 0]: both links point along +x. G = ∂V/∂q is the holding
    # torque; its sign is negative because a positive torque would turn the
    # arm further towards +x and down. |G1| = (M1 + M2)·g·L1 + M2·g·L2.
    G = d.gravity_terms([np.pi / 2, 0.0])
    np.testing.assert_allclose(G, [-29.43, -9.81], rtol=0, atol=1e-12)
    # Upright is an equilibrium.
    np.testing.assert_allclose(d.gravity_terms([0.0, 0.0]), [0.0, 0.0], atol=1e-15)


def _energy_rate_symbolic(coriolis):
    """d/dt (T + V) = ∂E/∂x · f(x, u), by CasADi's differentiation of E."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    energy = d.kinetic_energy(x) + d.potential_energy(x)
    rate = ca.jtimes(energy, x, d.forward_dynamics(x, u, coriolis=coriolis))
    return ca.Function("rate", [x, u], [rate])


def test_power_balance_lagrange(rng):
    rate = _energy_rate_symbolic("lagrange")
    for x in random_states(rng, 100):
        u = rng.uniform(-20, 20, size=2)
        assert float(rate(x, u)) == pytest.approx(u @ x[2:], abs=1e-9)


def test_power_balance_fails_for_paper_variant(rng):
    # Eq. (11) as printed does work on the arm that no torque supplies:
    # the residual is (C2_lagrange - C2_paper)·θ̇2 = h·θ̇1·(θ̇1 + θ̇2)·θ̇2.
    rate = _energy_rate_symbolic("paper")
    x = np.array([0.3, 0.8, 1.5, -0.5])
    u = np.zeros(2)
    h = PARAMS.M2 * PARAMS.L1 * PARAMS.L2 * np.sin(x[1])
    expected_spurious_power = h * x[2] * (x[2] + x[3]) * x[3]
    assert float(rate(x, u)) == pytest.approx(expected_spurious_power, abs=1e-12)
    assert abs(expected_spurious_power) > 0.1


def _energy_drift(coriolis, x0, duration=10.0):
    """Relative change of T + V over ``duration`` with τ = 0 (Drake's RK5)."""
    arm = TwoLinkArm(coriolis=coriolis)
    simulator = Simulator(arm)
    context = simulator.get_mutable_context()
    arm.get_input_port_torque().FixValue(context, [0.0, 0.0])
    context.SetContinuousState(x0)
    integrator = ResetIntegratorFromFlags(simulator, "runge_kutta5", 0.01)
    integrator.set_target_accuracy(1e-10)

    def energy():
        x = context.get_continuous_state_vector().CopyToVector()
        return d.kinetic_energy(x) + d.potential_energy(x)

    e0 = energy()
    simulator.AdvanceTo(duration)
    assert context.get_time() == duration
    e1 = energy()
    # V ranges over ±29.43 J, so scale by the energy's natural size too.
    return abs(e1 - e0) / max(abs(e0), 1.0)


def test_energy_conserved_lagrange(rng):
    drifts = [_energy_drift("lagrange", x0) for x0 in random_states(rng, 20, speed=2.0)]
    assert max(drifts) < 1e-6, drifts


def test_energy_drift_paper_variant_is_large(rng):
    # Documented in the README: eq. (11) gains or loses energy at order one.
    drifts = [_energy_drift("paper", x0) for x0 in random_states(rng, 20, speed=2.0)]
    assert np.median(drifts) > 1e-2, drifts


def test_inverse_dynamics_inverts_forward_dynamics(rng):
    for coriolis in d.CORIOLIS_VARIANTS:
        for x in random_states(rng, 50):
            u = rng.uniform(-20, 20, size=2)
            vdot = d.forward_dynamics(x, u, coriolis=coriolis)[2:]
            tau = d.inverse_dynamics(x[:2], x[2:], vdot, coriolis=coriolis)
            np.testing.assert_allclose(tau, u, rtol=0, atol=1e-10)


def test_vectorised_evaluation_matches_loop(rng):
    xs = random_states(rng, 7)
    us = rng.uniform(-20, 20, size=(7, 2))
    batch = d.forward_dynamics(xs.T, us.T)
    for i in range(7):
        np.testing.assert_allclose(batch[:, i], d.forward_dynamics(xs[i], us[i]))


def test_rk4_converges_at_fourth_order():
    x0 = np.array([0.4, -0.6, 0.5, 1.0])
    u = np.array([3.0, -1.0])
    T = 0.4

    def integrate(h):
        x = x0
        for _ in range(round(T / h)):
            x = d.rk4_step(x, u, h)
        return x

    reference = integrate(T / 2048)
    errors = [np.linalg.norm(integrate(T / n) - reference) for n in (8, 16, 32)]
    ratios = [errors[0] / errors[1], errors[1] / errors[2]]
    for ratio in ratios:
        assert 14.0 < ratio < 18.0, (errors, ratios)


def _random_xu(rng):
    x = random_states(rng, 1)[0]
    return x, rng.uniform(-20, 20, size=2)


def _central_difference_jacobian(f, z, eps=1e-6):
    columns = []
    for i in range(len(z)):
        step = np.zeros_like(z)
        step[i] = eps
        columns.append((f(z + step) - f(z - step)) / (2 * eps))
    return np.column_stack(columns)


def _f_of_z(z, coriolis="lagrange"):
    return d.forward_dynamics(z[:4], z[4:], coriolis=coriolis)


@pytest.mark.parametrize("coriolis", d.CORIOLIS_VARIANTS)
def test_casadi_matches_floats_and_finite_differences(rng, coriolis):
    for cas_type in (ca.SX, ca.MX):
        z = cas_type.sym("z", 6)
        f = d.forward_dynamics(z[:4], z[4:], coriolis=coriolis)
        fun = ca.Function("f", [z], [f, ca.jacobian(f, z)])
        for _ in range(10):
            x, u = _random_xu(rng)
            z0 = np.concatenate([x, u])
            value, jac = (np.array(a) for a in fun(z0))
            np.testing.assert_allclose(value.ravel(), _f_of_z(z0, coriolis), rtol=1e-14, atol=1e-12)
            fd = _central_difference_jacobian(lambda zz: _f_of_z(zz, coriolis), z0)
            np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-6)


def test_autodiff_matches_floats_and_finite_differences(rng):
    for _ in range(10):
        x, u = _random_xu(rng)
        z0 = np.concatenate([x, u])
        z_ad = InitializeAutoDiff(z0).ravel()
        f_ad = _f_of_z(z_ad)
        assert isinstance(f_ad[0], AutoDiffXd)
        np.testing.assert_allclose(ExtractValue(f_ad).ravel(), _f_of_z(z0), rtol=1e-14)
        fd = _central_difference_jacobian(_f_of_z, z0)
        np.testing.assert_allclose(ExtractGradient(f_ad), fd, rtol=1e-6, atol=1e-6)


def test_symbolic_expression_matches_floats(rng):
    z_vars = [Variable(f"z{i}") for i in range(6)]
    f_sym = _f_of_z(np.array([Expression(v) for v in z_vars]))
    for _ in range(5):
        x, u = _random_xu(rng)
        z0 = np.concatenate([x, u])
        env = dict(zip(z_vars, z0, strict=True))
        value = Evaluate(f_sym, env).ravel()
        np.testing.assert_allclose(value, _f_of_z(z0), rtol=1e-12)


def test_forward_kinematics_hand_values():
    elbow, tip = d.forward_kinematics([0.0, 0.0])
    np.testing.assert_allclose(elbow, [0.0, 1.0], atol=1e-15)  # upright: z = L1
    np.testing.assert_allclose(tip, [0.0, 2.0], atol=1e-15)
    elbow, tip = d.forward_kinematics([np.pi / 2, -np.pi / 2])
    np.testing.assert_allclose(elbow, [1.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(tip, [1.0, 1.0], atol=1e-15)


@pytest.mark.parametrize(
    "call, name",
    [
        (lambda: d.forward_dynamics(np.zeros(3), np.zeros(2)), "x"),
        (lambda: d.forward_dynamics(np.zeros(4), np.zeros(3)), "u"),
        (lambda: d.mass_matrix(np.zeros(4)), "q"),
        (lambda: d.forward_dynamics(ca.SX.sym("x", 5), np.zeros(2)), "x"),
        (lambda: d.inverse_dynamics(np.zeros(2), np.zeros(2), np.zeros(1)), "vdot"),
    ],
)
def test_wrong_sizes_are_clear_errors(call, name):
    with pytest.raises(ValueError, match=rf"^{name} has shape .* expected"):
        call()


def test_unknown_coriolis_variant():
    with pytest.raises(ValueError, match=r"coriolis = 'christoffel' .* \('lagrange', 'paper'\)"):
        d.forward_dynamics(np.zeros(4), np.zeros(2), coriolis="christoffel")
    with pytest.raises(ValueError, match="coriolis = 'Paper'"):
        TwoLinkArm(coriolis="Paper")
