"""`coop run|simulate --foxglove [HOST:]PORT`: the run live in Foxglove while it steps.

A LiveView is the run's step sink (physics_server.node.StepSink) around its recorder (or
none, with --no-record): every block of steps goes to the recorder as before, and the last
step of a block is served on Foxglove's WebSocket protocol by foxglove-sdk's server
(`foxglove.start_server`, the `foxglove` extra), at most LIVE_HZ times a second of wall time.
The view asks for no block sooner than the run writes one (every BLOCK_STEPS steps, and with a
record every 0.1 s of wall time): ~6-10 publications a second at this machine's lockstep rates.

The channels are the MCAP export's (coop.results.foxglove), created when the view opens,
before the run's first step, so a client that connects early sees them all. Their messages are
the record's values of that step (the same JSON), stamped with the step's simulated time,
which the server also broadcasts as its time. Only the channels a client subscribes to are
built (nothing while none does). The constant channels (the URDFs, the box) are sent again
after each new subscription. The meshes of the URDFs (package://example-robot-data/...) are
served by the server's asset handler, from example-robot-data's directory only.

In a distributed run the view lives in the server process (`coop server --foxglove`), beside
the record.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from coop.core.errors import ConfigError
from coop.results.foxglove import LATCHED, MESH_PACKAGE, NS_PER_S, SERIES, VIEW, TeamView
from coop.results.record import BlockFields, header_for

if TYPE_CHECKING:
    from coop.evaluation.block import StepBlock
    from coop.scenario.scenarios import Scenario
    from physics_server.node import StepSink

LIVE_HZ = 30.0  # [Hz] of wall time: the live view's rate at most
DEFAULT_HOST = "127.0.0.1"
INSTALL = "pip install -e '.[foxglove]'"


def parse_address(text: str) -> tuple[str, int]:
    """--foxglove's value, PORT or HOST:PORT (0: a free port), as (host, port); ConfigError
    naming the value otherwise."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or DEFAULT_HOST
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"--foxglove {text!r}: not PORT or HOST:PORT (a port is 0-65535)")
    return host, int(port)


def free_port(host: str) -> int:
    """A TCP port free on `host` now (the kernel's choice)."""
    import socket

    with socket.socket() as s:
        try:
            s.bind((host, 0))
        except OSError as exc:
            raise ConfigError(f"--foxglove {host}: cannot listen there ({exc.strerror})") from None
        return int(s.getsockname()[1])


def require_sdk() -> Any:
    """The foxglove module; ConfigError saying how to install it where it is missing."""
    try:
        import foxglove
    except ImportError:
        raise ConfigError(f"--foxglove needs foxglove-sdk: {INSTALL}") from None
    return foxglove


class LiveView:
    """The step sink that serves the run live (module docstring) and hands every block to
    `recorder`. Open at construction (listening on `host`:`port`); use as a context manager
    or call `close`. `subscribed` is set at the first subscription of a client."""

    def __init__(
        self,
        scenario: Scenario,
        host: str = DEFAULT_HOST,
        port: int = 8765,
        recorder: StepSink | None = None,
        rate: float = LIVE_HZ,
        name: str = "coop",
    ):
        foxglove = require_sdk()
        from foxglove.websocket import Capability

        self.recorder = recorder
        self.header = header_for(scenario)
        self.view = TeamView(self.header, scenario)
        self.dt_ns = round(scenario.options.dt * NS_PER_S)
        self.period = 1.0 / rate
        self.subscribed = threading.Event()
        self._latch = threading.Event()  # a new subscription: send the constant channels
        self._fields = BlockFields(self.header)
        self._next = 0.0  # [s] monotonic: the next publication at the earliest
        self.published = 0  # steps published
        self.context = foxglove.Context()
        self.channels = [
            foxglove.Channel(
                c.topic,
                schema=foxglove.Schema(name=c.schema_name, encoding="jsonschema", data=c.schema),
                message_encoding="json",
                context=self.context,
                metadata=c.metadata,
            )
            for c in self.view.channels
        ]
        try:
            self.server = foxglove.start_server(
                name=name,
                host=host,
                port=port,
                context=self.context,
                capabilities=[Capability.Time],
                server_listener=_listener(self),
                asset_handler=_mesh_asset,
            )
        except Exception as exc:  # the SDK's error for a port in use, a bad host
            raise ConfigError(
                f"--foxglove {host}:{port}: cannot listen ({str(exc).splitlines()[0]})"
            ) from None
        self.host, self.port = host, int(self.server.port)

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    # -- the step sink ------------------------------------------------------------------------
    def begin(self, scenario: Scenario) -> None:
        if self.recorder is not None:
            self.recorder.begin(scenario)

    def due(self, pending: int) -> bool:
        """The recorder's due: the view takes the blocks as they come and asks for none
        sooner (a block's metrics cost the server a fixed time: coop bench foxglove measured
        blocks of 17 steps against 100 at 0.70-0.88 of the steps/s)."""
        return self.recorder is not None and self.recorder.due(pending)

    def write(self, block: StepBlock) -> None:
        """`block` to the recorder, and its last step to the clients if one is due."""
        if self.recorder is not None:
            self.recorder.write(block)
        if block.n == 0:
            return
        fields = self._fields(block)  # every block: the links' lost counts run on
        now = time.monotonic()
        if now < self._next:
            return
        self._next = now + self.period
        watched = {c for c, channel in enumerate(self.channels) if channel.has_sinks()}
        if watched:
            self._publish({name: a[-1] for name, a in fields.items()}, watched)

    def _publish(self, values: dict[str, Any], watched: set[int]) -> None:
        """The step of `values` on the channels `watched` (those with a subscriber)."""
        ns = int(values["k"]) * self.dt_ns
        kinds: tuple[str, ...] = (SERIES, VIEW)
        if self._latch.is_set():
            self._latch.clear()
            kinds = (SERIES, VIEW, LATCHED)
        for c, message in self.view.messages(values, ns, kinds, only=watched):
            self.channels[c].log(json.dumps(message, allow_nan=False).encode(), log_time=ns)
        self.server.broadcast_time(ns)
        self.published += 1

    # -- closing ------------------------------------------------------------------------------
    def close(self) -> None:
        self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(
        self, kind: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _listener(live: LiveView) -> Any:
    """A foxglove.websocket.ServerListener that notes each subscription (called on the SDK's
    threads); the listener's other callbacks are its defaults."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client: Any, channel: Any) -> None:
            live._latch.set()
            live.subscribed.set()

    return Listener()


def _mesh_asset(uri: str) -> bytes | None:
    """A mesh of the URDFs (package://example-robot-data/<path>), from example-robot-data's
    directory; None for anything else."""
    from coop.core.robots import example_robot_data_dir

    if not uri.startswith(MESH_PACKAGE):
        return None
    root = example_robot_data_dir().resolve()
    path = (root / uri[len(MESH_PACKAGE) :]).resolve()
    if not path.is_relative_to(root) or not path.is_file():
        return None
    return Path(path).read_bytes()
