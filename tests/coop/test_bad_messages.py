"""Bad messages in the nodes: a recorded clean run, replayed into a fresh agent and a fresh
server with junk mixed into the valid stream (garbage, truncated msgpack, another schema version,
wrong field types, wrong array sizes, NaN and inf, steps from the past or the far future,
oversized payloads, forged senders). They drop and count it (per reason) and compute exactly
what they compute without it; the counts reach the run summary. The decoder's own rejection of
each kind of payload: test_decoder.py."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from wire_body import BY_TYPE, fields_of, payload_of, with_fields

from agents.controller import Agent
from agents.node import AgentNode
from coop.run.inprocess import run_inprocess
from coop.scenario.scenarios import ScenarioOptions, agent_config, build_scenario
from coop.wire import keys
from coop.wire.impairment_config import ImpairmentConfig
from coop.wire.messages import (
    DROP_REASONS,
    MAX_PAYLOAD,
    SCHEMA_VERSION,
    Command,
    Estimate,
    Final,
    Sensing,
)
from coop.wire.transport import InMemoryTransport
from physics_server.node import ServerNode
from physics_server.summary import finish_summary

RUN = "t"
CYCLES = 12  # lockstep steps of the recorded run
AGENT = 1  # the agent fed junk (ring4: neighbours 2 and 4)


# ---- a recorded clean run, replayed into fresh nodes with junk ---------------------------------
IMPAIRMENTS = ImpairmentConfig.model_validate(
    {"default": {"delay_steps": {"dist": "uniform", "low": 0, "high": 3}, "loss": 0.2}}
)


@dataclasses.dataclass
class Recording:
    scenario: object
    agent_in: list  # per step: the (key, payload) agent AGENT reads before it steps
    agent_out: list  # per step: the payloads it publishes (its command)
    priors: dict  # neighbour -> its Estimate(-1) payload
    server_in: list  # per step: the (key, payload) of the commands
    server_out: list  # per step: the sensing payloads the server publishes
    server_state: bytes


def _taps(transport, keys_):
    return [(key, transport.subscribe(key)) for key in keys_]


def _drain(taps):
    return [(key, p) for key, inbox in taps for p in inbox.drain()]


@pytest.fixture(scope="module")
def recording() -> Recording:
    opts = ScenarioOptions(scenario="case2", seconds=CYCLES * 1e-3, impairments=IMPAIRMENTS, seed=5)
    scenario = build_scenario(opts)
    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, RUN)
    nodes = {
        i: AgentNode(Agent(agent_config(scenario, i)), transport, RUN, IMPAIRMENTS, 5)
        for i in server.ids
    }
    agent_in_taps = _taps(
        transport,
        [keys.sensing_key(RUN, AGENT)] + [keys.step_key(RUN, j) for j in nodes[AGENT].neighbours],
    )
    command_taps = _taps(transport, [keys.step_key(RUN, i) for i in server.ids])
    sensing_taps = _taps(transport, [keys.sensing_key(RUN, i) for i in server.ids])
    for node in nodes.values():
        node.announce()
    agent_out_taps = _taps(transport, [keys.step_key(RUN, AGENT)])
    rec = Recording(scenario, [], [], {}, [], [], b"")
    for _ in range(CYCLES):
        server.publish_sensing()
        rec.server_out.append(_drain(sensing_taps))
        rec.agent_in.append(_drain(agent_in_taps))
        for i in server.ids:  # AGENT (1) first: it reads what the others sent at k - 1
            assert nodes[i].poll() == 1
        rec.agent_out.append(_drain(agent_out_taps))
        # the commands (the step keys carry the priors too, for the neighbours)
        rec.server_in.append([kp for kp in _drain(command_taps) if _cls(kp[1]) is Command])
        assert server.try_advance()
    rec.priors = {int(key.split("/")[-2]): p for key, p in rec.agent_in[0] if key.endswith("step")}
    rec.server_state = server.core.state_bytes()
    assert not any(n.dropped for n in nodes.values()) and not server.dropped
    return rec


def _cls(payload: bytes):
    return BY_TYPE[msgpack.unpackb(payload)[1]]


def _body(payload: bytes) -> dict:
    """The fields of a valid payload by name (wire_body)."""
    return fields_of(_cls(payload), payload)


def _with(payload: bytes, **changes) -> bytes:
    return with_fields(payload, **changes)


def _without(payload: bytes, name: str) -> bytes:
    return payload_of(_cls(payload), {n: v for n, v in _body(payload).items() if n != name})


def _with_array(payload: bytes, name: str, change) -> bytes:
    body = _body(payload)
    body[name] = change(np.frombuffer(body[name], "<f8").copy()).tobytes()
    return payload_of(_cls(payload), body)


def _set(index: int, value: float):
    def change(a):
        a[index] = value
        return a

    return change


# Junk on a neighbour's step key, made from the estimate agent AGENT uses at this step (its
# priors at step 0, an Estimate; its Command of the step before after, whose next_* fields the
# agent uses): kind -> (payload, step k) -> (junk, the reason it must be counted under, None:
# not counted).
def _estimate_junk(kind: str, valid: bytes, k: int, prior: bytes) -> tuple[bytes, str | None]:
    def used(name: str) -> str:  # the field that carries the estimate's `name`
        return name if _cls(valid) is Estimate else f"next_{name}"

    return {
        "garbage": lambda: (b"\xc1" + valid[1:], "undecodable"),
        "truncated": lambda: (valid[: len(valid) // 2], "undecodable"),
        "oversized": lambda: (_with(valid, pad=bytes(MAX_PAYLOAD)), "oversized"),
        "version": lambda: (_with(valid, v=SCHEMA_VERSION - 1), "version"),
        "type": lambda: (_with(valid, type="sensing"), "type"),
        "missing": lambda: (
            _without(valid, "zeta_hat"),
            "field",
        ),
        "bool_step": lambda: (_with(valid, step=True), "field"),
        "ragged": lambda: (_with(valid, x_hat=_body(valid)["x_hat"][:-3]), "field"),
        "nan": lambda: (_with_array(valid, used("x_hat"), _set(0, np.nan)), "non_finite"),
        "inf": lambda: (_with_array(valid, used("zeta_hat_dot"), _set(-1, -np.inf)), "non_finite"),
        "size": lambda: (_with_array(valid, used("x_hat"), lambda a: np.append(a, 1.0)), "size"),
        "short": lambda: (_with_array(valid, used("zeta_hat"), lambda a: a[:-6]), "size"),
        "sender": lambda: (_with(valid, sender=3), "sender"),  # 3 is no neighbour of 1
        "old": lambda: (_with(valid, step=-7), "stale"),
        "future": lambda: (_with(valid, step=k + 1), "future"),
        "far_future": lambda: (_with(valid, step=2**62), "future"),
        "prior_copy": lambda: (prior, None),  # the priors are re-sent until the run starts
    }[kind]()


ESTIMATE_JUNK = (
    "garbage",
    "truncated",
    "oversized",
    "version",
    "type",
    "missing",
    "bool_step",
    "ragged",
    "nan",
    "inf",
    "size",
    "short",
    "sender",
    "old",
    "future",
    "far_future",
    "prior_copy",
)


def _sensing_junk(kind: str, valid: bytes, k: int) -> tuple[bytes, str]:
    return {
        "s_sender": lambda: (_with(valid, sender=AGENT), "sender"),
        "s_old": lambda: (_with(valid, step=k - 1), "stale"),
        "s_future": lambda: (_with(valid, step=k + 2), "future"),
        "s_size": lambda: (_with_array(valid, "q", lambda a: a[:-1]), "size"),
        "s_nan": lambda: (_with_array(valid, "wrench", _set(2, np.nan)), "non_finite"),
        "s_garbage": lambda: (valid[:-1], "undecodable"),
    }[kind]()


SENSING_JUNK = ("s_sender", "s_old", "s_future", "s_size", "s_nan", "s_garbage")


def _replay_agent(rec: Recording, plan) -> tuple[AgentNode, Counter]:
    """Replay the recorded inputs of AGENT into a fresh node, with the junk of `plan`:
    (step, kind, which neighbour, before the valid stream?) or (step, raw bytes, key index,
    before?); assert it publishes exactly what the recorded node did. Returns the node and
    the drops expected per reason ("?": raw bytes, any reason)."""
    transport = InMemoryTransport()
    node = AgentNode(Agent(agent_config(rec.scenario, AGENT)), transport, RUN, IMPAIRMENTS, 5)
    node.announce()
    out = _taps(transport, [keys.step_key(RUN, AGENT)])
    expected: Counter = Counter()
    for k in range(CYCLES):
        valid = rec.agent_in[k]
        before, after = [], []
        for step, kind, which, first in plan:
            if step != k:
                continue
            if isinstance(kind, bytes):  # raw bytes on one of the keys the agent reads
                key = valid[which % len(valid)][0]
                junk, reason = kind, "?"
            elif kind in SENSING_JUNK:
                key, payload = next(kp for kp in valid if kp[0].endswith("sensing"))
                junk, reason = _sensing_junk(kind, payload, k)
            else:
                j = node.neighbours[which % len(node.neighbours)]
                key = keys.step_key(RUN, j)
                payload = next(p for kk, p in valid if kk == key)
                junk, reason = _estimate_junk(kind, payload, k, rec.priors[j])
            (before if first else after).append((key, junk))
            if reason is not None:
                expected[reason] += 1
        for key, payload in before + valid + after:
            transport.publish(key, payload)
        if k > 0:  # a copy of a valid estimate already received: after the original
            transport.publish(*next(kp for kp in valid if kp[0].endswith("step")))
            expected["stale"] += 1
        assert node.poll() == 1
        assert _drain(out) == rec.agent_out[k], f"step {k}: the output changed"
    return node, expected


def _assert_counted(dropped: Counter, expected: Counter) -> None:
    anything = expected.pop("?", 0)
    assert sum(dropped.values()) == sum(expected.values()) + anything
    assert set(dropped) <= set(DROP_REASONS)
    if not anything:
        assert dropped == expected


def test_an_agent_fed_every_kind_of_junk_at_every_step_computes_exactly_the_same(recording):
    plan = [
        (k, kind, which, first)
        for k in range(CYCLES)
        for kind in ESTIMATE_JUNK + SENSING_JUNK
        for which in (0, 1)
        for first in (True, False)
    ]
    node, expected = _replay_agent(recording, plan)
    _assert_counted(node.dropped, expected)
    assert set(node.dropped) == set(DROP_REASONS)  # every reason is exercised


junk_plans = st.lists(
    st.tuples(
        st.integers(0, CYCLES - 1),
        st.sampled_from(ESTIMATE_JUNK + SENSING_JUNK) | st.binary(max_size=64),
        st.integers(0, 2),
        st.booleans(),
    ),
    max_size=25,
)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(plan=junk_plans)
def test_an_agent_fed_random_junk_computes_exactly_the_same_and_counts_it(recording, plan):
    node, expected = _replay_agent(recording, plan)
    _assert_counted(node.dropped, expected)


def test_an_agent_never_hears_a_non_neighbour_and_counts_a_forged_sender(recording):
    transport = InMemoryTransport()
    node = AgentNode(Agent(agent_config(recording.scenario, AGENT)), transport, RUN)
    valid_2 = recording.priors[2]
    # a well-formed estimate of agent 3, not a neighbour of 1, on 3's own key: not subscribed
    transport.publish(keys.step_key(RUN, 3), _with(valid_2, sender=3))
    assert not node.has_priors() and not node.dropped
    # the same on neighbour 2's key, claiming to be 3: counted, never offered to the link
    transport.publish(keys.step_key(RUN, 2), _with(valid_2, sender=3))
    assert not node.has_priors() and node.dropped == {"sender": 1}
    assert not node.links[2].ready(0)


def _replay_server(rec: Recording, junk_for) -> ServerNode:
    """Replay the recorded commands into a fresh server, `junk_for(k, key, valid command)`
    giving the (payloads before, payloads after) to publish on that key; assert it publishes
    the recorded sensing and ends in the recorded state."""
    transport = InMemoryTransport()
    server = ServerNode(rec.scenario, transport, RUN)
    sensing = _taps(transport, [keys.sensing_key(RUN, i) for i in server.ids])
    for k in range(CYCLES):
        server.publish_sensing()
        assert _drain(sensing) == rec.server_out[k], f"step {k}: the sensing changed"
        for key, payload in rec.server_in[k]:
            before, after = junk_for(k, key, payload)
            for p in [*before, payload, *after]:
                transport.publish(key, p)
        assert server.try_advance()
    assert server.core.state_bytes() == rec.server_state
    return server


def _command_junk(k: int, valid: bytes) -> dict[str, list[bytes]]:
    """Junk on a robot's command key, from its valid Command(k), by the reason it must get."""
    return {
        "undecodable": [b"", valid[:-2], b"\xc1" * 8],
        "oversized": [_with(valid, pad=bytes(MAX_PAYLOAD))],
        "version": [_with(valid, v=SCHEMA_VERSION + 1)],
        "type": [_with(valid, type="estimate")],
        "field": [
            _with(valid, sender=False),
            _with(valid, kappa="0"),
            _without(valid, "tau"),
        ],
        "non_finite": [
            _with_array(valid, "tau", _set(0, np.nan)),
            _with(valid, kappa=math.inf),
            _with_array(valid, "x_hat", _set(-1, np.inf)),
        ],
        "size": [
            _with_array(valid, "tau", lambda a: a[:-1]),
            _with_array(valid, "estimate_step", lambda a: np.append(a, 0.0)),
            _with_array(valid, "x_hat", lambda a: np.append(a, 0.0)),
        ],
        "sender": [_with(valid, sender=_body(valid)["sender"] % 4 + 1)],
        "stale": [_with(valid, step=k - 1), _with(valid, step=-(2**62))],
        "future": [_with(valid, step=k + 1), _with(valid, step=2**63 - 1)],
    }


def test_a_server_fed_junk_commands_steps_exactly_the_same_and_counts_them(recording):
    expected: Counter = Counter()

    def junk_for(k, key, valid):
        junk = _command_junk(k, valid)
        for reason, payloads in junk.items():
            expected[reason] += len(payloads)
        expected["stale"] += 1  # the copy
        return [p for ps in junk.values() for p in ps], [valid]  # a copy after the original

    server = _replay_server(recording, junk_for)
    assert server.dropped == expected
    assert set(server.dropped) == set(DROP_REASONS)


@settings(max_examples=10, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(junk=st.lists(st.binary(max_size=64), max_size=6))
def test_a_server_fed_random_bytes_steps_exactly_the_same(recording, junk):
    server = _replay_server(recording, lambda k, key, valid: (junk, junk))
    assert sum(server.dropped.values()) == 2 * len(junk) * CYCLES * recording.scenario.n


# ---- the counts in the run summary -------------------------------------------------------------
def test_a_clean_run_reports_no_drops_for_every_reason():
    s = run_inprocess(build_scenario(ScenarioOptions(scenario="case2", seconds=0.005))).summary
    assert s["messages_dropped_invalid"] == 0 and s["messages_dropped_nonneighbour"] == 0
    assert s["messages_dropped_by_reason"] == {r: 0 for r in DROP_REASONS}


def test_the_agents_drops_reach_the_summary_through_their_final(recording):
    """The in-process summary (the nodes' Final objects) and the distributed one (the Finals
    decoded from the wire) agree, and add the server's drops to every agent's."""
    scenario = recording.scenario
    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, RUN)
    nodes = {
        i: AgentNode(Agent(agent_config(scenario, i)), transport, RUN, IMPAIRMENTS, 5)
        for i in server.ids
    }
    for node in nodes.values():
        node.announce()
    transport.publish(keys.step_key(RUN, 2), b"junk")  # agents 1 and 3 hear 2, the server too
    # priors: only the neighbours read them (1 and 3)
    transport.publish(keys.step_key(RUN, 4), _with(recording.priors[4], sender=2))
    transport.publish(keys.step_key(RUN, 3), b"\x80")  # a map, no schema version: 2, 4, server
    for _ in range(3):
        server.publish_sensing()
        for node in nodes.values():
            node.poll()
        assert server.try_advance()
    finals = {i: n.final() for i, n in nodes.items()}
    inprocess = finish_summary(server, 1.0, finals)
    wire = {i: server.usable_final(i, f.encode()) for i, f in finals.items()}
    distributed = finish_summary(server, 1.0, wire)
    assert distributed == inprocess
    assert inprocess["messages_dropped_by_reason"] == dict(
        {r: 0 for r in DROP_REASONS}, undecodable=3, sender=2, version=3
    )
    assert inprocess["messages_dropped_invalid"] == 8
    assert inprocess["messages_dropped_nonneighbour"] == 2


def test_a_bad_final_is_dropped_and_counted(recording):
    server = ServerNode(recording.scenario, InMemoryTransport(), RUN)
    good = Final(
        sender=1, step=3, state=b"s", step_us_median=1.0, step_us_p99=2.0, link_stats=np.zeros(12)
    )
    assert server.usable_final(1, good.encode()) is not None
    bad = {
        "sender": dataclasses.replace(good, sender=2),
        "size": dataclasses.replace(good, link_stats=np.zeros(6)),
    }
    for msg in bad.values():
        assert server.usable_final(1, msg.encode()) is None
    assert server.usable_final(1, dataclasses.replace(good, dropped=np.zeros(3)).encode()) is None
    assert server.usable_final(1, b"\xc1") is None
    assert server.dropped == {"sender": 1, "size": 2, "undecodable": 1}


def test_decoded_messages_are_read_only(recording):
    key, payload = next(kp for kp in recording.agent_in[1] if kp[0].endswith("step"))
    msg = Command.decode(payload)
    with pytest.raises(ValueError):
        msg.next_x_hat[0] = 1.0
    sensing = Sensing.decode(next(p for k, p in recording.agent_in[1] if k.endswith("sensing")))
    assert not sensing.q.flags.writeable
