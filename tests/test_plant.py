"""The Lagrangian LeafSystem against the MultibodyPlant parsed from the URDF."""

import numpy as np
import pytest
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import FirstOrderTaylorApproximation

from drake_arm import AddMultibodyArm, ArmParams, TwoLinkArm
from drake_arm import dynamics as d
from drake_arm.plant import URDF_PATH
from tests.conftest import random_states


@pytest.fixture(scope="module")
def multibody():
    builder = DiagramBuilder()
    arm = AddMultibodyArm(builder)
    return arm.plant, arm.plant.CreateDefaultContext()


def test_ports_and_sizes():
    arm = TwoLinkArm()
    assert arm.get_input_port(0).get_name() == "torque"
    assert arm.get_input_port(0).size() == 2
    assert arm.get_output_port_state().get_name() == "state"
    assert arm.get_output_port_state().size() == 4
    assert arm.coriolis == "lagrange" and arm.params == ArmParams()
    assert not arm.HasDirectFeedthrough(0, 0)


def test_lagrangian_plant_matches_multibody_plant(multibody, rng):
    plant, plant_context = multibody
    arm = TwoLinkArm()
    arm_context = arm.CreateDefaultContext()
    worst = 0.0
    for x in random_states(rng, 100, speed=10.0):
        # Torques beyond the motors' 20 N·m rating too: the plant must not clip them.
        u = rng.uniform(-60, 60, size=2)
        plant.SetPositionsAndVelocities(plant_context, x)
        plant.get_actuation_input_port().FixValue(plant_context, u)
        arm_context.SetContinuousState(x)
        arm.get_input_port_torque().FixValue(arm_context, u)
        expected = plant.EvalTimeDerivatives(plant_context).CopyToVector()
        actual = arm.EvalTimeDerivatives(arm_context).CopyToVector()
        np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-8)
        worst = max(worst, np.max(np.abs(actual - expected)))
    print(f"max |ẋ_lagrange - ẋ_multibody| over 100 samples: {worst:.2e}")


def test_paper_variant_differs_from_multibody_plant(multibody):
    # The check above can fail: the printed eq. (11) disagrees with Drake.
    plant, plant_context = multibody
    x = np.array([0.2, 0.9, 2.0, 1.0])
    plant.SetPositionsAndVelocities(plant_context, x)
    plant.get_actuation_input_port().FixValue(plant_context, [0.0, 0.0])
    expected = plant.EvalTimeDerivatives(plant_context).CopyToVector()
    paper = d.forward_dynamics(x, np.zeros(2), coriolis="paper")
    assert np.max(np.abs(paper - expected)) > 1.0


def test_multibody_mass_matrix_and_gravity_match(multibody, rng):
    plant, plant_context = multibody
    for x in random_states(rng, 20):
        plant.SetPositionsAndVelocities(plant_context, x)
        np.testing.assert_allclose(
            plant.CalcMassMatrix(plant_context), d.mass_matrix(x[:2]), atol=1e-12
        )
        # Drake's generalized gravity force is on the right-hand side: -G.
        np.testing.assert_allclose(
            -plant.CalcGravityGeneralizedForces(plant_context), d.gravity_terms(x[:2]), atol=1e-12
        )


def test_urdf_agrees_with_default_params():
    # Read the model with a bare MultibodyPlant, independently of AddMultibodyArm.
    plant = MultibodyPlant(0.0)
    Parser(plant).AddModels(str(URDF_PATH))
    plant.Finalize()
    p = ArmParams()
    context = plant.CreateDefaultContext()
    assert plant.CalcTotalMass(context) == pytest.approx(p.M1 + p.M2)
    assert plant.GetBodyByName("link1").default_mass() == pytest.approx(p.M1)
    assert plant.GetBodyByName("link2").default_mass() == pytest.approx(p.M2)
    assert [
        plant.get_joint_actuator(i).effort_limit() for i in plant.GetJointActuatorIndices()
    ] == [
        20.0,
        20.0,
    ]
    for q in ([0.0, 0.0], [0.7, -1.2]):
        plant.SetPositions(context, q)
        elbow, tip = d.forward_kinematics(q)
        for body, expected in (("link1", elbow), ("link2", tip)):
            X_WB = plant.GetBodyByName(body).EvalPoseInWorld(context)
            com_W = X_WB.multiply(plant.GetBodyByName(body).default_com())
            np.testing.assert_allclose(com_W[[0, 2]], expected, atol=1e-12)
            assert com_W[1] == pytest.approx(0.0)  # planar: the x-z plane


def test_multibody_arm_ports_and_param_checks():
    builder = DiagramBuilder()
    arm = AddMultibodyArm(builder, params=ArmParams(g=3.7))
    assert arm.torque_input_port.size() == 2 and arm.state_output_port.size() == 4
    context = arm.plant.CreateDefaultContext()
    arm.plant.SetPositions(context, [np.pi / 2, 0.0])
    np.testing.assert_allclose(
        -arm.plant.CalcGravityGeneralizedForces(context),
        d.gravity_terms([np.pi / 2, 0.0], ArmParams(g=3.7)),
    )
    with pytest.raises(ValueError, match=r"time_step = -0.1"):
        AddMultibodyArm(DiagramBuilder(), time_step=-0.1)


@pytest.mark.parametrize(
    "params", [ArmParams(M2=1.5), ArmParams(M1=0.7, M2=1.3, L1=0.8, L2=1.25, g=9.0)]
)
def test_multibody_arm_with_other_masses_and_lengths_matches_the_equations(params, rng):
    # The URDF rewritten with other params is an independent model of eqs. (5)-(15).
    arm = AddMultibodyArm(DiagramBuilder(), params=params)
    plant = arm.plant
    context = plant.CreateDefaultContext()
    for x in random_states(rng, 30, speed=10.0):
        u = rng.uniform(-60, 60, size=2)
        plant.SetPositionsAndVelocities(context, x)
        plant.get_actuation_input_port().FixValue(context, u)
        expected = d.forward_dynamics(x, u, params)
        actual = plant.EvalTimeDerivatives(context).CopyToVector()
        np.testing.assert_allclose(actual, expected, rtol=0, atol=1e-8)
    # And it differs from Table 1's arm: the test can fail.
    x, u = np.array([0.3, -0.4, 1.0, 2.0]), np.zeros(2)
    plant.SetPositionsAndVelocities(context, x)
    plant.get_actuation_input_port().FixValue(context, u)
    default = d.forward_dynamics(x, u, ArmParams(g=params.g))
    assert np.max(np.abs(plant.EvalTimeDerivatives(context).CopyToVector() - default)) > 0.1


def test_scalar_conversion_linearises_like_casadi():
    # Drake's linearisation of the AutoDiffXd-converted arm at the upright
    # rest equals CasADi's Jacobian of the same equations.
    import casadi as ca

    arm = TwoLinkArm()
    context = arm.CreateDefaultContext()
    x0 = np.array([0.1, -0.2, 0.0, 0.0])
    u0 = d.gravity_terms(x0[:2])
    context.SetContinuousState(x0)
    arm.get_input_port_torque().FixValue(context, u0)
    linear = FirstOrderTaylorApproximation(arm, context)
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u", 2)
    f = d.forward_dynamics(x, u)
    jac = ca.Function("linearised", [x, u], [ca.jacobian(f, x), ca.jacobian(f, u)])
    A, B = (np.array(m) for m in jac(x0, u0))
    np.testing.assert_allclose(linear.A(), A, atol=1e-12)
    np.testing.assert_allclose(linear.B(), B, atol=1e-12)
    assert TwoLinkArm().ToSymbolic() is not None
