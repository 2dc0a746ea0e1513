"""drake-arm: design, simulate and compare controllers for robot arms on Drake."""

from drake_arm.params import ArmParams
from drake_arm.plant import AddMultibodyArm, MultibodyArm, TwoLinkArm, TwoLinkArm_

__all__ = ["AddMultibodyArm", "ArmParams", "MultibodyArm", "TwoLinkArm", "TwoLinkArm_"]
__version__ = "0.1.0"
