"""The Zenoh transport: the `Transport` of coop.wire.transport over Eclipse Zenoh, and the one
place that builds Zenoh configurations.

Default (embedded, nothing to install): peer mode on loopback, multicast scouting off, explicit
endpoints. Peers with gossip off do not forward for each other, so every pair of processes that
exchanges messages gets its own link: the server listens on tcp/127.0.0.1:<port>; agent i
listens on <port + i>, connects to the server and to each neighbour with a smaller id (so every
edge of the topology is one TCP link). Across hosts, point every process at a Zenoh router
instead (`--connect tcp/<router>:7447`, or a config file / ZENOH_CONFIG), which routes for them;
a router with access control (coop.wire.acl) wants each process's user and password (usrpwd).
With `--tls DIR` (coop.wire.tls) every link is Zenoh's TLS transport with mutual certificate
authentication, and every process but the router is its client: none listens, so no process
accepts a link the router's access control does not see.

Lockstep traffic is published reliable with congestion control BLOCK: the default DROP lost
half the messages at high rate on these machines. No project code runs on Zenoh's threads.

Profiles (PROFILES, `--zenoh-profile`): "tuned", the default, turns Zenoh's shared memory off
(1.10 uses it only for payloads above 3 KB, larger than any lockstep message, yet pays for it
on every put), uses the lowlatency unicast transport (no batching, no QoS priorities: the
project sets none) and wakes the loop through a queue.SimpleQueue (no lock per message unless
the loop is blocked waiting) and runs Zenoh's tasks on one thread pool ($ZENOH_RUNTIME,
ONE_POOL_RUNTIME, unless the user set it). "default" is Zenoh's own configuration with a
threading.Event per message (a lock and a notify each), as before. Measured with
coop.bench.floor (1 server + 4 agents, no compute, shared 2-core machine): tuned ~20-40 % more
steps/s and ~25 % less CPU per step in every process (the one pool: ~20 % of that). Processes
of the two profiles exchange messages (measured, both ways), so a router or a monitor with the
other profile still serves the run; the ACL router, TLS links and the distributed tests pass
under "tuned". Its cost: the lowlatency transport drops a put larger than ~48 KB silently
(measured in 1.10: 49 144 bytes arrive, 49 145 do not), so `publish` refuses payloads above
LOWLATENCY_MAX_PAYLOAD under it (the largest message of a 16-robot team, its Final, is ~2.4
KB).

Two kinds of subscription. The lockstep keys (`subscribe(key, lockstep=True)`: sensing, the
agents' steps) each get Zenoh's FIFO channel handler, which the process loop reads itself: a
sample goes from Zenoh's receiving thread into the channel and wakes the loop blocked on it,
with no Python thread in between (zenoh-python's callback handler hands each sample to a Python
thread of its own per subscription, ~40 us a message here). A lockstep loop waits for one
input at a time, the one its step needs next (`wait(timeout, inbox)`): the others queue in
their channels meanwhile. The control plane (ready, faults, finals, control, liveliness) keeps
callbacks: each appends to its inbox and signals, and a signal also wakes a loop blocked on a
channel (an empty sample put on that key with a session-local publisher, which never leaves
the process: a real payload is never empty). zenoh-python's recv() has no timeout, so one
alarm thread wakes a wait whose `timeout` passed; it sleeps until the latest deadline armed
and needs no notification unless a wait arms an earlier one (a pacer's slot end). Measured in
coop.bench.floor (`coop bench`, the floor's designs side by side).
"""

from __future__ import annotations

import json
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import zenoh

from coop.core.errors import ConfigError, SchemaError
from coop.wire.tls import TlsFiles, tls_endpoints

DEFAULT_PORT = 7650  # server endpoint of the embedded configuration; agent i uses PORT + i
LOOPBACK = "127.0.0.1"
ROUTER_PORT = 7447  # Zenoh's customary router port
ROUTER_LISTEN = f"tcp/0.0.0.0:{ROUTER_PORT}"  # `coop router` default: every interface
DEFAULT_ROUTER = f"tcp/{LOOPBACK}:{ROUTER_PORT}"  # where `coop health` looks by default

USER_ENV, PASSWORD_ENV = "COOP_ZENOH_USER", "COOP_ZENOH_PASSWORD"  # credentials for a router
# Zenoh 1.10's lowlatency transport silently drops larger puts (~48 KB; measured): refused
LOWLATENCY_MAX_PAYLOAD = 32 * 1024  # [bytes]


@dataclass(frozen=True)
class ZenohProfile:
    """How a session trades Zenoh features for speed (PROFILES; module docstring). None
    leaves Zenoh's own setting (or a config file's) alone."""

    name: str
    shared_memory: bool | None = None  # Zenoh's shared-memory transport optimisation
    lowlatency: bool | None = None  # the lowlatency unicast transport (turns QoS off)
    # How a subscription's callback wakes the process loop: "event" (threading.Event.set, a
    # lock per message) or "queue" (queue.SimpleQueue.put: no lock unless the loop waits)
    wake: str = "queue"
    # Run subscription callbacks on Zenoh's receiving thread (zenoh.handlers.Callback with
    # indirect=False) instead of zenoh-python's default hand-over to a Python thread
    direct_callbacks: bool = False
    # Zenoh's thread pools ($ZENOH_RUNTIME, RON; None: Zenoh's own): read once per process,
    # when its first session opens; a ZENOH_RUNTIME the user set wins (apply_runtime)
    runtime: str | None = None

    def apply_runtime(self) -> None:
        """Set $ZENOH_RUNTIME to this profile's pools, unless it is set: call before the
        process's first Zenoh session opens (later, Zenoh's pools exist and it is not read)."""
        if self.runtime is not None:
            os.environ.setdefault(ZENOH_RUNTIME_ENV, self.runtime)

    def apply(self, config: zenoh.Config) -> None:
        """Write this profile's entries into `config`."""
        if self.wake not in WAKES:
            raise ConfigError(f"Zenoh profile wake '{self.wake}' (valid: {', '.join(WAKES)})")
        if self.shared_memory is not None:
            config.insert_json5("transport/shared_memory/enabled", json.dumps(self.shared_memory))
        if self.lowlatency is not None:
            config.insert_json5("transport/unicast/lowlatency", json.dumps(self.lowlatency))
            if self.lowlatency:  # Zenoh refuses lowlatency with QoS
                config.insert_json5("transport/unicast/qos/enabled", "false")


WAKES = ("event", "queue")
ZENOH_RUNTIME_ENV = "ZENOH_RUNTIME"
# One worker thread for Zenoh's application and transmit pools, the receive, accept and network
# tasks handed over to the application pool: a process here has 2 of Zenoh's threads, not 4-6.
# On 2 cores shared by 1 + N processes fewer threads mean fewer wake-ups and switches: the floor
# (1 server + 4 agents, no compute) measured 851 -> 1060 steps/s, ~20 % less CPU per step.
ONE_POOL_RUNTIME = (
    "(rx: (handover: app), net: (handover: app), acc: (handover: app), "
    "app: (worker_threads: 1), tx: (worker_threads: 1))"
)
PROFILES = {
    "default": ZenohProfile("default", wake="event"),  # Zenoh's configuration, as before
    "tuned": ZenohProfile(
        "tuned", shared_memory=False, lowlatency=True, wake="queue", runtime=ONE_POOL_RUNTIME
    ),
}
DEFAULT_PROFILE = "tuned"  # measured faster (coop.bench.floor)


def profile_named(name: str) -> ZenohProfile:
    """The profile `name` (`--zenoh-profile`); ConfigError naming the valid ones."""
    try:
        return PROFILES[name]
    except KeyError:
        raise ConfigError(f"Zenoh profile '{name}' (valid: {', '.join(PROFILES)})") from None


def credentials_from_env() -> tuple[str | None, str | None]:
    """(user, password) for a router with access control, from COOP_ZENOH_USER and
    COOP_ZENOH_PASSWORD (None where unset)."""
    return os.environ.get(USER_ENV) or None, os.environ.get(PASSWORD_ENV) or None


@dataclass(frozen=True)
class ZenohSettings:
    """How one process joins the Zenoh network."""

    mode: str = "peer"  # "peer" | "client" | "router"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None  # a Zenoh JSON5 config; listen/connect are added to it
    gossip: bool = False
    # usrpwd credentials for a router with access control (coop.wire.acl). Only for links to such a
    # router: Zenoh 1.10 refuses a link on which one side sends credentials and the other has
    # no dictionary (measured), so the embedded peer layout must go without.
    user: str | None = None
    password: str | None = field(default=None, repr=False)
    extra: tuple[tuple[str, str], ...] = ()  # (config path, JSON value) inserted after the file
    # TLS with mutual authentication (coop.wire.tls): only tls/ links, with these files;
    # tcp/ endpoints become tls/ ones. Excludes user/password.
    tls: TlsFiles | None = None
    # Applied after a config file too, so that every process of a run has the same profile
    profile: ZenohProfile = PROFILES[DEFAULT_PROFILE]

    def to_config(self) -> zenoh.Config:
        path = self.config_file or os.environ.get("ZENOH_CONFIG")
        try:
            config = zenoh.Config.from_file(path) if path else zenoh.Config()
            for key, value in self.extra:
                config.insert_json5(key, value)
        except Exception as exc:  # zenoh raises ZError with a multi-line message
            where = f"'{path}'" if path else "entries"
            raise ConfigError(f"Zenoh config {where}: {str(exc).splitlines()[0]}") from None
        if self.mode not in ("peer", "client", "router"):
            raise ConfigError(f"Zenoh mode '{self.mode}' (valid: peer, client, router)")
        if bool(self.user) != bool(self.password):
            raise ConfigError(
                f"Zenoh credentials need both a user and a password ({USER_ENV} and {PASSWORD_ENV})"
            )
        if self.user and self.tls is not None:
            raise ConfigError(
                f"--tls authenticates by certificate: unset {USER_ENV} and {PASSWORD_ENV}"
            )
        if self.user:
            config.insert_json5("transport/auth/usrpwd/user", json.dumps(self.user))
            config.insert_json5("transport/auth/usrpwd/password", json.dumps(self.password))
        listen, connect = self.listen, self.connect
        if self.tls is not None:
            for key, value in self.tls.entries():
                config.insert_json5(key, value)
            listen, connect = tls_endpoints(listen), tls_endpoints(connect)
        config.insert_json5("mode", json.dumps(self.mode))
        self.profile.apply(config)
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
        if listen:
            config.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            config.insert_json5("connect/endpoints", json.dumps(list(connect)))
            # Processes start in any order: retry a missing listener quickly (default 1 s).
            config.insert_json5(
                "connect/retry",
                json.dumps(
                    {"period_init_ms": 50, "period_max_ms": 1000, "period_increase_factor": 2}
                ),
            )
        return config


def endpoint(port: int, host: str = LOOPBACK) -> str:
    return f"tcp/{host}:{port}"


def server_settings(port: int = DEFAULT_PORT) -> ZenohSettings:
    """The physics server of the embedded configuration: listens, connects to no one."""
    return ZenohSettings(listen=(endpoint(port),))


def agent_settings(
    agent_id: int, neighbours: Sequence[int], port: int = DEFAULT_PORT
) -> ZenohSettings:
    """Agent `agent_id` of the embedded configuration: its own listener, a link to the server
    and one to each neighbour with a smaller id."""
    connect = (endpoint(port),) + tuple(
        endpoint(port + j) for j in sorted(neighbours) if j < agent_id
    )
    return ZenohSettings(listen=(endpoint(port + agent_id),), connect=connect)


def settings_from_options(
    role_settings: ZenohSettings,
    connect: Sequence[str] | None,
    listen: Sequence[str] | None,
    config_file: str | os.PathLike[str] | None,
    mode: str | None = None,
    profile: str | None = None,
    tls: TlsFiles | None = None,
) -> ZenohSettings:
    """The settings a process's options ask for (`--connect`, `--listen`, `--zenoh-config`,
    `--zenoh-mode`, `--zenoh-profile`, `--tls`): explicit endpoints or a config file replace
    `role_settings`, the process's place in the embedded loopback layout (server_settings,
    agent_settings). `profile` (a PROFILES name; None: DEFAULT_PROFILE) applies to either.

    A process that only connects (`--connect ROUTER`, no `--listen`) is a Zenoh client: a
    router does not forward between the peers attached to it (they are meant to reach each
    other directly), so peers behind one router never hear each other, while the router
    routes everything for its clients. COOP_ZENOH_USER / COOP_ZENOH_PASSWORD authenticate the
    process to a router with access control (`coop router --acl-from`); the embedded layout
    has no router and ignores them.

    With `tls` (`--tls DIR`: this process's files, coop.wire.tls) the process is a client of
    the router at `--connect` over TLS with its certificate (tcp/ endpoints become tls/), and
    listens nowhere: no process accepts a direct link, so all traffic passes the router's
    access control; COOP_ZENOH_USER / COOP_ZENOH_PASSWORD are not used.

    Raises:
        ConfigError: `mode` not peer or client, or a mode other than the layout's without
            endpoints or a config file; `profile` not in PROFILES; with `tls`, `listen`, a
            mode other than client, or neither `connect` nor a config file.
    """
    if mode is not None and mode not in ("peer", "client"):
        raise ConfigError(f"--zenoh-mode '{mode}' (valid: peer, client)")
    chosen = profile_named(profile or DEFAULT_PROFILE)
    if tls is not None:
        if listen:
            raise ConfigError(
                "--tls: a process is a client of the router and accepts no links "
                "(--listen is the router's: `coop router --tls DIR --listen EP`)"
            )
        if mode not in (None, "client"):
            raise ConfigError(f"--tls: --zenoh-mode '{mode}' (valid with --tls: client)")
        if not connect and not config_file:
            raise ConfigError(
                "--tls needs --connect ROUTER, e.g. tls/127.0.0.1:7447 (`coop router --tls DIR`)"
            )
        return ZenohSettings(
            mode="client",
            connect=tls_endpoints(connect or ()),
            config_file=os.fspath(config_file) if config_file else None,
            tls=tls,
            profile=chosen,
        )
    if connect or listen or config_file:
        if mode is None:
            mode = "client" if connect and not listen else "peer"
        user, password = credentials_from_env()
        return ZenohSettings(
            mode=mode,
            connect=tuple(connect or ()),
            listen=tuple(listen or ()),
            config_file=os.fspath(config_file) if config_file else None,
            user=user,
            password=password,
            profile=chosen,
        )
    if mode is not None and mode != role_settings.mode:
        raise ConfigError(
            "--zenoh-mode needs --connect, --listen or --zenoh-config (the "
            "embedded loopback layout is peer-to-peer)"
        )
    return replace(role_settings, profile=chosen)


def probe_liveliness(
    connect: Sequence[str], key: str | None, timeout: float, tls: TlsFiles | None = None
) -> tuple[bool, str]:
    """Open a short-lived client session to the router(s) at `connect` and report
    (healthy, why): healthy when a router answers and, if `key` is given, at least one
    liveliness token matching `key` is alive in the network it routes for. `timeout` [s]
    bounds the connection and the query each. `tls`: over TLS with these files (the
    monitor's), else with the credentials of the environment, if any. Never raises for an
    unreachable router."""
    user, password = credentials_from_env() if tls is None else (None, None)
    if tls is not None:
        connect = tls_endpoints(connect)
    config = ZenohSettings(
        mode="client", connect=tuple(connect), user=user, password=password, tls=tls
    ).to_config()
    # A client that cannot reach its router fails the open after `timeout` instead of
    # retrying for ever (the default for sessions that wait for a router to appear).
    config.insert_json5("connect/timeout_ms", json.dumps(int(timeout * 1000)))
    config.insert_json5("connect/exit_on_failure", "true")
    try:
        session = zenoh.open(config)
    except Exception as exc:
        why = str(exc).splitlines()[0].split(" at /")[0]  # without Zenoh's Rust source line
        return False, f"no Zenoh router at {', '.join(connect)}: {why}"
    try:
        routers = list(session.info.routers_zid())
        if not routers:
            return False, f"no Zenoh router at {', '.join(connect)}"
        if key is None:
            return True, f"router {routers[0]} at {', '.join(connect)}"
        alive = sorted(
            {
                str(reply.ok.key_expr)
                for reply in session.liveliness().get(key, timeout=timeout)
                if reply.ok is not None
            }
        )
        if not alive:
            return False, f"no liveliness token matches '{key}'"
        return True, ", ".join(alive)
    finally:
        session.close()


@dataclass
class _Inbox:
    """What one control-plane subscription has received and the process has not drained yet."""

    _queue: deque[bytes] = field(default_factory=deque)

    def drain(self) -> list[bytes]:
        out = []
        q = self._queue
        while q:
            out.append(q.popleft())
        return out


class _ChannelInbox:
    """One lockstep subscription: Zenoh's FIFO channel, read by the process loop itself. An
    empty payload is a wake-up (ZenohTransport._signal), never a message: dropped here."""

    def __init__(self, subscriber: Any, waker: zenoh.Publisher):
        self._try_recv = subscriber.try_recv  # the transport keeps the subscriber declared
        self.recv = subscriber.recv
        self.waker = waker  # session-local: puts an empty sample in this channel
        self.pending: list[bytes] = []  # the payload a wait took out of the channel

    def drain(self) -> list[bytes]:
        out, self.pending = self.pending, []
        try_recv = self._try_recv
        sample = try_recv()
        while sample is not None:
            payload = sample.payload.to_bytes()
            if payload:
                out.append(payload)
            sample = try_recv()
        return out


# Samples a lockstep channel holds (a lockstep key carries ~1 per step). A full channel (a
# flood) holds Zenoh's receiving thread until the loop drains it: at its next poll, at the
# latest when its current wait times out (the alarm's wake-up is a local put, which does not
# need that thread), so a flood on one key stalls the others for one wait, never for good.
CHANNEL_CAPACITY = 4096


class _Alarm:
    """Wakes the process loop when the deadline of its current wait has passed: one thread that
    sleeps until the latest deadline armed. Arming a later deadline (each wait of a loop in
    lockstep) only writes it; an earlier one (a pacer's slot end) notifies the thread."""

    def __init__(self, wake: Callable[[], None]):
        self._wake = wake
        self._deadline: float | None = None
        self._cond = threading.Condition(threading.Lock())
        self._closed = False
        self._thread: threading.Thread | None = None

    def arm(self, deadline: float) -> None:
        current = self._deadline
        if current is not None and deadline >= current:
            self._deadline = deadline  # the thread sees it when it wakes for the old one
            return
        with self._cond:
            self._deadline = deadline
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="coop-alarm", daemon=True)
                self._thread.start()
            self._cond.notify()

    def _run(self) -> None:
        with self._cond:
            while not self._closed:
                deadline = self._deadline
                if deadline is None:
                    self._cond.wait()
                    continue
                remaining = deadline - time.monotonic()
                if remaining > 0:
                    self._cond.wait(remaining)
                    continue
                self._deadline = None
                self._wake()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify()


class ZenohTransport:
    """publish/subscribe over one Zenoh session, plus liveliness and a wake-up signal (the
    settings' profile says which: a threading.Event or a queue.SimpleQueue of tokens).
    Lockstep subscriptions are FIFO channels, waited on one at a time (module docstring)."""

    def __init__(self, settings: ZenohSettings):
        profile = settings.profile
        if settings.mode != "router":  # a router serves every session: it keeps Zenoh's pools
            profile.apply_runtime()
        try:
            self.session = zenoh.open(settings.to_config())
        except ConfigError:
            raise
        except Exception as exc:
            raise ConfigError(f"cannot open a Zenoh session: {str(exc).splitlines()[0]}") from None
        self.profile = profile
        self._max_payload = LOWLATENCY_MAX_PAYLOAD if profile.lowlatency else None
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[Any] = []  # kept alive: undeclared when dropped
        self._tokens: list[zenoh.LivelinessToken] = []
        # One of the two wake-up signals, by profile: `_signal()` from any thread, `wait` here
        self._event = threading.Event()
        self._arrivals: queue.SimpleQueue[None] = queue.SimpleQueue()
        self._notify: Callable[[], None] = (
            self._event.set if profile.wake == "event" else partial(self._arrivals.put, None)
        )
        self._waiting_on: _ChannelInbox | None = None  # the channel the loop is blocked on
        self._woken = False  # a signal came since the loop's last wait began
        self._alarm = _Alarm(self._signal)

    def _signal(self) -> None:
        """Wake the process loop, whether it waits for the signal or on a channel."""
        self._woken = True
        self._notify()
        channel = self._waiting_on
        if channel is not None:
            channel.waker.put(b"")

    def _handler(
        self, on_sample: Callable[[zenoh.Sample], None]
    ) -> zenoh.handlers.Callback[zenoh.Sample]:
        # indirect=False: called on the receiving thread of Zenoh (the profile's choice)
        return zenoh.handlers.Callback(on_sample, indirect=not self.profile.direct_callbacks)

    # ---- data plane -------------------------------------------------------------------------
    def publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
            )
            self._publishers[key] = pub
        return pub

    def publish(self, key: str, payload: bytes) -> None:
        if self._max_payload is not None and len(payload) > self._max_payload:
            raise SchemaError(
                f"a payload of {len(payload)} bytes on '{key}': the '{self.profile.name}' "
                f"Zenoh profile (lowlatency transport) carries at most {self._max_payload}",
                "oversized",
            )
        self.publisher(key).put(payload)

    def subscribe(self, key: str, lockstep: bool = False) -> _Inbox | _ChannelInbox:
        """The inbox of `key`: a FIFO channel for a lockstep key (waited on by `wait`), else a
        callback's queue that signals the loop."""
        if lockstep:
            subscriber = self.session.declare_subscriber(
                key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY)
            )
            waker = self.session.declare_publisher(
                key, allowed_destination=zenoh.Locality.SESSION_LOCAL
            )
            self._subscribers.append(subscriber)
            return _ChannelInbox(subscriber, waker)
        inbox = _Inbox()
        append, signal = inbox._queue.append, self._signal

        def on_sample(sample: zenoh.Sample) -> None:
            append(sample.payload.to_bytes())
            signal()

        self._subscribers.append(self.session.declare_subscriber(key, self._handler(on_sample)))
        return inbox

    def matched(self, key: str) -> bool:
        """Whether the publisher on `key` currently reaches at least one subscriber."""
        # zenoh 1.10's stub says matching_status is a bool; it is a MatchingStatus (measured)
        return bool(self.publisher(key).matching_status.matching)  # type: ignore[attr-defined]

    def wait(self, timeout: float, inbox: object = None) -> bool:
        """Block until a message arrived since the last call (or `timeout` [s] passed). With a
        lockstep `inbox`: until a message arrives on it, a signal (a control-plane message, a
        liveliness change, `wake`) or the timeout; what arrived is read with its `drain`.
        True unless the timeout passed."""
        if isinstance(inbox, _ChannelInbox):
            return self._wait_on(inbox, timeout)
        if self.profile.wake == "event":
            got = self._event.wait(timeout)
            self._event.clear()
            self._woken = False
            return got
        arrivals = self._arrivals
        self._woken = False
        if arrivals.empty():
            try:
                arrivals.get(timeout=max(timeout, 0.0))
            except queue.Empty:
                return False
        while not arrivals.empty():  # one token per message: they are in their inboxes
            arrivals.get_nowait()
        return True

    def _wait_on(self, channel: _ChannelInbox, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        self._waiting_on = channel  # from here a signal also puts a wake-up in the channel
        try:
            if self._woken:  # a signal came since the last wait: nothing to wait for
                self._woken = False
                return True
            self._alarm.arm(deadline)
            payload = channel.recv().payload.to_bytes()
        finally:
            self._waiting_on = None
        if payload:  # a message: drain() returns it first
            channel.pending.append(payload)
            return True
        self._woken = False  # a wake-up: a signal, or the alarm
        return time.monotonic() < deadline

    def wake(self) -> None:
        self._signal()

    # ---- liveliness ---------------------------------------------------------------------------
    def declare_alive(self, key: str) -> None:
        self._tokens.append(self.session.liveliness().declare_token(key))

    def watch_liveliness(self, key: str, on_change: Callable[[str, bool], None]) -> None:
        """Call on_change(key, alive) for tokens matching `key`, present ones included."""
        signal = self._signal

        def on_sample(sample: zenoh.Sample) -> None:
            on_change(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            signal()

        self._subscribers.append(
            self.session.liveliness().declare_subscriber(
                key, self._handler(on_sample), history=True
            )
        )

    def close(self) -> None:
        self._alarm.close()
        for token in self._tokens:
            token.undeclare()
        self._tokens.clear()
        try:
            self.session.close()
        except Exception:  # closing twice or after the peer vanished is not an error
            pass


ROUTER_LOSS_GRACE = 0.5  # [s] the tokens of a dead router's clients vanish before its link


def router_lost(
    transport: ZenohTransport, settings: ZenohSettings, grace: float = ROUTER_LOSS_GRACE
) -> bool:
    """Whether this Zenoh client has lost its router(s) (a router's death: every other process
    of the run then looks lost too, their tokens vanishing with it, so the router is what to
    name). The session may still list the router for a moment after the others' tokens went
    with it: asked again until `grace` [s] has passed. False for a peer or router, or a
    closed session."""
    if settings.mode != "client":
        return False
    t_end = time.monotonic() + grace
    while True:
        try:
            if not list(transport.session.info.routers_zid()):
                return True
        except Exception:  # closed: not the router's doing
            return False
        if time.monotonic() >= t_end:
            return False
        time.sleep(0.02)
