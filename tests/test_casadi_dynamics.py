"""The CasADi equations of motion generated from a MultibodyPlant, against Drake itself.

Oracles: ``CalcTimeDerivatives`` (forward dynamics), ``CalcMassMatrix``,
``CalcBiasTerm`` and ``CalcGravityGeneralizedForces`` (inverse dynamics),
``CalcPointsPositions`` (kinematics) and the hand-written equations of
:mod:`drake_arm.dynamics` for the paper's arm. Tolerances are relative to the
largest entry of the reference value.
"""

import casadi as ca
import numpy as np
import pytest
from pydrake.common import FindResourceOrThrow
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant

from drake_arm import dynamics
from drake_arm.casadi_dynamics import CasadiDynamics
from drake_arm.plant import URDF_PATH
from drake_arm.resources import MODELS_DIR

RTOL_DRAKE = 1e-9  # against Drake's own O(n) algorithms, in double precision
RTOL_HAND = 1e-12  # against the hand-written two-link equations
SAMPLES = 100

# Non-diagonal inertia, valid (its principal moments obey the triangle inequality).
_INERTIA = 'ixx="{a}" iyy="{b}" izz="{c}" ixy="0.002" ixz="-0.0015" iyz="0.001"'


def _link(name, mass, com="0 0 0.1", rpy="0.1 -0.2 0.3", moments=(0.05, 0.04, 0.03)):
    a, b, c = (mass * m for m in moments)
    return f"""
  <link name="{name}">
    <inertial>
      <origin xyz="{com}" rpy="{rpy}"/>
      <mass value="{mass}"/>
      <inertia {_INERTIA.format(a=a, b=b, c=c)}/>
    </inertial>
  </link>"""


def _joint(name, kind, parent, child, xyz, rpy, axis, damping=0.0):
    return f"""
  <joint name="{name}" type="{kind}">
    <parent link="{parent}"/><child link="{child}"/>
    <origin xyz="{xyz}" rpy="{rpy}"/>
    <axis xyz="{axis}"/>
    <dynamics damping="{damping}"/>
  </joint>"""


def _transmission(joint, rotor_inertia, gear_ratio):
    return f"""
  <transmission type="SimpleTransmission" name="{joint}_trans">
    <actuator name="{joint}_motor">
      <drake:rotor_inertia value="{rotor_inertia}"/>
      <drake:gear_ratio value="{gear_ratio}"/>
    </actuator>
    <joint name="{joint}"/>
    <mechanicalReduction>1</mechanicalReduction>
  </transmission>"""


def _robot(name, body):
    header = f'<robot name="{name}" xmlns:drake="http://drake.mit.edu">'
    return f'{header}\n  <link name="world"/>{body}\n</robot>'


# A 3-DOF spatial arm: a rotated base weld, a skew revolute axis, a prismatic
# joint, a fixed joint between two links with mass, damping and rotor inertia.
SPATIAL_3DOF = _robot(
    "spatial3",
    _link("base", 2.0)
    + _joint("base_weld", "fixed", "world", "base", "0.1 -0.2 0.3", "0.2 0.1 -0.4", "1 0 0")
    + _link("link1", 1.5)
    + _joint("j1", "revolute", "base", "link1", "0 0 0.2", "0 0 0.5", "0 0 1", damping=0.3)
    + _link("link2", 1.2, com="0.05 0.02 0.15")
    + _joint(
        "j2",
        "continuous",
        "link1",
        "link2",
        "0.05 0 0.3",
        "1.5707963267948966 0 0",
        "0.36 0.48 0.8",
        damping=0.1,
    )
    + _link("link2b", 0.4, com="0.02 0 0.03", rpy="0 0 0")
    + _joint("mid_weld", "fixed", "link2", "link2b", "0 0.1 0.25", "0.3 0.2 0.1", "1 0 0")
    + _link("link3", 0.8, com="0 0 0.05")
    + _joint("j3", "prismatic", "link2b", "link3", "0 0 0.1", "-0.3 0.4 0", "0 1 0", damping=0.5)
    + _transmission("j1", 2e-4, 50.0)
    + _transmission("j2", 1e-4, 30.0)
    + _transmission("j3", 0.0, 1.0),
)

# A 7-DOF arm: mixed axes (signed, skew), joint origins rotated by exact right
# angles (snapped) and by general angles, a fixed joint in the middle and one
# prismatic joint.
_ARM7 = [  # joint, type, xyz, rpy, axis, damping, rotor inertia, gear ratio
    ("a1", "revolute", "0 0 0.15", "0 0 0", "0 0 1", 0.5, 3e-4, 100.0),
    ("a2", "revolute", "0 0 0.2", "1.5707963267948966 0 0", "0 0 1", 0.4, 3e-4, 100.0),
    ("a3", "revolute", "0 -0.2 0", "-1.5707963267948966 0 0", "0 0 1", 0.3, 1e-4, 80.0),
    ("a4", "revolute", "0.02 0 0.2", "0.1 -0.2 0.15", "0 -1 0", 0.3, 1e-4, 80.0),
    ("a5", "prismatic", "0 0 0.1", "0 1.5707963267948966 0", "1 0 0", 2.0, 0.0, 1.0),
    ("a6", "revolute", "0 0.05 0.15", "0.4 0 -0.3", "0.6 0 -0.8", 0.1, 5e-5, 60.0),
    ("a7", "revolute", "0 0 0.08", "0 0 1.5707963267948966", "1 0 0", 0.05, 5e-5, 60.0),
]


def _arm7() -> str:
    body = _link("base", 3.0) + _joint(
        "base_weld", "fixed", "world", "base", "0 0 0", "0 0 0", "1 0 0"
    )
    parent = "base"
    for k, (name, kind, xyz, rpy, axis, damping, *_) in enumerate(_ARM7):
        child = f"l{k + 1}"
        body += _link(child, 2.0 - 0.2 * k, com=f"0.01 -0.02 {0.05 + 0.01 * k}")
        body += _joint(name, kind, parent, child, xyz, rpy, axis, damping)
        parent = child
        if k == 3:  # the fixed joint in the middle of the chain, carrying a mass
            body += _link("l4_cover", 0.5, com="0.03 0 0.02")
            body += _joint(
                "cover_weld", "fixed", "l4", "l4_cover", "0 0.04 0.1", "0.5 0.2 0", "1 0 0"
            )
            parent = "l4_cover"
    for name, *_, rotor, gear in _ARM7:
        body += _transmission(name, rotor, gear)
    return _robot("arm7", body)


ARM_7DOF = _arm7()

# The KUKA iiwa14's kinematics (joint origins of Drake's iiwa14 URDF, every axis z,
# twists of ±90° and 180°: the snapped, sparse case) with made-up inertias.
_PI, _HALF = "3.141592653589793", "1.5707963267948966"
_IIWA = [
    ("0 0 0.1575", "0 0 0"),
    ("0 0 0.2025", f"{_HALF} 0 {_PI}"),
    ("0 0.2045 0", f"{_HALF} 0 {_PI}"),
    ("0 0 0.2155", f"{_HALF} 0 0"),
    ("0 0.1845 0", f"-{_HALF} {_PI} 0"),
    ("0 0 0.2155", f"{_HALF} 0 0"),
    ("0 0.081 0", f"-{_HALF} {_PI} 0"),
]
IIWA_LIKE = _robot(
    "iiwa_like",
    _link("iiwa_link_0", 5.0)
    + _joint("iiwa_weld", "fixed", "world", "iiwa_link_0", "0 0 0", "0 0 0", "1 0 0")
    + "".join(
        _link(f"iiwa_link_{k + 1}", 4.0 - 0.4 * k, com=f"0 -0.03 {0.12 - 0.01 * k}", rpy="0 0 0")
        + _joint(
            f"iiwa_joint_{k + 1}",
            "revolute",
            f"iiwa_link_{k}",
            f"iiwa_link_{k + 1}",
            xyz,
            rpy,
            "0 0 1",
            damping=0.5,
        )
        for k, (xyz, rpy) in enumerate(_IIWA)
    )
    + "".join(_transmission(f"iiwa_joint_{k + 1}", 0.0, 1.0) for k in range(7)),
)

# A tree, not a chain: two branches on the first link.
TREE_3DOF = _robot(
    "tree",
    _link("trunk", 1.0)
    + _joint("t1", "revolute", "world", "trunk", "0 0 0.1", "0 0 0", "0 0 1", 0.2)
    + _link("left", 0.7)
    + _joint("t2", "revolute", "trunk", "left", "0.2 0 0.1", "0 0.3 0", "0 1 0", 0.1)
    + _link("right", 0.9)
    + _joint("t3", "revolute", "trunk", "right", "-0.2 0 0.1", "0.2 0 0", "1 0 0")
    + _transmission("t1", 1e-4, 20.0)
    + _transmission("t2", 0.0, 1.0)
    + _transmission("t3", 0.0, 1.0),
)


def _parse(source, weld=None, clip=False) -> MultibodyPlant:
    """A continuous plant of a URDF file or string; effort limits removed unless ``clip``.

    Drake clips u at the effort limits, the generated model does not (it is smooth in u;
    the NMPC bounds u), so the oracles run unclipped as ``drake_arm.plant`` does."""
    plant = MultibodyPlant(time_step=0.0)
    parser = Parser(plant)
    if source.lstrip().startswith("<"):
        parser.AddModelsFromString(source, "urdf")
    else:
        (model,) = parser.AddModels(source)
        if weld is not None:
            plant.WeldFrames(plant.world_frame(), plant.GetFrameByName(weld, model))
    if not clip:
        for actuator in plant.GetJointActuatorIndices():
            plant.get_joint_actuator(actuator).set_effort_limit(np.inf)
    plant.Finalize()
    return plant


MODELS = {
    "two_link_arm": lambda: _parse(str(URDF_PATH)),
    "pendulum": lambda: _parse(FindResourceOrThrow("drake/examples/pendulum/Pendulum.urdf")),
    "spatial_3dof": lambda: _parse(SPATIAL_3DOF),
    "tree_3dof": lambda: _parse(TREE_3DOF),
    "arm_7dof": lambda: _parse(ARM_7DOF),
    "iiwa_like_7dof": lambda: _parse(IIWA_LIKE),
    # The shipped models (drake_arm/models): the 3-DOF arm and the KUKA iiwa14 with Drake's
    # published inertias and damping 0.5 N·m·s/rad on every joint.
    "three_link_arm": lambda: _parse(str(MODELS_DIR / "three_link_arm.urdf")),
    "iiwa14": lambda: _parse(str(MODELS_DIR / "iiwa14.urdf")),
}


@pytest.fixture(params=list(MODELS))
def model(request):
    plant = MODELS[request.param]()
    return plant, CasadiDynamics(plant)


def _random_state(rng, plant):
    """q, v, u: q inside the joints' ranges."""
    lower, upper = plant.GetPositionLowerLimits(), plant.GetPositionUpperLimits()
    q = rng.uniform(np.maximum(lower, -np.pi), np.minimum(upper, np.pi))
    v = rng.uniform(-3.0, 3.0, plant.num_velocities())
    u = rng.uniform(-20.0, 20.0, plant.num_actuators())
    return q, v, u


def _drake_xdot(plant, context, q, v, u):
    plant.SetPositions(context, q)
    plant.SetVelocities(context, v)
    plant.get_actuation_input_port().FixValue(context, u)
    return plant.EvalTimeDerivatives(context).CopyToVector()


def _relative(got, reference):
    got, reference = np.ravel(np.asarray(got, dtype=float)), np.ravel(reference)
    return np.max(np.abs(got - reference)) / max(np.max(np.abs(reference)), 1e-300)


def _actuation_inverse(plant):
    return np.linalg.pinv(plant.MakeActuationMatrix())


def test_forward_dynamics_matches_drake(model, rng):
    plant, dyn = model
    context = plant.CreateDefaultContext()
    worst = 0.0
    for _ in range(SAMPLES):
        q, v, u = _random_state(rng, plant)
        reference = _drake_xdot(plant, context, q, v, u)
        worst = max(worst, _relative(dyn.forward_dynamics(np.concatenate([q, v]), u), reference))
    assert worst <= RTOL_DRAKE


def test_inverse_dynamics_matches_drake_and_round_trips(model, rng):
    plant, dyn = model
    context = plant.CreateDefaultContext()
    B_inv = _actuation_inverse(plant)
    damping = np.concatenate(
        [plant.get_joint(j).default_damping_vector() for j in plant.GetJointIndices()]
    )
    for _ in range(SAMPLES):
        q, v, _ = _random_state(rng, plant)
        vdot = rng.uniform(-5.0, 5.0, plant.num_velocities())
        plant.SetPositions(context, q)
        plant.SetVelocities(context, v)
        # M v̇ + C − τ_g = B u − d v, Drake's reflected inertia inside M.
        tau = (
            plant.CalcMassMatrix(context) @ vdot
            + plant.CalcBiasTerm(context)
            - plant.CalcGravityGeneralizedForces(context)
            + damping * v
        )
        u = np.asarray(dyn.inverse_dynamics(q, v, vdot)).ravel()
        assert _relative(u, B_inv @ tau) <= RTOL_DRAKE
        # Drake, driven by that u, accelerates by v̇; so does the generated model.
        assert _relative(_drake_xdot(plant, context, q, v, u)[len(q) :], vdot) <= RTOL_DRAKE
        assert (
            _relative(dyn.forward_dynamics(np.concatenate([q, v]), u)[len(q) :], vdot) <= RTOL_DRAKE
        )


def test_mass_matrix_and_gravity_match_drake(model, rng):
    plant, dyn = model
    context = plant.CreateDefaultContext()
    B_inv = _actuation_inverse(plant)
    for _ in range(20):
        q, _, _ = _random_state(rng, plant)
        plant.SetPositions(context, q)
        M = np.asarray(dyn.mass_matrix(q))
        assert _relative(M, plant.CalcMassMatrix(context)) <= RTOL_DRAKE
        np.testing.assert_allclose(M, M.T, rtol=0, atol=1e-14 * np.max(np.abs(M)))
        holding = B_inv @ -plant.CalcGravityGeneralizedForces(context)
        np.testing.assert_allclose(
            np.asarray(dyn.gravity_torque(q)).ravel(),
            holding,
            rtol=0,
            atol=1e-12 * (1 + np.max(np.abs(holding))),
        )


def test_frame_position_matches_drake(model, rng):
    plant, dyn = model
    context = plant.CreateDefaultContext()
    bodies = [
        plant.get_body(b)
        for b in plant.GetBodyIndices(
            plant.GetModelInstanceByName(
                plant.GetModelInstanceName(
                    plant.get_joint(plant.GetJointIndices()[-1]).model_instance()
                )
            )
        )
    ]
    for _ in range(10):
        q, _, _ = _random_state(rng, plant)
        plant.SetPositions(context, q)
        for body in bodies:
            offset = rng.uniform(-0.5, 0.5, 3)
            reference = plant.CalcPointsPositions(
                context, body.body_frame(), offset, plant.world_frame()
            )
            got = np.asarray(dyn.frame_position(q, body.name(), offset)).ravel()
            np.testing.assert_allclose(got, reference.ravel(), rtol=0, atol=1e-12)


def test_two_link_arm_matches_the_hand_written_equations(rng):
    plant = MODELS["two_link_arm"]()
    dyn = CasadiDynamics(plant)
    for _ in range(SAMPLES):
        q, v, u = _random_state(rng, plant)
        x = np.concatenate([q, v])
        hand = dynamics.forward_dynamics(x, u, coriolis="lagrange")
        assert _relative(dyn.forward_dynamics(x, u), hand) <= RTOL_HAND
        vdot = rng.uniform(-5.0, 5.0, 2)
        hand_u = dynamics.inverse_dynamics(q, v, vdot, coriolis="lagrange")
        assert _relative(dyn.inverse_dynamics(q, v, vdot), hand_u) <= RTOL_HAND
        assert _relative(dyn.gravity_torque(q), dynamics.gravity_terms(q)) <= RTOL_HAND
        assert _relative(dyn.mass_matrix(q), dynamics.mass_matrix(q)) <= RTOL_HAND
        _, tip = dynamics.forward_kinematics(q)
        p = np.asarray(dyn.frame_position(q, "link2", (0.0, 0.0, 1.0))).ravel()
        np.testing.assert_allclose([p[0], p[2]], tip, rtol=0, atol=1e-12)


def test_symbolic_inputs_and_the_batch_path(rng):
    plant = MODELS["arm_7dof"]()
    dyn = CasadiDynamics(plant)
    n = dyn.num_positions
    assert n == 7
    X = np.vstack([np.concatenate(_random_state(rng, plant)[:2]) for _ in range(12)]).T
    U = rng.uniform(-10.0, 10.0, (n, 12))
    batch = dyn.forward_dynamics_batch(X, U)
    assert batch.shape == (2 * n, 12)
    for kind in (ca.SX, ca.MX):
        x, u = kind.sym("x", 2 * n), kind.sym("u", n)
        xdot = dyn.forward_dynamics(x, u)
        assert isinstance(xdot, kind) and xdot.shape == (2 * n, 1)
        f = ca.Function("f", [x, u], [xdot])
        for k in range(12):
            np.testing.assert_allclose(
                np.asarray(f(X[:, k], U[:, k])).ravel(), batch[:, k], rtol=1e-13, atol=1e-12
            )
    np.testing.assert_allclose(
        dyn.forward_dynamics_batch(X[:, 0], U[:, 0]), batch[:, 0], rtol=1e-13, atol=1e-12
    )
    assert dyn.forward_dynamics_function.name() == "f"
    assert dyn.forward_dynamics_function.name_in() == ["x", "u"]


def test_parameters_set_in_a_context_are_used(rng):
    plant = MODELS["spatial_3dof"]()
    context = plant.CreateDefaultContext()
    plant.GetRigidBodyByName("link3").SetMass(context, 3.0)  # a payload on the last link
    plant.GetJointByName("j2").SetDamping(context, 0.7)
    plant.get_joint_actuator(plant.GetJointActuatorIndices()[0]).SetRotorInertia(context, 5e-4)
    loaded = CasadiDynamics(plant, context=context)
    default = CasadiDynamics(plant)
    drake = plant.CreateDefaultContext()
    drake.SetTimeStateAndParametersFrom(context)
    for _ in range(20):
        q, v, u = _random_state(rng, plant)
        x = np.concatenate([q, v])
        reference = _drake_xdot(plant, drake, q, v, u)
        assert _relative(loaded.forward_dynamics(x, u), reference) <= RTOL_DRAKE
        assert _relative(default.forward_dynamics(x, u), reference) > 1e-3


def test_one_model_instance_of_several(rng):
    plant = MultibodyPlant(time_step=0.0)
    first = Parser(plant, "first").AddModels(str(URDF_PATH))[0]
    second = Parser(plant, "second").AddModelsFromString(SPATIAL_3DOF, "urdf")[0]
    plant.Finalize()
    context = plant.CreateDefaultContext()
    whole = CasadiDynamics(plant)
    assert whole.num_positions == 5
    for instance in (first, second):
        dyn = CasadiDynamics(plant, instance)
        for _ in range(20):
            q, v, u = _random_state(rng, plant)
            xdot = _drake_xdot(plant, context, q, v, u)
            assert _relative(whole.forward_dynamics(np.concatenate([q, v]), u), xdot) <= RTOL_DRAKE
            x_i = plant.GetPositionsAndVelocities(context, instance)
            u_i = plant.GetActuationFromArray(instance, u)
            reference = np.concatenate(
                [
                    plant.GetVelocitiesFromArray(instance, xdot[: plant.num_positions()]),
                    plant.GetVelocitiesFromArray(instance, xdot[plant.num_positions() :]),
                ]
            )
            assert _relative(dyn.forward_dynamics(x_i, u_i), reference) <= RTOL_DRAKE


def test_effort_limits_are_reported_not_modelled():
    plant = _parse(str(URDF_PATH), clip=True)
    np.testing.assert_array_equal(CasadiDynamics(plant).effort_limits, [20.0, 20.0])


# --- bad inputs --------------------------------------------------------------------


def _without_world_weld(urdf):
    start = urdf.index('<joint name="base_weld"')
    return urdf[:start] + urdf[urdf.index("</joint>", start) + len("</joint>") :]


def test_a_floating_base_names_the_body():
    plant = _parse(_without_world_weld(SPATIAL_3DOF))
    with pytest.raises(ValueError, match="body 'base' is free"):
        CasadiDynamics(plant)


def test_an_unsupported_joint_type_names_the_joint():
    urdf = SPATIAL_3DOF.replace('name="j3" type="prismatic"', 'name="j3" type="planar"')
    urdf = urdf.replace('<dynamics damping="0.5"/>', '<dynamics damping="0.5 0.5 0.5"/>')
    urdf = (
        urdf[: urdf.index('<transmission type="SimpleTransmission" name="j3_trans">')]
        + "\n</robot>"
    )
    with pytest.raises(ValueError, match="joint 'j3' has type 'planar'"):
        CasadiDynamics(_parse(urdf))


def test_a_joint_without_actuator_names_the_joint():
    acrobot = _parse(FindResourceOrThrow("drake/examples/acrobot/Acrobot.urdf"))
    with pytest.raises(ValueError, match="joint 'shoulder' has no actuator"):
        CasadiDynamics(acrobot)


def test_a_mimic_joint_is_rejected():
    urdf = SPATIAL_3DOF.replace(
        '<dynamics damping="0.1"/>', '<dynamics damping="0.1"/><mimic joint="j1" multiplier="2"/>'
    )
    plant = _parse(urdf)
    assert plant.num_constraints() == 1
    with pytest.raises(ValueError, match="constraint"):
        CasadiDynamics(plant)


def test_a_discrete_plant_is_rejected():
    plant = MultibodyPlant(time_step=0.001)
    Parser(plant).AddModels(str(URDF_PATH))
    plant.Finalize()
    with pytest.raises(ValueError, match="time_step = 0.001"):
        CasadiDynamics(plant)


def test_an_unfinalized_plant_is_rejected():
    plant = MultibodyPlant(time_step=0.0)
    Parser(plant).AddModels(str(URDF_PATH))
    with pytest.raises(ValueError, match="finalized"):
        CasadiDynamics(plant)


def test_an_unknown_body_is_named():
    dyn = CasadiDynamics(MODELS["two_link_arm"]())
    with pytest.raises(ValueError, match="body 'link9'"):
        dyn.frame_position([0.0, 0.0], "link9")
