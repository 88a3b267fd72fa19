"""Listen to a coop run through its Zenoh router and print every message, decoded with nothing
but eclipse-zenoh, msgpack and the standard library (not the coop package).

    pip install eclipse-zenoh msgpack
    python examples/listen.py --connect tcp/127.0.0.1:7447 [--run NAME] [--json] [--finals N]

A run is heard through a router: `coop router`, and `--connect tcp/<router>:7447` for the
server and every agent (the compose demo, a multi-host run). The layout of each message type
(docs/wire.md) is read from docs/wire.schema.json (`--schema`), so this script decodes whatever
schema version that file describes. One line per message; with --json one JSON object per line
(arrays as lists of floats, bin fields as base64). On Ctrl-C, or after the Final of N agents
(--finals N: the end of a run), it prints how many messages came on each key and how many it
could not decode, and exits 0 if it decoded every one.
"""

from __future__ import annotations

import argparse
import base64
import json
import queue
import struct
import sys
from collections import Counter
from pathlib import Path

import msgpack
import zenoh

SCHEMA = Path(__file__).resolve().parents[1] / "docs" / "wire.schema.json"


class Decoder:
    """Payload bytes -> {"type": ..., field: value, ...}, from the wire's JSON Schema."""

    def __init__(self, schema: dict) -> None:
        self.form = schema["x-layout"]  # "array", "array-u32" or "map"
        self.types = {}  # type -> (version, scalar field names, array field names)
        for name, msg in schema["$defs"].items():
            if self.form == "map":
                props = msg["properties"]
                version = props["v"]["const"]
                fields = [f for f in props if f not in ("v", "type")]
                arrays = [f for f in fields if "x-encoding" in props[f]]
                scalars = [f for f in fields if f not in arrays]
            else:
                items = msg["prefixItems"]  # v, type, scalars..., lengths, arrays
                version = items[0]["const"]
                scalars = [item["title"] for item in items[2:-2]]
                arrays = [a["title"] for a in items[-1]["x-arrays"]]
            self.types[name] = (version, scalars, arrays)

    def decode(self, payload: bytes) -> dict:
        body = msgpack.unpackb(payload, raw=False)
        if self.form == "map":
            kind, version = body["type"], body["v"]
            scalars = [body[f] for f in self.types[kind][1]]
            arrays = {f: _floats(body[f]) for f in self.types[kind][2]}
        else:
            version, kind, *scalars, lengths, blob = body
            if isinstance(lengths, bytes):  # array-u32: one uint32 little-endian per array
                lengths = struct.unpack(f"<{len(lengths) // 4}I", lengths)
            flat, start, arrays = _floats(blob), 0, {}
            names = self.types[kind][2]
            if len(lengths) != len(names) or sum(lengths) != len(flat):
                raise ValueError(f"{kind}: lengths {list(lengths)} do not fit {len(flat)} floats")
            for name, n in zip(names, lengths, strict=True):
                arrays[name] = flat[start : start + n]
                start += n
        want, names, _ = self.types[kind]
        if version != want or len(scalars) != len(names):
            raise ValueError(f"{kind}: schema version {version} or fields {scalars!r} unknown")
        return {"type": kind, **dict(zip(names, scalars, strict=True)), **arrays}


def _floats(blob: bytes) -> list[float]:
    if len(blob) % 8:
        raise ValueError(f"{len(blob)} bytes are not whole float64s")
    return list(struct.unpack(f"<{len(blob) // 8}d", blob))


def _text(msg: dict) -> str:
    parts = []
    for name, value in msg.items():
        if name == "type":
            continue
        if isinstance(value, list):
            head = ", ".join(f"{v:.4g}" for v in value[:3])
            value = f"[{head}{', ...' if len(value) > 3 else ''}] ({len(value)})"
        elif isinstance(value, bytes):
            value = f"<{len(value)} bytes>"
        parts.append(f"{name}={value}")
    return f"{msg['type']:8} " + " ".join(parts)


def _jsonable(value: object) -> object:
    return base64.b64encode(value).decode() if isinstance(value, bytes) else value


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the Zenoh router")
    parser.add_argument("--run", default="*", help="the run's name (default: every run)")
    parser.add_argument("--schema", type=Path, default=SCHEMA, help="docs/wire.schema.json")
    parser.add_argument("--json", action="store_true", help="one JSON object per message")
    parser.add_argument("--finals", type=int, default=0, help="stop after N agents' Final")
    args = parser.parse_args()
    decoder = Decoder(json.loads(args.schema.read_text()))

    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([args.connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
    inbox: queue.Queue = queue.Queue()
    session = zenoh.open(config)
    # The control plane is under an `@` chunk, which `**` does not match: two subscriptions.
    keys = [f"coop/{args.run}/**", f"coop/{args.run}/@/**"]
    subscribers = [
        session.declare_subscriber(
            key, lambda s: inbox.put((str(s.key_expr), s.payload.to_bytes()))
        )
        for key in keys
    ]
    print(f"listening on {' and '.join(keys)} via {args.connect}", file=sys.stderr, flush=True)

    per_key: Counter[str] = Counter()
    undecodable: Counter[str] = Counter()
    finals: set[int] = set()
    try:
        while not args.finals or len(finals) < args.finals:
            try:
                key, payload = inbox.get(timeout=0.5)
            except queue.Empty:
                continue
            per_key[key] += 1
            try:
                msg = decoder.decode(payload)
            except Exception as exc:  # anything this client cannot read: count it, go on
                undecodable[key] += 1
                print(f"{key}: undecodable ({type(exc).__name__}: {exc})", file=sys.stderr)
                continue
            if msg["type"] == "final":
                finals.add(msg["sender"])
            if args.json:
                print(json.dumps({"key": key, **{k: _jsonable(v) for k, v in msg.items()}}))
            else:
                print(f"{key:34} {_text(msg)}")
    except KeyboardInterrupt:
        pass
    finally:
        for sub in subscribers:
            sub.undeclare()
        session.close()
    summary = {
        "messages": sum(per_key.values()),
        "undecodable": sum(undecodable.values()),
        "per_key": dict(sorted(per_key.items())),
        "undecodable_per_key": dict(sorted(undecodable.items())),
    }
    if args.json:
        print(json.dumps({"summary": summary}))
    else:
        for key, n in sorted(per_key.items()):
            print(
                f"{n:8d}  {key}"
                + (f"  ({undecodable[key]} undecodable)" if undecodable[key] else "")
            )
        print(f"{summary['messages']:8d}  messages, {summary['undecodable']} undecodable")
    return 0 if not undecodable else 1


if __name__ == "__main__":
    sys.exit(main())
