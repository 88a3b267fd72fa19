"""The wire layout of coop.wire.messages (schema version 5) as a map of field name to wire
value, for tests that forge payloads field by field: `fields_of` reads a payload into one,
`payload_of` packs one back, element by element as the module docstring lays them out.

The map has "v", "type", every scalar field, then every array field as its raw float64 bytes,
in wire order; packing it writes [v, type, <scalars>, lengths, arrays] with the lengths counted
from the array bytes (len // 8 each) and the arrays joined. So a map that lacks a field packs to
an array without that element (a scalar) or without that length and those bytes (an array);
an array of bytes that are not whole float64s packs to lengths that do not fit the arrays; an
array field that is not bytes stands in for the whole arrays element; keys that are no field
(e.g. "pad") are appended after the arrays.
"""

from __future__ import annotations

import dataclasses
import struct

import msgpack

from coop.wire.messages import MESSAGE_TYPES

BY_TYPE = {cls.TYPE: cls for cls in MESSAGE_TYPES}


def scalar_names(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.name not in cls.ARRAYS]


def fields_of(cls, payload: bytes) -> dict:
    """{"v", "type", each scalar field, each array field (bytes)} of a v5 payload of `cls`."""
    body = msgpack.unpackb(payload)
    names = scalar_names(cls)
    assert type(body) is list and len(body) == 2 + len(names) + 2, body
    v, kind, *scalars, lengths, blob = body
    out = {"v": v, "type": kind, **dict(zip(names, scalars, strict=True))}
    start = 0
    for name, n in zip(cls.ARRAYS, struct.unpack(f"<{len(cls.ARRAYS)}I", lengths), strict=True):
        out[name] = blob[8 * start : 8 * (start + n)]
        start += n
    return out


def payload_of(cls, fields: dict) -> bytes:
    """The payload of the map `fields` laid out as `cls`'s wire array (module docstring)."""
    names = ["v", "type", *scalar_names(cls)]
    arrays = [fields[n] for n in cls.ARRAYS if n in fields]
    if all(type(a) is bytes for a in arrays):
        lengths = struct.pack(f"<{len(arrays)}I", *[len(a) // 8 for a in arrays])
        blob = b"".join(arrays)
    else:
        lengths = struct.pack(f"<{len(arrays)}I", *[0] * len(arrays))
        blob = next(a for a in arrays if type(a) is not bytes)
    extra = [v for n, v in fields.items() if n not in names and n not in cls.ARRAYS]
    body = [fields[n] for n in names if n in fields] + [lengths, blob] + extra
    return msgpack.packb(body, use_bin_type=True)


def with_fields(payload: bytes, **changes) -> bytes:
    """`payload` (any message type) with fields changed or added."""
    cls = BY_TYPE[msgpack.unpackb(payload)[1]]
    return payload_of(cls, dict(fields_of(cls, payload), **changes))
