"""The MuJoCo work-cell at run time: N mobile manipulators around one box, the box grasped by
welds.

Pure core, no IO: compile a cell from a typed `CellConfig` (physics_server.cell_config; the
MjSpec is built by physics_server.cell_spec), set and read its state, apply torques, step. The
physics server process (elsewhere) is the loop that moves messages to and from it. The cell is
read and driven a team at a time (`TeamIndex`: one array operation per quantity for all robots).

The grasp. `WorkCell.grasp` writes the current pose of the tool in the box frame (or the given
seat) into the robot's weld ``relpose`` and activates it, so grasping causes no jump.

Time semantics of the readings. `step` evaluates the dynamics with the torques set by
`apply_team_torques`, integrates one timestep, then re-evaluates everything (kinematics,
constraint forces, sensors) at the new state with those same torques still applied. So every
reading is consistent with the current state: q, q_dot and the tool pose at t, and the wrench
at t given the last torques (the torques for the next step are not known when the sensors are
read). MuJoCo's own `mj_step` is not used because it leaves kinematics and sensors one step
behind qpos; `step` is `mj_forwardSkip` (acceleration stage only) + `mj_implicit` +
`mj_forward`.

MuJoCo is single-threaded and deterministic: identical inputs give bit-identical states. Cost:
one `step` of the four-UR5 cell takes about 85-95 us on the development machine (one full
forward pass, one acceleration-stage pass and the integration; `mj_step` alone is about 47 us).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import mujoco
import numpy as np

from coop.core.errors import ConfigError, PhysicsError
from coop.core.robots import TOOL_LINK, get_robot_type
from physics_server.cell_config import CellConfig
from physics_server.cell_spec import (
    BOX_BODY,
    BOX_JOINT,
    FORCE_SENSOR,
    GRASP_EQ,
    TOOL_SITE,
    TORQUE_SENSOR,
    WELD_ANCHOR,
    WELD_REL_POS,
    WELD_REL_QUAT,
    build_cell_spec,
    robot_prefix,
)

_STAGE_VEL = mujoco.mjtStage.mjSTAGE_VEL
# A state value beyond this counts as non-finite (nonfinite_parts): the per-step checks sum
# values or their squares (WorkCell.step, state_is_finite), which overflow from ~1e154 on, and
# with this bound the part that tripped them is always found (for a state of < 1e8 values).
# Whether a diverging value is already inf or still ~1e293 then depends on the platform.
STATE_LIMIT = 1e150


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
    # (N, 6) sensordata addresses of the tool force and torque, and (N,) the tool sites (each a
    # slice when contiguous: a view instead of a gather)
    wrench: np.ndarray | slice
    site: np.ndarray | slice

    joints: tuple[slice, ...]  # robot r's joints in a stacked joint vector

    def split(self, stacked: np.ndarray) -> list[np.ndarray]:
        """Views of a stacked joint vector, one per robot."""
        return [stacked[s] for s in self.joints]


class TeamReading(NamedTuple):
    """What every robot of a team senses, noise-free, in the team's order: q [m, rad] and q_dot
    [m/s, rad/s] in coop.core.robots joint order, stacked (TeamIndex.offsets), wrench (N, 6) =
    [force [N]; torque [N m]] each robot exerts on the object (nothing: zero, when not grasped)
    at its tool point, world frame, and tool_pos (N, 3) [m], the tool-centre points."""

    q: np.ndarray
    q_dot: np.ndarray
    wrench: np.ndarray
    tool_pos: np.ndarray


def _slice_if_contiguous(addresses: np.ndarray) -> np.ndarray | slice:
    """The slice of consecutive addresses, else the addresses themselves."""
    if addresses.size and bool(np.all(np.diff(addresses) == 1)):
        return slice(int(addresses[0]), int(addresses[-1]) + 1)
    return addresses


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
        data[WELD_ANCHOR] = 0.0  # the weld acts at the tool origin = the sensor site
        data[WELD_REL_POS] = rel_pos
        data[WELD_REL_QUAT] = rel_quat
        d.eq_active[ix.eq_id] = 1
        self._stale = True

    def release(self, agent_id: int) -> None:
        """Deactivate robot `agent_id`'s weld."""
        self.data.eq_active[self._ix(agent_id).eq_id] = 0
        self._stale = True

    def is_grasped(self, agent_id: int) -> bool:
        return bool(self.data.eq_active[self._ix(agent_id).eq_id])

    # -- actuation and time ------------------------------------------------------------------

    def team(self, ids: tuple[int, ...] | list[int]) -> TeamIndex:
        """The TeamIndex of robots `ids` (in that order)."""
        ixs = [self._ix(i) for i in ids]
        sizes = [len(ix.joint_names) for ix in ixs]

        def gather(part: str) -> np.ndarray:
            return np.concatenate(
                [np.arange(getattr(ix, part).start, getattr(ix, part).stop) for ix in ixs]
            )

        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        o = offsets.tolist()
        wrench = np.array(
            [
                np.r_[ix.force_adr : ix.force_adr + 3, ix.torque_adr : ix.torque_adr + 3]
                for ix in ixs
            ]
        )
        wrench_at = _slice_if_contiguous(wrench.ravel())
        return TeamIndex(
            ids=tuple(ids),
            offsets=offsets,
            qpos=gather("qpos"),
            qvel=gather("qvel"),
            ctrl=_slice_if_contiguous(gather("ctrl")),
            effort=np.concatenate([ix.effort for ix in ixs]),
            effort_low=-np.concatenate([ix.effort for ix in ixs]),
            wrench=wrench if isinstance(wrench_at, np.ndarray) else wrench_at,
            site=_slice_if_contiguous(np.array([ix.tool_site for ix in ixs])),
            joints=tuple(slice(a, b) for a, b in zip(o[:-1], o[1:], strict=True)),
        )

    def apply_team_torques(self, team: TeamIndex, tau: np.ndarray) -> np.ndarray:
        """Set the joint torques of every robot of `team` for the next `step`: `tau` stacked
        (TeamIndex.offsets) [N, N m], clipped to +-effort elementwise (the same numbers as robot
        by robot, tests/physics_server/robot_by_robot.py). Returns the number of clipped joints
        per robot. Raises PhysicsError on non-finite torques."""
        if tau.shape != team.effort.shape:
            raise ConfigError(f"team torques need shape {team.effort.shape}, got {tau.shape}")
        applied = np.minimum(np.maximum(tau, team.effort_low), team.effort)  # np.clip's numbers
        clipped = applied != tau  # an infinite torque is clipped too: checked with them
        # a NaN stays NaN through the clip and the sum of squares of bounded values does not
        # overflow: one dot product tells whether the torques are finite
        # (np.count_nonzero: ndarray.any costs ~1.2 us, through a Python-level wrapper)
        if not math.isfinite(applied.dot(applied)) or (
            np.count_nonzero(clipped) and not np.isfinite(tau).all()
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
        if not np.count_nonzero(self._warning_counts):
            return []
        return [
            f"{w.name.removeprefix('mjWARN_')}: {int(self.data.warning[int(w)].number)} "
            f"time(s), last info {int(self.data.warning[int(w)].lastinfo)}"
            for w in mujoco.mjtWarning.__members__.values()
            if w.name.startswith("mjWARN_") and self.data.warning[int(w)].number > 0
        ]

    # -- readings ----------------------------------------------------------------------------

    def team_reading(self, team: TeamIndex) -> TeamReading:
        """The noise-free joint state, tool wrench and tool position of every robot of `team`
        (see TeamReading): gathers and one stacked rotation per quantity, bit for bit the
        numbers robot by robot (tests/physics_server/robot_by_robot.py; the stacked
        matrix-vector products run the same BLAS kernel)."""
        self._fresh()
        # MuJoCo's force/torque sensors report, in the site frame, the wrench the parent body
        # exerts on the sensor's body subtree (torque about the site). The tool body is
        # massless and carries only the weld, so that wrench equals the one the weld passes on
        # to the box: the wrench the robot exerts on the object (verified in the tests).
        R = self._site_xmat[team.site].reshape(-1, 1, 3, 3)  # tool site -> world
        site_wrench = self._sensordata[team.wrench].reshape(-1, 2, 3, 1)  # force, torque
        tool_pos = self._site_xpos[team.site]
        return TeamReading(
            self._qpos[team.qpos],
            self._qvel[team.qvel],
            (R @ site_wrench).reshape(-1, 6),
            tool_pos.copy() if isinstance(team.site, slice) else tool_pos,  # new arrays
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


# ---------------------------------------------------------------------------------------------
# Holding a robot still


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
