"""One contract test over every message type, and the key expressions."""

import dataclasses

import msgpack
import numpy as np
import pytest
from wire_body import fields_of, payload_of

from coop.core.errors import ConfigError, SchemaError
from coop.wire import keys
from coop.wire.messages import MESSAGE_TYPES, SCHEMA_VERSION, Sensing, size_check


def _example(cls, rng):
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in cls.ARRAYS:
            values[f.name] = rng.normal(size=int(rng.integers(1, 30)))
        elif f.type == "int":
            values[f.name] = int(rng.integers(-1, 10_000))
        elif f.type == "float":
            values[f.name] = float(rng.normal())
        elif f.type == "str":
            values[f.name] = "finish"
        elif f.type == "bytes":
            values[f.name] = rng.bytes(40)
        else:
            raise AssertionError(f"{cls.__name__}.{f.name}: no example for {f.type}")
    return cls(**values)


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.__name__)
def test_message_contract(cls):
    rng = np.random.default_rng(0)
    msg = _example(cls, rng)
    payload = msg.encode()
    back = cls.decode(payload)
    for f in dataclasses.fields(cls):
        a, b = getattr(msg, f.name), getattr(back, f.name)
        if f.name in cls.ARRAYS:
            assert a.tobytes() == b.tobytes()  # bit-exact float64
        else:
            assert a == b
    wire = msgpack.unpackb(payload)
    assert type(wire) is list and wire[:2] == [SCHEMA_VERSION, cls.TYPE]
    body = fields_of(cls, payload)
    assert body["sender"] == msg.sender and body["step"] == msg.step
    assert payload_of(cls, body) == payload  # the test layout is the encoder's
    # a different schema version, a different type, a missing field, garbage: SchemaError
    for bad in (
        dict(body, v=SCHEMA_VERSION + 1),
        dict(body, type="nope"),
        {k: v for k, v in body.items() if k != "step"},
    ):
        with pytest.raises(SchemaError):
            cls.decode(payload_of(cls, bad))
    with pytest.raises(SchemaError):
        cls.decode(b"\xc1\xff garbage")
    with pytest.raises(SchemaError):
        cls.decode(payload[: len(payload) // 2])


def test_every_payload_of_a_type_begins_with_the_same_bytes():
    """The decoder's fast path: what the encoder writes starts with the canonical header."""
    rng = np.random.default_rng(1)
    for cls in MESSAGE_TYPES:
        heads = {_example(cls, rng).encode()[:12] for _ in range(5)}
        header = msgpack.packb([SCHEMA_VERSION, cls.TYPE])[1:]
        assert {h[1 : 1 + len(header)] for h in heads} == {header}


def test_message_types_are_distinct():
    assert len({c.TYPE for c in MESSAGE_TYPES}) == len(MESSAGE_TYPES)


def test_keys_name_each_agent_and_keep_the_control_plane_apart():
    run = "r1"
    per_agent = [
        f(run, i) for f in (keys.sensing_key, keys.step_key, keys.final_key) for i in (1, 2, 3)
    ]
    assert len(set(per_agent)) == len(per_agent)
    assert all("*" not in k and k.startswith("coop/r1/agent/") for k in per_agent)
    control = [keys.ready_key(run, 1), keys.control_key(run), keys.liveliness_key(run, 1)]
    assert all(k.startswith("coop/r1/@/") for k in control)
    with pytest.raises(ConfigError):
        keys.sensing_key("a/b", 1)


def test_a_message_class_defined_anywhere_gets_its_codec_at_first_use():
    """The compiled codec (coop.wire.messages._codec_source) of a class with one array, a
    float, a str and a bytes field: it round-trips and rejects as the module's classes do."""
    from dataclasses import dataclass
    from typing import ClassVar

    from coop.wire.messages import _codec_source, _Message

    @dataclass(frozen=True)
    class Probe(_Message):
        TYPE: ClassVar[str] = "probe"
        ARRAYS: ClassVar[tuple[str, ...]] = ("a",)
        sender: int
        step: int
        a: np.ndarray
        x: float
        label: str
        blob: bytes

    assert "def encode(self)" in _codec_source(Probe)
    msg = Probe(sender=3, step=-1, a=np.array([1.5, -0.0]), x=2.0, label="l", blob=b"\x00")
    payload = msg.encode()
    assert msgpack.unpackb(payload)[:2] == [SCHEMA_VERSION, "probe"]
    back = Probe.decode(payload)
    assert back.a.tobytes() == msg.a.tobytes() and (back.x, back.label, back.blob) == (
        2.0,
        "l",
        b"\x00",
    )
    body = fields_of(Probe, payload)
    for bad, reason in (
        (dict(body, x=float("nan")), "non_finite"),
        (dict(body, x=True), "field"),
        (dict(body, a=np.array([np.inf]).tobytes()), "non_finite"),
        (dict(body, a=b"\x00" * 7), "field"),
        (dict(body, type="estimate"), "type"),
    ):
        with pytest.raises(SchemaError) as err:
            Probe.decode(payload_of(Probe, bad))
        assert err.value.reason == reason
    assert Probe.decode(payload_of(Probe, dict(body, x=2))).x == 2  # an int for a float


def test_a_receivers_size_check_names_the_first_field_of_another_size():
    from coop.core.errors import SchemaError

    check = size_check(Sensing, {"q": 8, "q_dot": 8, "wrench": 6})
    good = Sensing(sender=0, step=3, q=np.zeros(8), q_dot=np.zeros(8), wrench=np.zeros(6))
    check(Sensing.decode(good.encode()))  # nothing to say
    bad = Sensing(sender=0, step=3, q=np.zeros(8), q_dot=np.zeros(7), wrench=np.zeros(5))
    with pytest.raises(SchemaError, match="field 'q_dot' has 7 entries, expected 8") as exc:
        check(Sensing.decode(bad.encode()))
    assert exc.value.reason == "size"
    with pytest.raises(TypeError, match="no array field tau"):
        size_check(Sensing, {"tau": 8})


@pytest.mark.parametrize("cls", MESSAGE_TYPES)
def test_encode_fields_writes_the_encoders_bytes_without_a_message(cls):
    rng = np.random.default_rng(7)
    for _ in range(20):
        msg = _example(cls, rng)
        values = {f.name: getattr(msg, f.name) for f in dataclasses.fields(cls)}
        assert cls.encode_fields(**values) == msg.encode()
    defaults = {  # the optional fields left out: their defaults, as the dataclass has them
        f.name: getattr(msg, f.name)
        for f in dataclasses.fields(cls)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    }
    assert cls.encode_fields(**defaults) == cls(**defaults).encode()
