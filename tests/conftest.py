"""Shared test helpers."""

import dataclasses

import pinocchio as pin

from coop.core.robots import get_robot_type
from coop.model.robot import build_model


def mobile_ur5_model(armature: float = 0.1) -> pin.Model:
    """The project's `ur5_base` (UR5 on the X-Y prismatic base, nq = nv = 8) with the same
    armature on every joint, base joints included [kg m^2, kg]."""
    rt = dataclasses.replace(
        get_robot_type("ur5_base"), arm_armature=armature, base_armature=armature
    )
    return build_model(rt)
