"""A client of Foxglove's WebSocket protocol, written from its specification
(github.com/foxglove/ws-protocol docs/spec.md, v1) on the `websockets` package (the
`foxglove` extra), not the SDK: what the tests use to watch a live run (coop.results.live) as
the Foxglove app would, and `coop bench foxglove`'s subscriber (`python -m
coop.bench.foxglove_client URL [TOPIC ...]`: subscribes to every channel, or to those topics,
and prints the messages per topic as one JSON line when the server closes).

JSON text frames: the server's `serverInfo`, `advertise` (channels: id, topic, encoding,
schemaName, schema, schemaEncoding) and `unadvertise`; the client's `subscribe`
(subscriptions: id, channelId) and `fetchAsset` (requestId, uri). Binary frames from the
server: opcode 0x01 message data (u32 subscription id, u64 log time [ns], payload), 0x02 time
(u64 [ns]), 0x04 fetch asset response (u32 request id, u8 status 0 ok / 1 error, u32 error
length, the error, the asset); all little-endian.
"""

from __future__ import annotations

import json
import struct
import sys
import time
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

SUBPROTOCOLS = [Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")]
MESSAGE_DATA, TIME, FETCH_ASSET_RESPONSE = 0x01, 0x02, 0x04


@dataclass
class Received:
    """What a client got: the server's info, the channels advertised {id: channel}, the
    decoded messages per topic [(log time, message)], the server's times."""

    info: dict[str, Any] | None = None
    channels: dict[int, dict[str, Any]] = field(default_factory=dict)
    messages: dict[str, list[tuple[int, Any]]] = field(default_factory=dict)
    times: list[int] = field(default_factory=list)
    assets: dict[int, bytes | str] = field(default_factory=dict)  # request id: data, or error
    subprotocol: str | None = None


class FoxgloveClient:
    """Connects to `url` (raises OSError while nothing listens there), subscribes to every
    channel as it is advertised (or to those of `topics`), and decodes messages until the
    server closes. A context manager (the connection's)."""

    def __init__(self, url: str, open_timeout: float = 10.0, topics: Collection[str] | None = None):
        self.topics = topics
        connection = connect(
            url, subprotocols=SUBPROTOCOLS, open_timeout=open_timeout, max_size=None
        )
        self.ws: ClientConnection = connection.__enter__()  # websockets' non-legacy use
        self.got = Received(subprotocol=self.ws.subprotocol)
        self._subscription: dict[int, int] = {}  # subscription id -> channel id

    def receive(self, until: Callable[[Received], bool] | None = None) -> Received:
        """Read frames until the server closes the connection, or until `until(got)` is true
        after a frame."""
        try:
            for frame in self.ws:
                if isinstance(frame, str):
                    self._text(json.loads(frame))
                else:
                    self._binary(frame)
                if until is not None and until(self.got):
                    break
        except ConnectionClosed:
            pass
        return self.got

    def fetch_asset(self, uri: str) -> bytes | str:
        """The asset at `uri` (bytes), or the server's error message (str)."""
        request = len(self.got.assets) + 1000
        self.ws.send(json.dumps({"op": "fetchAsset", "requestId": request, "uri": uri}))
        self.receive(until=lambda got: request in got.assets)
        return self.got.assets[request]

    def close(self) -> None:
        self.ws.__exit__(None, None, None)

    def __enter__(self) -> FoxgloveClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _text(self, msg: dict[str, Any]) -> None:
        op = msg["op"]
        if op == "serverInfo":
            self.got.info = msg
        elif op == "advertise":
            new = []
            for ch in msg["channels"]:
                self.got.channels[ch["id"]] = ch
                if self.topics is not None and ch["topic"] not in self.topics:
                    continue
                sub = len(self._subscription) + 1
                self._subscription[sub] = ch["id"]
                new.append({"id": sub, "channelId": ch["id"]})
            if new:
                self.ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
        elif op == "unadvertise":
            for cid in msg["channelIds"]:
                self.got.channels.pop(cid, None)

    def _binary(self, frame: bytes) -> None:
        op = frame[0]
        if op == MESSAGE_DATA:
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            channel = self.got.channels[self._subscription[sub]]
            if channel["encoding"] != "json":
                raise ValueError(f"{channel['topic']}: encoding {channel['encoding']}, not json")
            message = json.loads(frame[13:])
            self.got.messages.setdefault(channel["topic"], []).append((log_time, message))
        elif op == TIME:
            (t,) = struct.unpack_from("<Q", frame, 1)
            self.got.times.append(t)
        elif op == FETCH_ASSET_RESPONSE:
            request, status, length = struct.unpack_from("<IBI", frame, 1)
            body = frame[10:]
            self.got.assets[request] = body[length:] if status == 0 else body[:length].decode()


def connect_when_listening(
    url: str, deadline: float, topics: Collection[str] | None = None
) -> FoxgloveClient:
    """A client of `url` (of `topics`, default all) as soon as a server listens there (retried
    until `deadline`, a time.monotonic() value; then the last OSError)."""
    while True:
        try:
            return FoxgloveClient(url, topics=topics)
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def main(argv: list[str]) -> int:
    """`python -m coop.bench.foxglove_client URL [TOPIC ...]`: module docstring (TOPIC:
    subscribe to these only)."""
    url, topics = argv[0], argv[1:] or None
    with connect_when_listening(url, time.monotonic() + 120.0, topics) as client:
        got = client.receive()
    counts = {topic: len(messages) for topic, messages in got.messages.items()}
    print(json.dumps({"channels": len(got.channels), "messages": counts}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
