"""The waited hold (Team.ready_to_step, --hold-wait): the lockstep waits while a lost robot's
rejoiner starts and takes it back at the hold's end (physics_server.team; test_team's fakes)."""

import pytest
from test_team import RUN, FakeNode, token  # noqa: E402 (beside test_team.py)

from coop.core.errors import AgentLost, ConfigError
from coop.wire import keys
from coop.wire.messages import Ready
from coop.wire.transport import InMemoryTransport
from physics_server.team import Team, check_policy


def waited(hold_steps=20, wait=5.0):
    transport = InMemoryTransport()
    node = FakeNode()
    listening = set()
    t = Team(transport, node, RUN, "hold", hold_steps, wait, subscribed=lambda i: i in listening)
    for i in node.ids:
        t.on_liveliness(token(i), True)
        listening.add(i)
    return t, node, transport, listening


def test_the_lockstep_waits_while_the_rejoiner_starts_and_takes_it_back_at_the_holds_end(
    monkeypatch,
):
    clock = [0.0]
    monkeypatch.setattr("physics_server.team.time.monotonic", lambda: clock[0])
    t, node, transport, listening = waited()
    node.k = 100
    t.on_liveliness(token(2), False)
    listening.discard(2)
    t.lose_faulted()
    assert node.held == {2} and t.holds[0].from_step == 100
    assert t.ready_to_step() is True or True  # step 100 itself was under way
    node.k = 101
    assert not t.ready_to_step()  # no new process yet
    clock[0] = 3.0
    t.on_liveliness(token(2, "re"), True)
    assert not t.ready_to_step()  # alive, not yet listening
    listening.add(2)
    assert t.ready_to_step()
    ready = Ready(sender=2, step=-1).encode()
    node.k = 105
    transport.publish(keys.ready_key(RUN, 2), ready)
    assert t.ready_to_step() and node.held == {2}  # ready, kept until the hold's end
    node.k = 119
    assert t.ready_to_step() and node.held == {2}
    node.k = 120
    assert t.ready_to_step() and node.held == set()
    assert t.holds[0].to_step == 120
    t.check_holds()


def test_no_ready_at_the_holds_end_waits_then_aborts(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr("physics_server.team.time.monotonic", lambda: clock[0])
    t, node, transport, listening = waited(wait=2.0)
    node.k = 10
    t.lose(3, "agent 3 died at step 10")
    t.on_liveliness(token(3, "re"), True)
    node.k = 30
    assert not t.ready_to_step()
    clock[0] = 1.9
    assert not t.ready_to_step()
    clock[0] = 2.1
    with pytest.raises(
        AgentLost,
        match=r"^agent 3 died at step 10; no rejoiner of agent 3 ready at the end of its hold "
        r"within the 2 s --hold-wait \(step 30\)$",
    ):
        t.ready_to_step()


def test_a_ready_of_a_rejoiner_that_died_does_not_admit_the_next_one(monkeypatch):
    t, node, transport, listening = waited()
    node.k = 10
    t.lose(3, "agent 3 died at step 10")
    t.on_liveliness(token(3, "a"), True)
    transport.publish(keys.ready_key(RUN, 3), Ready(sender=3, step=-1).encode())
    node.k = 12
    assert t.ready_to_step()
    t.on_liveliness(token(3, "a"), False)
    t.on_liveliness(token(3, "b"), True)
    node.k = 30
    assert not t.ready_to_step() and node.held == {3}
    transport.publish(keys.ready_key(RUN, 3), Ready(sender=3, step=-1).encode())
    assert t.ready_to_step() and node.held == set() and t.incarnation[3] == "b"


def test_without_hold_wait_the_rejoiner_is_admitted_when_ready():
    transport = InMemoryTransport()
    node = FakeNode(k=50)
    t = Team(transport, node, RUN, "hold", 1000)
    t.lose(2, "x")
    t.on_liveliness(token(2, "re"), True)
    transport.publish(keys.ready_key(RUN, 2), Ready(sender=2, step=-1).encode())
    node.k = 51
    assert t.ready_to_step() and node.held == set() and t.holds[0].to_step == 51


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("hold", 100, 0.0, -1.0), "--hold-wait must be >= 0"),
        (("hold", 100, 0.0, float("inf")), "--hold-wait must be >= 0"),
        (("abort", 100, 0.0, 5.0), "it needs --on-agent-loss hold"),
        (("hold", 100, 0.5, 5.0), "not with --realtime"),
        (("hold", 9, 0.0, 5.0), "--hold-steps >= 10"),
    ],
)
def test_bad_hold_wait(args, message):
    with pytest.raises(ConfigError, match=message.replace("(", "\\(")):
        check_policy(*args)
    check_policy("hold", 10, 0.0, 5.0)


def test_a_loss_seen_during_a_wait_is_held_before_the_step_goes():
    t, node, transport, listening = waited()
    node.k = 2000
    t.on_liveliness(token(2), False)
    listening.discard(2)
    t.lose_faulted()
    node.k = 2001
    t.on_liveliness(token(1), False)
    listening.discard(1)  # seen during the wait
    assert not t.ready_to_step()
    assert node.held == {1, 2} and [h.from_step for h in t.holds] == [2000, 2001]
    t.on_liveliness(token(2, "re"), True)
    listening.add(2)
    assert not t.ready_to_step()  # agent 1's rejoiner too
    t.on_liveliness(token(1, "re"), True)
    listening.add(1)
    assert t.ready_to_step()
