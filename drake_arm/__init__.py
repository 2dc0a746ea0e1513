"""drake-arm: design, simulate and compare controllers for robot arms on Drake.

The public API, by job:

- the arm: :class:`RobotModel` / :func:`LoadRobotModel` (any fixed-base URDF/SDF, parsed
  once by Drake), :class:`Payload`, :class:`ArmModel` (what the controllers know of it:
  :class:`GeneratedArmModel` from the parse, :class:`EquationsArmModel` the paper's
  hand-written two-link equations), :class:`JointLimits`; the paper's arm as Drake
  systems (:class:`TwoLinkArm`, :func:`AddMultibodyArm`) with :class:`ArmParams`;
- controllers: :class:`NmpcController` with :class:`NmpcConfig` (:func:`nmpc_config_for`
  fills the limits from a model), :class:`PidController` with :class:`PidConfig`;
- references: :class:`Sinusoid`, :class:`TrajectoryReference`, :class:`ReferenceSource`;
- closed loops from scenarios: :class:`Scenario` (:func:`load_scenario`,
  :func:`save_scenario`), :func:`BuildClosedLoop`, :func:`SimulateClosedLoop`,
  :class:`RunResult`.

Studies built on this API live in :mod:`drake_arm.studies` (the paper's, its fault study).
"""

from drake_arm.arm_model import ArmModel, EquationsArmModel, JointLimits
from drake_arm.controllers.nmpc import NmpcController
from drake_arm.controllers.ocp import NmpcConfig, nmpc_config_for
from drake_arm.controllers.pid import PidConfig, PidController
from drake_arm.diagram import BuildClosedLoop, ClosedLoop, RunResult, SimulateClosedLoop
from drake_arm.params import ArmParams
from drake_arm.plant import AddMultibodyArm, MultibodyArm, TwoLinkArm, TwoLinkArm_
from drake_arm.references import ReferenceSource, Sinusoid, TrajectoryReference
from drake_arm.resources import IIWA14_URL, PAPER_ARM_URL, THREE_LINK_ARM_URL
from drake_arm.robot_model import (
    GeneratedArmModel,
    LoadRobotModel,
    ModelError,
    Payload,
    RobotModel,
)
from drake_arm.scenario import (
    NmpcSpec,
    PidSpec,
    Scenario,
    SinusoidSpec,
    load_scenario,
    save_scenario,
)

__all__ = [
    "AddMultibodyArm",
    "ArmModel",
    "ArmParams",
    "BuildClosedLoop",
    "ClosedLoop",
    "EquationsArmModel",
    "GeneratedArmModel",
    "IIWA14_URL",
    "JointLimits",
    "LoadRobotModel",
    "ModelError",
    "MultibodyArm",
    "NmpcConfig",
    "NmpcController",
    "NmpcSpec",
    "PAPER_ARM_URL",
    "Payload",
    "PidConfig",
    "PidController",
    "PidSpec",
    "ReferenceSource",
    "RobotModel",
    "RunResult",
    "Scenario",
    "SimulateClosedLoop",
    "Sinusoid",
    "SinusoidSpec",
    "THREE_LINK_ARM_URL",
    "TrajectoryReference",
    "TwoLinkArm",
    "TwoLinkArm_",
    "load_scenario",
    "nmpc_config_for",
    "save_scenario",
]
__version__ = "0.1.0"
