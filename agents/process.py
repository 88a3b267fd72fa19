"""The agent process: a thin shell that moves messages between Zenoh and one robot's controller.

Lifecycle: open the session, declare this process's liveliness token (its own incarnation:
coop.wire.keys), subscribe to the control key and the server's liveliness, build the controller
(the slow part), subscribe to its own sensing and each neighbour's estimate, then keep
publishing the priors (Estimate(-1)) until every neighbour's priors have arrived, and `Ready`
until the first sensing arrives. Then step whenever the inbox allows (agents.node.AgentNode),
waiting on the one input the next step needs (coop.wire.zenoh_transport).
The run ends on the server's `finish` (reply with `Final`), its `abort`, the loss of its
liveliness token, or no message from it for `server_timeout` seconds (a hung server keeps its
token for Zenoh's 10 s lease). An agent that has waited HEARTBEAT_PERIOD for its next step (for
a neighbour, or the server) re-sends `Ready` with its last step as a heartbeat: in wall-clock
mode the server then tells the hung agent (silent) from the ones waiting for it
(physics_server.team).

A step that fails (an exception, a non-finite torque or estimate) is reported to the server on
the fault key, naming the step and the error, and ends this process (exit 1).

Rejoin (`rejoin=True`, a restarted agent of a run whose server holds this robot, policy "hold"):
no priors; wait until an estimate of every neighbour has arrived, then say Ready. The server
counts this robot again from the first step whose Sensing no longer lists it as held; the
controller then re-initialises its estimates from its neighbours' (Agent.rejoin) and steps on.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from agents.controller import Agent, AgentConfig
from agents.node import AgentNode
from coop.core import timeline
from coop.core.errors import AgentFailed, LockstepTimeout, SchemaError
from coop.wire import keys
from coop.wire.impairment_config import NO_IMPAIRMENTS, ImpairmentConfig
from coop.wire.messages import SERVER_ID, Control, Ready
from coop.wire.zenoh_transport import ZenohSettings, ZenohTransport, router_lost

HANDSHAKE_PERIOD = 0.05  # [s] priors and Ready are re-sent this often until the run starts
HEARTBEAT_PERIOD = 0.25  # [s] a running agent waiting this long for a step says it is alive
STEPS_KEPT = timeline.MAX_STEPS  # an agent does not know the run's length: the most kept


@dataclass
class AgentOutcome:
    steps: int
    reason: str  # "finished", or why the agent stopped


def run_agent(
    config: AgentConfig,
    settings: ZenohSettings,
    run: str,
    impairments: ImpairmentConfig = NO_IMPAIRMENTS,
    seed: int = 0,
    server_timeout: float = 5.0,
    startup_timeout: float = 60.0,
    rejoin: bool = False,
    fail_at_step: int | None = None,
) -> AgentOutcome:
    """Run robot `config.agent_id`'s controller until the server ends the run. `impairments`
    and `seed` decide what its incoming links let it use (the run's; coop.wire.impairments).
    `fail_at_step` (fault drills and tests) makes the controller raise at that step."""
    agent_id = config.agent_id
    transport = ZenohTransport(settings)
    node: AgentNode | None = None
    try:
        # The token first, before the controller's start-up (the model, the gain schedule:
        # the slow part): a process killed during it is then named by the server at once
        # ("died before the run started"), not left to its start timeout.
        transport.declare_alive(keys.liveliness_key(run, agent_id, keys.new_incarnation()))
        # The server's token and word too: a server that ends meanwhile is not missed.
        control = transport.subscribe(keys.control_key(run))
        server = {"alive": False, "lost": False}

        def on_server(_key: str, alive: bool) -> None:
            server["alive"] = alive
            server["lost"] = server["lost"] or not alive

        transport.watch_liveliness(keys.liveliness_key(run, SERVER_ID), on_server)
        agent = Agent(config)
        if fail_at_step is not None:
            agent.step = _failing_at(agent.step, fail_at_step)  # type: ignore[method-assign]
        node = AgentNode(agent, transport, run, impairments, seed, joining=rejoin)
        node.timeline = timeline.from_env(f"agent{agent_id}", timeline.AGENT_POINTS, STEPS_KEPT)
        step_key = keys.step_key(run, agent_id)
        transport.publisher(keys.fault_key(run, agent_id))  # declared early: ready when needed
        ready = Ready(sender=agent_id, step=-1).encode()
        started = False
        ready_key = keys.ready_key(run, agent_id)
        t_start = last_handshake = last_heard = last_beat = time.monotonic()
        while True:
            now = time.monotonic()
            if not started and now - last_handshake >= HANDSHAKE_PERIOD:
                if not rejoin:
                    node.announce()
                if node.has_priors() and transport.matched(step_key):
                    transport.publish(ready_key, ready)
                last_handshake = now
            transport.wait(HANDSHAKE_PERIOD, node.awaiting())  # a signal wakes it too
            for payload in control.drain():
                try:
                    msg = Control.decode(payload)
                except SchemaError as exc:
                    node.dropped[exc.reason] += 1
                    continue
                if msg.sender != SERVER_ID:  # only the server ends a run
                    node.dropped["sender"] += 1
                    continue
                if msg.command == "finish":
                    _send_final(node, transport, run)
                    return AgentOutcome(node.steps_done, "finished")
                if msg.command == "abort":
                    return AgentOutcome(node.steps_done, f"server aborted: {msg.reason}")
            try:
                stepped = node.poll()
            except Exception as exc:  # report any failure of the step, then stop
                reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
                transport.publish(
                    keys.fault_key(run, agent_id),
                    Control(sender=agent_id, step=node.k, command="fault", reason=reason).encode(),
                )
                time.sleep(0.2)  # let the report leave before the session closes
                raise AgentFailed(f"agent {agent_id} failed at step {node.k}: {reason}") from exc
            if stepped:
                started = True
                last_heard = time.monotonic()
            now = time.monotonic()
            if started and now - max(last_heard, last_beat) >= HEARTBEAT_PERIOD:
                # blocked (its neighbours, the server): tell the server it is alive, not hung
                transport.publish(ready_key, Ready(sender=agent_id, step=node.k).encode())
                last_beat = now
            if server["lost"]:
                if router_lost(transport, settings):
                    return AgentOutcome(node.steps_done, "lost the Zenoh router")
                return AgentOutcome(node.steps_done, "the physics server went away")
            if started and now - last_heard > server_timeout:
                raise LockstepTimeout(
                    f"agent {agent_id}: no sensing from the server for "
                    f"{server_timeout:g} s after step {node.k}"
                )
            if not started and now - t_start > startup_timeout:
                raise LockstepTimeout(
                    f"agent {agent_id}: the run did not start within {startup_timeout:g} s"
                )
    finally:
        transport.close()
        if node is not None:
            timeline.save_to_env(node.timeline)


_R = TypeVar("_R")


def _failing_at(step: Callable[..., _R], k_fail: int) -> Callable[..., _R]:
    def failing_step(k: int, *args: Any) -> _R:
        if k == k_fail:
            raise RuntimeError(f"injected fault (--fail-at-step {k_fail})")
        return step(k, *args)

    return failing_step


def _send_final(node: AgentNode, transport: ZenohTransport, run: str) -> None:
    transport.publish(keys.final_key(run, node.id), node.final().encode())
