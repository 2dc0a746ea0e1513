"""The shipped models (drake_arm/models) as Drake parses them, against their URDF text.

The oracles: the URDF files read independently with ElementTree, the numbers
written into them (and their comments), the published iiwa parameters
(Drake's iiwa14_primitive_collision.urdf at commit 007f5fc), and the
solid/hollow-cylinder formulas for the 3-DOF arm.
"""

import math
import xml.etree.ElementTree as ElementTree

import numpy as np
import pytest
from pydrake.multibody.parsing import PackageMap, Parser
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, MultibodyPlant
from pydrake.systems.framework import DiagramBuilder

from drake_arm.plant import URDF_PATH
from drake_arm.resources import (
    IIWA14_URL,
    MODELS_DIR,
    PAPER_ARM_URL,
    THREE_LINK_ARM_URL,
    AddDrakeArmPackage,
    ResolveModelPath,
)

DRAKE_NS = "{http://drake.mit.edu}"

# url -> the actuated joints, in order.
MODELS = {
    PAPER_ARM_URL: ["shoulder", "elbow"],
    THREE_LINK_ARM_URL: ["base_yaw", "shoulder", "elbow"],
    IIWA14_URL: [f"iiwa_joint_{i}" for i in range(1, 8)],
}

# The numbers written into the URDFs (and documented in their comments).
EFFORTS = {
    PAPER_ARM_URL: [20.0, 20.0],
    THREE_LINK_ARM_URL: [15.0, 30.0, 10.0],
    IIWA14_URL: [320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0],  # KUKA's data sheet
}
VELOCITIES = {
    PAPER_ARM_URL: [10.0, 10.0],
    THREE_LINK_ARM_URL: [3.0, 2.5, 3.5],
    # Drake's file: 85, 85, 100, 75, 130, 135, 135 deg/s.
    IIWA14_URL: [math.radians(v) for v in (85, 85, 100, 75, 130, 135, 135)],
}
UPPER = {
    PAPER_ARM_URL: [math.inf, math.inf],
    THREE_LINK_ARM_URL: [math.radians(v) for v in (170, 110, 150)],
    IIWA14_URL: [math.radians(v) for v in (170, 120, 170, 120, 170, 120, 175)],
}


def _file(url):
    return MODELS_DIR / url.removeprefix("package://drake_arm/")


def _parse(url, *, scene_graph=False):
    """(plant, scene_graph or None, model) with ``url`` parsed via the package map."""
    if scene_graph:
        plant, graph = AddMultibodyPlantSceneGraph(DiagramBuilder(), 0.0)
    else:
        plant, graph = MultibodyPlant(0.0), None
    parser = Parser(plant)
    AddDrakeArmPackage(parser.package_map())
    (model,) = parser.AddModelsFromUrl(url)
    plant.Finalize()
    return plant, graph, model


def _xml(url):
    return ElementTree.parse(_file(url)).getroot()


def _xml_joints(url):
    """The movable joints of the URDF text, in file order, as dicts."""
    joints = []
    for joint in _xml(url).findall("joint"):
        if joint.get("type") == "fixed":
            continue
        limit, dynamics = joint.find("limit"), joint.find("dynamics")
        joints.append(
            dict(
                name=joint.get("name"),
                type=joint.get("type"),
                lower=float(limit.get("lower", "-inf")),
                upper=float(limit.get("upper", "inf")),
                effort=float(limit.get("effort")),
                velocity=float(limit.get("velocity")),
                acceleration=float(limit.get(DRAKE_NS + "acceleration", "inf")),
                damping=0.0 if dynamics is None else float(dynamics.get("damping", "0")),
            )
        )
    return joints


@pytest.fixture(scope="module", params=list(MODELS), ids=lambda url: url.rsplit("/", 1)[1])
def parsed(request):
    url = request.param
    plant, _, model = _parse(url)
    return url, plant, model


def test_models_dir_is_the_package_drake_arm():
    assert MODELS_DIR.is_dir() and MODELS_DIR.parent.name == "drake_arm"
    manifest = ElementTree.parse(MODELS_DIR / "package.xml").getroot()
    assert manifest.tag == "package" and manifest.findtext("name") == "drake_arm"
    assert URDF_PATH == MODELS_DIR / "two_link_arm.urdf"


def test_every_shipped_model_is_tested():
    assert sorted(p.name for p in MODELS_DIR.glob("*.urdf")) == sorted(
        _file(url).name for url in MODELS
    )


def test_sizes_joints_and_actuators(parsed):
    url, plant, model = parsed
    names = MODELS[url]
    assert [j["name"] for j in _xml_joints(url)] == names
    assert plant.num_positions(model) == plant.num_velocities(model) == len(names)
    assert plant.num_positions() == len(names)  # nothing else (no floating base)
    assert plant.num_actuators(model) == len(names)
    actuated = [plant.get_joint_actuator(i).joint().name() for i in plant.GetJointActuatorIndices()]
    assert actuated == names  # every joint actuated, once, in file order
    for name in names:
        assert plant.GetJointByName(name, model).num_positions() == 1


def test_limits_read_back_as_the_xml(parsed):
    url, plant, model = parsed
    for expected in _xml_joints(url):
        joint = plant.GetJointByName(expected["name"], model)
        (actuator,) = [
            plant.get_joint_actuator(i)
            for i in plant.GetJointActuatorIndices()
            if plant.get_joint_actuator(i).joint().index() == joint.index()
        ]
        assert joint.position_lower_limits()[0] == expected["lower"]
        assert joint.position_upper_limits()[0] == expected["upper"]
        assert joint.velocity_upper_limits()[0] == expected["velocity"]
        assert joint.velocity_lower_limits()[0] == -expected["velocity"]
        assert joint.acceleration_upper_limits()[0] == expected["acceleration"]
        assert actuator.effort_limit() == expected["effort"]
        assert joint.default_damping() == expected["damping"]


def test_limits_are_the_documented_numbers(parsed):
    url, plant, model = parsed
    joints = [plant.GetJointByName(name, model) for name in MODELS[url]]
    efforts = [plant.get_joint_actuator(i).effort_limit() for i in plant.GetJointActuatorIndices()]
    np.testing.assert_allclose(efforts, EFFORTS[url])
    np.testing.assert_allclose([j.velocity_upper_limits()[0] for j in joints], VELOCITIES[url])
    # Rounded in the files (e.g. 2.9671 for 170 deg): 1e-4 rad.
    np.testing.assert_allclose(
        [j.position_upper_limits()[0] for j in joints], UPPER[url], atol=1e-4
    )
    np.testing.assert_array_equal(
        [j.position_lower_limits()[0] for j in joints],
        [-j.position_upper_limits()[0] for j in joints],
    )


def test_total_mass_is_the_xml_masses(parsed):
    url, plant, model = parsed
    xml_mass = sum(float(m.get("value")) for m in _xml(url).iter("mass"))
    context = plant.CreateDefaultContext()
    assert plant.CalcTotalMass(context, [model]) == pytest.approx(xml_mass, rel=1e-12)
    assert xml_mass > 0


@pytest.mark.parametrize("url", list(MODELS), ids=lambda url: url.rsplit("/", 1)[1])
def test_geometry_registered_with_a_scene_graph(url):
    plant, graph, model = _parse(url, scene_graph=True)
    root = _xml(url)
    assert not list(root.iter("mesh"))  # primitives only: parses and renders anywhere
    visuals = list(root.iter("visual"))
    inspector = graph.model_inspector()
    assert inspector.num_geometries() == len(visuals) > 0
    bodies = [plant.get_body(i) for i in plant.GetBodyIndices(model)]
    registered = sum(len(plant.GetVisualGeometriesForBody(b)) for b in bodies)
    assert registered == len(visuals)
    for visual in visuals:  # every visual has a colour
        assert visual.find("material") is not None


@pytest.mark.parametrize("url", list(MODELS), ids=lambda url: url.rsplit("/", 1)[1])
def test_base_welded_to_world(url):
    plant, _, model = _parse(url)
    context = plant.CreateDefaultContext()
    base = {PAPER_ARM_URL: "base", THREE_LINK_ARM_URL: "base_link", IIWA14_URL: "iiwa_link_0"}[url]
    body = plant.GetBodyByName(base, model)
    assert not body.is_floating_base_body()
    # Welded at the world origin, whatever the joint angles.
    plant.SetPositions(context, np.full(plant.num_positions(), 0.3))
    np.testing.assert_array_equal(plant.EvalBodyPoseInWorld(context, body).translation(), 0.0)


def test_paper_arm_package_url_and_file_path_give_the_same_plant(rng):
    by_url, _, _ = _parse(PAPER_ARM_URL)
    by_path = MultibodyPlant(0.0)
    Parser(by_path).AddModels(str(URDF_PATH))
    by_path.Finalize()
    assert by_url.num_positions() == by_path.num_positions() == 2
    assert by_url.num_actuators() == by_path.num_actuators() == 2
    c_url, c_path = by_url.CreateDefaultContext(), by_path.CreateDefaultContext()
    assert by_url.CalcTotalMass(c_url) == by_path.CalcTotalMass(c_path) == 2.0
    for x in rng.uniform(-3, 3, size=(5, 4)):
        by_url.SetPositionsAndVelocities(c_url, x)
        by_path.SetPositionsAndVelocities(c_path, x)
        np.testing.assert_array_equal(by_url.CalcMassMatrix(c_url), by_path.CalcMassMatrix(c_path))
        np.testing.assert_array_equal(
            by_url.CalcGravityGeneralizedForces(c_url),
            by_path.CalcGravityGeneralizedForces(c_path),
        )
        np.testing.assert_array_equal(by_url.CalcBiasTerm(c_url), by_path.CalcBiasTerm(c_path))


# --- the 3-DOF arm: its inertias are the cylinder formulas of its comment ----------

RHO_ALUMINIUM = 2700.0  # kg/m³


def _solid(r, h):
    m = RHO_ALUMINIUM * math.pi * r**2 * h
    return m, m * (3 * r**2 + h**2) / 12, m * r**2 / 2


def _tube(ro, ri, length):
    m = RHO_ALUMINIUM * math.pi * (ro**2 - ri**2) * length
    return m, m * (3 * (ro**2 + ri**2) + length**2) / 12, m * (ro**2 + ri**2) / 2


THREE_LINK_BODIES = {  # body: ((mass, Ixx = Iyy, Izz) about the COM, COM height in the link)
    "base_link": (_solid(0.07, 0.10), 0.05),
    "turret": (_solid(0.05, 0.10), 0.05),
    "upper_arm": (_tube(0.035, 0.028, 0.45), 0.225),
    "forearm": (_tube(0.032, 0.026, 0.40), 0.20),
}


def _inertia_about_com(body):
    inertia = body.default_spatial_inertia()
    com = inertia.get_com()
    return com, inertia.Shift(com).CalcRotationalInertia().CopyToFullMatrix3()


def test_three_link_arm_inertias_are_the_cylinder_formulas():
    plant, _, model = _parse(THREE_LINK_ARM_URL)
    for name, ((mass, transverse, axial), com_z) in THREE_LINK_BODIES.items():
        body = plant.GetBodyByName(name, model)
        assert 1.0 <= body.default_mass() <= 5.0
        assert body.default_mass() == pytest.approx(mass, rel=5e-4)  # 4 significant digits
        com, inertia = _inertia_about_com(body)
        np.testing.assert_allclose(com, [0, 0, com_z], atol=1e-15)
        np.testing.assert_allclose(np.diag(inertia), [transverse, transverse, axial], rtol=5e-4)
        np.testing.assert_allclose(inertia - np.diag(np.diag(inertia)), 0.0, atol=1e-15)


def test_three_link_arm_pose_zero_is_upright_and_it_can_hold_any_pose(rng):
    plant, _, model = _parse(THREE_LINK_ARM_URL)
    context = plant.CreateDefaultContext()
    tool = plant.GetBodyByName("tool", model)
    np.testing.assert_allclose(
        plant.EvalBodyPoseInWorld(context, tool).translation(), [0, 0, 1.05], atol=1e-15
    )
    # Horizontal arm (shoulder at +90°, towards +x): gravity turns it further
    # (+y), with the hand-computed holding torques of the URDF's comment.
    m_upper = THREE_LINK_BODIES["upper_arm"][0][0]
    m_fore = THREE_LINK_BODIES["forearm"][0][0]
    plant.SetPositions(context, [0.4, math.pi / 2, 0.0])
    np.testing.assert_allclose(
        plant.CalcGravityGeneralizedForces(context),
        [0.0, 9.81 * (m_upper * 0.225 + m_fore * 0.65), 9.81 * m_fore * 0.20],
        rtol=1e-3,
        atol=1e-12,
    )
    # Any pose inside the limits: gravity needs at most 40 % of each joint's effort.
    joints = [plant.GetJointByName(name, model) for name in MODELS[THREE_LINK_ARM_URL]]
    lower = np.array([j.position_lower_limits()[0] for j in joints])
    upper = np.array([j.position_upper_limits()[0] for j in joints])
    effort = np.array(EFFORTS[THREE_LINK_ARM_URL])
    for q in rng.uniform(lower, upper, size=(200, 3)):
        plant.SetPositions(context, q)
        assert np.all(np.abs(plant.CalcGravityGeneralizedForces(context)) <= 0.4 * effort)


# --- the iiwa: the published (Drake) parameters -----------------------------------------

# From RobotLocomotion/drake@007f5fc9322b48985b40574638e0e6b5697668f7,
# manipulation/models/iiwa_description/urdf/iiwa14_primitive_collision.urdf.
IIWA_PUBLISHED = {  # link: (mass kg, COM m, (ixx, iyy, izz) kg·m² about the COM)
    "iiwa_link_0": (5.0, (-0.1, 0.0, 0.07), (0.05, 0.06, 0.03)),
    "iiwa_link_1": (5.76, (0.0, -0.03, 0.12), (0.033, 0.0333, 0.0123)),
    "iiwa_link_2": (6.35, (0.0003, 0.059, 0.042), (0.0305, 0.0304, 0.011)),
    "iiwa_link_4": (3.5, (0.0, 0.067, 0.034), (0.017, 0.0164, 0.006)),
    "iiwa_link_7": (1.2, (0.0, 0.0, 0.02), (0.001, 0.001, 0.001)),
}


def test_iiwa_inertias_are_the_published_ones():
    plant, _, model = _parse(IIWA14_URL)
    for name, (mass, com_published, inertia_published) in IIWA_PUBLISHED.items():
        body = plant.GetBodyByName(name, model)
        assert body.default_mass() == mass
        com, inertia = _inertia_about_com(body)
        np.testing.assert_allclose(com, com_published, atol=1e-15)
        np.testing.assert_allclose(inertia, np.diag(inertia_published), rtol=1e-12, atol=1e-15)
    context = plant.CreateDefaultContext()
    assert plant.CalcTotalMass(context, [model]) == pytest.approx(30.61)


def test_iiwa_pose_zero_is_upright():
    plant, _, model = _parse(IIWA14_URL)
    context = plant.CreateDefaultContext()
    # The joint offsets along the column: 0.1575 + 0.2025 + 0.2045 + 0.2155
    # + 0.1845 + 0.2155 + 0.081 + 0.045 = 1.306 m.
    ee = plant.GetBodyByName("iiwa_link_ee", model)
    np.testing.assert_allclose(
        plant.EvalBodyPoseInWorld(context, ee).translation(), [0, 0, 1.306], atol=1e-12
    )
    for name in ("iiwa_joint_1", "iiwa_joint_7"):
        assert plant.GetJointByName(name, model).default_damping() == 0.5


# --- resources: the package map and model paths -------------------------------------


def test_add_drake_arm_package_is_idempotent_and_refuses_another_folder(tmp_path):
    package_map = PackageMap.MakeEmpty()
    AddDrakeArmPackage(package_map)
    AddDrakeArmPackage(package_map)  # already there: no error
    assert package_map.GetPath("drake_arm") == str(MODELS_DIR)
    assert package_map.ResolveUrl(PAPER_ARM_URL) == str(URDF_PATH)
    other = PackageMap.MakeEmpty()
    other.Add("drake_arm", str(tmp_path))
    with pytest.raises(RuntimeError, match="already has package 'drake_arm'"):
        AddDrakeArmPackage(other)


def test_resolve_model_path(tmp_path, monkeypatch):
    assert ResolveModelPath(PAPER_ARM_URL) == URDF_PATH
    assert ResolveModelPath(IIWA14_URL) == MODELS_DIR / "iiwa14.urdf"
    (tmp_path / "arms").mkdir()
    model = tmp_path / "arms" / "my_arm.urdf"
    model.write_text("<robot name='x'/>")
    assert ResolveModelPath("arms/my_arm.urdf", relative_to=tmp_path) == model
    assert ResolveModelPath(model, relative_to="/nowhere") == model  # absolute: as is
    monkeypatch.chdir(tmp_path / "arms")
    assert ResolveModelPath("my_arm.urdf").resolve() == model.resolve()
    with pytest.raises(ValueError, match="package://drake_arm"):
        ResolveModelPath("package://drake/manipulation/models/iiwa.urdf")


@pytest.mark.parametrize(
    "url, missing",
    [
        ("package://drake_arm/no_such_arm.urdf", MODELS_DIR / "no_such_arm.urdf"),
        ("nothing/here.urdf", "RELATIVE"),
    ],
)
def test_resolve_model_path_missing_file_names_it(tmp_path, url, missing):
    if missing == "RELATIVE":
        missing = tmp_path / url
    with pytest.raises(FileNotFoundError) as error:
        ResolveModelPath(url, relative_to=tmp_path)
    message = str(error.value)
    assert str(missing) in message and "\n" not in message
    assert message.startswith("model file not found: ")
