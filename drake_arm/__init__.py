"""drake-arm: design, simulate and compare controllers for robot arms on Drake."""

import importlib

from drake_arm.params import ArmParams
from drake_arm.plant import AddMultibodyArm, MultibodyArm, TwoLinkArm, TwoLinkArm_

# Imported on first use (they pull in the controllers and their solvers).
_LAZY = {
    "BuildClosedLoop": "drake_arm.diagram",
    "ClosedLoop": "drake_arm.diagram",
    "RunResult": "drake_arm.diagram",
    "SimulateClosedLoop": "drake_arm.diagram",
    "Scenario": "drake_arm.scenario",
    "NmpcSpec": "drake_arm.scenario",
    "PidSpec": "drake_arm.scenario",
    "SinusoidSpec": "drake_arm.scenario",
    "load_scenario": "drake_arm.scenario",
    "save_scenario": "drake_arm.scenario",
    "paper_scenarios": "drake_arm.scenario",
    "PidConfig": "drake_arm.controllers.pid",
    "PidController": "drake_arm.controllers.pid",
    "NmpcConfig": "drake_arm.controllers.ocp",
    "NmpcController": "drake_arm.controllers.nmpc",
    "ReferenceSource": "drake_arm.references",
    "Sinusoid": "drake_arm.references",
    "TrajectoryReference": "drake_arm.references",
}


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'drake_arm' has no attribute {name!r}")


__all__ = [
    "AddMultibodyArm",
    "ArmParams",
    "MultibodyArm",
    "TwoLinkArm",
    "TwoLinkArm_",
    *_LAZY,
]
__version__ = "0.1.0"
