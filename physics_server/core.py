"""The physics server's step, with no IO: build the work-cell of a scenario, produce each robot's
sensing at step k, apply the torques of step k and advance the clock. The in-process engine and
the Zenoh server process both drive this class.

Clocks: one control period dt is `options.substeps` = dt / physics_dt MuJoCo steps with the
step-k torques held (a zero-order hold, as a real torque interface); one step by default.

Faults (coop.core.errors): a torque beyond its actuator's effort limit is clipped to it and counted
(`saturations`, the summary's `torque_saturations` [joint steps]); a non-finite torque, or a
MuJoCo state (qpos, qvel, tool wrench sensors) that turns non-finite, stops the run with a
NumericalFault naming the robot (or the box), the quantity and the step k; a MuJoCo warning (a
full constraint arena that would drop constraints, a bad control) stops it with a
PhysicsError. The checks cost a few us per step against ~90 us of MuJoCo per substep.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from coop.core.config import NoiseConfig
from coop.core.errors import ConfigError, NumericalFault, PhysicsError
from coop.core.rotations import quat_from_matrix
from coop.wire.messages import SERVER_ID, Sensing
from physics_server.workcell import BoxSpec, CellConfig, CellRobot, WeldSpec, WorkCell

if TYPE_CHECKING:  # annotations only: the scenario is built by the caller
    from coop.scenario.scenarios import Scenario

# The true state of a step (PhysicsCore.truth): per robot in topology order q, q_dot and
# (wrench [f; m] at the tool point [N, N m], tool position [m]); the box position [m].
Truth = tuple[list[np.ndarray], list[np.ndarray], list[tuple[np.ndarray, np.ndarray]], np.ndarray]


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

    def sense(self, k: int) -> dict[int, Sensing]:
        """Every robot's own sensing at step k."""
        out = {}
        for i in self.ids:
            r = self.cell.noisy_sensing(i, self.rng, self.noise)
            out[i] = Sensing(sender=SERVER_ID, step=k, q=r.q, q_dot=r.q_dot, wrench=r.wrench_tool)
        return out

    def truth(self) -> Truth:
        """Noise-free joint states, tool wrenches (with the tool position) and box position."""
        qs, qds, wrenches = [], [], []
        for i in self.ids:
            r = self.cell.true_sensing(i)
            qs.append(r.q)
            qds.append(r.q_dot)
            wrenches.append((r.wrench_tool, self.cell.tool_pose(i)[0]))
        return qs, qds, wrenches, self.cell.box_state()[0]

    def advance(self, k: int, torques: dict[int, np.ndarray]) -> None:
        """Apply the torques of step k (clipped to the effort limits, counted), step the physics
        to t_{k+1} (`substeps` MuJoCo steps), then switch the grasp if an event falls due.

        Raises:
            NumericalFault: a non-finite torque, or a non-finite state after the step, naming
                the robot or the box, the quantity and k.
            PhysicsError: MuJoCo warned (e.g. its constraint arena is full).
        """
        for i in self.ids:
            tau = torques[i]
            if not np.isfinite(tau).all():
                raise NumericalFault(f"robot {i}: non-finite torque at step {k}")
            self.saturations[i] += self.cell.apply_torques(i, tau).n_saturated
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
        robots, and lists the rest."""
        order = {"qpos": 0, "qvel": 1, "qacc": 2}
        parts = sorted(
            self.cell.nonfinite_parts(), key=lambda p: (order.get(p[1], 3), p[0] != "box")
        )
        if not parts:
            return NumericalFault(f"physics: non-finite state at step {k}")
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
