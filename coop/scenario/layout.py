"""Where the robots stand and how they hold the box: base placements, grasp poses and initial
joint configurations for N robots around the box, computed once from the robot models.

Robot k of N (0-based, in topology order) stands on the ray at angle theta_k = pi + 2 pi k / N
from the box centre (robot 1 on the -x side, then counter-clockwise), faces the box, and meets
it where the ray leaves the box's footprint: at mid-height with a horizontal approach ("side"
grasp) or on the top face, `top_inset` inside the edge, approaching downwards ("top" grasp). The
base is placed so that the arm is in its registry's nominal posture at the grasp pose; an
inverse-kinematics refinement makes the tool meet the grasp point exactly.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from coop.core.errors import ConfigError
from coop.core.robots import get_robot_type
from coop.core.rotations import euler_zyx_from_matrix
from coop.core.types import BasePose
from coop.model.robot import build_model, solve_ik, tool_frame_id
from coop.scenario.topology import BasePlacement


@dataclass(frozen=True)
class BoxGeometry:
    """The grasped box: full extents and initial centre [m]; axes aligned with the world."""

    size: tuple[float, float, float] = (0.4, 0.3, 0.2)
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    top_inset: float = 0.05  # [m] top grasps sit this far inside the box edge


@dataclass(frozen=True)
class RobotLayout:
    agent_id: int
    robot: str
    base: BasePose
    q_grasp: np.ndarray  # joint configuration with the tool on the grasp point
    q_start: np.ndarray  # joint configuration at t = 0 (the grasp, or `standoff` back from it)
    p_grasp: np.ndarray  # tool position at the grasp [m], world
    R_grasp: np.ndarray  # tool orientation at the grasp, world
    p_start: np.ndarray
    face_normal: np.ndarray  # outward unit normal of the box face the tool touches


@dataclass(frozen=True)
class Layout:
    robots: tuple[RobotLayout, ...]
    box: BoxGeometry
    floor_z: float  # [m] the floor the bases stand on

    def T_tool_object(self, k: int) -> pin.SE3:
        """The box frame (centre, world-aligned at t = 0) seen from robot k's tool at the grasp:
        the 'virtual stick' of Assumption 3.4."""
        r = self.robots[k]
        T_world_tool = pin.SE3(r.R_grasp, r.p_grasp)
        T_world_object = pin.SE3(np.eye(3), np.asarray(self.box.center, float))
        return T_world_tool.actInv(T_world_object)


def _ray_exit(theta: float, half: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where the ray from the box centre at angle theta leaves the footprint, and the face
    normal there."""
    c, s = np.cos(theta), np.sin(theta)
    tx = half[0] / abs(c) if abs(c) > 1e-12 else np.inf
    ty = half[1] / abs(s) if abs(s) > 1e-12 else np.inf
    if tx <= ty:
        return np.array([tx * c, tx * s]), np.array([np.sign(c), 0.0])
    return np.array([ty * c, ty * s]), np.array([0.0, np.sign(s)])


def _nominal_tool(robot: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rt = get_robot_type(robot)
    model = build_model(rt)
    data = model.createData()
    q = np.concatenate([[0.0, 0.0], rt.nominal_arm_q])
    pin.framesForwardKinematics(model, data, q)
    T = data.oMf[tool_frame_id(model)]
    return q, T.translation.copy(), T.rotation.copy()


def plan_layout(
    robots: Sequence[tuple[int, str, BasePlacement | None]], box: BoxGeometry, standoff: float = 0.0
) -> Layout:
    """Place `robots` = [(agent_id, robot type, base placement from the topology or None)]
    around `box`; a given placement is kept and all the robot's joints reach the grasp. With
    standoff > 0 the robots start with their tools `standoff` [m] back along the approach axis
    (case 1: approach, then grasp)."""
    n = len(robots)
    half = np.asarray(box.size, float) / 2
    center = np.asarray(box.center, float)
    first_nominal = _nominal_tool(robots[0][1])
    floor_z = center[2] - first_nominal[1][2]  # side-grasping robots meet the box mid-height
    out = []
    for k, (agent_id, robot, base_override) in enumerate(robots):
        rt = get_robot_type(robot)
        q_nom, p_nom, R_nom = _nominal_tool(robot)
        theta = np.pi + 2.0 * np.pi * k / n
        exit_xy, normal_xy = _ray_exit(theta, half[:2])
        if rt.grasp_style == "side":
            p_grasp = np.array([*(center[:2] + exit_xy), center[2]])
        else:
            inset = exit_xy - box.top_inset * normal_xy
            p_grasp = np.array([*(center[:2] + inset), center[2] + half[2]])
        normal = np.array([*normal_xy, 0.0]) if rt.grasp_style == "side" else np.array([0, 0, 1.0])
        yaw = float(np.arctan2(np.sin(theta + np.pi), np.cos(theta + np.pi)))
        Rz = pin.utils.rotate("z", yaw)
        if base_override is None:
            p_base = p_grasp - Rz @ p_nom
            base = BasePose(x=float(p_base[0]), y=float(p_base[1]), z=float(floor_z), yaw=yaw)
        else:
            base = BasePose(
                x=base_override.x, y=base_override.y, z=float(floor_z), yaw=base_override.yaw
            )
        model = build_model(rt, base)
        fid = tool_frame_id(model)
        R_grasp = Rz @ R_nom
        active = rt.arm_mask if base_override is None else np.ones(rt.nv, bool)
        try:
            q_grasp = solve_ik(model, fid, pin.SE3(R_grasp, p_grasp), q_nom, active)
            p_start = p_grasp - standoff * R_grasp[:, 2]
            q_start = solve_ik(model, fid, pin.SE3(R_grasp, p_start), q_grasp, active)
        except ValueError as exc:
            raise ConfigError(
                f"robot {agent_id} ({robot}) cannot reach its grasp on the box: {exc}"
            ) from None
        out.append(
            RobotLayout(
                agent_id=agent_id,
                robot=robot,
                base=base,
                q_grasp=q_grasp,
                q_start=q_start,
                p_grasp=p_grasp,
                R_grasp=R_grasp,
                p_start=p_start,
                face_normal=normal,
            )
        )
    return Layout(robots=tuple(out), box=box, floor_z=float(floor_z))


def tool_euler_reference(r: RobotLayout) -> np.ndarray:
    """ZYX angles of the tool at the grasp: the reference near which the agent unwraps its
    Euler angles."""
    return euler_zyx_from_matrix(r.R_grasp)
