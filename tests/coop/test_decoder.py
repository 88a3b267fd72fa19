"""The decoder (coop.wire.messages' decode) against bad payloads: garbage, arbitrary and flipped
bytes, truncated msgpack, another schema version or message type, fields of any other value,
ragged arrays, lengths and arrays that do not fit, NaN and inf, oversized payloads. It rejects
each with a SchemaError naming its reason (one of DROP_REASONS), and decodes every valid message
to itself bit for bit; the largest messages of a 16-robot team fit well within MAX_PAYLOAD.
What the nodes do with what it rejects: test_bad_messages.py."""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from wire_body import fields_of, payload_of

from agents.controller import Agent
from agents.node import AgentNode
from coop.core.errors import SchemaError
from coop.model.regressor import parameter_count
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, agent_config, build_scenario
from coop.wire.messages import (
    DROP_REASONS,
    MAX_PAYLOAD,
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    Command,
    Estimate,
)
from coop.wire.transport import InMemoryTransport

FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
RUN = "t"

finite = st.floats(allow_nan=False, allow_infinity=False)  # the extremes and subnormals too
_WIRE = {
    "int": st.integers(-(2**63), 2**63 - 1),
    "float": finite,
    "str": st.text(max_size=20),
    "bytes": st.binary(max_size=40),
}


def messages(cls) -> st.SearchStrategy:
    """Valid messages of type `cls`: any finite numbers, any sizes."""
    fields = {
        f.name: (
            st.lists(finite, max_size=12).map(np.array) if f.name in cls.ARRAYS else _WIRE[f.type]
        )
        for f in dataclasses.fields(cls)
    }
    return st.fixed_dictionaries(fields).map(lambda values: cls(**values))


def _well_formed(cls, msg) -> None:
    """What a decoded message guarantees: its type, exact wire types, finite float64 arrays."""
    assert type(msg) is cls
    for f in dataclasses.fields(cls):
        value = getattr(msg, f.name)
        if f.name in cls.ARRAYS:
            assert value.dtype == np.float64 and value.ndim == 1
            assert np.isfinite(value).all()
        elif f.type == "float":
            assert type(value) in (float, int) and math.isfinite(value)
        else:
            assert type(value) is {"int": int, "str": str, "bytes": bytes}[f.type]


def _decode(cls, payload):
    """decode(payload): the message (checked well formed), or the SchemaError's reason. Any
    other exception fails the test."""
    try:
        msg = cls.decode(payload)
    except SchemaError as exc:
        assert exc.reason in DROP_REASONS, exc.reason
        assert str(exc)
        return exc.reason
    _well_formed(cls, msg)
    return msg


def _example(cls):
    """A valid message of type `cls` with arrays of 3 entries."""
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in cls.ARRAYS:
            values[f.name] = np.array([1.0, -2.0, 3.5])
        else:
            values[f.name] = {"int": 7, "float": 0.25, "str": "finish", "bytes": b"x"}[f.type]
    return cls(**values)


def _packb(body: object) -> bytes:
    """Any msgpack object as a payload (wire_body.payload_of lays out a message's fields)."""
    return msgpack.packb(body, use_bin_type=True)


each_type = pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)


@each_type
@FUZZ
@given(data=st.data())
def test_a_valid_message_decodes_to_itself_bit_for_bit(cls, data):
    msg = data.draw(messages(cls))
    back = cls.decode(msg.encode())
    for f in dataclasses.fields(cls):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        assert a.tobytes() == b.tobytes() if f.name in cls.ARRAYS else a == b


@each_type
@FUZZ
@given(payload=st.binary(max_size=400))
def test_arbitrary_bytes_decode_or_raise_schema_error(cls, payload):
    _decode(cls, payload)


@each_type
@FUZZ
@given(data=st.data())
def test_a_truncated_payload_is_undecodable(cls, data):
    payload = data.draw(messages(cls)).encode()
    n = data.draw(st.integers(0, len(payload) - 1))
    assert _decode(cls, payload[:n]) == "undecodable"


@each_type
@FUZZ
@given(data=st.data())
def test_flipped_bytes_decode_or_raise_schema_error(cls, data):
    payload = bytearray(data.draw(messages(cls)).encode())
    for _ in range(data.draw(st.integers(1, 4))):
        at = data.draw(st.integers(0, len(payload) - 1))
        payload[at] ^= data.draw(st.integers(1, 255))
    _decode(cls, bytes(payload))


wire_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=24),
    lambda inner: (
        st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3)
    ),
    max_leaves=6,
)


def _acceptable(cls, name: str, value) -> str | None:
    """The reason decode must give for field `name` = `value` (None: it must accept it)."""
    if name in cls.ARRAYS:
        if type(value) is not bytes or len(value) % 8:
            return "field"
        return None if np.isfinite(np.frombuffer(value, "<f8")).all() else "non_finite"
    kind = next(f.type for f in dataclasses.fields(cls) if f.name == name)
    allowed = {"int": (int,), "float": (float, int), "str": (str,), "bytes": (bytes,)}[kind]
    if type(value) not in allowed:  # a bool is not an int
        return "field"
    return "non_finite" if type(value) is float and not math.isfinite(value) else None


@each_type
@FUZZ
@given(data=st.data())
def test_a_field_of_any_other_value_is_accepted_exactly_when_its_schema_allows(cls, data):
    body = fields_of(cls, data.draw(messages(cls)).encode())
    name = data.draw(st.sampled_from([f.name for f in dataclasses.fields(cls)]))
    value = data.draw(wire_values | st.binary(max_size=24).filter(lambda b: len(b) % 8 == 0))
    body[name] = value
    expected = _acceptable(cls, name, value)
    got = _decode(cls, payload_of(cls, body))
    if expected is None:
        assert not isinstance(got, str), got
    else:
        assert got == expected


@each_type
@FUZZ
@given(data=st.data())
def test_nan_or_inf_anywhere_in_an_array_is_non_finite(cls, data):
    if not cls.ARRAYS:
        return
    body = fields_of(cls, data.draw(messages(cls)).encode())
    name = data.draw(st.sampled_from(cls.ARRAYS))
    values = np.frombuffer(body[name], "<f8").copy()
    values = np.append(values, 0.0) if not values.size else values
    values[data.draw(st.integers(0, values.size - 1))] = data.draw(
        st.sampled_from([np.nan, np.inf, -np.inf])
    )
    body[name] = values.tobytes()
    assert _decode(cls, payload_of(cls, body)) == "non_finite"


def test_every_finite_float_is_accepted_and_nan_and_inf_are_not():
    """The finiteness check scans the top byte of each float64 (sign, 7 exponent bits): the
    finite values that share it with NaN and inf (|x| >= 2**1009) must still pass."""
    edge = [
        2.0**1009,
        -(2.0**1009),
        np.nextafter(2.0**1009, 0),
        np.finfo(float).max,
        -np.finfo(float).max,
        5e-324,
        -0.0,
        0.0,
    ]
    x_hat = np.array(edge)
    msg = Estimate(sender=1, step=0, x_hat=x_hat, zeta_hat=x_hat[::-1], zeta_hat_dot=x_hat)
    assert Estimate.decode(msg.encode()).x_hat.tobytes() == x_hat.tobytes()
    for bad in (np.nan, np.inf, -np.inf, -np.nan):
        for at in range(len(edge)):
            x = x_hat.copy()
            x[at] = bad
            forged = Estimate(
                sender=1, step=0, x_hat=np.zeros(3), zeta_hat=x, zeta_hat_dot=np.zeros(2)
            )
            with pytest.raises(SchemaError, match="zeta_hat") as err:
                Estimate.decode(forged.encode())
            assert err.value.reason == "non_finite"


@each_type
def test_each_malformed_payload_names_its_reason(cls):
    msg = _example(cls)
    payload = msg.encode()
    body = fields_of(cls, payload)
    wire = msgpack.unpackb(payload)  # [v, type, <scalars>, lengths, arrays]

    def packed(b: dict) -> bytes:
        return payload_of(cls, b)

    cases = {
        "undecodable": [
            b"",
            b"\xc1",
            _packb(None),
            "a str",
            None,
            memoryview(payload),
            b"\x91" * 5000,
            payload + b"\x00",  # trailing bytes
            _packb(7),
        ],
        "oversized": [packed(dict(body, pad=bytes(MAX_PAYLOAD)))],
        "version": [
            packed(dict(body, v=SCHEMA_VERSION - 1)),
            packed(dict(body, v=True)),
            packed(dict(body, v=float(SCHEMA_VERSION))),
            packed({k: v for k, v in body.items() if k != "v"}),
            _packb([]),
            b"\x93\x01\x02\x03",  # [1, 2, 3]: version 1
            _packb(dict(body, v=SCHEMA_VERSION - 1)),  # the map of versions 1-4
            _packb(dict(body)),  # a map, even of this version's fields
        ],
        "type": [
            packed(dict(body, type="other")),
            packed(dict(body, type=None)),
            _packb([SCHEMA_VERSION]),
        ],
        "field": [
            packed({k: v for k, v in body.items() if k != "step"}),
            packed(dict(body, step=True)),
            packed(dict(body, sender=1.0)),
            packed(dict(body, step="3")),
            packed(dict(body, pad=b"")),  # an element too many
            _packb([*wire[:-2], list(wire[-2]), wire[-1]]),  # lengths not bytes
            _packb([*wire[:-2], wire[-2] + b"\x00", wire[-1]]),  # a partial length
            _packb([*wire[:-1], None]),  # arrays not bytes
        ],
    }
    if cls.ARRAYS:
        name = cls.ARRAYS[0]
        cases["field"] += [
            packed(dict(body, **{name: body[name] + b"\x00"})),
            packed(dict(body, **{name: [1.0, 2.0]})),
            packed({k: v for k, v in body.items() if k != name}),  # an array missing
            _packb([*wire[:-1], wire[-1][:-8]]),  # the arrays shorter than the lengths
            _packb([*wire[:-1], wire[-1] + bytes(8)]),  # longer
            _packb([*wire[:-2], b"\xff" * len(wire[-2]), wire[-1]]),  # lengths far too long
        ]
        cases["non_finite"] = [packed(dict(body, **{name: np.array([1.0, np.nan]).tobytes()}))]
    floats = [f.name for f in dataclasses.fields(cls) if f.type == "float"]
    if floats:
        cases.setdefault("non_finite", []).append(packed(dict(body, **{floats[-1]: math.inf})))
    for reason, payloads in cases.items():
        for bad in payloads:
            with pytest.raises(SchemaError) as err:
                cls.decode(bad)
            assert err.value.reason == reason, (bad[:40], str(err.value))


def _split(total: int, parts: int) -> st.SearchStrategy[list[int]]:
    """Lists of `parts` counts >= 0 that sum to `total`."""
    if parts == 0:
        return st.just([])
    cuts = st.lists(st.integers(0, total), min_size=parts - 1, max_size=parts - 1)
    return cuts.map(lambda c: [b - a for a, b in itertools.pairwise([0, *sorted(c), total])])


@each_type
@FUZZ
@given(data=st.data())
def test_any_lengths_or_arrays_element_is_accepted_exactly_when_they_fit(cls, data):
    """The two elements the v5 layout adds: lengths (one <u4 per array field) and the arrays
    (all float64 entries in one bin). Any split of the entries is a valid message; any other
    value is a "field" error, or "non_finite" for whole float64s that are not all finite."""
    wire = msgpack.unpackb(data.draw(messages(cls)).encode())
    n = len(cls.ARRAYS)
    total = len(wire[-1]) // 8
    lengths = data.draw(
        wire_values
        | st.binary(max_size=4 * n + 4)
        | _split(total, n).map(lambda c: struct.pack(f"<{n}I", *c))
    )
    arrays = data.draw(
        wire_values
        | st.just(wire[-1])
        | st.binary(min_size=8 * total, max_size=8 * total)
        | st.binary(max_size=8 * total + 16)
    )
    counts = (
        struct.unpack(f"<{n}I", lengths)
        if type(lengths) is bytes and len(lengths) == 4 * n
        else None
    )
    if type(arrays) is not bytes or counts is None or 8 * sum(counts) != len(arrays):
        expected = "field"
    elif not np.isfinite(np.frombuffer(arrays, "<f8")).all():
        expected = "non_finite"
    else:
        expected = None
    got = _decode(cls, _packb([*wire[:-2], lengths, arrays]))
    if expected is None:
        assert not isinstance(got, str), got
        start = 0
        for name, count in zip(cls.ARRAYS, counts, strict=True):
            assert getattr(got, name).tobytes() == arrays[8 * start : 8 * (start + count)]
            start += count
    else:
        assert got == expected


def test_the_largest_messages_of_a_16_robot_team_fit_with_room_to_spare():
    scenario = build_scenario(
        ScenarioOptions(scenario="case2", seconds=0.01, topology=str(TOPOLOGY_DIR / "ring16.yaml"))
    )
    node = AgentNode(Agent(agent_config(scenario, 1)), InMemoryTransport(), RUN)
    final = node.final()
    n, m = scenario.n * 6, scenario.J_sigma.shape[0]
    command = Command(
        sender=1,
        step=10**6,
        tau=np.zeros(9),
        x_hat=np.zeros(n),
        zeta_hat=np.zeros(m),
        h_int_hat=np.zeros(6),
        u_f=np.zeros(6),
        pi_hat=np.zeros(parameter_count(9)),  # the Panda's, the larger robot
        q_hat=np.zeros(9),
        next_x_hat=np.zeros(n),
        next_zeta_hat=np.zeros(m),
        next_zeta_hat_dot=np.zeros(m),
        kappa=0.0,
        s_norm=0.0,
        estimate_step=np.zeros(15),
        estimate_dropped=np.zeros(15),
    )
    for msg in (final, command):
        assert 4 * len(msg.encode()) < MAX_PAYLOAD
