"""Hostile and probing Zenoh processes for tests/coop/test_acl.py, run as their own OS processes
(the test process never opens a Zenoh session, so it can go on forking children).

`intrude`: a peer that connects to every process of an embedded-layout run, listens to the real
estimates and sensing and republishes each, perturbed, only in ways the receivers can reject:
an estimate on every other agent's key with its true sender (a sender that does not own the
key), on its own key under an id outside the topology, and on its own key with its true sender
but a step the lockstep cannot have reached (+FUTURE_STEPS); a sensing under an agent's id
instead of the server's. It never forges sender j on j's own key with a plausible step: nothing
but authentication can tell that from j (tests/coop/test_acl.py covers it through the router). Runs
until SIGTERM, then prints {"forged": n, "future": m} as JSON.

`probe`: clients of an access-controlled router (`coop router --acl-from`), one per user of a
ring4 run, that try forged and unauthorised publications and subscriptions, order every check
behind a later allowed message on the same links (so a message that is not there is not merely
late), and print what each received as JSON. With `--credentials` the clients log in with
their passwords, with `--tls DIR` (`coop router --tls DIR --acl-from`) with their certificates;
then it tries clients the router must refuse: a wrong password and none, or a certificate of
another CA (`--other-ca DIR`), none, and plain TCP.
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import replace

import zenoh

from coop.wire import keys, tls
from coop.wire.acl import MONITOR_USER, SERVER_USER, agent_user, read_credentials
from coop.wire.messages import SERVER_ID, Command, Estimate, Sensing, canonical_prefix
from coop.wire.zenoh_transport import ZenohSettings

OUTSIDER_ID = 99  # a sender id in no topology
FUTURE_STEPS = 1000  # a forged step this far ahead of the real one
WAIT = 20.0  # [s] longest wait for any one expected message


def _perturbed(msg: Estimate | Command, **changes) -> bytes:
    """`msg` with its estimate moved (an Estimate's fields, a Command's next_* ones)."""
    names = ("x_hat", "zeta_hat", "zeta_hat_dot")
    if isinstance(msg, Command):
        names = tuple(f"next_{n}" for n in names)
    return replace(msg, **{n: getattr(msg, n) + 1.0 for n in names}, **changes).encode()


def intrude(run: str, connect: list[str], ids: list[int]) -> dict:
    session = zenoh.open(ZenohSettings(mode="peer", connect=tuple(connect)).to_config())
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    real: queue.Queue[tuple[str, int, bytes]] = queue.Queue()
    subscribers = []
    for j in ids:
        for kind, key in (
            ("estimate", keys.step_key(run, j)),
            ("sensing", keys.sensing_key(run, j)),
        ):

            def on_sample(sample: zenoh.Sample, kind: str = kind, j: int = j) -> None:
                real.put((kind, j, sample.payload.to_bytes()))

            subscribers.append(session.declare_subscriber(key, on_sample))
    # REMOTE: the forgeries never come back to this session's own subscribers
    estimates = {
        t: session.declare_publisher(
            keys.step_key(run, t), allowed_destination=zenoh.Locality.REMOTE
        )
        for t in ids
    }
    sensing = {
        t: session.declare_publisher(
            keys.sensing_key(run, t), allowed_destination=zenoh.Locality.REMOTE
        )
        for t in ids
    }
    forged = future = 0
    while not stop.is_set():
        try:
            kind, j, payload = real.get(timeout=0.05)
        except queue.Empty:
            continue
        if kind == "sensing":
            msg = Sensing.decode(payload)
            if msg.sender == SERVER_ID:
                sensing[j].put(replace(msg, sender=j, q=msg.q + 1.0).encode())
                forged += 1
            continue
        # j's step key: its priors (an Estimate), then its Commands (next_*: the estimate)
        estimate: Estimate | Command = (
            Estimate.decode(payload)
            if payload.startswith(canonical_prefix(Estimate))
            else Command.decode(payload)
        )
        msg = estimate
        if msg.sender != j:
            continue
        for t in ids:
            if t != j:  # j's estimate on t's key: t's neighbours must refuse it
                estimates[t].put(_perturbed(msg))
                forged += 1
        estimates[j].put(_perturbed(msg, sender=OUTSIDER_ID))
        estimates[j].put(_perturbed(msg, step=msg.step + FUTURE_STEPS))
        forged += 2
        future += 1
    session.close()
    return {"forged": forged, "future": future}


class _Inbox:
    def __init__(self) -> None:
        self.got: list[str] = []
        self._cond = threading.Condition()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.got.append(sample.payload.to_bytes().decode())
            self._cond.notify_all()

    def wait_for(self, item: str, what: str) -> None:
        with self._cond:
            if not self._cond.wait_for(lambda: item in self.got, WAIT):
                raise SystemExit(f"probe: {what}: '{item}' did not arrive within {WAIT:g} s")


def _open(config: zenoh.Config) -> zenoh.Session:
    config.insert_json5("connect/timeout_ms", "3000")
    config.insert_json5("connect/exit_on_failure", "true")
    return zenoh.open(config)


def _client(connect: str, user: str | None, password: str | None) -> zenoh.Session:
    return _open(
        ZenohSettings(mode="client", connect=(connect,), user=user, password=password).to_config()
    )


TLS_PROCESS = {SERVER_USER: tls.SERVER, MONITOR_USER: tls.MONITOR} | {
    agent_user(i): tls.agent_process(i) for i in (1, 2, 3, 4)
}


def _tls_client(connect: str, files: tls.TlsFiles) -> zenoh.Session:
    return _open(ZenohSettings(mode="client", connect=(connect,), tls=files).to_config())


def _refused(label: str, open_session: Callable[[], zenoh.Session], refused: dict) -> None:
    try:
        open_session().close()
        refused[label] = False
    except Exception:  # zenoh.ZError: the router closed the handshake
        refused[label] = True


def _tls_refusals(connect: str, tls_dir: str, other_ca: str) -> dict:
    """A certificate of another CA (trusting the run's CA: only the router can refuse it),
    no certificate at all (mTLS off on the client's side), and a plain TCP client."""
    own = tls.tls_files(tls_dir, tls.agent_process(1))
    foreign = tls.tls_files(other_ca, tls.agent_process(1))
    refused: dict = {}
    _refused("other_ca", lambda: _tls_client(connect, replace(foreign, ca=own.ca)), refused)

    def no_certificate() -> zenoh.Session:
        config = ZenohSettings(mode="client", connect=(connect,), tls=own).to_config()
        for key in ("connect_certificate", "connect_private_key"):
            config.insert_json5(f"transport/link/tls/{key}", "null")
        config.insert_json5("transport/link/tls/enable_mtls", "false")
        return _open(config)

    _refused("no_certificate", no_certificate, refused)
    plain = connect.replace("tls/", "tcp/", 1)
    _refused("plain_tcp", lambda: _client(plain, None, None), refused)
    return refused


def _wait_matching(publisher: zenoh.Publisher, what: str) -> None:
    t_end = time.monotonic() + WAIT
    while not publisher.matching_status.matching:
        if time.monotonic() > t_end:
            raise SystemExit(f"probe: {what} never matched its subscriber")
        time.sleep(0.02)


def probe(
    run: str,
    connect: str,
    credentials_file: str | None = None,
    tls_dir: str | None = None,
    other_ca: str | None = None,
) -> dict:
    if tls_dir is not None:
        assert other_ca is not None, "--tls needs --other-ca"

        def login(user: str) -> zenoh.Session:
            return _tls_client(connect, tls.tls_files(tls_dir, TLS_PROCESS[user]))
    else:
        assert credentials_file is not None, "--credentials or --tls"
        creds = read_credentials(credentials_file)

        def login(user: str) -> zenoh.Session:
            return _client(connect, user, creds[user])

    srv = login(SERVER_USER)
    a = {i: login(agent_user(i)) for i in (1, 2, 3, 4)}
    e, s = keys.step_key, keys.sensing_key
    inbox = {name: _Inbox() for name in ("a4_e1", "a1_s1", "a3_e1", "a3_s1", "a3_e2", "a3_e4")}
    subs = [
        a[4].declare_subscriber(e(run, 1), inbox["a4_e1"]),  # 1's neighbour: allowed
        a[1].declare_subscriber(s(run, 1), inbox["a1_s1"]),  # its own sensing: allowed
        a[3].declare_subscriber(e(run, 1), inbox["a3_e1"]),  # not 3's neighbour: denied
        a[3].declare_subscriber(s(run, 1), inbox["a3_s1"]),  # 1's sensing: denied
        a[3].declare_subscriber(e(run, 2), inbox["a3_e2"]),  # neighbours: allowed
        a[3].declare_subscriber(e(run, 4), inbox["a3_e4"]),
    ]
    p1 = a[1].declare_publisher(e(run, 1))
    p2 = a[2].declare_publisher(e(run, 2))
    p4 = a[4].declare_publisher(e(run, 4))
    ps = srv.declare_publisher(s(run, 1))
    forged_estimate = a[2].declare_publisher(e(run, 1))  # agent 2 claiming to be agent 1
    forged_sensing = a[2].declare_publisher(s(run, 1))  # agent 2 claiming to be the server
    for pub, what in (
        (p1, "agent 1's estimate"),
        (p2, "agent 2's estimate"),
        (p4, "agent 4's estimate"),
        (ps, "the server's sensing of agent 1"),
    ):
        _wait_matching(pub, what)
    result = {
        "forger_matched": bool(
            forged_estimate.matching_status.matching or forged_sensing.matching_status.matching
        )
    }
    # Forged first; then a marker on the forger's own key: once it is in, the router has
    # handled every forged message before it (one link, in order).
    for _ in range(5):
        forged_estimate.put(b"forged")
        forged_sensing.put(b"forged")
    p2.put(b"marker")
    inbox["a3_e2"].wait_for("marker", "agent 2's marker")
    # Legit: arrives behind any forged message on the receivers' links.
    p1.put(b"legit")
    ps.put(b"sensing")
    inbox["a4_e1"].wait_for("legit", "agent 1's estimate at agent 4")
    inbox["a1_s1"].wait_for("sensing", "the server's sensing at agent 1")
    # A message agent 3 may receive, behind any denied one on its link.
    p4.put(b"after")
    inbox["a3_e4"].wait_for("after", "agent 4's estimate at agent 3")
    # Liveliness: agent 2 declares agent 3's token (forged), then its own.
    alive: list[str] = []
    alive_cond = threading.Condition()

    def on_alive(sample: zenoh.Sample) -> None:
        with alive_cond:
            alive.append(str(sample.key_expr))
            alive_cond.notify_all()

    watch = srv.liveliness().declare_subscriber(
        keys.liveliness_key(run, "*"), on_alive, history=True
    )
    tokens = [
        a[2].liveliness().declare_token(keys.liveliness_key(run, 3)),
        a[2].liveliness().declare_token(keys.liveliness_key(run, 2)),
    ]
    with alive_cond:
        if not alive_cond.wait_for(lambda: keys.liveliness_key(run, 2) in alive, WAIT):
            raise SystemExit("probe: agent 2's own token never reached the server")
    monitor = login(MONITOR_USER)
    monitored = sorted(
        str(r.ok.key_expr)
        for r in monitor.liveliness().get(keys.liveliness_key(run, "*"), timeout=5.0)
        if r.ok is not None
    )
    result.update(
        {name: box.got for name, box in inbox.items()},
        server_saw_alive=alive,
        monitor_saw_alive=monitored,
    )
    if tls_dir is not None:
        assert other_ca is not None
        result["refused"] = _tls_refusals(connect, tls_dir, other_ca)
    else:
        refused: dict = {}
        for label, user, password in (
            ("wrong_password", agent_user(1), "not-the-password"),
            ("no_credentials", None, None),
        ):
            _refused(label, lambda u=user, pw=password: _client(connect, u, pw), refused)
        result["refused"] = refused
    for token in tokens:
        token.undeclare()
    del subs, watch
    for session in (monitor, srv, *a.values()):
        session.close()
    return result


def main() -> None:
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("intrude")
    p.add_argument("--run", required=True)
    p.add_argument("--connect", nargs="+", required=True)
    p.add_argument("--ids", nargs="+", type=int, required=True)
    q = sub.add_parser("probe")
    q.add_argument("--run", required=True)
    q.add_argument("--connect", required=True)
    q.add_argument("--credentials")
    q.add_argument("--tls")
    q.add_argument("--other-ca")
    args = parser.parse_args()
    if args.command == "intrude":
        out = intrude(args.run, args.connect, args.ids)
    else:
        out = probe(args.run, args.connect, args.credentials, args.tls, args.other_ca)
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    sys.exit(main())
