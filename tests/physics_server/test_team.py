"""The team policy (physics_server.team) without Zenoh or physics: liveliness, fault reports,
abort and hold, rejoin, the hold limit, the wall-clock deadline. Messages go through the
in-memory transport; the server node is a stand-in with the attributes the policy reads."""

from collections import Counter

import pytest

from coop.core.errors import AgentLost, ConfigError
from coop.wire import keys
from coop.wire.messages import SERVER_ID, Control, Ready
from coop.wire.transport import InMemoryTransport
from physics_server.team import Team, check_policy

RUN = "t"


class FakeNode:
    """What Team reads and writes of physics_server.node.ServerNode."""

    def __init__(self, ids=(1, 2, 3), k=0):
        self.ids = ids
        self.k = k
        self.held: set[int] = set()
        self.dropped: Counter[str] = Counter()
        self.last_heard: dict[int, float] = {}
        self.sent = set(ids)  # robots that sent a torque (can_hold)
        self.waiting: tuple[int, ...] = ()

    def can_hold(self, i: int) -> bool:
        return i in self.sent

    def missing(self) -> tuple[int, ...]:
        return tuple(i for i in self.waiting if i not in self.held)


def team(policy="abort", hold_steps=10, **node_kw):
    transport = InMemoryTransport()
    node = FakeNode(**node_kw)
    return Team(transport, node, RUN, policy, hold_steps), node, transport


def token(i, incarnation="first"):
    """The key of agent i's liveliness token, of one process (`incarnation`)."""
    return keys.liveliness_key(RUN, i, incarnation)


def test_a_vanished_token_is_a_death_named_with_the_step():
    t, node, _ = team()
    for i in node.ids:
        t.on_liveliness(token(i), True)
    node.k = 42
    t.on_liveliness(token(2), False)
    assert t.faults() == [(2, "agent 2 died at step 42 (its liveliness token vanished)")]
    assert t.faults() == []  # reported once


def test_a_token_never_seen_alive_or_the_servers_is_no_death():
    t, _, _ = team()
    t.on_liveliness(token(3), False)
    t.on_liveliness(token(SERVER_ID), False)
    assert t.faults() == []


def test_a_fault_report_names_agent_step_and_error_and_a_forged_one_is_ignored():
    t, _, transport = team()
    report = Control(sender=1, step=7, command="fault", reason="RuntimeError: boom")
    forged = Control(sender=2, step=7, command="fault", reason="forged")
    transport.publish(keys.fault_key(RUN, 1), report.encode())
    transport.publish(keys.fault_key(RUN, 1), forged.encode())  # on agent 1's key
    transport.publish(keys.fault_key(RUN, 3), b"junk")
    assert t.faults() == [(1, "agent 1 failed at step 7: RuntimeError: boom")]


def test_one_reason_per_agent_when_its_report_and_its_token_vanishing_come_together():
    t, node, transport = team()
    t.on_liveliness(token(1), True)
    transport.publish(
        keys.fault_key(RUN, 1), Control(sender=1, step=3, command="fault", reason="x").encode()
    )
    t.on_liveliness(token(1), False)
    assert [agent for agent, _ in t.faults()] == [1]


def test_abort_raises_naming_the_agent():
    t, _, _ = team("abort")
    with pytest.raises(AgentLost, match="agent 2 died"):
        t.lose(2, "agent 2 died at step 5")


def test_hold_holds_once_then_the_limit_aborts():
    t, node, _ = team("hold", hold_steps=10, k=100)
    t.lose(2, "agent 2 died at step 100")
    t.lose(2, "agent 2 died again")  # already held: one hold
    assert node.held == {2}
    assert [h.report() for h in t.holds] == [
        {"agent": 2, "from_step": 100, "to_step": None, "reason": "agent 2 died at step 100"}
    ]
    node.k = 110
    t.check_holds()  # 10 held steps: still within the limit
    node.k = 111
    with pytest.raises(AgentLost, match="not back after 10 held steps \\(step 111\\)"):
        t.check_holds()


def test_a_robot_without_a_torque_cannot_be_held():
    t, node, _ = team("hold")
    node.sent.discard(3)
    with pytest.raises(AgentLost, match="it never sent a torque to hold"):
        t.lose(3, "agent 3 died at step 0")


def test_a_held_agent_rejoins_when_alive_and_ready_and_only_then():
    t, node, transport = team("hold", k=50)
    t.on_liveliness(token(2), True)
    t.lose(2, "agent 2 died at step 50")
    t.on_liveliness(token(2), False)
    ready = Ready(sender=2, step=-1).encode()
    transport.publish(keys.ready_key(RUN, 2), ready)
    t.admit_rejoined()  # ready, but its new token is not alive yet
    assert node.held == {2}
    t.on_liveliness(token(2), True)  # the lost process's token again: not a new process
    transport.publish(keys.ready_key(RUN, 2), ready)
    t.admit_rejoined()
    assert node.held == {2}
    node.k = 80
    t.on_liveliness(token(2, "rejoiner"), True)
    transport.publish(keys.ready_key(RUN, 2), ready)
    t.admit_rejoined()
    assert node.held == set()
    assert t.holds[0].to_step == 80
    assert 2 in node.last_heard
    assert t.incarnation[2] == "rejoiner" and t.alive[2]


def test_the_late_lease_of_a_stopped_process_does_not_hold_its_healthy_rejoiner():
    """Agent 2's process is stopped (SIGSTOP: it keeps its token for Zenoh's lease) and held on
    the step deadline; its rejoiner is admitted; then the stopped process's lease lapses (or it
    is killed): that token vanishing is no loss, the rejoiner's is."""
    t, node, transport = team("hold", k=10)
    for i in node.ids:
        t.on_liveliness(token(i), True)
    node.waiting = (2,)
    t.missed_deadline(5.0)  # hung: held, its token still alive
    assert node.held == {2} and not t.alive[2]
    t.on_liveliness(token(2, "rejoiner"), True)
    transport.publish(keys.ready_key(RUN, 2), Ready(sender=2, step=-1).encode())
    node.k = 40
    t.admit_rejoined()
    assert node.held == set() and t.alive[2]
    node.k = 60
    t.on_liveliness(token(2), False)  # the stopped process's lease lapses
    assert t.faults() == [] and t.alive[2]
    t.lose_faulted()
    assert node.held == set() and len(t.holds) == 1
    t.on_liveliness(token(2, "rejoiner"), False)  # the rejoiner itself dies: a loss
    assert t.faults() == [(2, "agent 2 died at step 60 (its liveliness token vanished)")]


def test_another_agents_or_an_unknown_processs_token_vanishing_is_no_loss():
    t, node, _ = team()
    for i in node.ids:
        t.on_liveliness(token(i), True)
    t.on_liveliness(token(3, "duplicate"), True)  # a second process under id 3
    t.on_liveliness(token(3, "duplicate"), False)
    t.on_liveliness(token(1, "never-seen"), False)
    t.on_liveliness("coop/t/@/ready/1", False)  # not a token key
    assert t.faults() == [] and all(t.alive[i] for i in node.ids)


def test_a_bad_ready_is_counted_not_admitted():
    t, node, transport = team("hold")
    transport.publish(keys.ready_key(RUN, 1), b"\x00\x01")
    transport.publish(keys.ready_key(RUN, 1), Ready(sender=3, step=-1).encode())  # forged
    assert t.ready_senders() == set()
    assert sum(node.dropped.values()) == 1


def test_a_missed_deadline_loses_every_agent_the_step_waits_for():
    t, node, _ = team("hold", k=9)
    node.waiting = (1, 3)
    t.missed_deadline(2.0)
    assert node.held == {1, 3}
    assert t.holds[0].reason == "agent 1, 3 did not answer step 9 within the 2 s deadline"


def test_wall_clock_mode_loses_only_the_agent_silent_longest_past_the_deadline(monkeypatch):
    t, node, _ = team("hold", k=4)
    node.waiting = (1, 2)
    monkeypatch.setattr("physics_server.team.time.perf_counter", lambda: 100.0)
    node.last_heard = {1: 99.0, 2: 94.0}  # silent 1 s and 6 s
    assert t.lose_hung(5.0)
    assert node.held == {2}
    node.last_heard = {1: 99.0}
    assert not t.lose_hung(5.0)  # late, not hung


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("drop", 0, 0.0), "--on-agent-loss 'drop' (valid: abort, hold)"),
        (("hold", -1, 0.0), "--hold-steps must be >= 0, got -1"),
        (("abort", 0, -0.5), "--realtime must be >= 0"),
        (("abort", 0, float("nan")), "--realtime must be >= 0"),
    ],
)
def test_bad_policy_options_are_one_line(args, message):
    with pytest.raises(ConfigError, match=message.replace("(", "\\(").replace(")", "\\)")):
        check_policy(*args)


def test_a_heartbeat_marks_a_waiting_agent_alive_and_is_not_a_ready(monkeypatch):
    """Wall-clock mode: agents 2 and 3 both sent their last command at t = 94 s; agent 2 has
    waited since with heartbeats (Ready of its last step), agent 3 is hung: 3 is lost."""
    t, node, transport = team("hold", k=4)
    node.waiting = (2, 3)
    node.last_heard = {2: 94.0, 3: 94.0}
    monkeypatch.setattr("physics_server.team.time.perf_counter", lambda: 99.5)
    transport.publish(keys.ready_key(RUN, 2), Ready(sender=2, step=3).encode())
    monkeypatch.setattr("physics_server.team.time.perf_counter", lambda: 100.0)
    assert t.lose_hung(5.0)
    assert node.held == {3}
    assert t.ready_senders() == set()  # a heartbeat is not a Ready
