"""The MuJoCo work-cell: N mobile manipulators around one box, the box grasped by welds.

Pure core, no IO: build a cell from a typed `CellConfig`, set and read its state, apply torques,
step. The physics server process (elsewhere) is the loop that moves messages to and from it.

Composition. `build_cell_spec` attaches the one-robot MjSpec of `physics_server.robot` once per
agent, under the prefix ``r{agent_id}_``, at a frame on the worldbody placed at the agent's base
pose. Before attaching, each robot copy is instrumented: a motor per joint (gear 1, ctrlrange
= +-effort of the URDF, so MuJoCo saturates too), a site ``tool_site`` at the origin of the
massless ``tool`` body with a ``force`` and a ``torque`` sensor, and all its geoms made
non-colliding (contype = conaffinity = 0): the grasp is a weld, and arms passing close to each
other must not jam the simulation. Only the box and the floor collide.

Joint limits. MuJoCo's joint-limit constraints from the URDF ranges are KEPT: they are the
hardware's stops. Inside the range they produce no constraint row and cost nothing; the
controller's null-space term (eq. 50) is meant to keep the arms away from them.

The grasp. One weld equality per robot, body1 = the box, body2 = that robot's ``tool`` body,
anchor at the tool origin, inactive at start. `WorkCell.grasp` writes the current pose of the
tool in the box frame into the weld's ``relpose`` and activates it, so grasping causes no jump.
MuJoCo 4 weld ``eq_data`` (12 numbers): anchor on body2 [0:3], relpose position of body2 in
body1 [3:6], relpose quaternion (wxyz) [6:10], torquescale [10], unused [11].

Weld compliance (the default `WeldSpec`). MuJoCo's soft constraint with solref = (tc, zeta)
and a flat impedance d (solimp[0] = solimp[1] = d) behaves, row by row, as

    static stiffness  k_row = K d / R = 1 / ((1 - d) tc^2 zeta^2 A0)
    relative motion   r_ddot + g (B r_dot + K d r) = ...,  K = 1/(d tc zeta)^2, B = 2/(d tc)

where A0 [1/kg or 1/(kg m^2)] is MuJoCo's diagonal estimate of the inverse inertia the row sees:
the sum of the two bodies' `body_invweight0` (translational or rotational), computed once at
the model's reference pose, and g an eigenvalue of A (A + R)^-1 (A the true inverse inertia):
g = d when A = A0, and then the relative mode has omega = 1 / (tc zeta), damping ratio zeta.
The rotational rows measure torquescale * theta / 2 through a Jacobian scaled the same way, so
their stiffness is k_row torquescale^2 / 4 [N m/rad] while A0 ignores torquescale.

Default tc = 0.017 s, zeta = 1, d = 0.9, torquescale = 4. The box (A0 = 1/3 kg^-1) on a UR5
tool (0.345 kg^-1 at qpos0, with armature 0.1):

    per weld, translation  1 / (0.1 * 0.017^2 * 0.678) = 5.1e4 N/m, isotropic
    per weld, rotation     6.5e3 N m/rad
    4 welds (ring of UR5s) 2.04e5 N/m for the box COM relative to the tools

`measure_weld_stiffness` (a known force, then a torque, on the box with xfrc_applied, robots
held, static stretch read) reproduces these to < 1e-6 relative. A 0.01 m error in the planned
tool-to-tool distance, taken up by two welds in series (2.55e4 N/m), therefore squeezes with
about 2.5e2 N under rigid position control (the paper, with its own unstated compliance, saw
~1.8e3 N). Why not stiffer: under pure kinematic control the robots' own tracking errors of the
relative variables (~1 cm while carrying, with the paper's gains) are squeezed into the box just
the same; at 1.47e5 N/m per weld (tc = 0.01 s) that saturated the UR5 wrists (28 N m) for much
of case 1. `WorkCell.weld_modes` for four UR5s holding the box: omega in [44, 62] rad/s
(omega dt <= 0.07 at 1 ms), zeta in [0.75, 1.05]; the lightly damped end are rotational modes
whose true inverse inertia is below A0, which is why torquescale is 4 and not MuJoCo's 1 (that
gave zeta down to 0.34). Simulated impulse responses
of the weld error do not overshoot (< 0.1 %). The flat impedance makes the spring linear.

Time semantics of the readings. `step` evaluates the dynamics with the torques set by
`apply_torques`, integrates one timestep, then re-evaluates everything (kinematics, constraint
forces, sensors) at the new state with those same torques still applied. So every reading is
consistent with the current state: q, q_dot and the tool pose at t, and the wrench at t given
the last torques (the torques for the next step are not known when the sensors are read).
MuJoCo's own `mj_step` is not used because it leaves kinematics and sensors one step behind qpos;
`step` is `mj_forwardSkip` (acceleration stage only) + `mj_implicit` + `mj_forward`.

Solver settings (`SolverSpec`): implicitfast integrator (the joints' viscous friction is
integrated implicitly; the weld damping acts through the constraint solver), Newton solver,
tolerance 1e-10 with up to 100 iterations (Newton converges in one or two with only welds
active), elliptic friction cone for the box on the floor. MuJoCo is single-threaded and
deterministic: identical inputs give bit-identical states. Cost: one `step` of the four-UR5
cell takes about 85-95 us on the development machine (one full forward pass, one
acceleration-stage pass and the integration; `mj_step` alone is about 47 us).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import mujoco
import numpy as np

from coop.core.config import NoiseConfig
from coop.core.errors import ConfigError, PhysicsError, RobotModelError
from coop.core.robots import TOOL_LINK, get_robot_type
from coop.core.types import BasePose
from physics_server.robot import robot_spec

# Names inside one robot copy (before the r{id}_ prefix) and in the cell.
TOOL_SITE = "tool_site"
FORCE_SENSOR = "tool_force"
TORQUE_SENSOR = "tool_torque"
GRASP_EQ = "grasp"
BOX_BODY = "box"
BOX_JOINT = "box_free"
BOX_GEOM = "box_geom"
FLOOR_GEOM = "floor"

# Collision bitmasks: only the box and the floor carry this bit; robot geoms carry none.
_ENV_COLLISION_BIT = 1
# MuJoCo 4 weld eq_data layout (see module docstring).
_WELD_ANCHOR = slice(0, 3)
_WELD_REL_POS = slice(3, 6)
_WELD_REL_QUAT = slice(6, 10)
_WELD_TORQUESCALE = 10
_WELD_NDATA = 12
_STAGE_VEL = mujoco.mjtStage.mjSTAGE_VEL
# A state value beyond this counts as non-finite (nonfinite_parts): the per-step checks sum
# values or their squares (WorkCell.step, state_is_finite), which overflow from ~1e154 on, and
# with this bound the part that tripped them is always found (for a state of < 1e8 values).
# Whether a diverging value is already inf or still ~1e293 then depends on the platform.
STATE_LIMIT = 1e150


def robot_prefix(agent_id: int) -> str:
    """Name prefix of agent `agent_id`'s elements in the cell."""
    return f"r{agent_id}_"


# ---------------------------------------------------------------------------------------------
# Configuration


def _check(cond: bool | np.bool_, msg: str) -> None:
    if not cond:
        raise ConfigError(msg)


@dataclass(frozen=True)
class BoxSpec:
    """The manipulated object: a box with explicit mass and inertia (the paper's case 2).

    mass [kg]; inertia_diag [kg m^2] about the COM along the box axes; size [m] full extents
    along the box x, y, z; friction: MuJoCo's (sliding [-], torsional [m], rolling [m]) against
    the floor.
    """

    mass: float = 3.0  # [kg]
    inertia_diag: tuple[float, float, float] = (0.05, 0.05, 0.1)  # [kg m^2]
    size: tuple[float, float, float] = (0.4, 0.3, 0.2)  # [m]
    friction: tuple[float, float, float] = (1.0, 0.005, 0.0001)  # [-, m, m]

    def __post_init__(self) -> None:
        _check(self.mass > 0, f"box mass must be > 0 kg, got {self.mass}")
        _check(
            len(self.inertia_diag) == 3 and all(i > 0 for i in self.inertia_diag),
            f"box inertia_diag must be 3 values > 0 kg m^2, got {self.inertia_diag}",
        )
        _check(
            len(self.size) == 3 and all(s > 0 for s in self.size),
            f"box size must be 3 full extents > 0 m, got {self.size}",
        )
        _check(
            len(self.friction) == 3 and all(f >= 0 for f in self.friction),
            f"box friction must be 3 values >= 0, got {self.friction}",
        )


@dataclass(frozen=True)
class WeldSpec:
    """Compliance of the grasp welds, in MuJoCo's soft-constraint terms.

    solref = (timeconst [s], dampratio [-]); solimp = (dmin, dmax, width [m], midpoint, power)
    with dmin = dmax so that the impedance is flat and the grasp a linear spring-damper.
    torquescale [m] weighs the rotational error against the translational one. Default: 5.1e4
    N/m and 6.5e3 N m/rad per weld on a UR5 holding the 3 kg box, modes damped with zeta >=
    0.75 (derivation and measurements in the module docstring).
    """

    solref: tuple[float, float] = (0.017, 1.0)  # [s], [-]
    solimp: tuple[float, float, float, float, float] = (0.9, 0.9, 0.001, 0.5, 2.0)
    torquescale: float = 4.0  # [m]

    def __post_init__(self) -> None:
        _check(
            len(self.solref) == 2 and self.solref[0] > 0 and self.solref[1] > 0,
            f"weld solref must be (timeconst > 0 s, dampratio > 0), got {self.solref}",
        )
        _check(
            len(self.solimp) == 5 and 0 < self.solimp[0] < 1 and 0 < self.solimp[1] < 1,
            f"weld solimp must be 5 values with 0 < dmin, dmax < 1, got {self.solimp}",
        )
        _check(self.torquescale > 0, f"weld torquescale must be > 0, got {self.torquescale}")


# `WorkCell.step` integrates with mj_implicit, which serves these two.
_INTEGRATORS = {
    "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST,
    "implicit": mujoco.mjtIntegrator.mjINT_IMPLICIT,
}
_SOLVERS = {
    "newton": mujoco.mjtSolver.mjSOL_NEWTON,
    "cg": mujoco.mjtSolver.mjSOL_CG,
    "pgs": mujoco.mjtSolver.mjSOL_PGS,
}
_CONES = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC, "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}


@dataclass(frozen=True)
class SolverSpec:
    """MuJoCo integrator and constraint-solver options (module docstring says why)."""

    integrator: str = "implicitfast"
    solver: str = "newton"
    iterations: int = 100
    tolerance: float = 1e-10  # [-] relative cost improvement at which the solver stops
    ls_iterations: int = 50
    cone: str = "elliptic"

    def __post_init__(self) -> None:
        for what, value, valid in (
            ("integrator", self.integrator, _INTEGRATORS),
            ("solver", self.solver, _SOLVERS),
            ("cone", self.cone, _CONES),
        ):
            _check(value in valid, f"unknown {what} '{value}' (valid: {', '.join(valid)})")
        _check(
            self.iterations > 0 and self.ls_iterations > 0,
            "solver iterations and ls_iterations must be > 0",
        )
        _check(self.tolerance >= 0, f"solver tolerance must be >= 0, got {self.tolerance}")


@dataclass(frozen=True)
class CellRobot:
    """One agent's robot in the cell: its id (prefix r{id}_), robot type name, base pose."""

    agent_id: int
    robot: str
    base: BasePose = field(default_factory=BasePose)

    def __post_init__(self) -> None:
        _check(
            isinstance(self.agent_id, int) and self.agent_id >= 0,
            f"agent_id must be an int >= 0, got {self.agent_id!r}",
        )
        get_robot_type(self.robot)  # raises RobotModelError listing the valid types


@dataclass(frozen=True)
class CellConfig:
    """The work-cell: robots, box, grasp compliance, clock and world.

    timestep [s]; floor_z [m] height of the floor plane; box_pose0 = (x, y, z [m], qw, qx, qy,
    qz) the box COM's initial pose (default: the default box resting on a floor at z = 0, at
    the origin); gravity [m/s^2].
    """

    robots: tuple[CellRobot, ...]
    box: BoxSpec = field(default_factory=BoxSpec)
    weld: WeldSpec = field(default_factory=WeldSpec)
    solver: SolverSpec = field(default_factory=SolverSpec)
    timestep: float = 1e-3  # [s]
    floor_z: float = 0.0  # [m]
    box_pose0: tuple[float, float, float, float, float, float, float] = (
        0.0,
        0.0,
        0.1,
        1.0,
        0.0,
        0.0,
        0.0,
    )  # [m], quaternion wxyz
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)  # [m/s^2]
    # Static tables the box can rest on: (x, y, z of the top surface) [m] each; their top is
    # `table_size` (x, y) [m] and they reach down to the floor.
    tables: tuple[tuple[float, float, float], ...] = ()
    table_size: tuple[float, float] = (0.5, 0.4)  # [m]

    def __post_init__(self) -> None:
        object.__setattr__(self, "robots", tuple(self.robots))
        _check(len(self.robots) > 0, "a work-cell needs at least one robot")
        _check(
            all(len(t) == 3 and t[2] > self.floor_z for t in self.tables),
            f"tables must be (x, y, z_top) with z_top above the floor, got {self.tables}",
        )
        ids = [r.agent_id for r in self.robots]
        _check(len(set(ids)) == len(ids), f"agent ids must be unique, got {ids}")
        _check(self.timestep > 0, f"timestep must be > 0 s, got {self.timestep}")
        # MuJoCo silently raises a constraint time constant below 2 timesteps to 2 timesteps,
        # which would change the grasp stiffness behind the configuration's back.
        _check(
            self.weld.solref[0] >= 2 * self.timestep,
            f"weld solref timeconst {self.weld.solref[0]} s must be >= 2 timesteps "
            f"({2 * self.timestep} s)",
        )
        _check(
            len(self.box_pose0) == 7 and np.linalg.norm(self.box_pose0[3:]) > 0,
            f"box_pose0 must be (x, y, z, qw, qx, qy, qz) with a non-zero quaternion, "
            f"got {self.box_pose0}",
        )
        _check(len(self.gravity) == 3, f"gravity must have 3 components, got {self.gravity}")

    @property
    def agent_ids(self) -> tuple[int, ...]:
        return tuple(r.agent_id for r in self.robots)


# ---------------------------------------------------------------------------------------------
# Building the MjSpec


def _base_quat(base: BasePose) -> np.ndarray:
    """MuJoCo quaternion (wxyz) of the base frame, from the one definition in BasePose.se3."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(base.rotation()).ravel())
    return quat


def _instrumented_robot(robot: str) -> mujoco.MjSpec:
    """One robot's MjSpec with motors, the tool site and its force/torque sensors, no
    collisions. Names are unprefixed; attaching adds r{id}_."""
    rt = get_robot_type(robot)
    spec = robot_spec(rt)
    for geom in spec.geoms:
        geom.contype = 0
        geom.conaffinity = 0
    for joint in spec.joints:
        lo, hi = joint.actfrcrange
        if joint.actfrclimited == mujoco.mjtLimited.mjLIMITED_FALSE or not hi > 0 or lo != -hi:
            raise RobotModelError(
                f"robot type '{rt.name}': joint '{joint.name}' has no symmetric "
                f"effort limit in its URDF (actfrcrange {lo}, {hi})"
            )
        act = spec.add_actuator(
            name=joint.name, target=joint.name, trntype=mujoco.mjtTrn.mjTRN_JOINT
        )
        act.set_to_motor()
        act.gear = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [lo, hi]  # [N or N m]
    tool = spec.body(TOOL_LINK)
    if tool is None:
        raise RobotModelError(f"robot type '{rt.name}': no body '{TOOL_LINK}' in its MuJoCo model")
    tool.add_site(name=TOOL_SITE)
    for name, kind in (
        (FORCE_SENSOR, mujoco.mjtSensor.mjSENS_FORCE),
        (TORQUE_SENSOR, mujoco.mjtSensor.mjSENS_TORQUE),
    ):
        spec.add_sensor(name=name, type=kind, objtype=mujoco.mjtObj.mjOBJ_SITE, objname=TOOL_SITE)
    return spec


def build_cell_spec(cfg: CellConfig) -> mujoco.MjSpec:
    """The work-cell as an MjSpec: floor, free box, one instrumented robot per agent attached
    under r{agent_id}_ at its base pose, one inactive grasp weld per robot."""
    spec = mujoco.MjSpec()
    spec.modelname = "workcell"
    opt = spec.option
    opt.timestep = cfg.timestep
    opt.gravity = list(cfg.gravity)
    opt.integrator = _INTEGRATORS[cfg.solver.integrator]
    opt.solver = _SOLVERS[cfg.solver.solver]
    opt.iterations = cfg.solver.iterations
    opt.tolerance = cfg.solver.tolerance
    opt.ls_iterations = cfg.solver.ls_iterations
    opt.cone = _CONES[cfg.solver.cone]

    world = spec.worldbody
    world.add_geom(
        name=FLOOR_GEOM,
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        pos=[0.0, 0.0, cfg.floor_z],
        size=[0.0, 0.0, 1.0],  # 0 = infinite plane
        contype=_ENV_COLLISION_BIT,
        conaffinity=_ENV_COLLISION_BIT,
        friction=list(cfg.box.friction),
    )

    for k, (x, y, z_top) in enumerate(cfg.tables):
        half_h = (z_top - cfg.floor_z) / 2
        world.add_geom(
            name=f"table{k}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[x, y, cfg.floor_z + half_h],
            size=[cfg.table_size[0] / 2, cfg.table_size[1] / 2, half_h],
            contype=_ENV_COLLISION_BIT,
            conaffinity=_ENV_COLLISION_BIT,
            friction=list(cfg.box.friction),
        )

    box = world.add_body(name=BOX_BODY, pos=list(cfg.box_pose0[:3]), quat=list(cfg.box_pose0[3:]))
    box.add_freejoint(name=BOX_JOINT)
    box.explicitinertial = True
    box.mass = cfg.box.mass
    box.ipos = [0.0, 0.0, 0.0]  # the body frame is the COM: free-joint forces act there
    box.iquat = [1.0, 0.0, 0.0, 0.0]
    box.inertia = list(cfg.box.inertia_diag)
    box.add_geom(
        name=BOX_GEOM,
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[s / 2 for s in cfg.box.size],
        friction=list(cfg.box.friction),
        contype=_ENV_COLLISION_BIT,
        conaffinity=_ENV_COLLISION_BIT,
    )

    for cr in cfg.robots:
        frame = world.add_frame(pos=[cr.base.x, cr.base.y, cr.base.z], quat=_base_quat(cr.base))
        spec.attach(_instrumented_robot(cr.robot), prefix=robot_prefix(cr.agent_id), frame=frame)

    weld_data = np.zeros(_WELD_NDATA)
    weld_data[_WELD_REL_QUAT] = (1.0, 0.0, 0.0, 0.0)  # replaced by `WorkCell.grasp`
    weld_data[_WELD_TORQUESCALE] = cfg.weld.torquescale
    for cr in cfg.robots:
        p = robot_prefix(cr.agent_id)
        spec.add_equality(
            name=p + GRASP_EQ,
            type=mujoco.mjtEq.mjEQ_WELD,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            name1=BOX_BODY,
            name2=p + TOOL_LINK,
            active=False,
            solref=list(cfg.weld.solref),
            solimp=list(cfg.weld.solimp),
            data=weld_data.copy(),
        )
    return spec


# ---------------------------------------------------------------------------------------------
# The cell


@dataclass(frozen=True)
class RobotReading:
    """What robot i senses: q [m, rad], q_dot [m/s, rad/s] in coop.core.robots joint order, and
    wrench_tool = [force [N]; torque [N m]] the robot exerts on the object (nothing: zero, when
    not grasped) at the tool point, world frame."""

    q: np.ndarray
    q_dot: np.ndarray
    wrench_tool: np.ndarray


class BoxState(NamedTuple):
    """Box pose and twist: COM position [m], quaternion wxyz, COM linear velocity [m/s] and
    angular velocity [rad/s], both in the world frame."""

    pos: np.ndarray
    quat: np.ndarray
    lin_vel: np.ndarray
    ang_vel: np.ndarray


class ToolPose(NamedTuple):
    """Tool-centre point position [m] and orientation (3x3, columns = tool axes), world frame."""

    pos: np.ndarray
    R: np.ndarray


class TorqueCommand(NamedTuple):
    """The torques actually applied [N, N m] after clipping to +-effort, and how many joints
    were clipped."""

    applied: np.ndarray
    n_saturated: int


class WeldModes(NamedTuple):
    """Relative-motion modes of the grasp, ascending: omega [rad/s], zeta [-]."""

    omega: np.ndarray
    zeta: np.ndarray


@dataclass(frozen=True)
class RobotIndex:
    """Where one robot lives in the compiled model."""

    agent_id: int
    robot: str
    joint_names: tuple[str, ...]  # unprefixed, coop.core.robots order
    qpos: slice
    qvel: slice
    ctrl: slice
    effort: np.ndarray  # [N or N m] per joint
    force_adr: int  # sensordata address of the 3 force values
    torque_adr: int  # sensordata address of the 3 torque values
    eq_id: int
    tool_body: int
    tool_site: int


@dataclass(frozen=True, eq=False)
class TeamIndex:
    """Several robots of the cell in a given order (a team), as gather indices into mjData:
    what `WorkCell.team_reading` and `WorkCell.apply_team_torques` read and write with one
    array operation each instead of one per robot. A stacked joint vector holds robot r's
    n_r joints at [offsets[r], offsets[r + 1])."""

    ids: tuple[int, ...]
    offsets: np.ndarray  # (N + 1,)
    qpos: np.ndarray  # (sum n_r,) qpos addresses
    qvel: np.ndarray  # (sum n_r,) qvel addresses
    ctrl: np.ndarray | slice  # (sum n_r,) ctrl addresses (a slice when contiguous)
    effort: np.ndarray  # (sum n_r,) [N or N m]
    effort_low: np.ndarray  # -effort
    wrench: np.ndarray  # (N, 6) sensordata addresses of the tool force and torque
    site: np.ndarray  # (N,) tool sites

    joints: tuple[slice, ...]  # robot r's joints in a stacked joint vector

    def split(self, stacked: np.ndarray) -> list[np.ndarray]:
        """Views of a stacked joint vector, one per robot."""
        return [stacked[s] for s in self.joints]


class TeamReading(NamedTuple):
    """`WorkCell.true_sensing` of every robot of a team at once, in its order: q [m, rad] and
    q_dot [m/s, rad/s] stacked (TeamIndex.offsets), wrench (N, 6) = [force [N]; torque [N m]]
    at each tool point, world frame, and tool_pos (N, 3) [m], the tool-centre points."""

    q: np.ndarray
    q_dot: np.ndarray
    wrench: np.ndarray
    tool_pos: np.ndarray


def _contiguous(ids: list[int], what: str) -> slice:
    if ids != list(range(ids[0], ids[0] + len(ids))):
        raise PhysicsError(f"{what} are not contiguous in the compiled model: {ids}")
    return slice(ids[0], ids[0] + len(ids))


class WorkCell:
    """The compiled cell with its state. Not thread-safe; one per physics process."""

    def __init__(self, cfg: CellConfig) -> None:
        self.config = cfg
        try:
            self.model = build_cell_spec(cfg).compile()
        except ValueError as exc:  # MuJoCo's compiler error
            raise PhysicsError(f"work-cell does not compile: {str(exc).splitlines()[0]}") from None
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.index: dict[int, RobotIndex] = {}
        for cr in cfg.robots:
            rt = get_robot_type(cr.robot)
            p = robot_prefix(cr.agent_id)
            jids = [m.joint(p + j).id for j in rt.joint_names]
            one_dof = (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE))
            if any(int(m.jnt_type[j]) not in one_dof for j in jids):
                raise PhysicsError(f"robot '{p}': only 1-dof joints are supported")
            aids = [m.actuator(p + j).id for j in rt.joint_names]
            ctrl = _contiguous(aids, f"actuators of {p}")
            self.index[cr.agent_id] = RobotIndex(
                agent_id=cr.agent_id,
                robot=cr.robot,
                joint_names=rt.joint_names,
                qpos=_contiguous([int(m.jnt_qposadr[j]) for j in jids], f"qpos of {p}"),
                qvel=_contiguous([int(m.jnt_dofadr[j]) for j in jids], f"qvel of {p}"),
                ctrl=ctrl,
                effort=m.actuator_ctrlrange[ctrl, 1].copy(),
                force_adr=int(m.sensor_adr[m.sensor(p + FORCE_SENSOR).id]),
                torque_adr=int(m.sensor_adr[m.sensor(p + TORQUE_SENSOR).id]),
                eq_id=m.equality(p + GRASP_EQ).id,
                tool_body=m.body(p + TOOL_LINK).id,
                tool_site=m.site(p + TOOL_SITE).id,
            )
        self._box_body = m.body(BOX_BODY).id
        box_joint = m.joint(BOX_JOINT).id
        self._box_qpos = int(m.jnt_qposadr[box_joint])
        self._box_dof = int(m.jnt_dofadr[box_joint])
        self._weld_eq_ids = np.array([ix.eq_id for ix in self.index.values()])
        self._weld_data0 = m.eq_data[self._weld_eq_ids].copy()
        self._stale = True  # derived quantities (kinematics, forces, sensors) out of date
        # Views into mjData (its buffers never move): numpy re-wraps them on every attribute
        # access, which costs more than the per-step checks that read them.
        self._qpos, self._sensordata = self.data.qpos, self.data.sensordata
        self._qvel, self._ctrl = self.data.qvel, self.data.ctrl
        self._site_xpos, self._site_xmat = self.data.site_xpos, self.data.site_xmat
        self._xpos = self.data.xpos
        self._warning_counts = self.data.warning.number
        self.reset()

    # -- state -------------------------------------------------------------------------------

    @property
    def agent_ids(self) -> tuple[int, ...]:
        return self.config.agent_ids

    @property
    def time(self) -> float:
        """Simulation time [s]."""
        return float(self.data.time)

    @property
    def timestep(self) -> float:
        """[s]"""
        return float(self.model.opt.timestep)

    def _ix(self, agent_id: int) -> RobotIndex:
        try:
            return self.index[agent_id]
        except KeyError:
            raise ConfigError(
                f"no robot with agent id {agent_id} in the cell "
                f"(valid: {', '.join(map(str, self.index))})"
            ) from None

    def reset(self) -> None:
        """Time 0, box at box_pose0 at rest, every arm at its registry's nominal posture
        (zeros where it has none), bases at their origin, all welds released, zero torques,
        no external forces."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        m.eq_data[self._weld_eq_ids] = self._weld_data0  # grasp references are state too
        pose0 = np.asarray(self.config.box_pose0, float)
        d.qpos[self._box_qpos : self._box_qpos + 3] = pose0[:3]
        d.qpos[self._box_qpos + 3 : self._box_qpos + 7] = pose0[3:] / np.linalg.norm(pose0[3:])
        for ix in self.index.values():
            rt = get_robot_type(ix.robot)
            q = np.zeros(rt.nv)
            if rt.nominal_arm_q:
                q[2:] = rt.nominal_arm_q
            d.qpos[ix.qpos] = q
        self.forward()

    def set_robot_state(self, agent_id: int, q: np.ndarray, q_dot: np.ndarray) -> None:
        """Joint positions [m, rad] and velocities [m/s, rad/s] of one robot (coop.core.robots
        order). Call `forward` (or read, or step: both refresh) afterwards."""
        ix = self._ix(agent_id)
        n = len(ix.joint_names)
        q, q_dot = np.asarray(q, float), np.asarray(q_dot, float)
        if q.shape != (n,) or q_dot.shape != (n,):
            raise ConfigError(
                f"robot {agent_id}: q and q_dot need shape ({n},), got {q.shape} and {q_dot.shape}"
            )
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(q_dot))):
            raise ConfigError(f"robot {agent_id}: non-finite q or q_dot")
        self.data.qpos[ix.qpos] = q
        self.data.qvel[ix.qvel] = q_dot
        self._stale = True

    def set_box_pose(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """Box COM position [m] and orientation (quaternion wxyz, normalised here), at rest."""
        quat = np.asarray(quat, float)
        norm = np.linalg.norm(quat)
        if (
            not norm > 0
            or np.shape(pos) != (3,)
            or quat.shape != (4,)
            or not np.all(np.isfinite(pos))
        ):
            raise ConfigError(
                f"box pose needs pos (3,) and a non-zero quat (4,), got {pos}, {quat}"
            )
        self.data.qpos[self._box_qpos : self._box_qpos + 3] = pos
        self.data.qpos[self._box_qpos + 3 : self._box_qpos + 7] = quat / norm
        self.data.qvel[self._box_dof : self._box_dof + 6] = 0.0
        self._stale = True

    def set_box_twist(self, lin_vel: np.ndarray, ang_vel: np.ndarray) -> None:
        """Box COM linear velocity [m/s] and angular velocity [rad/s], both world frame."""
        if np.shape(lin_vel) != (3,) or np.shape(ang_vel) != (3,):
            raise ConfigError(
                f"box twist needs lin_vel (3,) and ang_vel (3,), got "
                f"{np.shape(lin_vel)} and {np.shape(ang_vel)}"
            )
        self._fresh()
        R_box = self.data.xmat[self._box_body].reshape(3, 3)
        # free joint: linear velocity of the body origin (= COM) in world axes, angular in body
        self.data.qvel[self._box_dof : self._box_dof + 3] = lin_vel
        self.data.qvel[self._box_dof + 3 : self._box_dof + 6] = R_box.T @ np.asarray(ang_vel)
        self._stale = True

    def forward(self) -> None:
        """Recompute kinematics, constraint forces and sensors at the current state."""
        mujoco.mj_forward(self.model, self.data)
        self._stale = False

    def _fresh(self) -> None:
        if self._stale:
            self.forward()

    # -- grasp -------------------------------------------------------------------------------

    def grasp(self, agent_id: int, rel_pose: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Weld robot `agent_id`'s tool to the box, holding the tool at `rel_pose` = (position
        [m], quaternion wxyz) in the box frame: where the gripper seats on the box. None: at
        their current relative pose (no jump)."""
        ix = self._ix(agent_id)
        self._fresh()
        m, d = self.model, self.data
        b, t = self._box_body, ix.tool_body
        data = m.eq_data[ix.eq_id]
        if rel_pose is None:
            rel_pos = d.xmat[b].reshape(3, 3).T @ (d.xpos[t] - d.xpos[b])
            box_inv, rel_quat = np.zeros(4), np.zeros(4)
            mujoco.mju_negQuat(box_inv, d.xquat[b])
            mujoco.mju_mulQuat(rel_quat, box_inv, d.xquat[t])
        else:
            rel_pos, rel_quat = (np.asarray(v, dtype=float) for v in rel_pose)
        data[_WELD_ANCHOR] = 0.0  # the weld acts at the tool origin = the sensor site
        data[_WELD_REL_POS] = rel_pos
        data[_WELD_REL_QUAT] = rel_quat
        d.eq_active[ix.eq_id] = 1
        self._stale = True

    def release(self, agent_id: int) -> None:
        """Deactivate robot `agent_id`'s weld."""
        self.data.eq_active[self._ix(agent_id).eq_id] = 0
        self._stale = True

    def is_grasped(self, agent_id: int) -> bool:
        return bool(self.data.eq_active[self._ix(agent_id).eq_id])

    # -- actuation and time ------------------------------------------------------------------

    def apply_torques(self, agent_id: int, tau: np.ndarray) -> TorqueCommand:
        """Set robot `agent_id`'s joint torques [N, N m] for the next `step`, clipped to
        +-effort. Raises PhysicsError on non-finite torques."""
        ix = self._ix(agent_id)
        tau = np.asarray(tau, float)
        if tau.shape != ix.effort.shape:
            raise ConfigError(
                f"robot {agent_id}: tau needs shape {ix.effort.shape}, got {tau.shape}"
            )
        if not np.all(np.isfinite(tau)):
            raise PhysicsError(f"robot {agent_id}: non-finite torque command {tau}")
        applied = np.clip(tau, -ix.effort, ix.effort)
        self.data.ctrl[ix.ctrl] = applied
        return TorqueCommand(applied, int(np.count_nonzero(applied != tau)))

    def team(self, ids: tuple[int, ...] | list[int]) -> TeamIndex:
        """The TeamIndex of robots `ids` (in that order)."""
        ixs = [self._ix(i) for i in ids]
        sizes = [len(ix.joint_names) for ix in ixs]

        def gather(part: str) -> np.ndarray:
            return np.concatenate(
                [np.arange(getattr(ix, part).start, getattr(ix, part).stop) for ix in ixs]
            )

        ctrl = gather("ctrl")
        contiguous = bool(np.all(np.diff(ctrl) == 1))
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        o = offsets.tolist()
        return TeamIndex(
            ids=tuple(ids),
            offsets=offsets,
            qpos=gather("qpos"),
            qvel=gather("qvel"),
            ctrl=slice(int(ctrl[0]), int(ctrl[-1]) + 1) if contiguous else ctrl,
            effort=np.concatenate([ix.effort for ix in ixs]),
            effort_low=-np.concatenate([ix.effort for ix in ixs]),
            wrench=np.array(
                [
                    np.r_[ix.force_adr : ix.force_adr + 3, ix.torque_adr : ix.torque_adr + 3]
                    for ix in ixs
                ]
            ),
            site=np.array([ix.tool_site for ix in ixs]),
            joints=tuple(slice(a, b) for a, b in zip(o[:-1], o[1:], strict=True)),
        )

    def apply_team_torques(self, team: TeamIndex, tau: np.ndarray) -> np.ndarray:
        """`apply_torques` for every robot of `team` at once: `tau` stacked (TeamIndex.offsets)
        [N, N m], clipped to +-effort elementwise (the same numbers robot by robot). Returns
        the number of clipped joints per robot. Raises PhysicsError on non-finite torques."""
        if tau.shape != team.effort.shape:
            raise ConfigError(f"team torques need shape {team.effort.shape}, got {tau.shape}")
        applied = np.minimum(np.maximum(tau, team.effort_low), team.effort)  # np.clip's numbers
        clipped = applied != tau  # an infinite torque is clipped too: checked with them
        # a NaN stays NaN through the clip and the sum of squares of bounded values does not
        # overflow: one dot product tells whether the torques are finite
        if not math.isfinite(applied.dot(applied)) or (
            clipped.any() and not np.isfinite(tau).all()
        ):
            raise PhysicsError("non-finite torque command")
        self._ctrl[team.ctrl] = applied
        return np.add.reduceat(clipped, team.offsets[:-1])

    def step(self) -> None:
        """Advance one timestep with the torques set, then refresh every derived quantity at the
        new state (module docstring: time semantics). Raises PhysicsError if the state turns
        non-finite."""
        m, d = self.model, self.data
        if self._stale:
            mujoco.mj_forward(m, d)
        else:  # positions and velocities unchanged since the last evaluation: only ctrl moved
            mujoco.mj_forwardSkip(m, d, _STAGE_VEL, 1)
        mujoco.mj_implicit(m, d)
        # one reduction instead of elementwise checks: a NaN or inf in qacc reaches qvel (and
        # qpos) through the integration, and the inputs are checked where they are set
        if not math.isfinite(self._qvel.sum()):
            raise PhysicsError(f"non-finite velocities at t = {d.time:.4f} s")
        mujoco.mj_forward(m, d)
        self._stale = False

    # -- numerical health --------------------------------------------------------------------

    def state_is_finite(self) -> bool:
        """Whether qpos and the sensors are finite (qvel is checked by `step`). Two dot
        products, ~1 us: a NaN or inf anywhere makes them non-finite (so would a value above
        ~1e154, which is no state either)."""
        qpos, sensors = self._qpos, self._sensordata
        return math.isfinite(qpos.dot(qpos) + sensors.dot(sensors))

    def nonfinite_parts(self) -> list[tuple[str, str]]:
        """(owner, quantity) of every non-finite part of the state (NaN, inf, or beyond
        STATE_LIMIT in magnitude), robots in config order, then the box: owner 'robot <id>' or
        'box', quantity 'qpos', 'qvel', 'qacc' or 'wrench sensor'. For the message of a fault,
        not for every step."""
        d = self.data
        parts = [
            (
                f"robot {ix.agent_id}",
                ix.qpos,
                ix.qvel,
                np.r_[ix.force_adr : ix.force_adr + 3, ix.torque_adr : ix.torque_adr + 3],
            )
            for ix in self.index.values()
        ]
        parts.append(
            (
                "box",
                slice(self._box_qpos, self._box_qpos + 7),
                slice(self._box_dof, self._box_dof + 6),
                None,
            )
        )
        found = []
        for owner, qpos, qvel, sensors in parts:
            for quantity, values in (
                ("qpos", d.qpos[qpos]),
                ("qvel", d.qvel[qvel]),
                ("qacc", d.qacc[qvel]),
                ("wrench sensor", None if sensors is None else d.sensordata[sensors]),
            ):
                if values is not None and not np.all(np.abs(values) <= STATE_LIMIT):
                    found.append((owner, quantity))
        return found

    def warnings(self) -> list[str]:
        """MuJoCo's warnings raised so far ('CNSTRFULL: 1 time(s), last info 1234', ...): empty
        unless the simulation is in trouble (a full arena drops constraints; a bad control is
        zeroed). About 1 us when empty."""
        if not self._warning_counts.any():
            return []
        return [
            f"{w.name.removeprefix('mjWARN_')}: {int(self.data.warning[int(w)].number)} "
            f"time(s), last info {int(self.data.warning[int(w)].lastinfo)}"
            for w in mujoco.mjtWarning.__members__.values()
            if w.name.startswith("mjWARN_") and self.data.warning[int(w)].number > 0
        ]

    # -- readings ----------------------------------------------------------------------------

    def true_sensing(self, agent_id: int) -> RobotReading:
        """Noise-free joint state and tool wrench of robot `agent_id` (see RobotReading)."""
        ix = self._ix(agent_id)
        self._fresh()
        d = self.data
        R = d.site_xmat[ix.tool_site].reshape(3, 3)
        # MuJoCo's force/torque sensors report, in the site frame, the wrench the parent body
        # exerts on the sensor's body subtree (torque about the site). The tool body is
        # massless and carries only the weld, so that wrench equals the one the weld passes on
        # to the box: the wrench the robot exerts on the object (verified in the tests).
        force = R @ d.sensordata[ix.force_adr : ix.force_adr + 3]
        torque = R @ d.sensordata[ix.torque_adr : ix.torque_adr + 3]
        return RobotReading(
            d.qpos[ix.qpos].copy(), d.qvel[ix.qvel].copy(), np.concatenate([force, torque])
        )

    def team_reading(self, team: TeamIndex) -> TeamReading:
        """`true_sensing` (and the tool positions) of every robot of `team` at once: gathers and
        one stacked rotation per quantity, bit for bit the numbers robot by robot (the stacked
        matrix-vector products run the same BLAS kernel)."""
        self._fresh()
        R = self._site_xmat[team.site].reshape(-1, 1, 3, 3)  # tool site -> world
        site_wrench = self._sensordata[team.wrench].reshape(-1, 2, 3, 1)  # force, torque
        return TeamReading(
            self._qpos[team.qpos],
            self._qvel[team.qvel],
            (R @ site_wrench).reshape(-1, 6),
            self._site_xpos[team.site],
        )

    def noisy_sensing(
        self, agent_id: int, rng: np.random.Generator, noise: NoiseConfig
    ) -> RobotReading:
        """`true_sensing` plus zero-mean Gaussian noise of the configured sd. Draws, in this
        order, n values for q, n for q_dot and 6 for the wrench whenever noise is enabled
        (also for a zero sd), so a seed gives the same numbers whatever the sds; draws
        nothing when disabled."""
        true = self.true_sensing(agent_id)
        if not noise.enabled:
            return true
        n = true.q.shape[0]
        e_q = rng.standard_normal(n)
        e_qd = rng.standard_normal(n)
        e_w = rng.standard_normal(6)
        return RobotReading(
            true.q + noise.q_sd * e_q,
            true.q_dot + noise.qd_sd * e_qd,
            true.wrench_tool + noise.wrench_sd * e_w,
        )

    def box_pose(self) -> np.ndarray:
        """(x, y, z [m], qw, qx, qy, qz) of the box COM: a view of its free joint's qpos (the
        body frame is the COM), valid without a forward pass. Do not write to it."""
        return self.data.qpos[self._box_qpos : self._box_qpos + 7]

    def box_position(self) -> np.ndarray:
        """The box COM position [m] (BoxState.pos without the twist)."""
        self._fresh()
        return self._xpos[self._box_body].copy()

    def box_state(self) -> BoxState:
        """Box pose and world-frame twist at its COM (see BoxState)."""
        self._fresh()
        d, b = self.data, self._box_body
        vel = np.zeros(6)  # [angular; linear] at the body frame origin = COM, world axes
        mujoco.mj_objectVelocity(self.model, d, mujoco.mjtObj.mjOBJ_BODY, b, vel, 0)
        return BoxState(d.xpos[b].copy(), d.xquat[b].copy(), vel[3:].copy(), vel[:3].copy())

    def tool_pose(self, agent_id: int) -> ToolPose:
        """Pose of robot `agent_id`'s tool-centre point in the world (see ToolPose)."""
        ix = self._ix(agent_id)
        self._fresh()
        d = self.data
        return ToolPose(
            d.site_xpos[ix.tool_site].copy(), d.site_xmat[ix.tool_site].reshape(3, 3).copy()
        )

    def state_bytes(self) -> bytes:
        """time, qpos, qvel, act, eq_active, ctrl and the weld references (eq_data of the grasp
        welds: they are state once `grasp` has written them), float64, for a state hash."""
        d = self.data
        parts = [
            np.array([d.time]),
            d.qpos,
            d.qvel,
            d.act,
            d.eq_active.astype(np.float64),
            d.ctrl,
            self.model.eq_data[self._weld_eq_ids].ravel(),
        ]
        return np.concatenate([np.asarray(p, np.float64).ravel() for p in parts]).tobytes()

    # -- constraint diagnostics ----------------------------------------------------------------

    def _weld_rows(self, agent_id: int) -> np.ndarray:
        d = self.data
        eq = self._ix(agent_id).eq_id
        return np.flatnonzero(
            (d.efc_type == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)) & (d.efc_id == eq)
        )

    def weld_reaction(self, agent_id: int) -> np.ndarray:
        """[force [N]; torque [N m]] robot `agent_id`'s weld applies to the BOX, about the box
        COM, world frame, from the constraint forces (zero when not grasped). J^T f restricted
        to the box's free joint gives [force, world; torque about the COM, box frame]."""
        self._fresh()
        m, d = self.model, self.data
        rows = self._weld_rows(agent_id)
        if rows.size == 0:
            return np.zeros(6)
        f = np.zeros(d.nefc)
        f[rows] = d.efc_force[rows]
        qfrc = np.zeros(m.nv)
        mujoco.mj_mulJacTVec(m, d, qfrc, f)
        gen = qfrc[self._box_dof : self._box_dof + 6]
        R_box = d.xmat[self._box_body].reshape(3, 3)
        return np.concatenate([gen[:3], R_box @ gen[3:]])

    def weld_points(self, agent_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(box-side point, tool-side point) of robot `agent_id`'s weld, world [m]: where the
        weld force acts on each body. They coincide when the weld is unloaded and separate by
        force / stiffness under load."""
        self._fresh()
        d = self.data
        ix = self._ix(agent_id)
        data = self.model.eq_data[ix.eq_id]
        b = self._box_body
        box_point = d.xpos[b] + d.xmat[b].reshape(3, 3) @ data[_WELD_REL_POS]
        tool_point = d.xpos[ix.tool_body] + d.xmat[ix.tool_body].reshape(3, 3) @ data[_WELD_ANCHOR]
        return box_point, tool_point

    def weld_error(self, agent_id: int) -> np.ndarray:
        """What robot `agent_id`'s weld resists, world frame: [box-side point minus tool point
        [m]; rotation vector [rad] taking the tool frame to the box-side reference frame]. Zero
        right after `grasp`."""
        self._fresh()
        d = self.data
        ix = self._ix(agent_id)
        box_pt, tool_pt = self.weld_points(agent_id)
        ref, tool_inv, err = np.zeros(4), np.zeros(4), np.zeros(4)
        mujoco.mju_mulQuat(
            ref, d.xquat[self._box_body], self.model.eq_data[ix.eq_id][_WELD_REL_QUAT]
        )
        mujoco.mju_negQuat(tool_inv, d.xquat[ix.tool_body])
        mujoco.mju_mulQuat(err, tool_inv, ref)
        rotvec = np.zeros(3)
        mujoco.mju_quat2Vel(rotvec, err, 1.0)
        return np.concatenate([box_pt - tool_pt, d.xmat[ix.tool_body].reshape(3, 3) @ rotvec])

    def weld_stiffness(self, agent_id: int) -> tuple[float, float]:
        """Static stiffness of robot `agent_id`'s active weld: (translational [N/m],
        rotational [N m/rad]), from MuJoCo's impedance (module docstring): per row,
        f = -(K imp / R) e at rest, and the rotational rows see e = torquescale theta / 2 through
        a Jacobian scaled by torquescale / 2. Raises PhysicsError when not grasped."""
        self._fresh()
        rows = self._weld_rows(agent_id)
        if rows.size != 6:
            raise PhysicsError(f"robot {agent_id}: weld not active")
        kbip = self.data.efc_KBIP.reshape(-1, 4)[rows]
        k_row = kbip[:, 0] * kbip[:, 2] / self.data.efc_R[rows]
        ts = self.model.eq_data[self._ix(agent_id).eq_id][_WELD_TORQUESCALE]
        return float(k_row[0]), float(k_row[3] * ts * ts / 4.0)

    def weld_modes(self) -> WeldModes:
        """Natural frequencies and damping ratios of the relative motion at the active welds,
        joint torques held constant (the controller's feedback is not included).

        MuJoCo's soft constraints give r_ddot + G (B r_dot + K imp r) = ..., with G = A (A +
        R)^-1, A = J M^-1 J^T over all active weld rows: each eigenvalue g of G is a mode with
        omega = sqrt(g K imp) and zeta = (B / 2) sqrt(g / (K imp)). With A equal to MuJoCo's
        diagonal estimate, g = imp and zeta = solref[1] exactly."""
        self._fresh()
        m, d = self.model, self.data
        rows = np.flatnonzero(
            np.isin(d.efc_id, self._weld_eq_ids)
            & (d.efc_type == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY))
        )
        if rows.size == 0:
            raise PhysicsError("weld_modes: no weld is active")
        JT = np.zeros((rows.size, m.nv))  # line k: column k of J^T (one weld row)
        unit = np.zeros(d.nefc)
        for k, r in enumerate(rows):
            unit[r] = 1.0
            mujoco.mj_mulJacTVec(m, d, JT[k], unit)
            unit[r] = 0.0
        MinvJT = np.zeros_like(JT)
        mujoco.mj_solveM(m, d, MinvJT, JT)
        A = JT @ MinvJT.T
        G = np.linalg.solve((A + np.diag(d.efc_R[rows])).T, A.T).T
        g = np.sort(np.linalg.eigvals(G).real)
        kbip = d.efc_KBIP.reshape(-1, 4)[rows[0]]  # one WeldSpec for all welds
        k_imp, b = kbip[0] * kbip[2], kbip[1]
        return WeldModes(np.sqrt(g * k_imp), 0.5 * b * np.sqrt(g / k_imp))


# ---------------------------------------------------------------------------------------------
# Measuring the grasp stiffness


@dataclass(frozen=True)
class StiffnessProbe:
    """How `measure_weld_stiffness` loads the grasp: a force, then a torque, on the box COM
    (world frame), the robots held by a computed-torque joint hold at hold_omega (critically
    damped), each load case settling for settle_time."""

    force: tuple[float, float, float] = (40.0, 0.0, 0.0)  # [N]
    torque: tuple[float, float, float] = (0.0, 0.0, 2.0)  # [N m]
    hold_omega: float = 40.0  # [rad/s]
    settle_time: float = 1.5  # [s]


class StiffnessReport(NamedTuple):
    """Measured static grasp stiffness: per weld, translational [N/m] (change of its force
    over change of its stretch along the load) and rotational [N m/rad] (its torque about its
    box-side point over its relative rotation about the load axis); combined translational
    [N/m] (load over displacement of the box COM relative to the mean tool position); and
    `WorkCell.weld_stiffness` predictions for comparison."""

    translational: dict[int, float]
    rotational: dict[int, float]
    combined_translational: float
    predicted_translational: dict[int, float]
    predicted_rotational: dict[int, float]


def hold_torques(cell: WorkCell, agent_id: int, q_hold: np.ndarray, omega: float) -> np.ndarray:
    """Computed-torque joint hold for one robot: qfrc_bias + M (omega^2 (q_hold - q) - 2 omega
    q_dot) with the robot's own mass-matrix block [N, N m]. Ignores the weld load, which the
    hold takes up with a small static offset."""
    m, d = cell.model, cell.data
    ix = cell.index[agent_id]
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    acc = omega**2 * (q_hold - d.qpos[ix.qpos]) - 2.0 * omega * d.qvel[ix.qvel]
    return d.qfrc_bias[ix.qvel] + M[ix.qvel, ix.qvel] @ acc


def measure_weld_stiffness(cell: WorkCell, probe: StiffnessProbe | None = None) -> StiffnessReport:
    """Measure the static stiffness of the grasp of `cell` (the robots that grasp the box, as
    set up by the caller): settle unloaded, under probe.force, under probe.torque, and compare
    the weld stretches and reactions. Steps the cell; its state is not restored."""
    probe = probe or StiffnessProbe()
    ids = [a for a in cell.agent_ids if cell.is_grasped(a)]
    if not ids:
        raise PhysicsError("measure_weld_stiffness: no robot is grasping the box")
    q_hold = {a: cell.data.qpos[cell.index[a].qpos].copy() for a in ids}
    n_steps = int(round(probe.settle_time / cell.timestep))
    xfrc = cell.data.xfrc_applied[cell.model.body(BOX_BODY).id]

    def settle(wrench: np.ndarray) -> dict[str | int, Any]:
        """The box's offset from the tools' mean ("box_rel") and, per robot id, its weld's
        (error, reaction force, torque at the weld), once settled under `wrench`."""
        xfrc[:] = wrench
        for _ in range(n_steps):
            for a in ids:
                cell.apply_torques(a, hold_torques(cell, a, q_hold[a], probe.hold_omega))
            cell.step()
        com = cell.box_state().pos
        out: dict[str | int, Any] = {
            "box_rel": com - np.mean([cell.tool_pose(a).pos for a in ids], axis=0)
        }
        for a in ids:
            box_pt, _ = cell.weld_points(a)
            reaction = cell.weld_reaction(a)
            torque_at_weld = reaction[3:] + np.cross(com - box_pt, reaction[:3])
            out[a] = (cell.weld_error(a), reaction[:3], torque_at_weld)
        return out

    F, T = np.asarray(probe.force, float), np.asarray(probe.torque, float)
    uF, uT = F / np.linalg.norm(F), T / np.linalg.norm(T)
    s0 = settle(np.zeros(6))
    sF = settle(np.concatenate([F, np.zeros(3)]))
    sT = settle(np.concatenate([np.zeros(3), T]))
    xfrc[:] = 0.0
    # A weld resists its stretch: its reaction on the box changes against the stretch.
    trans = {
        a: -float(uF @ (sF[a][1] - s0[a][1]) / (uF @ (sF[a][0][:3] - s0[a][0][:3]))) for a in ids
    }
    rot = {
        a: -float(uT @ (sT[a][2] - s0[a][2]) / (uT @ (sT[a][0][3:] - s0[a][0][3:]))) for a in ids
    }
    combined = float(np.linalg.norm(F) / (uF @ (sF["box_rel"] - s0["box_rel"])))
    predicted = {a: cell.weld_stiffness(a) for a in ids}
    return StiffnessReport(
        trans,
        rot,
        combined,
        {a: p[0] for a, p in predicted.items()},
        {a: p[1] for a, p in predicted.items()},
    )
