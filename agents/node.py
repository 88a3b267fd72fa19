"""Agent i's node: its message logic, transport-agnostic (own sensing and the neighbours'
estimates in, torque and estimate out), around its controller (agents.controller.Agent).

The same node runs over the in-memory transport (coop.run.inprocess) and over Zenoh
(agents.process); payloads are the same bytes, so the two are bit-identical.

Protocol of step k (docs/architecture in README): the server publishes each robot's Sensing(k)
on that robot's key; agent i waits for it and for every neighbour's estimate of step k-1 (the
`next_*` fields of its Command(k-1)), steps, and publishes Command(k) on its step key, one
publication that the server and the neighbours read. Before step 0 every agent publishes its
priors as Estimate(-1) on the same key. "Estimate(s)" below is sender j's estimate sent at
step s: the priors for s = -1, Command(s)'s next_* fields after.

Impairments (coop.wire.impairments) are applied at the receiving side, in simulation time: the
sender always sends; agent i still waits until it has *received* every neighbour's Estimate(k-1),
then uses, from each neighbour, the newest estimate its link lets it use at step k (zero-order
hold). Without impairments this is exactly "use Estimate(k-1)", bit for bit.

Bad messages never reach the math: a payload that does not decode (coop.wire.messages), has
array sizes other than this robot's, a sender other than the owner of its key, or a step
outside the lockstep's window (sensing: the next step; estimates: one its link can still use,
at most one step ahead) is dropped and counted per reason (`dropped`,
coop.wire.messages.DROP_REASONS); the counts go to the server in the agent's Final.
"""

from __future__ import annotations

import time
from collections import Counter, deque

import numpy as np

from agents.controller import POSE, Agent, EstimateOut
from coop.core.errors import AgentHeldOut, SchemaError
from coop.core.stats import LogHistogram
from coop.core.timeline import Timeline
from coop.wire import keys
from coop.wire.impairment_config import NO_IMPAIRMENTS, ImpairmentConfig
from coop.wire.impairments import FIRST_STEP, HeldLink, held_link
from coop.wire.messages import (
    SERVER_ID,
    Command,
    Estimate,
    Final,
    Sensing,
    canonical_prefix,
    drop_counts,
    size_check,
)
from coop.wire.transport import Transport

_ABSENT = object()  # a joining robot's placeholder for an absent neighbour's estimate
_PRIORS = canonical_prefix(Estimate)  # the step key's payloads before step 0


class AgentNode:
    """Agent i's message logic: its own sensing and its neighbours' estimates in, torque and
    estimate out. `poll()` does whatever the inbox allows and returns the steps it completed.
    `impairments` and `seed` decide what each incoming link lets it use (coop.wire.impairments)."""

    def __init__(
        self,
        agent: Agent,
        transport: Transport,
        run: str,
        impairments: ImpairmentConfig = NO_IMPAIRMENTS,
        seed: int = 0,
        joining: bool = False,
    ):
        self.agent = agent
        self.id = agent.cfg.agent_id
        self.neighbours = agent.cfg.neighbours
        self.transport = transport
        self.run = run
        self.dropped: Counter[str] = Counter()  # messages dropped, per reason (DROP_REASONS)
        e = agent.estimate()
        sizes = {
            "x_hat": e.x_hat.size,
            "zeta_hat": e.zeta_hat.size,
            "zeta_hat_dot": e.zeta_hat_dot.size,
        }
        self._check_prior = size_check(Estimate, sizes)
        self._check_step = size_check(  # of a neighbour's Command: the fields this robot uses
            Command, {f"next_{name}": n for name, n in sizes.items()}
        )
        self._check_sensing = size_check(
            Sensing, {"q": agent.model.nq, "q_dot": agent.model.nv, "wrench": POSE}
        )
        self._sensing = transport.subscribe(keys.sensing_key(run, self.id), lockstep=True)
        self._estimates = {
            j: transport.subscribe(keys.step_key(run, j), lockstep=True) for j in self.neighbours
        }
        self._step_key = keys.step_key(run, self.id)
        self.links: dict[int, HeldLink] = {
            j: held_link(impairments, "estimate", seed, self.id, j) for j in self.neighbours
        }
        self._sensing_queue: deque[Sensing] = deque()
        self.step_us = LogHistogram()  # [us] each step's controller time, in fixed memory
        self.timeline: Timeline | None = None  # each step's marks (coop.core.timeline)
        self.k = -1  # the last step taken
        # Joining a running team (agents.process, rejoin): no priors; the first step not held
        # for this robot re-initialises the controller from the neighbours' newest estimates.
        self._joining = joining
        self._joined_links = False
        # Joining: the neighbours the newest Sensing says are held or silent (lost too, or
        # rejoining themselves): no estimate of theirs is waited for (has_priors, poll).
        self._absent: set[int] = set()
        # The step of the next Sensing: the server sends every step in order (joining: from
        # whichever comes first).
        self._sensing_next: int | None = None if joining else 0

    @property
    def steps_done(self) -> int:
        return self.step_us.count

    def announce(self) -> None:
        """Publish the priors as Estimate(-1) (before step 0; idempotent)."""
        if self.steps_done == 0:
            self._publish_estimate(-1, self.agent.estimate())

    def has_priors(self) -> bool:
        """Whether every neighbour's Estimate(-1) has arrived (joining: any estimate of every
        neighbour the server does not hold, and of one at least)."""
        self._receive()
        if self._joining:
            return self._can_join()
        return all(link.ready(0) for link in self.links.values())

    def _can_join(self) -> bool:
        """Joining: whether an estimate of each neighbour has arrived, or the server says it
        is absent (held, silent), and at least one estimate to start from has."""
        received = {j for j, link in self.links.items() if link.received()}
        return bool(received) and all(j in received or j in self._absent for j in self.links)

    def _join_links(self, sensing: Sensing) -> bool:
        """Joining, at the first step that counts this robot: each link starts at the oldest
        estimate that has arrived; a neighbour absent at this step (held: lost too, or not yet
        back; silent: back from this step too) starts at a placeholder of step k - 1, for
        which this robot uses its own estimate until the neighbour's first (its edge adds
        nothing meanwhile). False, and nothing joined, while an estimate is still awaited."""
        self._absent = {int(j) for j in sensing.held} | {int(j) for j in sensing.silent}
        if not self._can_join():
            return False
        for j, link in self.links.items():
            # absent at k: its Estimate(k) may be in already (a neighbour rejoining at k too)
            if j in self._absent or not link.received():
                link.offer(sensing.step - 1, _ABSENT)
            link.join()
        return True

    def _publish_estimate(self, k: int, e: EstimateOut) -> None:
        msg = Estimate(
            sender=self.id, step=k, x_hat=e.x_hat, zeta_hat=e.zeta_hat, zeta_hat_dot=e.zeta_hat_dot
        )
        self.transport.publish(self._step_key, msg.encode())

    def awaiting(self) -> object:
        """The inbox the next step waits for: this robot's sensing, else the first neighbour
        whose estimate it still needs (a process loop may wait on it alone: the others queue)."""
        if not self._sensing_queue:
            return self._sensing
        k = self._sensing_queue[0].step
        for j, link in self.links.items():
            if not link.ready(k):
                return self._estimates[j]
        return self._sensing

    def _receive(self) -> None:
        """Queue the usable sensing, offer the usable estimates to their links; drop and count
        (self.dropped) the rest: it never reaches the controller."""
        for payload in self._sensing.drain():
            try:
                sensing = self._usable_sensing(payload)
            except SchemaError as exc:
                self.dropped[exc.reason] += 1
                continue
            self._sensing_queue.append(sensing)
            if self.timeline is not None:
                self.timeline.mark(sensing.step, 0)
            if self._joining:
                self._absent = {int(j) for j in sensing.held} | {int(j) for j in sensing.silent}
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
        self._check_sensing(msg)
        expected = self._sensing_next
        if msg.step < (0 if expected is None else expected):
            raise SchemaError(f"sensing of step {msg.step}, expected {expected}", "stale")
        if expected is not None and msg.step > expected:
            raise SchemaError(f"sensing of step {msg.step}, expected {expected}", "future")
        self._sensing_next = msg.step + 1
        return msg

    def _offer_estimate(self, j: int, payload: bytes) -> None:
        """Offer the estimate in `payload` (neighbour j's priors, an Estimate, or its
        Command's next_* fields) to j's link if it is j's, of the team's sizes, and of a step
        the link can still use; else SchemaError with the reason.

        The lockstep bounds the step from above: j's Estimate(s) needs the server's Sensing(s),
        which needs this robot's Command(s - 1), so s <= self.k + 1 (a joining robot does not
        know the team's step yet). The priors Estimate(-1) are re-sent until the run starts
        (agents.process): their copies are not counted."""
        msg: Estimate | Command
        if payload.startswith(_PRIORS):
            msg = Estimate.decode(payload)
            self._check_prior(msg)
            estimate = EstimateOut(msg.x_hat, msg.zeta_hat, msg.zeta_hat_dot)
        else:
            msg = Command.decode(payload)
            self._check_step(msg)
            estimate = EstimateOut(msg.next_x_hat, msg.next_zeta_hat, msg.next_zeta_hat_dot)
        if msg.sender != j:
            raise SchemaError(f"estimate on agent {j}'s key claims sender {msg.sender}", "sender")
        s, priors = msg.step, FIRST_STEP["estimate"]
        if s < priors:
            raise SchemaError(f"estimate of agent {j} for step {s}", "stale")
        if not self._joining and s > self.k + 1:
            raise SchemaError(
                f"estimate of agent {j} for step {s}, this robot's last step is {self.k}", "future"
            )
        if (s == priors) != (type(msg) is Estimate):
            raise SchemaError(f"{msg.TYPE} of agent {j} for step {s}", "type")
        if not self.links[j].offer(s, estimate) and s != priors:
            raise SchemaError(f"estimate of agent {j} for step {s}: already received", "stale")

    def poll(self) -> int:
        self._receive()
        done = 0
        while self._sensing_queue:
            sensing = self._sensing_queue[0]
            k = sensing.step
            rejoining = self._joining
            held = sensing.held.size > 0 and self.id in sensing.held
            if not rejoining and held:
                raise AgentHeldOut(
                    f"agent {self.id}: the server holds this robot at step {k} "
                    "(it was lost); restart it with --rejoin"
                )
            if rejoining:
                if held:  # the server does not count this robot yet
                    self._sensing_queue.popleft()
                    continue
                if not self._joined_links:
                    if not self._join_links(sensing):
                        break
                    self._joined_links = True
            for j in sensing.silent:  # no Command(k - 1) of j was used: nor its Estimate(k - 1)
                if int(j) in self.links:
                    self.links[int(j)].not_sent(k - 1)
            if not all(link.ready(k) for link in self.links.values()):
                break
            self._sensing_queue.popleft()
            got: list[EstimateOut | None] = []  # None: absent since this robot joined
            used = np.empty(len(self.neighbours))
            dropped = np.empty(len(self.neighbours))
            for n, j in enumerate(self.neighbours):
                link = self.links[j]
                used[n], e = link.use(k)
                dropped[n] = link.stats.dropped
                got.append(None if e is _ABSENT else e)
            if rejoining:  # from the neighbours present only
                self.agent.rejoin(sensing.q, sensing.q_dot, [e for e in got if e is not None])
                self._joining = False
            neighbours = [e for e in got if e is not None]
            if len(neighbours) < len(got):
                own = self.agent.estimate()
                neighbours = [own if e is None else e for e in got]
            self.k = k
            timeline = self.timeline
            if timeline is not None:
                timeline.mark(k, 1)
            t0 = time.perf_counter()
            ages = [k - 1 - int(s) for s in used.tolist()]  # each estimate's extra age [steps]
            tau, estimate, tel = self.agent.step(
                k, sensing.q, sensing.q_dot, sensing.wrench, neighbours, ages
            )
            self.step_us.add((time.perf_counter() - t0) * 1e6)
            if timeline is not None:
                timeline.mark(k, 2)
            payload = Command.encode_fields(
                sender=self.id,
                step=k,
                tau=tau,
                x_hat=tel.x_hat,
                zeta_hat=tel.zeta_hat,
                h_int_hat=tel.h_int_hat,
                u_f=tel.u_f,
                pi_hat=tel.pi_hat,
                q_hat=tel.q_hat,
                next_x_hat=estimate.x_hat,
                next_zeta_hat=estimate.zeta_hat,
                next_zeta_hat_dot=estimate.zeta_hat_dot,
                kappa=tel.kappa,
                s_norm=tel.s_norm,
                estimate_step=used,
                estimate_dropped=dropped,
            )
            # One publication: a server that used Command(k) knows that the estimate of step k
            # was sent with it (a robot killed before it is silent at k + 1, and its
            # neighbours do not wait for an estimate that never comes).
            if timeline is not None:
                timeline.mark(k, 3)
            self.transport.publish(self._step_key, payload)
            done += 1
        return done

    def final(self) -> Final:
        """The end-of-run report: state bytes, counters, step times, each link's statistics."""
        us, ran = self.step_us, self.steps_done > 0
        stats = [self.links[j].stats.as_array() for j in self.neighbours]
        return Final(
            sender=self.id,
            step=self.steps_done - 1,
            state=self.agent.state_bytes(),
            step_us_median=us.median() if ran else 0.0,  # to 0.23 % (coop.core.stats)
            step_us_p99=us.percentile(99) if ran else 0.0,
            link_stats=np.concatenate(stats) if stats else np.zeros(0),
            dropped=drop_counts(self.dropped),
        )
