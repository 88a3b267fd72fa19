"""The physics server's step, with no IO: build the work-cell of a scenario, produce each robot's
sensing at step k, apply the torques of step k and advance the clock. The in-process engine and
the Zenoh server process both drive this class.

Clocks: one control period dt is `options.substeps` = dt / physics_dt MuJoCo steps with the
step-k torques held (a zero-order hold, as a real torque interface); one step by default.

Sensing and torques are array operations over the team (physics_server.workcell.TeamIndex):
one gather of the true state, one draw of the step's noise added to all readings at once (the
same numbers, in the same order, as robot by robot: n values for q, n for q_dot and 6 for the
wrench per robot in topology order), one clip of every torque. The true state of step k is
read once, when the sensing of step k is made, and kept for the metrics (`truth`) until the
physics advances.

Faults (coop.core.errors): a torque beyond its actuator's effort limit is clipped to it and counted
(`saturations`, the summary's `torque_saturations` [joint steps]); a non-finite torque, or a
MuJoCo state (qpos, qvel, tool wrench sensors) that turns non-finite, stops the run with a
NumericalFault naming the robot (or the box), the quantity and the step k; a MuJoCo warning (a
full constraint arena that would drop constraints, a bad control) stops it with a
PhysicsError. The checks cost a few us per step against ~90 us of MuJoCo per substep.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from coop.core.config import NoiseConfig
from coop.core.errors import ConfigError, NumericalFault, PhysicsError
from coop.core.rotations import quat_from_matrix
from coop.wire.messages import SERVER_ID, Sensing
from physics_server.cell_config import BoxSpec, CellConfig, CellRobot, WeldSpec
from physics_server.workcell import TeamIndex, TeamReading, WorkCell

if TYPE_CHECKING:  # annotations only: the scenario is built by the caller
    from coop.scenario.scenarios import Scenario


class Truth(NamedTuple):
    """The true (noise-free) state of a step (PhysicsCore.truth), robots in topology order:
    `reading` the team's joint states, tool wrenches and tool positions (TeamReading: q, q_dot
    stacked, wrench (N, 6) [N, N m], tool_pos (N, 3) [m]), the box COM position [m], and each
    robot's joints in the stacked vectors."""

    reading: TeamReading
    box_pos: np.ndarray
    joints: tuple[slice, ...]

    @property
    def qs(self) -> list[np.ndarray]:
        """Each robot's q [m, rad]."""
        return [self.reading.q[j] for j in self.joints]

    @property
    def q_dots(self) -> list[np.ndarray]:
        """Each robot's q_dot [m/s, rad/s]."""
        return [self.reading.q_dot[j] for j in self.joints]


def cell_config(scenario: Scenario) -> CellConfig:
    """The work-cell of `scenario`: its robots at their bases, its box, its tables, its clock.
    The one place that turns a scenario into a CellConfig (the server and `coop render`)."""
    layout = scenario.layout
    box = BoxSpec(size=layout.box.size)
    robots = tuple(
        CellRobot(agent_id=r.agent_id, robot=r.robot, base=r.base) for r in layout.robots
    )
    opts = scenario.options
    step = opts.physics_step
    weld = WeldSpec()
    if weld.solref[0] < 2 * step:  # CellConfig refuses it too, without naming the option
        raise ConfigError(
            f"options: field 'physics_dt': the physics step {step:g} s "
            f"(physics_dt, default dt) exceeds {weld.solref[0] / 2:g} s, half the "
            f"grasp welds' time constant {weld.solref[0]:g} s; set physics_dt = "
            f"dt / n, e.g. {opts.dt / 2:g}"
        )
    return CellConfig(
        robots=robots,
        box=box,
        weld=weld,
        timestep=step,
        floor_z=layout.floor_z,
        box_pose0=(*layout.box.center, 1.0, 0.0, 0.0, 0.0),
        tables=tuple(scenario.tables),
    )


class PhysicsCore:
    """The work-cell of one scenario and its clock. Sensor noise is drawn from one
    numpy Generator seeded by the scenario seed, in topology order, so runs repeat exactly."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        opts = scenario.options
        layout = scenario.layout
        self.cell = WorkCell(cell_config(scenario))
        self.ids = tuple(r.agent_id for r in layout.robots)
        for r in layout.robots:
            self.cell.set_robot_state(r.agent_id, r.q_start, np.zeros(r.q_start.size))
        self.cell.forward()
        # Where each gripper seats on the box: the layout's grasp pose, i.e. the true geometry.
        box_center = np.asarray(layout.box.center, dtype=float)
        self._seat = {
            r.agent_id: (r.p_grasp - box_center, quat_from_matrix(r.R_grasp)) for r in layout.robots
        }
        if scenario.grasped_at_start:
            for i in self.ids:
                self.cell.grasp(i, self._seat[i])
        self.noise: NoiseConfig = opts.noise
        self.rng = np.random.default_rng([opts.seed, 0x5E45])
        self._events = list(scenario.events)
        self._substeps = opts.substeps
        self.saturations = {i: 0 for i in self.ids}  # joints clipped to their effort, summed
        self.team: TeamIndex = self.cell.team(self.ids)
        # One step's readings as one vector [q (stacked); q_dot (stacked); wrench (N x 6)], and
        # where each draw of the step's noise goes in it: the draws run robot by robot in
        # topology order, n values for q, n for q_dot and 6 for the wrench.
        nq = int(self.team.offsets[-1])
        order = []  # the reading each draw goes to, in draw order
        for robot, j in enumerate(self.team.joints):
            order += [
                np.arange(j.start, j.stop),
                np.arange(nq + j.start, nq + j.stop),
                np.arange(2 * nq + 6 * robot, 2 * nq + 6 * robot + 6),
            ]
        self._draws = 2 * nq + 6 * len(self.ids)
        self._noise_at = np.argsort(np.concatenate(order))  # the draw each reading gets
        noise = opts.noise
        self._noise_sd = np.concatenate(  # [rad or m, rad/s or m/s, N or N m] per reading
            [
                np.full(nq, noise.q_sd, dtype=float),
                np.full(nq, noise.qd_sd, dtype=float),
                np.full(6 * len(self.ids), noise.wrench_sd, dtype=float),
            ]
        )
        self._reading_slices = [
            (j, slice(nq + j.start, nq + j.stop), slice(2 * nq + 6 * r, 2 * nq + 6 * r + 6))
            for r, j in enumerate(self.team.joints)
        ]
        self._truth: Truth | None = None  # the true state of the current step, once read

    def sense(self, k: int) -> dict[int, Sensing]:
        """Every robot's own sensing at step k: `truth` plus zero-mean Gaussian noise of the
        configured sd (drawn whenever noise is enabled, also for a zero sd; nothing when
        disabled), as robot by robot (tests/physics_server/robot_by_robot.py), bit for bit: the
        same draws, each added to its reading (one vector of all readings)."""
        true = self.truth().reading
        readings = np.concatenate([true.q, true.q_dot, true.wrench.ravel()])
        if self.noise.enabled:
            e = self.rng.standard_normal(self._draws)
            readings += self._noise_sd * e[self._noise_at]  # a new vector: added in place
        return {
            i: Sensing(
                sender=SERVER_ID, step=k, q=readings[q], q_dot=readings[q_dot], wrench=readings[w]
            )
            for i, (q, q_dot, w) in zip(self.ids, self._reading_slices, strict=True)
        }

    def truth(self) -> Truth:
        """The true state of the current step (read once per step: the physics has not moved
        since the sensing; the arrays are new each step and must not be written to)."""
        if self._truth is None:
            self._truth = Truth(
                self.cell.team_reading(self.team), self.cell.box_position(), self.team.joints
            )
        return self._truth

    def advance(self, k: int, torques: Mapping[int, np.ndarray] | np.ndarray) -> None:
        """Apply the torques of step k (per robot id, or stacked in topology order; clipped to
        the effort limits, counted), step the physics to t_{k+1} (`substeps` MuJoCo steps),
        then switch the grasp if an event falls due.

        Raises:
            NumericalFault: a non-finite torque, or a non-finite state after the step, naming
                the robot or the box, the quantity and k.
            PhysicsError: MuJoCo warned (e.g. its constraint arena is full).
        """
        tau = (
            torques
            if isinstance(torques, np.ndarray)
            else np.concatenate([torques[i] for i in self.ids])
        )
        try:
            clipped = self.cell.apply_team_torques(self.team, tau)
        except PhysicsError:  # a non-finite torque: name the (first) robot
            bad = next(
                i
                for i, t in zip(self.ids, self.team.split(tau), strict=True)
                if not np.isfinite(t).all()
            )
            raise NumericalFault(f"robot {bad}: non-finite torque at step {k}") from None
        self._truth = None  # the state moves
        if np.count_nonzero(clipped):
            for i, n in zip(self.ids, clipped.tolist(), strict=True):
                self.saturations[i] += n
        cell = self.cell
        for _ in range(self._substeps):
            try:
                cell.step()
            except PhysicsError:
                raise self._fault(k) from None
        if not cell.state_is_finite():
            raise self._fault(k)
        warnings = cell.warnings()
        if warnings:
            raise PhysicsError(f"physics: MuJoCo warned at step {k}: {'; '.join(warnings)}")
        t_next = (k + 1) * self.scenario.options.dt
        while self._events and self._events[0].t <= t_next + 1e-12:
            event = self._events.pop(0)
            for i in self.ids:
                if event.grasp:
                    self.cell.grasp(i, self._seat[i])
                else:
                    self.cell.release(i)

    def _fault(self, k: int) -> NumericalFault:
        """The error for a state that turned non-finite during step k. Through the welds a
        fault reaches every body within a step, so the message names the most basic quantity
        first (qpos, qvel, qacc, sensors), the box (the body the robots share) before the
        robots, and lists the rest. Non-finite is what the step's checks trip on: NaN, inf or
        a value beyond workcell.STATE_LIMIT (a diverging state is the one or the other after a
        step depending on the platform: the same parts are named on every one). Should no
        part be found, the step is named with MuJoCo's warnings, if any."""
        order = {"qpos": 0, "qvel": 1, "qacc": 2}
        parts = sorted(
            self.cell.nonfinite_parts(), key=lambda p: (order.get(p[1], 3), p[0] != "box")
        )
        if not parts:
            warned = "; ".join(self.cell.warnings())
            return NumericalFault(
                f"physics: non-finite state at step {k}"
                + (f" (MuJoCo warned: {warned})" if warned else "")
            )
        (owner, quantity), others = parts[0], parts[1:]
        groups: dict[str, list[str]] = {}
        for o, q in others:
            groups.setdefault(q, []).append(o)
        also = "; ".join(f"{q} of {', '.join(owners)}" for q, owners in groups.items())
        return NumericalFault(
            f"{owner}: non-finite {quantity} at step {k}"
            + (f" (non-finite too: {also})" if also else "")
        )

    def state_bytes(self) -> bytes:
        return self.cell.state_bytes()
