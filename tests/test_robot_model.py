"""RobotModel: the one Drake parse of an arm, its limits, payloads and clear errors.

Oracles: Drake's own MultibodyPlant of the same file (mass matrix, gravity,
time derivatives), the URDF text read with ElementTree, and the paper's
hand-written equations (a point-mass payload at the tip is a heavier M2).
"""

import math
import xml.etree.ElementTree as ElementTree

import numpy as np
import pytest
from pydrake.common import FindResourceOrThrow
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import DiagramBuilder

from drake_arm.arm_model import EquationsArmModel
from drake_arm.params import ArmParams
from drake_arm.resources import IIWA14_URL, MODELS_DIR, PAPER_ARM_URL, THREE_LINK_ARM_URL
from drake_arm.robot_model import LoadRobotModel, ModelError, Payload, RobotModel

SHIPPED = {
    "two_link_arm.urdf": PAPER_ARM_URL,
    "three_link_arm.urdf": THREE_LINK_ARM_URL,
    "iiwa14.urdf": IIWA14_URL,
}


def _urdf_joints(path):
    """(name, type, lower, upper, velocity, effort) of each movable joint, from the XML."""
    joints = []
    for joint in ElementTree.parse(path).getroot().findall("joint"):
        if joint.get("type") == "fixed":
            continue
        limit = joint.find("limit")
        values = {
            key: float(limit.get(key, default))
            for key, default in (
                ("lower", -math.inf),
                ("upper", math.inf),
                ("velocity", math.inf),
                ("effort", math.inf),
            )
        }
        joints.append((joint.get("name"), joint.get("type"), *values.values()))
    return joints


@pytest.mark.parametrize("file", SHIPPED)
def test_limits_and_joints_are_the_files(file):
    robot = LoadRobotModel(SHIPPED[file])
    joints = _urdf_joints(MODELS_DIR / file)
    assert robot.joint_names == tuple(j[0] for j in joints)
    limits = robot.limits
    for i, (_, kind, lower, upper, velocity, effort) in enumerate(joints):
        if kind == "continuous":  # no stop: the controllers' default is one turn either way
            assert (limits.position_lower[i], limits.position_upper[i]) == (-math.pi, math.pi)
        else:
            assert (limits.position_lower[i], limits.position_upper[i]) == (lower, upper)
        assert limits.velocity[i] == velocity
        assert limits.effort[i] == effort


@pytest.mark.parametrize("file", SHIPPED)
def test_plant_from_the_model_is_drakes_parse_without_torque_clipping(file, rng):
    """AddToBuilder's plant has the dynamics of Drake's own parse of the file; it does not
    clip the actuation at the URDF's effort (the controllers enforce it)."""
    robot = LoadRobotModel(SHIPPED[file])
    reference = MultibodyPlant(0.0)
    Parser(reference).AddModels(str(MODELS_DIR / file))
    reference.Finalize()
    builder = DiagramBuilder()
    plant, _, instance = robot.AddToBuilder(builder)
    n = robot.num_joints
    for _ in range(5):
        q, v = rng.uniform(-1, 1, n), rng.uniform(-1, 1, n)
        for p in (plant, reference):
            p.context = p.CreateDefaultContext()
            p.SetPositionsAndVelocities(p.context, np.concatenate([q, v]))
        np.testing.assert_allclose(
            plant.CalcMassMatrix(plant.context), reference.CalcMassMatrix(reference.context)
        )
        beyond = 2.0 * np.array(robot.limits.effort)  # twice the rating
        plant.get_actuation_input_port(instance).FixValue(plant.context, beyond)
        derivatives = plant.AllocateTimeDerivatives()
        plant.CalcTimeDerivatives(plant.context, derivatives)
        vdot = derivatives.CopyToVector()[n:]
        # M v̇ + C v − τ_g + d·v = τ, with the full torque τ (not clipped).
        M = reference.CalcMassMatrix(reference.context)
        bias = reference.CalcBiasTerm(reference.context)
        gravity = reference.CalcGravityGeneralizedForces(reference.context)
        damping = robot.damping * v
        np.testing.assert_allclose(M @ vdot + bias - gravity + damping, beyond, atol=1e-8)


def test_tip_payload_on_the_paper_arm_is_a_heavier_m2(rng):
    """A 0.7 kg point mass at the tip of link2 (its frame's z = L2) is the paper's arm with
    M2 = 1.7 kg: the generated model equals the hand-written equations with that M2."""
    robot = LoadRobotModel(PAPER_ARM_URL, payloads=(Payload("link2", 0.7, (0.0, 0.0, 1.0)),))
    generated = robot.arm_model()
    equations = EquationsArmModel(ArmParams(M2=1.7))
    q, v, a = (rng.uniform(-2, 2, (20, 2)) for _ in range(3))
    np.testing.assert_allclose(
        generated.inverse_dynamics(q, v, a), equations.inverse_dynamics(q, v, a), atol=1e-11
    )
    unloaded = LoadRobotModel(PAPER_ARM_URL).arm_model()
    assert abs(unloaded.gravity_torque([np.pi / 2, 0])[1]) == pytest.approx(9.81)
    assert abs(generated.gravity_torque([np.pi / 2, 0])[1]) == pytest.approx(1.7 * 9.81)


def test_damping_rate_is_the_fastest_mode_of_drakes_mass_matrix():
    robot = LoadRobotModel(IIWA14_URL)
    q = np.array([0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0])
    context = robot.plant.CreateDefaultContext()
    robot.plant.SetPositions(context, q)
    M = robot.plant.CalcMassMatrix(context)
    expected = np.max(np.abs(np.linalg.eigvals(np.linalg.solve(M, np.diag(robot.damping)))))
    assert robot.arm_model().damping_rate(q) == pytest.approx(expected, rel=1e-9)
    assert expected > 500.0  # the light last link: RK4 at h = 0.05 s would be unstable
    assert LoadRobotModel(PAPER_ARM_URL).arm_model().damping_rate([0.0, 0.0]) == 0.0


def _urdf(body: str) -> str:
    return f'<?xml version="1.0"?><robot name="bad">{body}</robot>'


LINK = '<link name="{0}"><inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>'  # noqa: E501
JOINT = '<joint name="{0}" type="{1}"><parent link="{2}"/><child link="{3}"/><axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="5" velocity="2"/></joint>'  # noqa: E501
TRANSMISSION = '<transmission name="t_{0}"><type>transmission_interface/SimpleTransmission</type><joint name="{0}"><hardwareInterface>EffortJointInterface</hardwareInterface></joint><actuator name="m_{0}"><mechanicalReduction>1</mechanicalReduction></actuator></transmission>'  # noqa: E501
WELD = '<joint name="weld" type="fixed"><parent link="world"/><child link="base"/></joint>'


@pytest.mark.parametrize(
    "text, words",
    [
        (  # no weld to the world: a floating base
            LINK.format("base")
            + LINK.format("l1")
            + JOINT.format("j1", "revolute", "base", "l1")
            + TRANSMISSION.format("j1"),
            ["floating", "base", "weld"],
        ),
        (  # no transmission: Drake makes no actuator
            '<link name="world"/>'
            + LINK.format("base")
            + WELD
            + LINK.format("l1")
            + JOINT.format("j1", "revolute", "base", "l1"),
            ["'j1'", "no actuator", "<transmission>"],
        ),
        (  # a planar joint
            '<link name="world"/>'
            + LINK.format("base")
            + WELD
            + LINK.format("l1")
            + JOINT.format("j1", "planar", "base", "l1"),
            ["'j1'", "planar", "revolute"],
        ),
        (  # a mimic joint: a coupler constraint
            '<link name="world"/>'
            + LINK.format("base")
            + WELD
            + LINK.format("l1")
            + LINK.format("l2")
            + JOINT.format("j1", "revolute", "base", "l1")
            + JOINT.format("j2", "revolute", "l1", "l2").replace(
                "</joint>", '<mimic joint="j1"/></joint>'
            )
            + TRANSMISSION.format("j1")
            + TRANSMISSION.format("j2"),
            ["constraint", "mimic"],
        ),
        ("<robot name='x'><link name='a'>", ["cannot parse"]),
    ],
)
def test_models_that_cannot_be_used_are_clear_errors(text, words):
    with pytest.raises(ModelError) as error:
        RobotModel("my_arm.urdf", text=_urdf(text) if text.startswith("<link") else text)
    message = str(error.value)
    assert message.startswith("my_arm.urdf: ")  # names the file
    assert "\n" not in message
    for word in words:
        assert word in message, message


def test_missing_limit_and_file_and_payload_body_are_clear_errors(tmp_path):
    pendulum = RobotModel(FindResourceOrThrow("drake/examples/pendulum/Pendulum.urdf"))
    with pytest.raises(ModelError, match="joint 'theta' has no velocity limit.*velocity_limit"):
        pendulum.limits
    with pytest.raises(ModelError, match="model file not found: .*nowhere.urdf"):
        LoadRobotModel(tmp_path / "nowhere.urdf")
    with pytest.raises(ModelError, match="payloads\\[0\\].body = 'hand'.*link1, link2"):
        RobotModel(PAPER_ARM_URL, payloads=(Payload("hand", 1.0),))
    with pytest.raises(ValueError, match="Payload.mass = -1"):
        Payload("link2", -1.0)


def test_pendulum_hangs_down_at_zero():
    """Other models keep their own conventions: Drake's pendulum hangs at θ = 0 (stable), so
    gravity needs no torque there and pulls it back when displaced."""
    pendulum = RobotModel(FindResourceOrThrow("drake/examples/pendulum/Pendulum.urdf"))
    model = pendulum.arm_model()
    assert abs(model.gravity_torque([0.0])[0]) < 1e-12
    assert model.gravity_torque([0.3])[0] > 0  # holding it displaced takes a positive torque


def _ros_package(root, name="my_arm"):
    """A ROS-style package: root/my_arm/{package.xml, urdf/arm.urdf, meshes/link.obj}, the
    paper's arm with one link drawn by a package:// mesh."""
    package = root / name
    (package / "urdf").mkdir(parents=True)
    (package / "meshes").mkdir()
    (package / "package.xml").write_text(
        f'<?xml version="1.0"?><package format="2"><name>{name}</name><version>0.0.1'
        "</version><description>t</description><maintainer email='a@b.c'>a</maintainer>"
        "<license>BSD</license></package>"
    )
    (package / "meshes" / "link.obj").write_text(
        "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
    )
    cylinder = '<geometry><cylinder length="1.0" radius="0.03"/></geometry>'
    text = (MODELS_DIR / "two_link_arm.urdf").read_text()
    assert cylinder in text
    mesh = f'<geometry><mesh filename="package://{name}/meshes/link.obj"/></geometry>'
    (package / "urdf" / "arm.urdf").write_text(text.replace(cylinder, mesh, 1))
    return package / "urdf" / "arm.urdf"


def test_package_meshes_resolve_from_the_models_own_ros_package(tmp_path):
    """A URDF inside a ROS package (package.xml above it) finds its package:// meshes once a
    SceneGraph is attached, with no package map given by the user."""
    path = _ros_package(tmp_path)
    robot = RobotModel(path)
    builder = DiagramBuilder()
    plant, scene_graph, _ = robot.AddToBuilder(builder)
    inspector = scene_graph.model_inspector()
    reference = LoadRobotModel(PAPER_ARM_URL)
    reference_builder = DiagramBuilder()
    _, reference_graph, _ = reference.AddToBuilder(reference_builder)
    # The same geometries as the paper's arm (one cylinder became the mesh).
    assert inspector.num_geometries() == reference_graph.model_inspector().num_geometries()
    # Without the package.xml the URI cannot resolve: a clear error naming it.
    (path.parents[1] / "package.xml").unlink()
    with pytest.raises(ModelError, match="package://my_arm/meshes/link.obj|my_arm"):
        RobotModel(path).AddToBuilder(DiagramBuilder())


@pytest.mark.parametrize("file", SHIPPED)
def test_end_effector_positions_are_drakes_points_and_a_repeat_the_same(file, rng):
    """end_effector_positions is Drake's CalcPointsPositions of an own parse of the file at
    each row of q, bit for bit; asked again (the figures and the replay of one comparison
    ask for the same paths) it gives the same numbers, in a new array, and any other q,
    body or offset its own."""
    robot = RobotModel(SHIPPED[file])  # a parse of its own: nothing asked of it before
    reference = MultibodyPlant(0.0)
    (instance,) = Parser(reference).AddModels(str(MODELS_DIR / file))
    reference.Finalize()
    context = reference.CreateDefaultContext()

    def drake(q, body, offset):
        frame = reference.GetFrameByName(body, instance)
        points = []
        for q_k in q:
            reference.SetPositions(context, instance, q_k)
            points.append(
                reference.CalcPointsPositions(
                    context, frame, np.reshape(offset, (3, 1)), reference.world_frame()
                ).ravel()
            )
        return np.array(points)

    n = robot.num_joints
    q = rng.uniform(-1.5, 1.5, (40, n))
    body, offset = robot.end_effector_body, (0.05, -0.02, 0.3)
    first = robot.end_effector_positions(q, body, offset)
    np.testing.assert_array_equal(first, drake(q, body, offset))
    first[:] = np.nan  # the caller's array: the next answer is not this one
    again = robot.end_effector_positions(q.copy(), body, offset)
    np.testing.assert_array_equal(again, drake(q, body, offset))
    # Another q (one number changed), offset, body: each its own answer.
    moved = q.copy()
    moved[17, n - 1] += 0.25
    np.testing.assert_array_equal(
        robot.end_effector_positions(moved, body, offset), drake(moved, body, offset)
    )
    np.testing.assert_array_equal(
        robot.end_effector_positions(q, body, (0, 0, 0)), drake(q, body, (0, 0, 0))
    )
    inner = robot.body_names()[-2]
    np.testing.assert_array_equal(
        robot.end_effector_positions(q, inner, offset), drake(q, inner, offset)
    )
    # The default is the end-effector body's origin; one row is a (1, 3) answer.
    np.testing.assert_array_equal(
        robot.end_effector_positions(q[3]), drake(q[3:4], body, (0, 0, 0))
    )
    # Many more paths than are kept: each still Drake's.
    for k in range(20):
        rows = q[k : k + 3]
        np.testing.assert_array_equal(
            robot.end_effector_positions(rows, body, offset), drake(rows, body, offset)
        )
    np.testing.assert_array_equal(robot.end_effector_positions(q, body, offset), again)
