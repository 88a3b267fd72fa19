"""Robot types: a registry of mobile manipulators built from example-robot-data URDFs.

Each type is an arm on a holonomic base (two prismatic joints, X then Y, as in the paper's
Section VII). The URDF is generated here once, as text, and that same text is loaded by Pinocchio
(`coop.model.robot`, for the controller) and by MuJoCo (the work-cell, `physics_server.robot`),
so the two engines see one model.

What the generated URDF adds to the arm's file:
- the base: link `base_x_link` on prismatic joint `base_x`, link `base_link_platform` on
  prismatic joint `base_y`, the arm's root link mounted on the platform's top;
- a massless tool link `tool` at the tool-centre point, with the tool z axis as approach axis,
  so that MuJoCo keeps it as a body (compiled with fusestatic="false") and can carry the
  force/torque sensor site there;
- viscous friction as `<dynamics damping=...>` on every moving joint (MuJoCo joint damping;
  the controller models it as F q_dot);
- collision meshes (STL) only, with absolute paths: the visual meshes are .dae, which MuJoCo
  cannot read; fingers of the Panda hand are fixed.

Armature (reflected rotor inertia) is not a URDF concept: it is carried in `RobotType.armature`
and set by both loaders (MuJoCo `joint.armature`, Pinocchio `model.armature`). The
example-robot-data arms have none, and without it the paper's k_q = 80 at 1 kHz is unstable on
the light wrist joints (docs/NOTES.md): k_q dt / M_jj = 80e-3 / 0.017 = 4.7 > 2. With 0.1 kg m^2 per
arm joint the ratio is below 0.7 on every joint.
"""

from __future__ import annotations

import functools
import site
import sys
import xml.etree.ElementTree as ET
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coop.core.errors import RobotModelError

BASE_JOINTS = ("base_x", "base_y")
TOOL_LINK = "tool"


@dataclass(frozen=True)
class RobotType:
    """A mobile manipulator: an example-robot-data arm on a 2-DOF X-Y base."""

    name: str
    urdf_relpath: str  # below example-robot-data/robots/
    arm_root_link: str
    arm_joints: tuple[str, ...]
    flange_link: str  # the link the tool is fixed to
    T_flange_tool_xyz: tuple[float, float, float]  # [m]
    T_flange_tool_rpy: tuple[float, float, float]  # [rad]
    fixed_joints: tuple[str, ...] = ()  # movable joints of the file turned fixed (fingers)
    drop_links: tuple[str, ...] = ()  # links (and their joints) removed from the file
    arm_armature: float = 0.1  # [kg m^2] reflected rotor inertia per arm joint
    base_armature: float = 0.0  # [kg]
    arm_damping: float = 0.5  # [N m s/rad] viscous friction per arm joint
    base_damping: float = 20.0  # [N s/m] viscous friction per base joint
    base_effort: float = 600.0  # [N] base actuator limit
    base_range: float = 6.0  # [m] each base joint moves in [-range, range]
    base_mass: tuple[float, float] = (20.0, 40.0)  # [kg] X carriage, platform
    platform_height: float = 0.45  # [m] arm mount above the base origin
    arm_mount_yaw: float = 0.0  # [rad]
    nominal_arm_q: tuple[float, ...] = ()  # a comfortable, non-singular arm posture [rad]
    # How the tool meets the box: "side" (approach axis horizontal, at the box's mid-height) or
    # "top" (approach axis down, on the top face near the robot's edge).
    grasp_style: str = "side"

    @property
    def joint_names(self) -> tuple[str, ...]:
        return BASE_JOINTS + self.arm_joints

    @property
    def nv(self) -> int:
        return len(self.joint_names)

    @property
    def armature(self) -> np.ndarray:
        """Per-joint armature in joint order (base joints first) [kg or kg m^2]."""
        return np.array([self.base_armature] * 2 + [self.arm_armature] * len(self.arm_joints))

    @property
    def damping(self) -> np.ndarray:
        """Per-joint viscous friction in joint order [N s/m or N m s/rad]."""
        return np.array([self.base_damping] * 2 + [self.arm_damping] * len(self.arm_joints))

    @property
    def arm_mask(self) -> np.ndarray:
        """True for the arm joints (the joint-limit term of eq. (50) acts on them only)."""
        return np.array([False, False] + [True] * len(self.arm_joints))

    def urdf(self) -> str:
        """The generated URDF text (cached)."""
        return _generate_urdf(self)


def example_robot_data_dir() -> Path:
    """example-robot-data installs data only, under <site-packages>/cmeel.prefix/share."""
    candidates = [Path(p) for p in site.getsitepackages()] + [Path(p) for p in sys.path if p]
    for root in candidates:
        d = root / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if d.is_dir():
            return d
    raise RobotModelError(
        "example-robot-data not found under any site-packages (pip install example-robot-data)"
    )


_UR5_ARM = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
_PANDA_ARM = tuple(f"panda_joint{i}" for i in range(1, 8))

ROBOT_TYPES: dict[str, RobotType] = {
    "ur5_base": RobotType(
        name="ur5_base",
        urdf_relpath="ur_description/urdf/ur5_robot.urdf",
        arm_root_link="base_link",
        arm_joints=_UR5_ARM,
        flange_link="wrist_3_link",
        # The UR5 flange axis is wrist_3's y axis; rotate so that the tool z axis is the
        # approach axis, 0.15 m out (a short parallel gripper).
        T_flange_tool_xyz=(0.0, 0.0823 + 0.15, 0.0),
        T_flange_tool_rpy=(-np.pi / 2, 0.0, 0.0),
        drop_links=("ee_link", "world"),
        nominal_arm_q=(0.0, -1.2, 1.9, -0.7, 1.5708, 0.0),
    ),
    "panda_base": RobotType(
        name="panda_base",
        urdf_relpath="panda_description/urdf/panda.urdf",
        arm_root_link="panda_link0",
        arm_joints=_PANDA_ARM,
        flange_link="panda_hand",
        T_flange_tool_xyz=(0.0, 0.0, 0.1034),
        T_flange_tool_rpy=(0.0, 0.0, 0.0),
        fixed_joints=("panda_finger_joint1", "panda_finger_joint2"),
        drop_links=("panda_hand_tcp",),
        platform_height=0.439,
        nominal_arm_q=(0.0, 0.5, 0.0, -1.5708, 0.0, 2.07, 0.785),
        grasp_style="top",
    ),
}


def robot_type_names() -> tuple[str, ...]:
    """Names of the registered robot types."""
    return tuple(ROBOT_TYPES)


def get_robot_type(name: str) -> RobotType:
    """The registered robot type `name`, or a RobotModelError listing the valid ones."""
    try:
        return ROBOT_TYPES[name]
    except KeyError:
        valid = ", ".join(ROBOT_TYPES)
        raise RobotModelError(f"unknown robot type '{name}' (valid: {valid})") from None


def _fmt(values: Iterable[float]) -> str:
    return " ".join(repr(float(v)) for v in values)


def _box_inertia(mass: float, size: tuple[float, float, float]) -> dict[str, str]:
    a, b, c = size
    k = mass / 12.0
    return {
        "ixx": repr(k * (b * b + c * c)),
        "iyy": repr(k * (a * a + c * c)),
        "izz": repr(k * (a * a + b * b)),
        "ixy": "0",
        "ixz": "0",
        "iyz": "0",
    }


def _add_link(
    root: ET.Element,
    name: str,
    mass: float,
    size: tuple[float, float, float] | None,
    geom_xyz: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> None:
    link = ET.SubElement(root, "link", name=name)
    if mass > 0 and size is not None:
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "origin", xyz=_fmt(geom_xyz), rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=repr(mass))
        ET.SubElement(inertial, "inertia", _box_inertia(mass, size))
        collision = ET.SubElement(link, "collision")
        ET.SubElement(collision, "origin", xyz=_fmt(geom_xyz), rpy="0 0 0")
        geometry = ET.SubElement(collision, "geometry")
        ET.SubElement(geometry, "box", size=_fmt(size))


def _add_joint(
    root: ET.Element,
    name: str,
    kind: str,
    parent: str,
    child: str,
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0),
    axis: tuple[float, float, float] | None = None,
    limit: tuple[float, float, float, float] | None = None,  # lower, upper, effort, velocity
    damping: float | None = None,
) -> None:
    joint = ET.SubElement(root, "joint", name=name, type=kind)
    ET.SubElement(joint, "parent", link=parent)
    ET.SubElement(joint, "child", link=child)
    ET.SubElement(joint, "origin", xyz=_fmt(xyz), rpy=_fmt(rpy))
    if axis is not None:
        ET.SubElement(joint, "axis", xyz=_fmt(axis))
    if limit is not None:
        lower, upper, effort, velocity = limit
        ET.SubElement(
            joint,
            "limit",
            lower=repr(lower),
            upper=repr(upper),
            effort=repr(effort),
            velocity=repr(velocity),
        )
    if damping is not None:
        ET.SubElement(joint, "dynamics", damping=repr(damping), friction="0.0")


@functools.cache
def _generate_urdf(rt: RobotType) -> str:
    data_dir = example_robot_data_dir()
    path = data_dir / rt.urdf_relpath
    if not path.is_file():
        raise RobotModelError(f"robot type '{rt.name}': URDF not found at {path}")
    arm = ET.parse(path).getroot()

    robot = ET.Element("robot", name=rt.name)
    # MuJoCo reads this block when compiling the URDF; Pinocchio ignores it.
    mj = ET.SubElement(robot, "mujoco")
    ET.SubElement(
        mj,
        "compiler",
        fusestatic="false",
        discardvisual="true",
        balanceinertia="false",
        strippath="false",
        angle="radian",
    )

    # Holonomic base: X carriage then Y platform, both prismatic. The root link is the base
    # origin on the floor; placement in the cell is applied by each loader.
    _add_link(robot, "base_origin", 0.0, None)
    _add_link(robot, "base_x_link", rt.base_mass[0], (0.5, 0.5, 0.05), (0.0, 0.0, 0.025))
    _add_link(
        robot,
        "base_link_platform",
        rt.base_mass[1],
        (0.5, 0.5, rt.platform_height - 0.05),
        (0.0, 0.0, 0.05 + (rt.platform_height - 0.05) / 2),
    )
    lim = (-rt.base_range, rt.base_range, rt.base_effort, 2.0)
    _add_joint(
        robot,
        "base_x",
        "prismatic",
        "base_origin",
        "base_x_link",
        axis=(1, 0, 0),
        limit=lim,
        damping=rt.base_damping,
    )
    _add_joint(
        robot,
        "base_y",
        "prismatic",
        "base_x_link",
        "base_link_platform",
        axis=(0, 1, 0),
        limit=lim,
        damping=rt.base_damping,
    )
    _add_joint(
        robot,
        "arm_mount",
        "fixed",
        "base_link_platform",
        rt.arm_root_link,
        xyz=(0.0, 0.0, rt.platform_height),
        rpy=(0.0, 0.0, rt.arm_mount_yaw),
    )

    dropped = set(rt.drop_links)
    for el in arm:
        if el.tag == "link":
            if el.get("name") in dropped:
                continue
            for visual in el.findall("visual"):
                el.remove(visual)
            for mesh in el.iter("mesh"):
                fn = mesh.get("filename", "")
                prefix = "package://example-robot-data/robots/"
                if fn.startswith(prefix):
                    mesh.set("filename", str(data_dir / fn[len(prefix) :]))
            robot.append(el)
        elif el.tag == "joint":
            child, parent = el.find("child"), el.find("parent")
            if child is None or parent is None:
                raise RobotModelError(
                    f"robot type '{rt.name}': joint '{el.get('name')}' of {path} has no "
                    "parent or child link"
                )
            if {child.get("link"), parent.get("link")} & dropped:
                continue
            name = el.get("name")
            if name in rt.fixed_joints:
                el.set("type", "fixed")
                for tag in ("axis", "limit", "dynamics", "mimic"):
                    for sub in el.findall(tag):
                        el.remove(sub)
            elif el.get("type") in ("revolute", "continuous", "prismatic"):
                if name not in rt.arm_joints:
                    raise RobotModelError(f"robot type '{rt.name}': unexpected joint '{name}'")
                for sub in el.findall("dynamics"):
                    el.remove(sub)
                ET.SubElement(el, "dynamics", damping=repr(rt.arm_damping), friction="0.0")
            robot.append(el)

    _add_link(robot, TOOL_LINK, 0.0, None)
    _add_joint(
        robot,
        "tool_joint",
        "fixed",
        rt.flange_link,
        TOOL_LINK,
        xyz=rt.T_flange_tool_xyz,
        rpy=rt.T_flange_tool_rpy,
    )
    ET.indent(robot)
    return ET.tostring(robot, encoding="unicode")
