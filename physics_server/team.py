"""The team policy: what the server knows and decides about the agent processes.

An agent is lost when its liveliness token vanishes (killed: ~1 ms), when it reports that its
step failed (`fault`: an exception, a non-finite value), or when it misses the wall-clock step
deadline (hung). The policy `on_agent_loss` decides:
- "abort" (default): the run ends with one line naming the agent and the step; everything
  recorded up to it is kept.
- "hold": the server reuses that robot's last torque (as a torque interface does) and tells the
  team in every Sensing (`held`) that it waits for neither its command nor its estimates; its
  neighbours hold its newest estimate. A process started with `coop agent --rejoin` takes the
  robot back: when it is alive and has said Ready, the server waits for it again from the next
  step. A robot held for more than `hold_steps` steps ends the run as under "abort".

A waited hold (`hold_wait` > 0 [s], policy "hold", lockstep only) lasts exactly `hold_steps`
steps whatever the machine, so that a rejoin can be reproduced: the lockstep does not step
while a held robot has no new process alive and subscribed to its sensing (its rejoiner is
starting: without the wait the team would run on, as many steps as the start takes), and the
rejoiner, once ready, is taken back at the hold's end (from_step + hold_steps), not sooner; the
lockstep waits there for its Ready if it has not come. A wait longer than `hold_wait` ends the
run as under "abort". The agents must outlast the waits (their --server-timeout longer than
`hold_wait`): no step comes meanwhile. A lost process that is stopped rather than gone keeps
its subscription: then only the new token is waited for.

Liveliness is per process: each process declares a token of its own incarnation
(coop.wire.keys.liveliness_key). The server counts one incarnation per agent, the first it saw
(the start) or the one it admitted (a rejoin); only that one's token vanishing is a loss. A lost
incarnation is retired, so the late lease lapse of a stopped process (Zenoh keeps a hung
process's token for its 10 s lease) never holds the healthy process that replaced it, and a
rejoin is admitted only with a token of a new incarnation.

No IO of its own: it reads the ready and fault keys through a coop.wire Transport (the
in-memory one in tests) and is told of liveliness changes (`on_liveliness`) by the shell.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from coop.core.errors import AgentLost, ConfigError, CoopError, SchemaError
from coop.wire import keys
from coop.wire.messages import SERVER_ID, Control, Ready
from coop.wire.transport import Transport
from physics_server.node import ServerNode

POLICIES = ("abort", "hold")
# [steps] the shortest waited hold (hold_wait): its rejoiner says Ready only once its
# neighbours' estimates of steps after its subscription have reached it
MIN_WAITED_HOLD = 10


@dataclass
class _Hold:
    agent: int
    from_step: int
    reason: str
    to_step: int | None = None  # the step from which the agent's commands count again

    def report(self) -> dict[str, Any]:
        return {
            "agent": self.agent,
            "from_step": self.from_step,
            "to_step": self.to_step,
            "reason": self.reason,
        }


class Team:
    """What the server knows of the agent processes: alive (liveliness), faults they
    reported, Ready messages of rejoining ones, and the holds under the "hold" policy.
    `hold_wait` [s]: waited holds (module docstring; 0: off); `subscribed(i)`: whether robot
    i's sensing reaches a subscriber now (the shell's publisher matching; None: not known, only
    the tokens are waited for)."""

    def __init__(
        self,
        transport: Transport,
        node: ServerNode,
        run: str,
        on_agent_loss: str = "abort",
        hold_steps: int = 0,
        hold_wait: float = 0.0,
        subscribed: Callable[[int], bool] | None = None,
    ):
        self.node = node
        self.on_agent_loss = on_agent_loss
        self.hold_steps = hold_steps
        self.hold_wait = hold_wait
        self._subscribed = subscribed
        self._ready_held: dict[int, str | None] = {}  # waited: held robot -> its Ready's sender
        self._waiting_since: float | None = None  # waited: when the lockstep began to wait
        self.alive: dict[int, bool] = {}  # whether the incarnation counted for each is alive
        self.incarnation: dict[int, str] = {}  # the process counted for each agent
        self._tokens: dict[int, list[str]] = {}  # alive incarnations per agent, oldest first
        self._retired: dict[int, set[str]] = {}  # incarnations lost (held, then replaced)
        self._lost: list[int] = []
        self._readies = {i: transport.subscribe(keys.ready_key(run, i)) for i in node.ids}
        self._faults = {i: transport.subscribe(keys.fault_key(run, i)) for i in node.ids}
        self.holds: list[_Hold] = []
        self._ready: set[int] = set()  # agents whose Ready (step -1) came, not yet taken

    def on_liveliness(self, key: str, is_alive: bool) -> None:
        """A liveliness token of the run appeared (`is_alive`) or vanished. Only the counted
        incarnation's vanishing loses its agent (module docstring)."""
        parsed = keys.liveliness_owner(key)
        if parsed is None or parsed[0] == SERVER_ID:
            return
        agent_id, incarnation = parsed
        tokens = self._tokens.setdefault(agent_id, [])
        if is_alive:
            if incarnation not in tokens:
                tokens.append(incarnation)
            self.incarnation.setdefault(agent_id, incarnation)
        elif incarnation in tokens:
            tokens.remove(incarnation)
            if self.incarnation.get(agent_id) == incarnation:
                self._lost.append(agent_id)
        self.alive[agent_id] = self.incarnation.get(agent_id) in tokens

    def _newcomer(self, agent: int) -> str | None:
        """The newest alive incarnation of `agent` that was never lost (a rejoiner), if any."""
        retired = self._retired.get(agent, set())
        fresh = [t for t in self._tokens.get(agent, []) if t not in retired]
        return fresh[-1] if fresh else None

    def lose_faulted(self) -> None:
        """Every agent newly lost (faults()) is lost by the policy; heartbeats are noted."""
        self.poll_ready_keys()
        for agent, why in self.faults():
            self.lose(agent, why)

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
            out.append((i, f"agent {i} died at step {self.node.k} (its liveliness token vanished)"))
        first: dict[int, str] = {}  # one reason per agent: a fault report and its token
        for i, why in out:  # vanishing often come together
            if i not in self.node.held:
                first.setdefault(i, why)
        return list(first.items())

    def poll_ready_keys(self) -> None:
        """Drain the ready keys (bad messages counted). A Ready of step -1 says that its agent
        is ready (the start barrier, a rejoin); one of a step >= 0 is the heartbeat of a running
        agent that has waited a while for its neighbours (agents.process): it is alive, which
        tells it from a hung one in wall-clock mode."""
        for i, inbox in self._readies.items():
            for payload in inbox.drain():
                try:
                    msg = Ready.decode(payload)
                except SchemaError as exc:
                    self.node.dropped[exc.reason] += 1
                    continue
                if msg.sender != i:
                    continue
                if msg.step < 0:
                    self._ready.add(i)
                else:
                    self.node.last_heard[i] = time.perf_counter()

    def ready_senders(self) -> set[int]:
        """The agents whose valid Ready (step -1) arrived since the last call."""
        self.poll_ready_keys()
        ready, self._ready = self._ready, set()
        return ready

    def lose(self, agent: int, reason: str) -> None:
        """Agent `agent` is lost: abort the run, or hold its torque, by the policy."""
        if self.on_agent_loss == "abort":
            raise AgentLost(reason)
        self.hold(agent, reason)

    def hold(self, agent: int, reason: str) -> None:
        """Hold robot `agent`'s last torque (policy hold); AgentLost if it has none."""
        node = self.node
        if agent in node.held:
            return
        if not node.can_hold(agent):
            raise AgentLost(f"{reason}; it never sent a torque to hold")
        node.held.add(agent)
        if agent in self.incarnation:  # that process no longer counts, whatever it does
            self._retired.setdefault(agent, set()).add(self.incarnation[agent])
            self.alive[agent] = False
        self.holds.append(_Hold(agent, node.k, reason))
        print(
            f"server: {reason}: holding its last torque for up to {self.hold_steps} steps",
            file=sys.stderr,
            flush=True,
        )

    def admit_rejoined(self) -> None:
        """A held agent that has said Ready, with the token of a new incarnation alive, counts
        again from this step (that incarnation from now on). A waited hold (hold_wait) ends
        only at its end: the Ready is kept until then, with the incarnation it came from."""
        ready = self.ready_senders()
        if self.hold_wait:
            for i in ready & self.node.held:
                self._ready_held[i] = self._newcomer(i)
            ready = {
                i
                for i, sender in self._ready_held.items()
                if sender is not None
                and sender == self._newcomer(i)
                and self._held_for(i) >= self.hold_steps
            }
        for i in ready:
            newcomer = self._newcomer(i)
            if i in self.node.held and newcomer is not None:
                self._ready_held.pop(i, None)
                self.incarnation[i] = newcomer
                self.alive[i] = True
                self.node.held.discard(i)
                self.node.last_heard[i] = time.perf_counter()
                hold = next(h for h in reversed(self.holds) if h.agent == i)
                hold.to_step = self.node.k
                print(
                    f"server: agent {i} rejoined at step {self.node.k}", file=sys.stderr, flush=True
                )

    def ready_to_step(self) -> bool:
        """Before each step's Sensing (policy hold): admit the rejoiners due (admit_rejoined),
        and whether step k may go: always, unless waited holds (hold_wait) await a rejoiner
        (module docstring; the agents lost meanwhile are held first); then the shell waits for
        messages and asks again. AgentLost if the lockstep has waited longer than hold_wait."""
        self.admit_rejoined()
        if not self.hold_wait:
            return True
        # the losses seen meanwhile too: a robot whose agent died during a wait is held (and
        # its rejoiner waited for) before a Sensing tells its rejoiner that it counts
        self.lose_faulted()
        awaited = self._awaited()
        if not awaited:
            self._waiting_since = None
            return True
        now = time.monotonic()
        if self._waiting_since is None:
            self._waiting_since = now
        elif now - self._waiting_since > self.hold_wait:
            hold, why = awaited[0]
            raise AgentLost(
                f"{hold.reason}; {why} within the {self.hold_wait:g} s --hold-wait "
                f"(step {self.node.k})"
            )
        return False

    def _awaited(self) -> list[tuple[_Hold, str]]:
        """The open waited holds whose rejoiner the lockstep must wait for now, and why."""
        out = []
        for h in self.holds:
            if h.to_step is not None:
                continue
            i = h.agent
            if self._held_for(i) >= self.hold_steps:
                out.append((h, f"no rejoiner of agent {i} ready at the end of its hold"))
            elif self._newcomer(i) is None or (
                self._subscribed is not None and not self._subscribed(i)
            ):
                out.append((h, f"no new process of agent {i} listening"))
        return out

    def _held_for(self, agent: int) -> int:
        """Steps robot `agent` has been held so far (its open hold)."""
        hold = next(h for h in reversed(self.holds) if h.agent == agent)
        return self.node.k - hold.from_step

    def check_holds(self) -> None:
        """AgentLost if a robot has been held for more than `hold_steps` steps."""
        for h in self.holds:
            if h.to_step is None and self.node.k - h.from_step > self.hold_steps:
                raise AgentLost(
                    f"{h.reason}; not back after {self.hold_steps} held steps (step {self.node.k})"
                )

    def missed_deadline(self, deadline: float) -> None:
        """The step's wall-clock deadline passed: every agent it still waits for is lost."""
        missing = self.node.missing()
        why = (
            f"agent {', '.join(map(str, missing))} did not answer step {self.node.k} within "
            f"the {deadline:g} s deadline"
        )
        for agent in missing:
            self.lose(agent, why)

    def lose_hung(self, deadline: float) -> bool:
        """Wall-clock mode, at the end of a step's slot: a late agent is not lost, but one
        silent for longer than `deadline` is (hung). Agents wait for each other, so only the one
        silent longest stopped first; the others, waiting for it, send heartbeats
        (poll_ready_keys). True if it was lost."""
        self.poll_ready_keys()
        now = time.perf_counter()
        silent = {i: now - self.node.last_heard.get(i, now) for i in self.node.missing()}
        if not silent:
            return False
        agent = max(silent, key=lambda i: silent[i])
        if silent[agent] <= deadline:
            return False
        self.lose(agent, f"agent {agent} sent no command for {deadline:g} s (step {self.node.k})")
        return True


def check_policy(
    on_agent_loss: str, hold_steps: int, realtime: float, hold_wait: float = 0.0
) -> None:
    """The server's fault and pacing options, or a ConfigError naming the bad one."""
    if on_agent_loss not in POLICIES:
        raise ConfigError(f"--on-agent-loss '{on_agent_loss}' (valid: {', '.join(POLICIES)})")
    if hold_steps < 0:
        raise ConfigError(f"--hold-steps must be >= 0, got {hold_steps}")
    if not realtime >= 0:
        raise ConfigError(f"--realtime must be >= 0 (0: as fast as lockstep), got {realtime}")
    if not (hold_wait >= 0 and math.isfinite(hold_wait)):
        raise ConfigError(f"--hold-wait must be >= 0 [s] (0: off), got {hold_wait}")
    if hold_wait > 0:
        if on_agent_loss != "hold":
            raise ConfigError(
                "--hold-wait waits for a held robot's rejoiner: it needs --on-agent-loss hold"
            )
        if realtime > 0:
            raise ConfigError("--hold-wait pauses the lockstep: not with --realtime")
        if hold_steps < MIN_WAITED_HOLD:
            raise ConfigError(
                f"--hold-wait needs --hold-steps >= {MIN_WAITED_HOLD} (the held robot is taken "
                f"back exactly then), got {hold_steps}"
            )
