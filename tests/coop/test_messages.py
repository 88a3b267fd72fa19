"""One contract test over every message type, and the key expressions."""

import dataclasses

import msgpack
import numpy as np
import pytest

from coop.core.errors import ConfigError, SchemaError
from coop.wire import keys
from coop.wire.messages import MESSAGE_TYPES, SCHEMA_VERSION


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
    body = msgpack.unpackb(payload)
    assert body["v"] == SCHEMA_VERSION and body["type"] == cls.TYPE
    assert "sender" in body and "step" in body
    # a different schema version, a different type, a missing field, garbage: SchemaError
    for bad in (
        dict(body, v=SCHEMA_VERSION + 1),
        dict(body, type="nope"),
        {k: v for k, v in body.items() if k != "step"},
    ):
        with pytest.raises(SchemaError):
            cls.decode(msgpack.packb(bad))
    with pytest.raises(SchemaError):
        cls.decode(b"\xc1\xff garbage")
    with pytest.raises(SchemaError):
        cls.decode(payload[: len(payload) // 2])


def test_message_types_are_distinct():
    assert len({c.TYPE for c in MESSAGE_TYPES}) == len(MESSAGE_TYPES)


def test_keys_name_each_agent_and_keep_the_control_plane_apart():
    run = "r1"
    per_agent = [
        f(run, i)
        for f in (keys.sensing_key, keys.command_key, keys.estimate_key, keys.final_key)
        for i in (1, 2, 3)
    ]
    assert len(set(per_agent)) == len(per_agent)
    assert all("*" not in k and k.startswith("coop/r1/agent/") for k in per_agent)
    control = [keys.ready_key(run, 1), keys.control_key(run), keys.liveliness_key(run, 1)]
    assert all(k.startswith("coop/r1/@/") for k in control)
    with pytest.raises(ConfigError):
        keys.sensing_key("a/b", 1)
