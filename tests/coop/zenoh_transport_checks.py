"""ZenohTransport checks for tests/coop/test_zenoh_transport.py, run as their own OS process
(the test process never opens a Zenoh session, so it can go on forking children).

`python zenoh_transport_checks.py LISTENER_PROFILE CONNECTOR_PROFILE PORT` opens a listening
and a connecting transport in this process with those profiles, waits until the publishers
reach the subscribers (matching status, no sleeps), and prints one JSON object: what the
inboxes received in which order, what wait() returned before and after the messages and after
wake(), and what publish() did with a payload above LOWLATENCY_MAX_PAYLOAD.
"""

from __future__ import annotations

import json
import sys
import time

from coop.core.errors import SchemaError
from coop.wire.zenoh_transport import (
    LOWLATENCY_MAX_PAYLOAD,
    ZenohSettings,
    ZenohTransport,
    endpoint,
    profile_named,
)

WAIT = 20.0  # [s] longest wait for any one expected event
MESSAGES = 50


def main(listener_profile: str, connector_profile: str, port: int) -> dict:
    a = ZenohTransport(
        ZenohSettings(listen=(endpoint(port),), profile=profile_named(listener_profile))
    )
    b = ZenohTransport(
        ZenohSettings(connect=(endpoint(port),), profile=profile_named(connector_profile))
    )
    try:
        inboxes = {key: a.subscribe(key) for key in ("t/one", "t/two")}
        t_end = time.monotonic() + WAIT
        while not all(b.matched(key) for key in inboxes):
            assert time.monotonic() < t_end, "the publishers never matched"
            b.wait(0.05)
        out: dict = {"idle_wait": a.wait(0.01)}  # nothing arrived yet (matching is not a sample)
        for n in range(MESSAGES):
            b.publish("t/one" if n % 2 else "t/two", n.to_bytes(2, "little"))
        got: dict[str, list[int]] = {key: [] for key in inboxes}
        t_end = time.monotonic() + WAIT
        waits = []
        while sum(map(len, got.values())) < MESSAGES and time.monotonic() < t_end:
            waits.append(a.wait(1.0))
            for key, inbox in inboxes.items():
                got[key] += [int.from_bytes(p, "little") for p in inbox.drain()]
        out["received"] = got
        out["waits_true"] = all(waits)
        a.wait(0.01)  # True if the last messages came after the last wait
        out["wait_after_drain"] = a.wait(0.01)  # nothing came since
        a.wake()
        out["wait_after_wake"] = a.wait(0.01)
        out["wait_after_that"] = a.wait(0.01)
        try:
            b.publish("t/one", bytes(LOWLATENCY_MAX_PAYLOAD + 1))
            out["oversized"] = "sent"
        except SchemaError as exc:
            out["oversized"] = exc.reason
        out["profiles"] = [a.profile.name, b.profile.name]
        return out
    finally:
        b.close()
        a.close()


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2], int(sys.argv[3]))), flush=True)
