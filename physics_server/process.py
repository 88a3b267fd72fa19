"""The physics-server process: a thin shell that moves messages between Zenoh and the server's
node (physics_server.node.ServerNode), its team policy (physics_server.team) and its pacer
(physics_server.pacer).

Start barrier: step 0 is sent only when every agent of the topology is alive (liveliness token),
has said `Ready` (subscribed, priors exchanged with its neighbours) and its sensing publisher
reaches it. Step k: publish each agent's own sensing, wait for every command of step k (or the
end of its wall-clock slot), step the physics. At the end the server asks every agent for its
`Final` (its state, for the state hash). What happens when an agent is lost is the team
policy's decision; in both pacing modes the summary reports, per server <-> agent link, the
wall time from publishing Sensing(k) to receiving Command(k) (p50, p99).

Stopping. `stop` (`coop server` turns SIGINT and SIGTERM into it; the launcher of `coop run`
forwards its own signal to the server) is asked before each step and while the server waits,
in the start barrier and for commands: a signal number ends the run at the current step k,
between two steps (k steps ran), with no final states; the agents are told to abort, and the
result is the summary of those k steps, marked `interrupted_at_step`, the record's last chunk
written.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, cast

from coop.core import timeline
from coop.core.errors import AgentLost, CoopError, Interrupted, LockstepTimeout
from coop.evaluation.summary import RunSummary
from coop.wire import keys
from coop.wire.messages import SERVER_ID, Control, Final
from coop.wire.transport import Inbox
from coop.wire.zenoh_transport import ZenohSettings, ZenohTransport, router_lost
from physics_server.node import ServerNode, StepSink
from physics_server.pacer import Pacer
from physics_server.summary import finish_summary
from physics_server.team import Team, check_policy

if TYPE_CHECKING:
    from coop.scenario.scenarios import Scenario

WAIT_SLICE = 0.05  # [s] longest uninterrupted wait (liveliness changes wake it earlier)
Stop = Callable[[], int | None]  # None: go on; a signal's number: stop the run at this step


@dataclass
class ServerResult:
    summary: RunSummary
    error: str | None = None
    node: ServerNode | None = field(default=None, repr=False)
    interrupted: int | None = None  # the signal that stopped the run (module docstring)


def run_server(
    scenario: Scenario,
    settings: ZenohSettings,
    run: str,
    deadline: float = 5.0,
    startup_timeout: float = 60.0,
    progress: Callable[[int, int], None] | None = None,
    finals_timeout: float = 5.0,
    recorder: StepSink | None = None,
    on_agent_loss: str = "abort",
    hold_steps: int = 1000,
    realtime: float = 0.0,
    stop: Stop | None = None,
    hold_wait: float = 0.0,
) -> ServerResult:
    """Run the scenario's physics in lockstep with its agent processes; never raises for an
    agent fault or an interruption (`stop`, module docstring): the result carries the error
    and everything recorded up to it. `recorder` (a coop.results.record.StepRecorder) gets
    every step."""
    stop = stop or _never
    check_policy(on_agent_loss, hold_steps, realtime, hold_wait)
    transport = ZenohTransport(settings)
    node = None
    try:
        node = ServerNode(scenario, transport, run, keep_series=False)  # flat memory
        node.recorder = recorder
        node.timeline = timeline.from_env("server", timeline.SERVER_POINTS, node.steps)
        ids = node.ids
        finals = {i: transport.subscribe(keys.final_key(run, i)) for i in ids}
        team = Team(
            transport,
            node,
            run,
            on_agent_loss,
            hold_steps,
            hold_wait,
            subscribed=lambda i: transport.matched(keys.sensing_key(run, i)),
        )
        transport.watch_liveliness(keys.liveliness_key(run, "*"), team.on_liveliness)
        transport.declare_alive(keys.liveliness_key(run, SERVER_ID, keys.new_incarnation()))
        for i in ids:
            transport.publisher(keys.sensing_key(run, i))
        pacer = Pacer(scenario.options.dt, realtime)
        steps = node.steps
        error = None
        t0 = time.perf_counter()
        holds_seen = 0
        interrupted = None
        try:
            _start_barrier(transport, node, team, startup_timeout, stop, progress)
            t0 = time.perf_counter()
            if progress is not None:  # started: the launcher hears it now, not at step 100
                progress(0, steps)
            while node.k < steps:
                _check_stop(stop, node.k)
                if on_agent_loss == "hold":
                    while not team.ready_to_step():  # a waited hold awaits its rejoiner
                        _check_stop(stop, node.k)
                        transport.wait(WAIT_SLICE)
                node.publish_sensing()
                ended_late = _await_commands(transport, node, team, pacer, deadline, stop)
                if len(team.holds) > holds_seen:  # new losses: all of them, with the router?
                    holds_seen = len(team.holds)
                    _check_router(transport, settings, node.k)
                team.check_holds()
                pacer.next_step(node.k, ended_late)
                if progress is not None and (node.k % 100 == 0 or node.k == steps):
                    progress(node.k, steps)
            _check_stop(stop, node.k)  # a signal during the last step: no final states either
        except Interrupted as exc:
            error, interrupted = str(exc), exc.signum
        except CoopError as exc:
            error = str(exc)
            if router_lost(transport, settings) and "Zenoh router" not in error:
                error = _router_message(settings, node.k, error)
        wall = time.perf_counter() - t0
        agent_finals = None
        if error is None and node.held:
            error = (
                f"the run ended with agent {', '.join(map(str, sorted(node.held)))} held "
                "(lost and not back)"
            )
        if error is None:
            try:
                agent_finals = _collect_finals(
                    transport, finals, ids, run, node.k, finals_timeout, node
                )
            except CoopError as exc:
                error = str(exc)
        if error is not None:
            transport.publish(
                keys.control_key(run),
                Control(sender=SERVER_ID, step=node.k, command="abort", reason=error).encode(),
            )
        summary: dict[str, Any] = dict(finish_summary(node, wall, agent_finals))
        summary.update(node.latency_summary())
        summary["on_agent_loss"] = on_agent_loss
        summary["agent_holds"] = [h.report() for h in team.holds]
        summary["realtime"] = realtime
        summary["realtime_overruns"] = pacer.overruns
        if error is not None:
            summary["error"] = error
        if interrupted is not None:
            summary["interrupted_at_step"] = node.k
        return ServerResult(
            summary=cast(RunSummary, summary), error=error, node=node, interrupted=interrupted
        )
    finally:
        transport.close()
        if node is not None:
            timeline.save_to_env(node.timeline)


def _never() -> int | None:
    return None


def _check_stop(stop: Stop, k: int) -> None:
    """Interrupted at step `k` if `stop()` names a signal."""
    signum = stop()
    if signum is not None:
        raise Interrupted(signum, k)


def _router_message(settings: ZenohSettings, k: int, why: str) -> str:
    return f"lost the Zenoh router ({', '.join(settings.connect)}) at step {k}: {why}"


def _check_router(transport: ZenohTransport, settings: ZenohSettings, k: int) -> None:
    if router_lost(transport, settings):
        raise CoopError(_router_message(settings, k, "every agent looks lost with it"))


def _await_commands(
    transport: ZenohTransport,
    node: ServerNode,
    team: Team,
    pacer: Pacer,
    deadline: float,
    stop: Stop,
) -> bool:
    """Wait until step k has advanced: every command in, or (wall-clock mode) its slot ended,
    the missing commands late. Lost agents go to the team policy. True if it ended late.
    Interrupted (step k not taken) when `stop()` names a signal meanwhile."""
    t_deadline = time.monotonic() + deadline
    t_slot_end = pacer.slot_end(node.k)
    while not node.try_advance():
        _check_stop(stop, node.k)
        team.lose_faulted()
        if t_slot_end is not None and time.perf_counter() >= t_slot_end:
            if team.lose_hung(deadline):
                continue
            node.advance_late()
            return True
        remaining = t_deadline - time.monotonic()
        if remaining <= 0:
            team.missed_deadline(deadline)
            continue
        transport.wait(
            min(WAIT_SLICE, remaining)
            if t_slot_end is None
            else max(min(t_slot_end - time.perf_counter(), WAIT_SLICE), 1e-4),
            node.awaiting(),
        )
    return False


def _start_barrier(
    transport: ZenohTransport,
    node: ServerNode,
    team: Team,
    startup_timeout: float,
    stop: Stop,
    progress: object = None,
) -> None:
    """Wait until every agent is alive, ready (subscribed, priors exchanged) and matched on
    its sensing key; tell `progress` (its `phase`, where it has one) each new ready count."""
    run, ids = node.run, node.ids
    ready: set[int] = set()
    phase = getattr(progress, "phase", None)
    if phase is not None:
        phase(f"agents ready 0/{len(ids)}")
    t_end = time.monotonic() + startup_timeout
    while True:
        _check_stop(stop, 0)
        before = len(ready)
        ready |= team.ready_senders()
        if phase is not None and len(ready) != before:
            phase(f"agents ready {len(ready)}/{len(ids)}")
        for _agent, why in team.faults():
            raise AgentLost(f"{why.replace(' at step 0', '')} before the run started")
        alive = team.alive
        if (
            all(alive.get(i) for i in ids)
            and ready == set(ids)
            and all(transport.matched(keys.sensing_key(run, i)) for i in ids)
        ):
            return
        if time.monotonic() > t_end:
            absent = [i for i in ids if not alive.get(i)]
            unready = [i for i in ids if i not in ready]
            raise LockstepTimeout(
                f"the run did not start within {startup_timeout:g} s: agents not alive "
                f"{absent or 'none'}, not ready {unready or 'none'}"
            )
        transport.wait(WAIT_SLICE)


def _collect_finals(
    transport: ZenohTransport,
    finals: Mapping[int, Inbox],
    ids: tuple[int, ...],
    run: str,
    k: int,
    timeout: float,
    node: ServerNode,
) -> dict[int, Final]:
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
