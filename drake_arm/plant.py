"""The arm as Drake systems: the Lagrangian LeafSystem and the URDF MultibodyPlant.

Both take a ``torque`` input (2, N·m) and give a ``state`` output
(4: [θ1, θ2, θ̇1, θ̇2] in rad and rad/s), so either can close a loop.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import JointActuatorIndex
from pydrake.systems.framework import (
    DiagramBuilder,
    InputPort,
    LeafSystem_,
    OutputPort,
)
from pydrake.systems.scalar_conversion import TemplateSystem

from drake_arm import dynamics
from drake_arm.params import ArmParams
from drake_arm.resources import MODELS_DIR as MODELS_DIR  # re-exported: the shipped models
from drake_arm.resources import PAPER_ARM_URL, ResolveModelPath

URDF_PATH = ResolveModelPath(PAPER_ARM_URL)  # drake_arm/models/two_link_arm.urdf


@TemplateSystem.define("TwoLinkArm_")
def TwoLinkArm_(T):
    class Impl(LeafSystem_[T]):
        """The paper's Lagrangian arm, eqs. (5)-(15), as a continuous LeafSystem.

        .. pydrake_system::

            name: TwoLinkArm
            input_ports:
            - torque
            output_ports:
            - state

        ``torque`` is u = [τ1, τ2] (N·m), ``state`` is x = [θ1, θ2, θ̇1, θ̇2]
        (rad, rad/s), θ = 0 upright. The dynamics are ẋ = [v; M⁻¹(τ − C − G)]
        from :mod:`drake_arm.dynamics`, with the Coriolis variant ``"lagrange"``
        (energy-consistent, the default) or ``"paper"`` (eq. (11) as printed).
        Supports scalar conversion to AutoDiffXd and Expression, so Drake's
        ``Linearize`` and friends work on it.
        """

        def _construct(
            self,
            params: ArmParams = ArmParams(),
            coriolis: str = "lagrange",
            converter=None,
        ):
            LeafSystem_[T].__init__(self, converter)
            if not isinstance(params, ArmParams):
                raise TypeError(f"params must be an ArmParams, got {type(params).__name__}")
            self._params = params
            self._coriolis = dynamics.check_coriolis(coriolis)
            self._torque = self.DeclareVectorInputPort("torque", dynamics.NUM_INPUTS)
            state_index = self.DeclareContinuousState(
                dynamics.NUM_POSITIONS, dynamics.NUM_POSITIONS, 0
            )
            self._state = self.DeclareStateOutputPort("state", state_index)

        def _construct_copy(self, other, converter=None):
            Impl._construct(self, other._params, other._coriolis, converter=converter)

        @property
        def params(self) -> ArmParams:
            """The arm's physical parameters."""
            return self._params

        @property
        def coriolis(self) -> str:
            """The Coriolis variant, ``"lagrange"`` or ``"paper"``."""
            return self._coriolis

        def get_input_port_torque(self):
            """The ``torque`` input port (2, N·m)."""
            return self._torque

        def get_output_port_state(self):
            """The ``state`` output port (4: rad, rad/s)."""
            return self._state

        def DoCalcTimeDerivatives(self, context, derivatives):
            x = context.get_continuous_state_vector().CopyToVector()
            u = self._torque.Eval(context)
            xdot = dynamics.forward_dynamics(x, u, self._params, self._coriolis)
            derivatives.get_mutable_vector().SetFromVector(xdot)

    return Impl


TwoLinkArm = TwoLinkArm_[None]
"""The Lagrangian arm on doubles: ``TwoLinkArm()`` is the paper's arm, ``"lagrange"``."""


@dataclasses.dataclass
class MultibodyArm:
    """Handles to the URDF arm added to a builder by :func:`AddMultibodyArm`."""

    plant: MultibodyPlant
    scene_graph: SceneGraph
    torque_input_port: InputPort  # actuation, [τ_shoulder, τ_elbow], N·m
    state_output_port: OutputPort  # [θ1, θ2, θ̇1, θ̇2], rad and rad/s


def _urdf_params(plant: MultibodyPlant, model) -> ArmParams:
    """Read the masses, lengths and gravity back from a parsed arm."""
    context = plant.CreateDefaultContext()
    link1 = plant.GetBodyByName("link1", model)
    link2 = plant.GetBodyByName("link2", model)
    elbow = plant.GetJointByName("elbow", model)
    elbow_offset = elbow.frame_on_parent().GetFixedPoseInBodyFrame().translation()
    link2_com = link2.CalcCenterOfMassInBodyFrame(context)
    return ArmParams(
        M1=link1.default_mass(),
        M2=link2.default_mass(),
        L1=float(np.linalg.norm(elbow_offset)),
        L2=float(np.linalg.norm(link2_com)),
        g=float(-plant.gravity_field().gravity_vector()[2]),
    )


def urdf_with_params(params: ArmParams) -> str:
    """The URDF of ``drake_arm/models/`` with the masses and link lengths of ``params``.

    The arm is two massless rods with point masses at their ends, so a change of
    M_i is the ``<mass>`` of link i, and a change of L_i moves link i's point mass
    (its ``<inertial>`` origin), the elbow joint (for L1), the rod's visual (a
    cylinder from 0 to L_i along z) and the ball drawn at the mass.
    """
    import xml.etree.ElementTree as ElementTree

    robot = ElementTree.parse(URDF_PATH).getroot()
    for name, mass, length in (("link1", params.M1, params.L1), ("link2", params.M2, params.L2)):
        (link,) = [element for element in robot.findall("link") if element.get("name") == name]
        inertial = link.find("inertial")
        inertial.find("mass").set("value", repr(float(mass)))
        inertial.find("origin").set("xyz", f"0 0 {float(length)!r}")
        for visual in link.findall("visual"):
            origin, geometry = visual.find("origin"), visual.find("geometry")
            cylinder, sphere = geometry.find("cylinder"), geometry.find("sphere")
            if cylinder is not None and origin.get("rpy") == "0 0 0":  # the rod, along z
                cylinder.set("length", repr(float(length)))
                origin.set("xyz", f"0 0 {float(length) / 2!r}")
            elif sphere is not None:  # the point mass
                origin.set("xyz", f"0 0 {float(length)!r}")
    (elbow,) = [element for element in robot.findall("joint") if element.get("name") == "elbow"]
    elbow.find("origin").set("xyz", f"0 0 {float(params.L1)!r}")
    return ElementTree.tostring(robot, encoding="unicode")


def AddMultibodyArm(
    builder: DiagramBuilder,
    *,
    params: ArmParams = ArmParams(),
    time_step: float = 0.0,
    model_name: str = "two_link_arm",
) -> MultibodyArm:
    """Add the URDF arm of ``drake_arm/models/`` as a MultibodyPlant (with a SceneGraph).

    The plant is continuous (``time_step = 0``) by default, so its state
    derivatives are those of eqs. (5)-(15) with the ``"lagrange"`` Coriolis
    term. The URDF file holds the paper's Table 1 arm; other masses or link
    lengths in ``params`` are written into a copy of it before parsing (e.g.
    a plant 50 % heavier than the controller's model), and the gravity
    ``params.g`` is applied to the plant. The actuators apply any torque: the
    URDF's 20 N·m effort limit is left to the controllers (not clipped here).
    Call this once per builder unless you give each arm its own
    ``model_name``; the plant is finalized here.
    """
    if not math.isfinite(time_step) or time_step < 0:
        raise ValueError(f"time_step = {time_step!r} is not allowed: it must be finite and >= 0")
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=time_step), builder)
    parser = Parser(plant, model_name)
    table1 = ArmParams(g=params.g)
    if params == table1:
        (model,) = parser.AddModels(str(URDF_PATH))
    else:
        (model,) = parser.AddModelsFromString(urdf_with_params(params), "urdf")
    plant.mutable_gravity_field().set_gravity_vector([0.0, 0.0, -params.g])
    # The URDF's effort="20" is the motors' rating, which the controllers
    # enforce (and the metrics audit). Drake would also clip the actuation to it,
    # silently, hiding a controller's violation or a disturbance on top of it:
    # the plant applies the torque it is given, as TwoLinkArm does.
    # (GetJointActuatorIndices(model) is empty before Finalize: walk them all.)
    for i in range(plant.num_actuators()):
        actuator = plant.get_mutable_joint_actuator(JointActuatorIndex(i))
        if actuator.model_instance() == model:
            actuator.set_effort_limit(math.inf)
    plant.Finalize()
    found = _urdf_params(plant, model)
    mismatch = [
        f"{f.name}: URDF {getattr(found, f.name)!r} vs params {getattr(params, f.name)!r}"
        for f in dataclasses.fields(ArmParams)
        if f.name != "g" and not math.isclose(getattr(found, f.name), getattr(params, f.name))
    ]
    if mismatch:  # the rewritten URDF must read back as params
        raise RuntimeError("the URDF arm does not have the given params: " + "; ".join(mismatch))
    return MultibodyArm(
        plant=plant,
        scene_graph=scene_graph,
        torque_input_port=plant.get_actuation_input_port(model),
        state_output_port=plant.get_state_output_port(model),
    )
