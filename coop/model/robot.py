"""The robot model both sides use: the generated URDF of a robot type loaded in Pinocchio, with the
armature and viscous friction of `coop.core.robots`, placed in the world at the robot's base pose;
its tool and offset frames; inverse kinematics. The controller (agents) and the evaluation of a
run (coop.evaluation, the true frames) build the same model from it. One Model per robot (per
process), each caller owns its Data."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from coop.core.robots import TOOL_LINK, RobotType, get_robot_type
from coop.core.types import BasePose


def base_se3(base: BasePose) -> pin.SE3:
    """The world pose of the base origin as a Pinocchio SE3."""
    return pin.SE3(base.rotation(), base.translation())


def build_model(robot: str | RobotType, base: BasePose | None = None) -> pin.Model:
    """Pinocchio model of `robot` with its base origin at `base` in the world frame."""
    rt = get_robot_type(robot) if isinstance(robot, str) else robot
    model = pin.buildModelFromXML(rt.urdf())
    names = tuple(model.names[1:])
    if names != rt.joint_names:
        raise AssertionError(f"joint order {names} != {rt.joint_names}")
    model.armature = rt.armature.copy()
    model.damping = rt.damping.copy()
    if base is not None:
        T = base_se3(base)
        model.jointPlacements[1] = T * model.jointPlacements[1]
        for frame in model.frames:
            if frame.parentJoint == 0 and frame.name != "universe":
                frame.placement = T * frame.placement
    return model


def tool_frame_id(model: pin.Model) -> int:
    """Pinocchio frame id of the tool-centre point."""
    return model.getFrameId(TOOL_LINK)


def add_offset_frame(model: pin.Model, name: str, T_tool_frame: pin.SE3) -> int:
    """Add a frame rigidly attached to the tool (e.g. the 'virtual stick' to the object point
    p_o, Assumption 3.4) and return its id."""
    tool = model.frames[tool_frame_id(model)]
    frame = pin.Frame(
        name,
        tool.parentJoint,
        tool_frame_id(model),
        tool.placement * T_tool_frame,
        pin.FrameType.OP_FRAME,
    )
    return model.addFrame(frame)


def solve_ik(
    model: pin.Model,
    frame_id: int,
    target: pin.SE3,
    q0: np.ndarray,
    active: np.ndarray,
    iterations: int = 500,
    tol: float = 1e-10,
    damping: float = 1e-6,
) -> np.ndarray:
    """Damped least-squares inverse kinematics of `frame_id` to `target`, moving only the joints
    where `active` is True, within the model's position limits. Raises ValueError if the pose is
    not reached to `tol` (norm of the SE3 log error)."""
    data = model.createData()
    q = np.array(q0, dtype=float)
    lo, hi = model.lowerPositionLimit, model.upperPositionLimit
    err = np.full(6, np.inf)
    for _ in range(iterations):
        pin.framesForwardKinematics(model, data, q)
        err = pin.log6(data.oMf[frame_id].actInv(target)).vector
        if np.linalg.norm(err) < tol:
            return q
        J = pin.computeFrameJacobian(model, data, q, frame_id, pin.LOCAL)[:, active]
        dq = J.T @ np.linalg.solve(J @ J.T + damping * np.eye(6), err)
        q[active] = np.clip(q[active] + dq, lo[active], hi[active])
    raise ValueError(f"inverse kinematics did not converge (pose error {np.linalg.norm(err):.2e})")
