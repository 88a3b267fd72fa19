"""The work-cell's robot model: the generated URDF of a robot type compiled by MuJoCo, with the
same armature and viscous friction the controller's Pinocchio model has (see coop.core.robots)."""

from __future__ import annotations

import mujoco

from coop.core.errors import RobotModelError
from coop.core.robots import RobotType, get_robot_type


def robot_spec(robot: str | RobotType) -> mujoco.MjSpec:
    """An MjSpec of one mobile manipulator, base origin at the world origin, with torque limits
    from the URDF efforts and the registry's armature (not a URDF concept)."""
    rt = get_robot_type(robot) if isinstance(robot, str) else robot
    try:
        spec = mujoco.MjSpec.from_string(rt.urdf())
    except Exception as exc:  # mujoco raises ValueError with a multi-line compiler log
        raise RobotModelError(
            f"robot type '{rt.name}': MuJoCo cannot load its URDF: {str(exc).splitlines()[0]}"
        ) from None
    joints = [j for j in spec.joints]
    names = tuple(j.name for j in joints)
    if names != rt.joint_names:
        raise RobotModelError(f"robot type '{rt.name}': MuJoCo joint order {names}")
    for joint, armature in zip(joints, rt.armature, strict=True):
        joint.armature = float(armature)
    return spec
