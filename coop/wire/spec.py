"""The wire, documented for clients that do not use this package: every message's fields with
their wire type, position, shape, unit and meaning, the key expressions, the order of the
protocol, and a JSON Schema of every message. docs/wire.md and docs/wire.schema.json are this
module's output:

    python -m coop.wire.spec --markdown > docs/wire.md
    python -m coop.wire.spec --json-schema > docs/wire.schema.json

What the code decides is read from coop.wire.messages when generating: the schema version, the
message classes, their TYPE, their fields in order (dataclasses.fields) with their wire types
(the annotations), which are float64 arrays (ARRAYS), the drop reasons. Before writing anything
the generator encodes a probe of every class and checks that the bytes have the layout it
documents (`check_layout`), so documentation of another layout is never written. The human part
is coop.wire.spec_fields: FIELDS (unit, shape, meaning of every field), MESSAGES (publisher,
key), KEYS, PROTOCOL, DROP_MEANINGS, and missing_docs, which the generator runs first.
tests/coop/test_wire_spec.py fails when a message field has no entry in FIELDS or an entry
names no field, when the two files differ from what the generator writes now, and when a real
encoded message does not validate against the schema.

The JSON Schema (draft 2020-12) describes the msgpack payload as a JSON value: msgpack decoded
as it is, each bin value written as its base64 text (`json_instance`).
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import struct
import sys
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import msgpack
import numpy as np

from coop.wire.messages import DROP_REASONS, MESSAGE_TYPES, SCHEMA_VERSION
from coop.wire.spec_fields import (
    DROP_MEANINGS,
    FIELDS,
    KEYS,
    MESSAGES,
    PROTOCOL,
    SIZES,
    FieldDoc,
    missing_docs,
)

JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
WIRE_MD = "docs/wire.md"
WIRE_SCHEMA = "docs/wire.schema.json"
GENERATOR = "python -m coop.wire.spec"


# ---- what the encoder does ---------------------------------------------------------------------
@dataclass(frozen=True)
class WireField:
    """A message field as the code defines it, with its documentation."""

    name: str
    wire: str  # the annotation: int, float, str, bytes; "array" for a float64 array
    doc: FieldDoc


def wire_fields(cls: type) -> tuple[WireField, ...]:
    """The fields of message class `cls` in order, with their wire types and FIELDS' entry
    (KeyError if FIELDS has none: `missing_docs` names them all)."""
    arrays = cls.ARRAYS  # type: ignore[attr-defined]
    table = FIELDS[cls.TYPE]  # type: ignore[attr-defined]
    return tuple(
        WireField(f.name, "array" if f.name in arrays else str(f.type), table[f.name])
        for f in fields(cls)
    )


def json_instance(value: Any) -> Any:
    """A decoded msgpack value as the JSON value the schema describes (bin -> base64 text)."""
    if isinstance(value, bytes | bytearray):
        return base64.b64encode(value).decode("ascii")
    if isinstance(value, list | tuple):
        return [json_instance(v) for v in value]
    if isinstance(value, dict):
        return {k: json_instance(v) for k, v in value.items()}
    return value


def payload_instance(payload: bytes) -> Any:
    """The JSON value of an encoded message (what the schema validates)."""
    return json_instance(msgpack.unpackb(payload, raw=False))


_PROBE_VALUES: dict[str, Callable[[int], Any]] = {
    "int": lambda i: 1000 + i,
    "float": lambda i: 0.25 + i,
    "str": lambda i: f"text{i}",
    "bytes": lambda i: bytes([i, 255 - i]),
    "array": lambda i: np.arange(1.0, i + 2.0),  # i + 1 entries: each array its own length
}


# The layouts this module can document: "map" (schema versions 1-4: a map of field name to
# value, each array its own bin) and [v, type, scalars..., lengths, arrays] (version 5) with the
# lengths as an array of ints ("array") or as a bin of uint32 little-endian ("array-u32").
FORMS = ("map", "array", "array-u32")


def layout_form() -> str:
    """Which of FORMS the encoder writes now (check_layout verifies it byte for byte)."""
    body = msgpack.unpackb(MESSAGE_TYPES[0](**_probe_kwargs(MESSAGE_TYPES[0])).encode())
    if isinstance(body, dict):
        return "map"
    return "array-u32" if isinstance(body[-2], bytes) else "array"


def _probe_kwargs(cls: type) -> dict[str, Any]:
    arrays = cls.ARRAYS  # type: ignore[attr-defined]
    return {
        f.name: _PROBE_VALUES["array" if f.name in arrays else str(f.type)](i)
        for i, f in enumerate(fields(cls))
    }


def expected_body(cls: type, values: dict[str, Any], form: str) -> Any:
    """The decoded msgpack value this module documents for a message of `values`."""
    wf = wire_fields(cls)
    if form == "map":
        return {
            "v": SCHEMA_VERSION,
            "type": cls.TYPE,  # type: ignore[attr-defined]
            **{f.name: _f64(values[f.name]) if f.wire == "array" else values[f.name] for f in wf},
        }
    arrays = [np.asarray(values[f.name], dtype="<f8") for f in wf if f.wire == "array"]
    sizes = [int(a.size) for a in arrays]
    return [
        SCHEMA_VERSION,
        cls.TYPE,  # type: ignore[attr-defined]
        *[values[f.name] for f in wf if f.wire != "array"],
        struct.pack(f"<{len(sizes)}I", *sizes) if form == "array-u32" else sizes,
        b"".join(_f64(a) for a in arrays),
    ]


def _f64(a: Any) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def check_layout() -> str:
    """Encode a probe of every message class (every field a distinct value, every array its own
    length) and check that the bytes are the layout documented here; return the form. Raises
    RuntimeError naming the class if not (the encoding changed: update this module)."""
    form = layout_form()
    for cls in MESSAGE_TYPES:
        values = _probe_kwargs(cls)
        got = msgpack.unpackb(cls(**values).encode(), raw=False)
        want = expected_body(cls, values, form)
        if got != want:
            raise RuntimeError(
                f"{cls.__name__}.encode() is not the {form} layout coop.wire.spec documents: "
                f"got {got!r}, documented {want!r}; update coop/wire/spec.py"
            )
    return form


# ---- JSON Schema -------------------------------------------------------------------------------
_JSON_TYPES = {
    "int": {"type": "integer"},
    "float": {"type": "number"},
    "str": {"type": "string"},
    "bytes": {"type": "string", "contentEncoding": "base64"},
}


def _describe(f: WireField) -> str:
    shape = f" ({_size_text(f.doc.size)} entries)" if f.doc.size else ""
    unit = "" if f.doc.unit == "-" else f" [{f.doc.unit}]"
    return f"{f.doc.meaning}{unit}{shape}"


def _size_text(size: str) -> str:
    return "any number of" if size == "*" else size


def _field_schema(f: WireField) -> dict[str, Any]:
    out: dict[str, Any] = {"title": f.name, "description": _describe(f), "x-unit": f.doc.unit}
    if f.wire == "array":
        out["x-size"] = f.doc.size
    return out


def message_schema(cls: type, form: str) -> dict[str, Any]:
    """The JSON Schema of one message type's payload (see json_instance)."""
    type_ = cls.TYPE  # type: ignore[attr-defined]
    wf = wire_fields(cls)
    doc = (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " ")
    head = [
        {"title": "v", "description": "the schema version", "const": SCHEMA_VERSION},
        {"title": "type", "description": "the message type", "const": type_},
    ]
    base64_f64 = {
        "type": "string",
        "contentEncoding": "base64",
        "contentMediaType": "application/octet-stream",
    }
    if form == "map":
        props: dict[str, Any] = {h["title"]: h for h in head}
        for f in wf:
            if f.wire == "array":
                props[f.name] = {
                    **_field_schema(f),
                    **base64_f64,
                    "x-encoding": "float64 little-endian, 8 bytes per entry",
                }
            else:
                props[f.name] = {**_field_schema(f), **_JSON_TYPES[f.wire]}
        return {
            "title": cls.__name__,
            "description": f"{doc} {MESSAGES[type_]}.",
            "type": "object",
            "properties": props,
            "required": list(props),
        }
    scalars = [{**_field_schema(f), **_JSON_TYPES[f.wire]} for f in wf if f.wire != "array"]
    arrays = [f for f in wf if f.wire == "array"]
    order = ", ".join(f.name for f in arrays) or "none"
    lengths: dict[str, Any]
    if form == "array-u32":
        chars = 4 * math.ceil(4 * len(arrays) / 3)  # base64 of 4 bytes per array field
        lengths = {
            "title": "lengths",
            "description": "the number of float64 entries of each array field as one uint32 "
            f"little-endian each ({4 * len(arrays)} bytes), in this order: {order}",
            **base64_f64,
            "minLength": chars,
            "maxLength": chars,
        }
    else:
        lengths = {
            "title": "lengths",
            "description": f"the number of float64 entries of each array field: {order}",
            "type": "array",
            "items": {"type": "integer", "minimum": 0},
            "minItems": len(arrays),
            "maxItems": len(arrays),
        }
        if arrays:
            lengths["prefixItems"] = [
                {**_field_schema(f), "type": "integer", "minimum": 0} for f in arrays
            ]
    blob = {
        "title": "arrays",
        "description": "the array fields' entries, IEEE 754 float64 little-endian, "
        "concatenated in the order of lengths (8 * sum(lengths) bytes)",
        **base64_f64,
        "x-arrays": [_field_schema(f) for f in arrays],
    }
    items = [*head, *scalars, lengths, blob]
    return {
        "title": cls.__name__,
        "description": f"{doc} {MESSAGES[type_]}.",
        "type": "array",
        "prefixItems": items,
        "items": False,
        "minItems": len(items),
    }


def json_schema() -> dict[str, Any]:
    """One JSON Schema for every payload on the wire: oneOf the message types ($defs/<type>)."""
    form = check_layout()
    defs = {cls.TYPE: message_schema(cls, form) for cls in MESSAGE_TYPES}
    return {
        "$schema": JSON_SCHEMA_DIALECT,
        "$id": f"urn:coop:wire:v{SCHEMA_VERSION}",
        "title": f"coop wire payloads, schema version {SCHEMA_VERSION}",
        "description": (
            "Every Zenoh payload of a coop run is one msgpack value; this schema describes it "
            "as a JSON value: decoded as it is, with each msgpack bin written as its base64 "
            "text. $defs has one schema per message type. Generated by "
            f"`{GENERATOR} --json-schema` (docs/wire.md has the same in prose)."
        ),
        "x-generator": f"{GENERATOR} --json-schema",
        "x-layout": form,
        "x-keys": {k.key: list(k.payloads) for k in KEYS if k.payload},
        "x-sizes": SIZES,
        "x-drop-reasons": list(DROP_REASONS),
        "oneOf": [{"$ref": f"#/$defs/{name}"} for name in defs],
        "$defs": defs,
    }


def render_json_schema() -> str:
    return json.dumps(json_schema(), indent=2) + "\n"


# ---- Markdown ----------------------------------------------------------------------------------
_WIRE_NAMES = {
    "int": "int",
    "float": "float (an int is accepted)",
    "str": "str",
    "bytes": "bin",
    "array": "float64 array",
}


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def _layout_text(form: str) -> list[str]:
    if form == "map":
        return [
            "A payload is one msgpack **map**: `v` (int, the schema version), `type` (str, the "
            "message type) and every field below by its name. A float64 array field is a bin "
            "of its entries, IEEE 754 float64 little-endian (8 bytes each).",
        ]
    return [
        "A payload is one msgpack **array** (no field names on the wire):",
        "",
        "    [v, type, <scalar fields>, lengths, arrays]",
        "",
        f"- `v` (int): the schema version, {SCHEMA_VERSION}. `type` (str): the message type.",
        "- the scalar fields (every field that is not a float64 array), in the order of the "
        "tables below (the `#` column is the element's index; `5[1]`: the second array inside "
        "element 5, `arrays`).",
        (
            "- `lengths` (bin): the number of float64 entries of each array field, one uint32 "
            "little-endian each (4 bytes per array field), in the tables' order."
            if form == "array-u32"
            else "- `lengths` (array of ints >= 0): the number of float64 entries of each "
            "array field, in the tables' order."
        ),
        "- `arrays` (bin): every array field's entries, IEEE 754 float64 little-endian, "
        "concatenated in the same order: 8 * sum(lengths) bytes. A message without array "
        + (
            "fields sends two empty bins."
            if form == "array-u32"
            else "fields sends `[]` and an empty bin."
        ),
        "",
        "Whole numbers inside an array (ids, steps, counts) are float64 too. Decoding with "
        "msgpack and the standard library only (examples/listen.py does this for every type):",
        "",
        "    import struct, msgpack",
        "    v, kind, *scalars, lengths, blob = msgpack.unpackb(payload)",
        *(
            ["    lengths = struct.unpack(f'<{len(lengths) // 4}I', lengths)"]
            if form == "array-u32"
            else []
        ),
        "    flat = struct.unpack(f'<{len(blob) // 8}d', blob)",
        "    # array field j is flat[sum(lengths[:j]) : sum(lengths[:j + 1])]",
    ]


def render_markdown() -> str:
    """docs/wire.md."""
    form = check_layout()
    out = [
        f"# The coop wire (schema version {SCHEMA_VERSION})",
        "",
        f"Generated by `{GENERATOR} --markdown > {WIRE_MD}` from `coop/wire/messages.py` (the "
        "field names, their order and wire types, which are arrays) and `coop/wire/spec.py` "
        "(units, sizes, meanings); do not edit by hand. The same as a JSON Schema (draft "
        f"2020-12), one definition per message type: [`wire.schema.json`](wire.schema.json) "
        f"(`{GENERATOR} --json-schema`). `examples/listen.py` subscribes to a run and decodes "
        "every message with nothing but eclipse-zenoh and msgpack.",
        "",
        "## Keys",
        "",
        "Every key of a run lives under `coop/<run>/`. The control plane is under an `@` chunk, "
        "which Zenoh's wildcards do not match: to hear everything of a run, subscribe to both "
        "`coop/<run>/**` and `coop/<run>/@/**` (`coop/*/...` for every run on the router). "
        "Liveliness tokens are not publications: query or watch them with Zenoh's liveliness "
        "API.",
        "",
        "| key | payload | publisher | subscribers |",
        "|---|---|---|---|",
    ]
    for k in KEYS:
        payload = (
            ", ".join(f"[`{t}`](#{t})" for t in k.payloads) if k.payload else "liveliness token"
        )
        out.append(f"| `{k.key}` | {payload} | {k.publisher} | {k.subscribers} |")
    out += ["", "## Encoding", "", *_layout_text(form), ""]
    out += [
        "## Sizes",
        "",
        "The size column counts an array's float64 entries in these symbols:",
        "",
    ]
    out += [f"- `{sym}`: {text}" for sym, text in SIZES.items()]
    out += ["", "## Messages", ""]
    for cls in MESSAGE_TYPES:
        type_ = cls.TYPE
        doc = " ".join((cls.__doc__ or "").split())
        out += [f"### {type_}", "", f"`{cls.__name__}`: {doc} ({MESSAGES[type_]}.)", ""]
        out += ["| # | field | wire type | size | unit | meaning |", "|---|---|---|---|---|---|"]
        wf = wire_fields(cls)
        rows: list[tuple[str, WireField | None]]  # None: the lengths element
        if form == "map":
            rows = [("-", f) for f in wf]
        else:  # in wire order: the scalars, lengths, then the arrays inside `arrays`
            scalars = [f for f in wf if f.wire != "array"]
            rows = [(str(2 + n), f) for n, f in enumerate(scalars)]
            rows.append((str(2 + len(scalars)), None))
            rows += [
                (f"{3 + len(scalars)}[{j}]", f)
                for j, f in enumerate(a for a in wf if a.wire == "array")
            ]
        for where, f in rows:
            if f is None:
                kind = "bin (uint32 each)" if form == "array-u32" else "array of int"
                out.append(
                    f"| {where} | `lengths` | {kind} | - | - | the arrays' sizes (Encoding) |"
                )
                continue
            size = _size_text(f.doc.size) if f.wire == "array" else "1"
            out.append(
                f"| {where} | `{f.name}` | {_WIRE_NAMES[f.wire]} | {size} | {_cell(f.doc.unit)} "
                f"| {_cell(f.doc.meaning)} |"
            )
        out.append("")
    out += ["## Protocol", ""]
    out += [f"{n}. {text}" for n, text in enumerate(PROTOCOL, start=1)]
    out += [
        "",
        "## Drop reasons",
        "",
        "In this order in `final.dropped` (and the summary's `messages_dropped_by_reason`):",
        "",
    ]
    out += [f"{n}. `{r}`: {DROP_MEANINGS[r]}" for n, r in enumerate(DROP_REASONS)]
    out.append("")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=GENERATOR, description=__doc__.split("\n\n")[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--markdown", action="store_true", help=f"print {WIRE_MD}")
    what.add_argument("--json-schema", action="store_true", help=f"print {WIRE_SCHEMA}")
    args = parser.parse_args(argv)
    problems = missing_docs()
    if problems:
        print("coop.wire.spec: " + "; ".join(problems), file=sys.stderr)
        return 1
    sys.stdout.write(render_markdown() if args.markdown else render_json_schema())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
