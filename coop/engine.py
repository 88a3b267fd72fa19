"""The lockstep engine: the agent node and the server node (the message logic of each process,
transport-agnostic), an in-memory transport, and the in-process run loop.

The same `AgentNode` and `ServerNode` run over Zenoh in the distributed runtime; only the
transport differs, and payloads are the same encoded bytes, so the two are bit-identical.

Protocol of step k: the server publishes each robot's Sensing(k) on that robot's key; agent i
waits for it and for every neighbour's Estimate(k-1), steps, publishes Estimate(k) and
Command(k); the server waits for every Command(k), applies the torques, steps the physics.
Before step 0 every agent publishes its priors as Estimate(-1).

Impairments (coop.impairments) are applied here, at the receiving side, in simulation time: the
sender always sends; agent i still waits until it has *received* every neighbour's Estimate(k-1),
then uses, from each neighbour, the newest estimate its link lets it use at step k (zero-order
hold). The server does the same with each robot's sensing (it may send a held, older reading)
and each robot's command (a lost command: it applies that robot's previous torque). Without
impairments this is exactly "use Estimate(k-1)", bit for bit.

Bad messages never reach the math: a payload that does not decode (coop.messages), has array
sizes other than the receiver's, a sender other than the owner of its key, or a step outside
the lockstep's window (sensing: the next step; estimates: one its link can still use, at most
one step ahead of the receiver; commands: step k, the first one) is dropped and counted per
reason (`dropped`, coop.messages.DROP_REASONS); the agents report theirs in their Final.
"""

from __future__ import annotations

import time
from collections import Counter, defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from agents.controller import POSE, Agent, AgentConfig, EstimateOut
from coop import keys
from coop.errors import CoopError, LockstepTimeout, SchemaError
from coop.impairments import (
    FIRST_STEP,
    NO_IMPAIRMENTS,
    HeldLink,
    ImpairmentConfig,
    LinkStats,
    held_link,
    link_name,
)
from coop.messages import (
    DROP_REASONS,
    SERVER_ID,
    Command,
    Estimate,
    Final,
    Sensing,
    check_sizes,
    drop_counts,
    drop_report,
)
from coop.metrics import MetricsRecorder, state_hash
from coop.robots import get_robot_type


class Inbox(Protocol):
    def drain(self) -> list[bytes]: ...


class Transport(Protocol):
    """What a node needs from the network: publish bytes on a key, subscribe to one key."""

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key: str) -> Inbox: ...


class _DequeInbox:
    def __init__(self):
        self._q: deque[bytes] = deque()

    def push(self, payload: bytes) -> None:
        self._q.append(payload)

    def drain(self) -> list[bytes]:
        out = list(self._q)
        self._q.clear()
        return out


class InMemoryTransport:
    """A process-local pub/sub bus with exact key matching and FIFO delivery."""

    def __init__(self):
        self._subs: dict[str, list[_DequeInbox]] = defaultdict(list)

    def publish(self, key: str, payload: bytes) -> None:
        for inbox in self._subs.get(key, ()):
            inbox.push(payload)

    def subscribe(self, key: str) -> _DequeInbox:
        inbox = _DequeInbox()
        self._subs[key].append(inbox)
        return inbox


def agent_config(scenario, agent_id: int) -> AgentConfig:
    """What robot `agent_id` is told before the run: its part of the scenario."""
    topo = scenario.topology
    k = topo.index_of(agent_id)
    spec = topo.agents[k]
    r = scenario.layout.robots[k]
    opts = scenario.options
    return AgentConfig(
        agent_id=agent_id, index=k, n_agents=topo.n, robot=r.robot, base=r.base,
        neighbours=topo.neighbours(agent_id), J_sigma=scenario.J_sigma, gains=scenario.gains,
        control=opts.control_mode, dt=opts.dt, q_start=r.q_start, x_prior=scenario.x0,
        prior_error=opts.prior_error,
        phi_reference=scenario.phi_reference[k],
        T_tool_frame=scenario.layout.T_tool_object(k) if scenario.frame == "stick" else None,
        reference=scenario.reference if spec.leader else None,
        h_int_d=scenario.h_int_d[k], param_error=opts.param_error, seed=opts.seed)


class AgentHeldOut(CoopError):
    """The server holds this agent's robot (it was lost): a new process must --rejoin."""


class AgentNode:
    """Agent i's message logic: its own sensing and its neighbours' estimates in, torque and
    estimate out. `poll()` does whatever the inbox allows and returns the steps it completed.
    `impairments` and `seed` decide what each incoming link lets it use (coop.impairments)."""

    def __init__(self, agent: Agent, transport: Transport, run: str,
                 impairments: ImpairmentConfig = NO_IMPAIRMENTS, seed: int = 0,
                 joining: bool = False):
        self.agent = agent
        self.id = agent.cfg.agent_id
        self.neighbours = agent.cfg.neighbours
        self.transport = transport
        self.run = run
        self.dropped: Counter[str] = Counter()  # messages dropped, per reason (DROP_REASONS)
        e = agent.estimate()
        self._estimate_sizes = {"x_hat": e.x_hat.size, "zeta_hat": e.zeta_hat.size,
                                "zeta_hat_dot": e.zeta_hat_dot.size}
        self._sensing_sizes = {"q": agent.model.nq, "q_dot": agent.model.nv, "wrench": POSE}
        self._sensing = transport.subscribe(keys.sensing_key(run, self.id))
        self._estimates = {j: transport.subscribe(keys.estimate_key(run, j))
                           for j in self.neighbours}
        self._estimate_key = keys.estimate_key(run, self.id)
        self._command_key = keys.command_key(run, self.id)
        self.links: dict[int, HeldLink] = {
            j: held_link(impairments, "estimate", seed, self.id, j) for j in self.neighbours}
        self._sensing_queue: deque[Sensing] = deque()
        self.step_us: list[float] = []
        self.k = -1  # the last step taken
        # Joining a running team (agents.process, rejoin): no priors; the first step not held
        # for this robot re-initialises the controller from the neighbours' newest estimates.
        self._joining = joining
        self._joined_links = False
        # The step of the next Sensing: the server sends every step in order (joining: from
        # whichever comes first).
        self._sensing_next: int | None = None if joining else 0

    @property
    def steps_done(self) -> int:
        return len(self.step_us)

    def announce(self) -> None:
        """Publish the priors as Estimate(-1) (before step 0; idempotent)."""
        if self.steps_done == 0:
            self._publish_estimate(-1, self.agent.estimate())

    def has_priors(self) -> bool:
        """Whether every neighbour's Estimate(-1) has arrived (joining: any estimate)."""
        self._receive()
        if self._joining:
            return all(link.received() for link in self.links.values())
        return all(link.ready(0) for link in self.links.values())

    def _publish_estimate(self, k: int, e: EstimateOut) -> None:
        msg = Estimate(sender=self.id, step=k, x_hat=e.x_hat, zeta_hat=e.zeta_hat,
                       zeta_hat_dot=e.zeta_hat_dot)
        self.transport.publish(self._estimate_key, msg.encode())

    def _receive(self) -> None:
        """Queue the usable sensing, offer the usable estimates to their links; drop and count
        (self.dropped) the rest: it never reaches the controller."""
        for payload in self._sensing.drain():
            try:
                self._sensing_queue.append(self._usable_sensing(payload))
            except SchemaError as exc:
                self.dropped[exc.reason] += 1
        for j, inbox in self._estimates.items():
            for payload in inbox.drain():
                try:
                    self._offer_estimate(j, payload)
                except SchemaError as exc:
                    self.dropped[exc.reason] += 1

    def _usable_sensing(self, payload: bytes) -> Sensing:
        """The Sensing in `payload` if it is the server's, of this robot's sizes, for the next
        step; else SchemaError with the reason."""
        msg = Sensing.decode(payload)
        if msg.sender != SERVER_ID:
            raise SchemaError(f"sensing claims sender {msg.sender}, not the server", "sender")
        check_sizes(msg, self._sensing_sizes)
        expected = self._sensing_next
        if msg.step < (0 if expected is None else expected):
            raise SchemaError(f"sensing of step {msg.step}, expected {expected}", "stale")
        if expected is not None and msg.step > expected:
            raise SchemaError(f"sensing of step {msg.step}, expected {expected}", "future")
        self._sensing_next = msg.step + 1
        return msg

    def _offer_estimate(self, j: int, payload: bytes) -> None:
        """Offer the Estimate in `payload` to neighbour j's link if it is j's, of the team's
        sizes, and of a step the link can still use; else SchemaError with the reason.

        The lockstep bounds the step from above: j's Estimate(s) needs the server's Sensing(s),
        which needs this robot's Command(s - 1), so s <= self.k + 1 (a joining robot does not
        know the team's step yet). The priors Estimate(-1) are re-sent until the run starts
        (agents.process): their copies are not counted."""
        msg = Estimate.decode(payload)
        if msg.sender != j:
            raise SchemaError(f"estimate on agent {j}'s key claims sender {msg.sender}",
                              "sender")
        check_sizes(msg, self._estimate_sizes)
        s, priors = msg.step, FIRST_STEP["estimate"]
        if s < priors:
            raise SchemaError(f"estimate of agent {j} for step {s}", "stale")
        if not self._joining and s > self.k + 1:
            raise SchemaError(f"estimate of agent {j} for step {s}, this robot's last step is "
                              f"{self.k}", "future")
        if not self.links[j].offer(s, msg) and s != priors:
            raise SchemaError(f"estimate of agent {j} for step {s}: already received", "stale")

    def poll(self) -> int:
        self._receive()
        done = 0
        while self._sensing_queue:
            sensing = self._sensing_queue[0]
            k = sensing.step
            rejoining = self._joining
            if not rejoining and self.id in sensing.held:
                raise AgentHeldOut(f"agent {self.id}: the server holds this robot at step {k} "
                                   "(it was lost); restart it with --rejoin")
            if rejoining:
                if self.id in sensing.held:  # the server does not count this robot yet
                    self._sensing_queue.popleft()
                    continue
                if not self._joined_links:
                    for link in self.links.values():
                        link.join()
                    self._joined_links = True
            for j in sensing.silent:  # no Command(k - 1) of j was used: nor its Estimate(k - 1)
                if int(j) in self.links:
                    self.links[int(j)].not_sent(k - 1)
            if not all(link.ready(k) for link in self.links.values()):
                break
            self._sensing_queue.popleft()
            neighbours = []
            used = np.empty(len(self.neighbours))
            dropped = np.empty(len(self.neighbours))
            for n, j in enumerate(self.neighbours):
                link = self.links[j]
                used[n], e = link.use(k)
                dropped[n] = link.stats.dropped
                neighbours.append(EstimateOut(e.x_hat, e.zeta_hat, e.zeta_hat_dot))
            if rejoining:
                self.agent.rejoin(sensing.q, sensing.q_dot, neighbours)
                self._joining = False
            self.k = k
            t0 = time.perf_counter()
            tau, estimate, tel = self.agent.step(k, sensing.q, sensing.q_dot, sensing.wrench,
                                                 neighbours)
            self.step_us.append((time.perf_counter() - t0) * 1e6)
            self._publish_estimate(k, estimate)
            cmd = Command(sender=self.id, step=k, tau=tau, x_hat=tel.x_hat, zeta_hat=tel.zeta_hat,
                          h_int_hat=tel.h_int_hat, u_f=tel.u_f, kappa=tel.kappa,
                          pi_error=tel.pi_error, s_norm=tel.s_norm, estimate_step=used,
                          estimate_dropped=dropped)
            self.transport.publish(self._command_key, cmd.encode())
            done += 1
        return done

    def final(self) -> Final:
        """The end-of-run report: state bytes, counters, step times, each link's statistics."""
        us = np.asarray(self.step_us) if self.step_us else np.zeros(1)
        stats = [self.links[j].stats.as_array() for j in self.neighbours]
        return Final(sender=self.id, step=self.steps_done - 1, state=self.agent.state_bytes(),
                     step_us_median=float(np.median(us)), step_us_p99=float(np.percentile(us, 99)),
                     link_stats=np.concatenate(stats) if stats else np.zeros(0),
                     dropped=drop_counts(self.dropped))


class ServerNode:
    """The server's message logic: sensing out, commands in, physics stepped in lockstep."""

    def __init__(self, scenario, transport: Transport, run: str):
        from physics_server.server import PhysicsCore

        self.scenario = scenario
        self.core = PhysicsCore(scenario)
        self.ids = self.core.ids
        self.transport = transport
        self.run = run
        self.metrics = MetricsRecorder(scenario)
        self.recorder = None  # a coop.record.StepRecorder: the per-step record, once per step
        self._commands = {i: transport.subscribe(keys.command_key(run, i)) for i in self.ids}
        self._sensing_keys = {i: keys.sensing_key(run, i) for i in self.ids}
        self._received: dict[int, Command] = {}
        impairments = scenario.impairments
        seed = scenario.options.seed
        self.sensing_links = {i: held_link(impairments, "sensing", seed, i, SERVER_ID)
                              for i in self.ids}
        self.command_links = {i: held_link(impairments, "command", seed, SERVER_ID, i)
                              for i in self.ids}
        self.torque_reused = {i: 0 for i in self.ids}  # steps a robot got an older torque
        # Robots whose torque is held (their agent was lost; physics_server.process): the step
        # waits for neither their command nor their estimates, and applies their last torque.
        self.held: set[int] = set()
        self.commands_late = {i: 0 for i in self.ids}  # wall-clock mode: slot ended first
        # [us] Sensing(k) published -> Command(k) received, per step and robot (NaN: late or
        # held); allocated for the whole run, as the metrics are
        self.command_wait_us = np.full((scenario.options.steps, len(self.ids)), np.nan)
        self._column = {i: c for c, i in enumerate(self.ids)}
        self._last_command: dict[int, Command] = {}
        self._timed: set[int] = set()  # robots whose Command(k) arrival time is recorded
        self._filled: set[int] = set()  # held robots whose Command(k) did not come
        self._silent: frozenset[int] = frozenset()  # the robots filled at step k - 1
        self.last_heard: dict[int, float] = {}  # wall time of each robot's last command
        self.k = 0
        self.dropped: Counter[str] = Counter()  # messages dropped, per reason (DROP_REASONS)
        self._command_sizes, self._final_sizes = _expected_sizes(scenario)
        self.step_us: list[float] = []  # wall time of each lockstep step [us]
        self._t_step = 0.0

    @property
    def steps(self) -> int:
        return self.scenario.options.steps

    def publish_sensing(self) -> None:
        self._t_step = time.perf_counter()
        k = self.k
        lost = {"held": np.array(sorted(self.held), float),
                "silent": np.array(sorted(self._silent), float)} if self.held or self._silent \
            else {}
        for i, msg in self.core.sense(k).items():
            link = self.sensing_links[i]
            link.offer(k, msg)
            s, reading = link.use(k)
            # a delayed or lost reading (the newest one this link lets through), or lost agents
            if s != k or lost:
                msg = Sensing(sender=msg.sender, step=k, q=reading.q, q_dot=reading.q_dot,
                              wrench=reading.wrench, **lost)
            self.transport.publish(self._sensing_keys[i], msg.encode())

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
                raise LockstepTimeout(f"agent {i} sent no command by the end of step {self.k}'s "
                                      "slot, and has no earlier torque to hold")
            self.commands_late[i] += 1
            self.torque_reused[i] += 1
            self._received[i] = self._last_command[i]
            self._timed.add(i)  # not silent: its Estimate(k) was sent, the team waits for it
        if not self.try_advance():
            raise AssertionError("advance_late: commands still missing")

    def latency_summary(self) -> dict:
        """Per server <-> agent link: wall time from Sensing(k) published to Command(k)
        received [ms], p50 and p99 (the round trip, the agent's step and its wait for its
        neighbours included); and the late commands of the wall-clock mode."""
        links = {}
        for i, c in self._column.items():
            w = self.command_wait_us[:self.k, c]
            w = w[np.isfinite(w)] / 1e3
            if w.size:
                links[f"server<->{i}"] = {"p50_ms": float(np.percentile(w, 50)),
                                          "p99_ms": float(np.percentile(w, 99))}
        return {"command_latency": links, "commands_late": sum(self.commands_late.values()),
                "commands_late_by_agent": {str(i): n for i, n in self.commands_late.items()}}

    def _usable_command(self, i: int, payload: bytes) -> Command:
        """The Command in `payload` if it is robot i's, of its sizes, the first for step k;
        else SchemaError with the reason (a late command of the wall-clock mode: "stale")."""
        cmd = Command.decode(payload)
        if cmd.sender != i:
            raise SchemaError(f"command on agent {i}'s key claims sender {cmd.sender}", "sender")
        check_sizes(cmd, self._command_sizes[i])
        if cmd.step < self.k or (cmd.step == self.k and i in self._received):
            raise SchemaError(f"command of agent {i} for step {cmd.step} at step {self.k}",
                              "stale")
        if cmd.step > self.k:
            raise SchemaError(f"command of agent {i} for step {cmd.step} at step {self.k}",
                              "future")
        return cmd

    def usable_final(self, i: int, payload: bytes) -> Final | None:
        """The Final in `payload` if it is agent i's and of its sizes; else None, counted."""
        try:
            msg = Final.decode(payload)
            if msg.sender != i:
                raise SchemaError(f"final on agent {i}'s key claims sender {msg.sender}",
                                  "sender")
            check_sizes(msg, self._final_sizes[i])
        except SchemaError as exc:
            self.dropped[exc.reason] += 1
            return None
        return msg

    def try_advance(self) -> bool:
        """Collect commands of step k; when all are in, record, step the physics, k += 1."""
        for i, inbox in self._commands.items():
            for payload in inbox.drain():
                try:
                    self._received[i] = self._usable_command(i, payload)
                except SchemaError as exc:
                    self.dropped[exc.reason] += 1
                    if exc.reason == "stale":  # a late command: its agent is alive
                        self.last_heard[i] = time.perf_counter()
        now = time.perf_counter()
        for i in self._received.keys() - self._timed:
            self.command_wait_us[self.k, self._column[i]] = (now - self._t_step) * 1e6
            self.last_heard[i] = now
            self._timed.add(i)
        if self.missing():
            return False
        for i in self.held - self._received.keys():  # a real Command(k) of theirs is used
            self._received[i] = self._last_command[i]
            self.torque_reused[i] += 1
            self._filled.add(i)
        self._last_command.update(self._received)
        commands = [self._received[i] for i in self.ids]
        qs, qds, wrenches, box_pos = self.core.truth()
        self.metrics.record(self.k, qs, qds, wrenches, box_pos, commands)
        if self.recorder is not None:
            self.recorder.record(self.k, commands, qs, qds, self.metrics, self.core)
        self.core.advance(self.k, self._applied_torques(commands))
        self._received.clear()
        self._timed.clear()
        self._silent = frozenset(self._filled)
        self._filled.clear()
        self.k += 1
        self.step_us.append((time.perf_counter() - self._t_step) * 1e6)
        return True


    def _applied_torques(self, commands: list[Command]) -> dict[int, np.ndarray]:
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


def _expected_sizes(scenario) -> tuple[dict[int, dict[str, int]], dict[int, dict[str, int]]]:
    """Per robot, the array sizes of its Command and of its Final."""
    n_pose = scenario.n * POSE
    m = scenario.J_sigma.shape[0]
    width = len(LinkStats().as_array())
    commands, finals = {}, {}
    for r in scenario.layout.robots:
        degree = len(scenario.topology.neighbours(r.agent_id))
        commands[r.agent_id] = {
            "tau": get_robot_type(r.robot).nv, "x_hat": n_pose, "zeta_hat": m,
            "h_int_hat": POSE, "u_f": POSE, "estimate_step": degree, "estimate_dropped": degree}
        finals[r.agent_id] = {"link_stats": degree * width, "dropped": len(DROP_REASONS)}
    return commands, finals


@dataclass
class RunResult:
    summary: dict
    metrics: MetricsRecorder = field(repr=False)


def base_summary(scenario, steps: int, wall_s: float) -> dict:
    opts = scenario.options
    return {
        "scenario": opts.scenario,
        "control": opts.control_mode,
        "topology": scenario.topology.name,
        "n_agents": scenario.n,
        "steps": steps,
        "dt": opts.dt,
        "physics_dt": opts.physics_step,
        "seed": opts.seed,
        "noise": opts.noise.enabled,
        "geometry_error": opts.geometry_error,
        "wall_s": wall_s,
        "steps_per_s": steps / wall_s if wall_s > 0 else None,
    }


def run_inprocess(scenario, progress: Callable[[int, int], None] | None = None,
                  run: str = "local", recorder=None) -> RunResult:
    """Run `scenario` in this process: one ServerNode and N AgentNodes over the in-memory
    transport, in lockstep. `recorder` (a coop.record.StepRecorder) gets every step."""
    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, run)
    server.recorder = recorder
    nodes = [AgentNode(Agent(agent_config(scenario, i)), transport, run,
                       scenario.impairments, scenario.options.seed) for i in server.ids]
    for node in nodes:
        node.announce()
    steps = server.steps
    t0 = time.perf_counter()
    try:
        for k in range(steps):
            server.publish_sensing()
            for node in nodes:
                node.poll()
            if not server.try_advance():
                raise LockstepTimeout(f"in-process lockstep stalled at step {k}: agent "
                                      f"{', '.join(map(str, server.missing()))} sent no command")
            if progress is not None and (k % 100 == 0 or k == steps - 1):
                progress(k + 1, steps)
    except CoopError as exc:  # a fault: the summary of the steps up to it goes with the error
        exc.summary = {**finish_summary(server, time.perf_counter() - t0, None),
                       "error": str(exc)}
        raise
    wall = time.perf_counter() - t0
    finals = {n.id: n.final() for n in nodes}
    return RunResult(summary=finish_summary(server, wall, finals), metrics=server.metrics)


def finish_summary(server: ServerNode, wall: float, finals: dict[int, Final] | None) -> dict:
    """The run's summary (the `--json` object), the same keys in-process and distributed.
    Without `finals` (a run that ended on a fault) there is no state hash."""
    scenario = server.scenario
    summary = base_summary(scenario, server.k, wall)
    if server.k == 0:  # ended before its first step: nothing was measured
        summary["state_hash"] = None
        return summary
    summary.update(server.metrics.summary())
    summary["torque_saturations"] = sum(server.core.saturations.values())
    summary.update(_server_link_summary(server))
    dropped = Counter(server.dropped)
    _add_drop_summary(summary, dropped)
    if server.step_us:
        summary["step_us_median"] = float(np.median(server.step_us))
        summary["step_us_p99"] = float(np.percentile(server.step_us, 99))
    if finals is None:
        summary["state_hash"] = None
        return summary
    ordered = [finals[i] for i in server.ids]
    summary["agent_step_us_median"] = float(np.median([f.step_us_median for f in ordered]))
    summary["agent_step_us_p99"] = float(max(f.step_us_p99 for f in ordered))
    agents_dropped = Counter()
    for f in ordered:
        agents_dropped.update(drop_report(f.dropped))
    # the estimates (or sensing) an agent got claiming a sender other than the key's owner
    summary["messages_dropped_nonneighbour"] = agents_dropped["sender"]
    _add_drop_summary(summary, dropped + agents_dropped)
    summary.update(link_summary(scenario, ordered))
    summary["state_hash"] = state_hash(server.core.state_bytes(), [f.state for f in ordered])
    return summary


def _add_drop_summary(summary: dict, dropped: Counter) -> None:
    """The messages dropped, in total and per reason (every reason of DROP_REASONS)."""
    summary["messages_dropped_invalid"] = sum(dropped.values())
    summary["messages_dropped_by_reason"] = {r: dropped[r] for r in DROP_REASONS}


def _server_link_summary(server: ServerNode) -> dict:
    """The sensing and command links, as the server saw them (both modes alike)."""
    out = {}
    for channel, links in (("sensing", server.sensing_links), ("command", server.command_links)):
        stats = [links[i].stats for i in server.ids]
        out[f"{channel}_dropped"] = sum(s.dropped for s in stats)
        out[f"{channel}_age_mean"] = _mean_age(stats)
        out[f"{channel}_age_max"] = max((s.age_max for s in stats), default=0)
    out["torque_reused"] = sum(server.torque_reused.values())
    return out


def link_summary(scenario, finals: list[Final]) -> dict:
    """Per directed estimate link j->i: delivered / dropped / stale counts and the mean and max
    age [steps] of the estimates i used; and the totals over the team. From the agents'
    Final messages, so that in-process and distributed runs report the same numbers."""
    links: dict[str, dict] = {}
    stats_all: list[LinkStats] = []
    width = len(LinkStats().as_array())
    for f in finals:
        neighbours = scenario.topology.neighbours(f.sender)
        rows = np.asarray(f.link_stats).reshape(len(neighbours), width) if neighbours else ()
        for j, row in zip(neighbours, rows, strict=True):
            st = LinkStats.from_array(row)
            stats_all.append(st)
            links[link_name(j, f.sender)] = st.report()
    return {
        "messages_delivered": sum(s.delivered for s in stats_all),
        "messages_dropped": sum(s.dropped for s in stats_all),
        "messages_stale": sum(s.stale for s in stats_all),
        "estimate_age_mean": _mean_age(stats_all),
        "estimate_age_max": max((s.age_max for s in stats_all), default=0),
        "links": links,
    }


def _mean_age(stats: list[LinkStats]) -> float:
    uses = sum(s.uses for s in stats)
    return sum(s.age_sum for s in stats) / uses if uses else 0.0
