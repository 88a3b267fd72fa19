"""The server's node: its message logic, transport-agnostic (sensing out, commands in, the
physics stepped in lockstep), around the physics core (physics_server.core.PhysicsCore).

The same node runs over the in-memory transport (coop.run.inprocess) and over Zenoh
(physics_server.process). Step k: publish each robot's Sensing(k); collect every Command(k)
(`try_advance`); when all are in, keep the step (for the metrics and the record, computed in
blocks: below), apply the torques, step the physics.

Impairments (coop.wire.impairments) act at the receiving side in simulation time: the server may
send a held, older reading on a robot's sensing link, and apply a robot's previous torque when
its command link delayed or lost Command(k). Robots whose agent was lost are `held`
(physics_server.team): the step waits for neither their command nor their estimates.

A Command that does not decode, has other sizes than its robot's, claims another sender than
its key's owner, or is not the first for step k is dropped and counted per reason (`dropped`).

Lean and flat: a link without impairments (LinkConfig.is_ideal) is not simulated (it always
delivers at once: age 0, nothing lost, the statistics HeldLink would report); each payload is
encoded and decoded once; a step only keeps references to what it saw, and the metrics and the
record are computed and written a block of steps at a time (coop.evaluation.metrics, `flush`:
at most BLOCK_STEPS steps, or when the record is due), with array operations over the block,
while the code and data are in the caches, and after the next Sensing is out, while the agents
compute (in a distributed run the lockstep does not wait for it); the wall times (step,
Sensing(k) -> Command(k) per robot) go to fixed-size histograms (coop.core.stats.
LogHistogram). Nothing the node keeps grows with the run (unless `keep_series`).
"""

from __future__ import annotations

import time
from collections import Counter
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from coop.core.errors import LockstepTimeout, SchemaError
from coop.core.stats import LogHistogram
from coop.core.timeline import Timeline
from coop.evaluation.block import BLOCK_STEPS, StepBlock
from coop.evaluation.metrics import MetricsRecorder
from coop.evaluation.summary import RunMetrics
from coop.scenario.sizes import command_sizes
from coop.wire import keys
from coop.wire.impairments import LinkStats, held_link
from coop.wire.messages import (
    DROP_REASONS,
    SERVER_ID,
    Command,
    Estimate,
    Final,
    Sensing,
    canonical_prefix,
    size_check,
)
from coop.wire.transport import Transport
from physics_server.core import PhysicsCore, Truth

if TYPE_CHECKING:
    from coop.scenario.scenarios import Scenario

# An agent's step key carries its priors before step 0 (for its neighbours): not the server's
_PRIORS = canonical_prefix(Estimate)


class StepEvaluator(Protocol):
    """What judges the run (coop.evaluation.metrics.MetricsRecorder): each step's truth, the
    agents' Commands, their torques and the box pose in (`add`, references kept), a block of
    steps out (`flush`: its errors computed, for the record), the summary's metrics at the end."""

    @property
    def pending(self) -> int: ...

    def add(
        self,
        k: int,
        truth: Truth,
        commands: list[Command],
        tau: np.ndarray,
        box_pose: np.ndarray,
    ) -> None: ...

    def flush(self) -> StepBlock | None: ...

    def summary(self) -> RunMetrics: ...


class StepSink(Protocol):
    """Where the lockstep steps go (coop.results.record.StepRecorder): `begin` at the first
    step, then blocks of steps (coop.evaluation.block.StepBlock), written
    when `due` says so and when the run ends."""

    def begin(self, scenario: Scenario) -> None: ...

    def due(self, pending: int) -> bool: ...

    def write(self, block: StepBlock) -> None: ...


class ServerNode:
    """The server's message logic: sensing out, commands in, physics stepped in lockstep.
    `metrics`: what each step's truth goes to (a StepEvaluator; by default the evaluation's
    MetricsRecorder of the scenario). `keep_series`: that default also keeps every step's
    errors in memory (for tests that look at them: the memory then grows with the run, ~2.2 kB
    a step at N = 16); off by default, as the summary and the record do not need them."""

    def __init__(
        self,
        scenario: Scenario,
        transport: Transport,
        run: str,
        keep_series: bool = False,
        metrics: StepEvaluator | None = None,
    ) -> None:
        self.scenario = scenario
        self.core = PhysicsCore(scenario)
        self.ids = self.core.ids
        self.transport = transport
        self.run = run
        self.metrics: StepEvaluator = (
            MetricsRecorder(scenario, keep_series=keep_series) if metrics is None else metrics
        )
        self.recorder: StepSink | None = None  # the per-step record, in blocks of steps
        self._recording = False  # the recorder has begun
        self._commands = {
            i: transport.subscribe(keys.step_key(run, i), lockstep=True) for i in self.ids
        }
        self._sensing_keys = {i: keys.sensing_key(run, i) for i in self.ids}
        self._received: dict[int, Command] = {}
        impairments = scenario.impairments
        seed = scenario.options.seed
        self.sensing_links = {
            i: held_link(impairments, "sensing", seed, i, SERVER_ID) for i in self.ids
        }
        self.command_links = {
            i: held_link(impairments, "command", seed, SERVER_ID, i) for i in self.ids
        }
        self._ideal_sensing = impairments.sensing.is_ideal  # no link to simulate
        self._ideal_command = impairments.command.is_ideal
        self.torque_reused = {i: 0 for i in self.ids}  # steps a robot got an older torque
        # Robots whose torque is held (their agent was lost; physics_server.process): the step
        # waits for neither their command nor their estimates, and applies their last torque.
        self.held: set[int] = set()
        self.commands_late = {i: 0 for i in self.ids}  # wall-clock mode: slot ended first
        # [us] Sensing(k) published -> Command(k) received, per robot (late or held: none)
        self.command_wait_us = {i: LogHistogram() for i in self.ids}
        self._last_command: dict[int, Command] = {}
        self._timed: set[int] = set()  # robots whose Command(k) arrival time is recorded
        self._filled: set[int] = set()  # held robots whose Command(k) did not come
        self._silent: frozenset[int] = frozenset()  # the robots filled at step k - 1
        self.last_heard: dict[int, float] = {}  # wall time of each robot's last command
        self.k = 0
        self.dropped: Counter[str] = Counter()  # messages dropped, per reason (DROP_REASONS)
        command_sizes, final_sizes = _expected_sizes(scenario)
        self._check_command = {i: size_check(Command, n) for i, n in command_sizes.items()}
        self._check_final = {i: size_check(Final, n) for i, n in final_sizes.items()}
        self.step_us = LogHistogram()  # wall time of each lockstep step [us]
        self.timeline: Timeline | None = None  # each step's marks (coop.core.timeline)
        self._t_step = 0.0

    @property
    def steps(self) -> int:
        return self.scenario.options.steps

    def publish_sensing(self) -> None:
        self._t_step = time.perf_counter()
        k = self.k
        timeline = self.timeline
        if timeline is not None:
            timeline.mark(k, 0)
        lost = (
            {
                "held": np.array(sorted(self.held), float),
                "silent": np.array(sorted(self._silent), float),
            }
            if self.held or self._silent
            else {}
        )
        for i, msg in self.core.sense(k).items():
            if self._ideal_sensing:
                s, reading = k, msg
            else:
                link = self.sensing_links[i]
                link.offer(k, msg)
                s, reading = link.use(k)
            # a delayed or lost reading (the newest one this link lets through), or lost agents
            if s != k or lost:
                msg = Sensing(
                    sender=msg.sender,
                    step=k,
                    q=reading.q,
                    q_dot=reading.q_dot,
                    wrench=reading.wrench,
                    **lost,
                )
            self.transport.publish(self._sensing_keys[i], msg.encode())
        if timeline is not None:
            timeline.mark(k, 1)
        # the steps kept so far, while the agents compute (a distributed run does not wait)
        pending = self.metrics.pending
        if pending >= BLOCK_STEPS or (self.recorder is not None and self.recorder.due(pending)):
            self.flush()

    def awaiting(self) -> object:
        """The inbox of the first robot whose Command(k) the step still waits for (a process
        loop may wait on it alone: the others queue meanwhile); None if none is missing."""
        missing = self.missing()
        return self._commands[missing[0]] if missing else None

    def missing(self) -> tuple[int, ...]:
        """The robots whose Command(k) the step still waits for."""
        return tuple(i for i in self.ids if i not in self._received and i not in self.held)

    def can_hold(self, i: int) -> bool:
        """Whether robot i has a torque to hold (it sent at least one command)."""
        return i in self._last_command

    def advance_late(self) -> None:
        """Wall-clock mode: step k's slot has ended; robots whose command has not arrived keep
        their previous torque (counted in commands_late), then the step advances."""
        for i in self.missing():
            if i not in self._last_command:
                raise LockstepTimeout(
                    f"agent {i} sent no command by the end of step {self.k}'s "
                    "slot, and has no earlier torque to hold"
                )
            self.commands_late[i] += 1
            self.torque_reused[i] += 1
            self._received[i] = self._last_command[i]
            self._timed.add(i)  # not silent: its Estimate(k) was sent, the team waits for it
        if not self.try_advance():
            raise AssertionError("advance_late: commands still missing")

    def latency_summary(self) -> dict[str, Any]:
        """Per server <-> agent link: wall time from Sensing(k) published to Command(k)
        received [ms], p50 and p99 (the round trip, the agent's step and its wait for its
        neighbours included); and the late commands of the wall-clock mode."""
        links = {}
        for i, waits in self.command_wait_us.items():
            if waits.count:
                links[f"server<->{i}"] = {
                    "p50_ms": waits.percentile(50) / 1e3,
                    "p99_ms": waits.percentile(99) / 1e3,
                }
        return {
            "command_latency": links,
            "commands_late": sum(self.commands_late.values()),
            "commands_late_by_agent": {str(i): n for i, n in self.commands_late.items()},
        }

    def _usable_command(self, i: int, payload: bytes) -> Command:
        """The Command in `payload` if it is robot i's, of its sizes, the first for step k;
        else SchemaError with the reason (a late command of the wall-clock mode: "stale")."""
        cmd = Command.decode(payload)
        if cmd.sender != i:
            raise SchemaError(f"command on agent {i}'s key claims sender {cmd.sender}", "sender")
        self._check_command[i](cmd)
        if cmd.step < self.k or (cmd.step == self.k and i in self._received):
            raise SchemaError(f"command of agent {i} for step {cmd.step} at step {self.k}", "stale")
        if cmd.step > self.k:
            raise SchemaError(
                f"command of agent {i} for step {cmd.step} at step {self.k}", "future"
            )
        return cmd

    def usable_final(self, i: int, payload: bytes) -> Final | None:
        """The Final in `payload` if it is agent i's and of its sizes; else None, counted."""
        try:
            msg = Final.decode(payload)
            if msg.sender != i:
                raise SchemaError(f"final on agent {i}'s key claims sender {msg.sender}", "sender")
            self._check_final[i](msg)
        except SchemaError as exc:
            self.dropped[exc.reason] += 1
            return None
        return msg

    def try_advance(self) -> bool:
        """Collect commands of step k; when all are in, record, step the physics, k += 1."""
        for i, inbox in self._commands.items():
            for payload in inbox.drain():
                if payload.startswith(_PRIORS):  # its neighbours' (agents.node)
                    continue
                try:
                    self._received[i] = self._usable_command(i, payload)
                except SchemaError as exc:
                    self.dropped[exc.reason] += 1
                    if exc.reason == "stale":  # a late command: its agent is alive
                        self.last_heard[i] = time.perf_counter()
        if len(self._timed) < len(self._received):
            now = time.perf_counter()
            for i in self._received.keys() - self._timed:
                self.command_wait_us[i].add((now - self._t_step) * 1e6)
                self.last_heard[i] = now
                self._timed.add(i)
        if len(self._received) < len(self.ids) and self.missing():
            return False
        if self.held:
            for i in self.held - self._received.keys():  # a real Command(k) of theirs is used
                self._received[i] = self._last_command[i]
                self.torque_reused[i] += 1
                self._filled.add(i)
        self._last_command.update(self._received)
        commands = [self._received[i] for i in self.ids]
        k = self.k
        timeline = self.timeline
        if timeline is not None:
            timeline.mark(k, 2)
        tau = np.concatenate([c.tau for c in commands])  # commanded, stacked
        metrics, recorder = self.metrics, self.recorder
        metrics.add(k, self.core.truth(), commands, tau, self.core.cell.box_pose().copy())
        if recorder is not None and not self._recording:
            recorder.begin(self.scenario)
            self._recording = True
        self.core.advance(k, tau if self._ideal_command else self._applied(commands))
        self._received.clear()
        self._timed.clear()
        if self._filled or self._silent:
            self._silent = frozenset(self._filled)
            self._filled.clear()
        self.k = k + 1
        self.step_us.add((time.perf_counter() - self._t_step) * 1e6)
        if timeline is not None:
            timeline.mark(k, 3)
        return True

    def flush(self) -> None:
        """Compute the metrics of the steps not yet flushed and hand them to the recorder:
        after publishing Sensing(k) once BLOCK_STEPS steps are kept or the recorder is due
        (every 0.1 s), and at the end of a run (physics_server.summary.finish_summary)."""
        block = self.metrics.flush()
        if block is not None and self.recorder is not None and self._recording:
            self.recorder.write(block)

    def _applied(self, commands: list[Command]) -> dict[int, np.ndarray]:
        """The torque each robot gets at step k: its Command(k)'s, or, if the command link
        delayed or lost it, the newest one it let through (the torque interface holds it)."""
        out = {}
        for c in commands:
            link = self.command_links[c.sender]
            link.offer(self.k, c.tau)
            s, out[c.sender] = link.use(self.k)
            if s != self.k:
                self.torque_reused[c.sender] += 1
        return out


def _expected_sizes(
    scenario: Scenario,
) -> tuple[dict[int, dict[str, int]], dict[int, dict[str, int]]]:
    """Per robot, the array sizes of its Command and of its Final."""
    width = len(LinkStats().as_array())
    finals = {
        r.agent_id: {
            "link_stats": len(scenario.topology.neighbours(r.agent_id)) * width,
            "dropped": len(DROP_REASONS),
        }
        for r in scenario.layout.robots
    }
    return command_sizes(scenario), finals
