"""The Transport protocol and the in-memory transport.

A node (agents.node.AgentNode, physics_server.node.ServerNode) needs only this from the network:
publish bytes on a key, subscribe to one key and drain what arrived. The in-memory transport
(tests, the in-process run) and the Zenoh transport (coop.wire.zenoh_transport) both provide it,
with the same encoded bytes, so that a distributed run equals the in-process one bit for bit.
"""

from __future__ import annotations

from collections import defaultdict, deque
from typing import Protocol


class Inbox(Protocol):
    def drain(self) -> list[bytes]: ...


class Transport(Protocol):
    """What a node needs from the network: publish bytes on a key, subscribe to one key.
    `lockstep`: a key of the lockstep's data (sensing, the agents' steps), which a transport may
    deliver through a channel the process loop waits on (coop.wire.zenoh_transport)."""

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key: str, lockstep: bool = False) -> Inbox: ...


class _DequeInbox:
    def __init__(self) -> None:
        self._q: deque[bytes] = deque()

    def push(self, payload: bytes) -> None:
        self._q.append(payload)

    def drain(self) -> list[bytes]:
        out = list(self._q)
        self._q.clear()
        return out


class InMemoryTransport:
    """A process-local pub/sub bus with exact key matching and FIFO delivery."""

    def __init__(self) -> None:
        self._subs: dict[str, list[_DequeInbox]] = defaultdict(list)

    def publish(self, key: str, payload: bytes) -> None:
        for inbox in self._subs.get(key, ()):
            inbox.push(payload)

    def subscribe(self, key: str, lockstep: bool = False) -> _DequeInbox:
        inbox = _DequeInbox()
        self._subs[key].append(inbox)
        return inbox
