"""The physics-server process: a thin shell that runs the lockstep protocol over Zenoh around
coop.engine.ServerNode (the work-cell and its clock).

Start barrier: step 0 is sent only when every agent of the topology is alive (liveliness token),
has said `Ready` (subscribed, priors exchanged with its neighbours) and its sensing publisher
reaches it. Step k: publish each agent's own sensing, wait for every command of step k, step the
physics. At the end the server asks every agent for its `Final` (its state, for the state hash).

Agent faults. An agent is lost when its liveliness token vanishes (killed: ~1 ms), when it
reports that its step failed (`fault`: an exception, a non-finite value), or when it misses the
wall-clock step deadline (hung). The policy `on_agent_loss` decides:
- "abort" (default): the run ends with one line naming the agent and the step; everything
  recorded up to it is kept.
- "hold": the server reuses that robot's last torque (as a torque interface does) and tells the
  team in every Sensing (`held`) that it waits for neither its command nor its estimates; its
  neighbours hold its newest estimate. A process started with `coop agent --rejoin` takes the
  robot back: when it is alive and has said Ready, the server waits for it again from the next
  step. A robot held for more than `hold_steps` steps ends the run as under "abort".

Wall-clock mode (`realtime` > 0): step k is published at t0 + k dt / realtime; a command that
has not arrived when its step's slot ends is late: the robot keeps its previous torque for that
step (counted per robot, `commands_late`) and the late command is dropped when it comes. Agents
still run in lockstep with each other. A step the server itself starts over a tenth of a slot
late (it could not keep the pace) is counted in `realtime_overruns`. In both modes the summary
reports, per server <-> agent link, the wall time from publishing Sensing(k) to receiving
Command(k) (p50, p99).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from coop import keys
from coop.engine import ServerNode, finish_summary
from coop.errors import ConfigError, CoopError, LockstepTimeout, SchemaError
from coop.messages import SERVER_ID, Control, Final, Ready
from coop.scenarios import ScenarioOptions, build_scenario
from coop.zenoh_transport import ZenohSettings, ZenohTransport

WAIT_SLICE = 0.05  # [s] longest uninterrupted wait (liveliness changes wake it earlier)
POLICIES = ("abort", "hold")


class AgentLost(CoopError):
    """An agent process died, failed or stopped answering during the run."""


@dataclass
class ServerResult:
    summary: dict
    error: str | None = None
    node: ServerNode | None = field(default=None, repr=False)


@dataclass
class _Hold:
    agent: int
    from_step: int
    reason: str
    to_step: int | None = None  # the step from which the agent's commands count again

    def report(self) -> dict:
        return {"agent": self.agent, "from_step": self.from_step, "to_step": self.to_step,
                "reason": self.reason}


class _Team:
    """What the server knows of the agent processes: alive (liveliness), faults they
    reported, Ready messages of rejoining ones, and the holds under the "hold" policy."""

    def __init__(self, transport: ZenohTransport, node: ServerNode, run: str,
                 on_agent_loss: str = "abort", hold_steps: int = 0):
        self.node = node
        self.on_agent_loss = on_agent_loss
        self.hold_steps = hold_steps
        self.alive: dict[int, bool] = {}
        self._lost: list[int] = []
        self._readies = {i: transport.subscribe(keys.ready_key(run, i)) for i in node.ids}
        self._faults = {i: transport.subscribe(keys.fault_key(run, i)) for i in node.ids}
        self.holds: list[_Hold] = []
        transport.watch_liveliness(keys.liveliness_key(run, "*"), self._on_liveliness)

    def _on_liveliness(self, key: str, is_alive: bool) -> None:
        agent_id = int(key.rsplit("/", 1)[1])
        if agent_id == SERVER_ID:
            return
        if self.alive.get(agent_id) and not is_alive:
            self._lost.append(agent_id)
        self.alive[agent_id] = is_alive

    def faults(self) -> list[tuple[int, str]]:
        """(agent, why) for every agent newly lost since the last call (held ones excluded)."""
        out = []
        for i, inbox in self._faults.items():
            for payload in inbox.drain():
                try:
                    msg = Control.decode(payload)
                except CoopError:
                    continue
                if msg.sender == i and msg.command == "fault":
                    out.append((i, f"agent {i} failed at step {msg.step}: {msg.reason}"))
        while self._lost:
            i = self._lost.pop(0)
            out.append((i, f"agent {i} died at step {self.node.k} (its liveliness token "
                           "vanished)"))
        first: dict[int, str] = {}  # one reason per agent: a fault report and its token
        for i, why in out:        # vanishing often come together
            if i not in self.node.held:
                first.setdefault(i, why)
        return list(first.items())

    def ready_senders(self) -> set[int]:
        """The agents whose valid Ready arrived since the last call (bad ones counted)."""
        ready = set()
        for i, inbox in self._readies.items():
            for payload in inbox.drain():
                try:
                    if Ready.decode(payload).sender == i:
                        ready.add(i)
                except SchemaError as exc:
                    self.node.dropped[exc.reason] += 1
        return ready

    def lose(self, agent: int, reason: str) -> None:
        """Agent `agent` is lost: abort the run, or hold its torque, by the policy."""
        if self.on_agent_loss == "abort":
            raise AgentLost(reason)
        self.hold(agent, reason, self.hold_steps)

    def hold(self, agent: int, reason: str, hold_steps: int) -> None:
        node = self.node
        if agent in node.held:
            return
        if not node.can_hold(agent):
            raise AgentLost(f"{reason}; it never sent a torque to hold")
        node.held.add(agent)
        self.holds.append(_Hold(agent, node.k, reason))
        print(f"server: {reason}: holding its last torque for up to {hold_steps} steps",
              file=sys.stderr, flush=True)

    def admit_rejoined(self) -> None:
        """A held agent that is alive again and has said Ready counts again from this step."""
        for i in self.ready_senders():
            if i in self.node.held and self.alive.get(i):
                self.node.held.discard(i)
                self.node.last_heard[i] = time.perf_counter()
                hold = next(h for h in reversed(self.holds) if h.agent == i)
                hold.to_step = self.node.k
                print(f"server: agent {i} rejoined at step {self.node.k}", file=sys.stderr,
                      flush=True)

    def check_holds(self, hold_steps: int) -> None:
        for h in self.holds:
            if h.to_step is None and self.node.k - h.from_step > hold_steps:
                raise AgentLost(f"{h.reason}; not back after {hold_steps} held steps "
                                f"(step {self.node.k})")


def check_policy(on_agent_loss: str, hold_steps: int, realtime: float) -> None:
    """The server's fault and pacing options, or a ConfigError naming the bad one."""
    if on_agent_loss not in POLICIES:
        raise ConfigError(f"--on-agent-loss '{on_agent_loss}' (valid: {', '.join(POLICIES)})")
    if hold_steps < 0:
        raise ConfigError(f"--hold-steps must be >= 0, got {hold_steps}")
    if not realtime >= 0:
        raise ConfigError(f"--realtime must be >= 0 (0: as fast as lockstep), got {realtime}")


def run_server(options: ScenarioOptions, settings: ZenohSettings, run: str,
               deadline: float = 5.0, startup_timeout: float = 60.0,
               progress: Callable[[int, int], None] | None = None,
               finals_timeout: float = 5.0, recorder=None, on_agent_loss: str = "abort",
               hold_steps: int = 1000, realtime: float = 0.0) -> ServerResult:
    """Run the scenario's physics in lockstep with its agent processes; never raises for an
    agent fault: the result carries the error and everything recorded up to it. `recorder`
    (a coop.record.StepRecorder) gets every step."""
    check_policy(on_agent_loss, hold_steps, realtime)
    scenario = build_scenario(options)
    transport = ZenohTransport(settings)
    node = None
    try:
        node = ServerNode(scenario, transport, run)
        node.recorder = recorder
        ids = node.ids
        finals = {i: transport.subscribe(keys.final_key(run, i)) for i in ids}
        team = _Team(transport, node, run, on_agent_loss, hold_steps)
        transport.declare_alive(keys.liveliness_key(run, SERVER_ID))
        for i in ids:
            transport.publisher(keys.sensing_key(run, i))

        t0 = time.perf_counter()
        slot = options.dt / realtime if realtime else 0.0  # [s] wall time of one step
        overruns = 0  # wall-clock mode: steps the server itself started late
        clock0 = None  # wall-clock mode: step k's slot is [clock0 + k slot, + slot); step 0
        # (the controllers' first, slowest step) has none: the clock starts when it is done
        steps = node.steps
        error = None
        try:
            _start_barrier(transport, node, team, startup_timeout)
            t0 = time.perf_counter()
            while node.k < steps:
                if on_agent_loss == "hold":
                    team.admit_rejoined()
                node.publish_sensing()
                t_deadline = time.monotonic() + deadline
                t_slot_end = clock0 + (node.k + 1) * slot if clock0 is not None else None
                ended_late = False
                while not node.try_advance():
                    for agent, why in team.faults():
                        team.lose(agent, why)
                    if t_slot_end is not None and time.perf_counter() >= t_slot_end:
                        # late is not lost, but silent past the deadline is (a hung agent)
                        # (agents wait for each other: the one silent longest stopped first)
                        now = time.perf_counter()
                        silent = {i: now - node.last_heard.get(i, now) for i in node.missing()}
                        hung = [max(silent, key=silent.get)] if silent and max(
                            silent.values()) > deadline else []
                        for agent in hung:
                            team.lose(agent, f"agent {agent} sent no command for "
                                             f"{deadline:g} s (step {node.k})")
                        if hung:
                            continue
                        node.advance_late()
                        ended_late = True
                        break
                    remaining = t_deadline - time.monotonic()
                    if remaining <= 0:
                        missing = node.missing()
                        why = (f"agent {', '.join(map(str, missing))} did not answer step "
                               f"{node.k} within the {deadline:g} s deadline")
                        for agent in missing:
                            team.lose(agent, why)
                        continue
                    transport.wait(min(WAIT_SLICE, remaining) if t_slot_end is None else
                                   max(min(t_slot_end - time.perf_counter(), WAIT_SLICE), 1e-4))
                team.check_holds(hold_steps)
                if realtime:
                    if clock0 is None:
                        clock0 = time.perf_counter() - slot
                    ahead = clock0 + node.k * slot - time.perf_counter()
                    if ahead < -0.1 * slot and not ended_late:  # the server itself was late
                        overruns += 1
                    while ahead > 0:
                        time.sleep(ahead)  # the next step's slot starts on time, not early
                        ahead = clock0 + node.k * slot - time.perf_counter()
                if progress is not None and (node.k % 100 == 0 or node.k == steps):
                    progress(node.k, steps)
        except CoopError as exc:
            error = str(exc)
        wall = time.perf_counter() - t0
        agent_finals = None
        if error is None and node.held:
            error = (f"the run ended with agent {', '.join(map(str, sorted(node.held)))} held "
                     "(lost and not back)")
        if error is None:
            try:
                agent_finals = _collect_finals(transport, finals, ids, run, node.k,
                                               finals_timeout, node)
            except CoopError as exc:
                error = str(exc)
        if error is not None:
            transport.publish(keys.control_key(run), Control(
                sender=SERVER_ID, step=node.k, command="abort", reason=error).encode())
        summary = finish_summary(node, wall, agent_finals)
        summary.update(node.latency_summary())
        summary["on_agent_loss"] = on_agent_loss
        summary["agent_holds"] = [h.report() for h in team.holds]
        summary["realtime"] = realtime
        summary["realtime_overruns"] = overruns
        if error is not None:
            summary["error"] = error
        return ServerResult(summary=summary, error=error, node=node)
    finally:
        transport.close()


def _start_barrier(transport: ZenohTransport, node: ServerNode, team: _Team,
                   startup_timeout: float) -> None:
    run, ids = node.run, node.ids
    ready: set[int] = set()
    t_end = time.monotonic() + startup_timeout
    while True:
        ready |= team.ready_senders()
        for _agent, why in team.faults():
            raise AgentLost(f"{why.replace(' at step 0', '')} before the run started")
        alive = team.alive
        if all(alive.get(i) for i in ids) and ready == set(ids) and all(
                transport.matched(keys.sensing_key(run, i)) for i in ids):
            return
        if time.monotonic() > t_end:
            absent = [i for i in ids if not alive.get(i)]
            unready = [i for i in ids if i not in ready]
            raise LockstepTimeout(
                f"the run did not start within {startup_timeout:g} s: agents not alive "
                f"{absent or 'none'}, not ready {unready or 'none'}")
        transport.wait(WAIT_SLICE)


def _collect_finals(transport: ZenohTransport, finals, ids, run: str, k: int,
                    timeout: float, node: ServerNode) -> dict[int, Final]:
    got: dict[int, Final] = {}
    finish = Control(sender=SERVER_ID, step=k, command="finish").encode()
    t_end = time.monotonic() + timeout
    last_sent = 0.0
    while len(got) < len(ids):
        now = time.monotonic()
        if now - last_sent > 0.2:  # the control key is not lockstep: re-send until answered
            transport.publish(keys.control_key(run), finish)
            last_sent = now
        for i, inbox in finals.items():
            for payload in inbox.drain():
                msg = node.usable_final(i, payload)
                if msg is not None:
                    got[i] = msg
        if now > t_end:
            missing = [i for i in ids if i not in got]
            raise LockstepTimeout(f"agents {missing} sent no final state within {timeout:g} s")
        transport.wait(WAIT_SLICE)
    return got
