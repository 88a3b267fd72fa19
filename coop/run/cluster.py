"""A sweep's points as tasks on a Dask distributed cluster: `coop sweep --dask ADDRESS` (a
running scheduler) or `--dask local:N` (a LocalCluster of N workers), the optional extra
`pip install -e '.[cluster]'`.

Each point is one task running coop.run.sweep.run_point, as a process of the local pool runs
it, so its numbers are the pool's (same seed, same bits); this process, the client, hands each
result to the sweep's journal as it arrives (coop.run.sweep.Journal). A point whose worker dies
is run again by Dask on another worker: a point's run is idempotent (its run directory made
anew, its ports found free from its own block). One that took down more workers than
`distributed.scheduler.allowed-failures` is in the table as an error, not in the journal, so
a resume runs it again. A lost scheduler ends the sweep with one line; the journal keeps what
finished, and the same sweep into the same directory resumes it.

local:N workers are nanny-supervised processes of one thread each (a point starts processes,
builds MuJoCo: nothing else beside it), each started by its nanny with
`distributed.worker.multiprocessing-method`, spawn by default: no forked Zenoh or MuJoCo state;
Dask's profiler is off in them (PROFILER).
Dask's own log lines below CRITICAL stay off the console (coop.run.console is the console).
"""

from __future__ import annotations

import logging
import re
import signal
import threading
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from types import FrameType
from typing import TYPE_CHECKING, Any

from coop.core.errors import ConfigError, CoopError, RunFailed, Terminated

if TYPE_CHECKING:
    from distributed import Client

    from coop.run.sweep import Finished, PointTask

LOCAL = "local:"
CONNECT_TIMEOUT_S = 5.0  # [s] for a scheduler to answer before the sweep is refused
INSTALL_HINT = "pip install -e '.[cluster]'"
# Dask's statistical profiler samples a worker's task thread every 10 ms, in the point's
# process: off in local:N's workers (measured: 5 s points ~14 % slower with it, ~4.5 % without,
# than in the pool). Remote workers: DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False.
PROFILER = "distributed.worker.profile.enabled"
_SCHEDULER = re.compile(
    r"(?:(?P<scheme>tcp|tls)://)?(?P<host>[\w.-]+|\[[0-9A-Fa-f:.]+\]):(?P<port>\d+)"
)
_VALID = "tcp://HOST:PORT, tls://HOST:PORT, HOST:PORT, or local:N for N >= 1 local workers"


@dataclass(frozen=True)
class Address:
    """Where the points run: a scheduler's address, or `workers` of a LocalCluster."""

    scheduler: str | None  # tcp://host:port; None: a LocalCluster of this process
    workers: int = 0

    def __str__(self) -> str:
        return self.scheduler or f"{LOCAL}{self.workers}"


def parse_address(text: str) -> Address:
    """`--dask`'s value, checked: local:N (N >= 1) or a scheduler's [tcp|tls://]HOST:PORT."""
    if text.startswith(LOCAL):
        count = text[len(LOCAL) :]
        if not count.isdigit() or int(count) < 1:
            raise ConfigError(f"--dask '{text}': local:N needs a number of workers N >= 1")
        return Address(None, int(count))
    match = _SCHEDULER.fullmatch(text)
    if match is None or not 0 < int(match["port"]) < 65536:
        raise ConfigError(f"--dask '{text}' is not a scheduler address (valid: {_VALID})")
    return Address(f"{match['scheme'] or 'tcp'}://{match['host']}:{int(match['port'])}")


def require_distributed() -> None:
    """ConfigError unless Dask distributed (the `cluster` extra) can be imported."""
    try:
        import distributed  # noqa: F401
    except ImportError as exc:
        raise ConfigError(f"--dask needs Dask distributed ({exc}): {INSTALL_HINT}") from None


def check_reachable(address: Address) -> None:
    """ConfigError unless `address`'s scheduler answers within CONNECT_TIMEOUT_S (a LocalCluster
    is always there: it is started with the sweep)."""
    if address.scheduler is not None:
        _client(address.scheduler).close()


@contextmanager
def connect(address: Address) -> Iterator[Client]:
    """A client of the scheduler at `address`, or of a LocalCluster started for it (closed,
    its workers stopped, on the way out)."""
    import dask
    from distributed import Client, LocalCluster

    if address.scheduler is not None:
        client = _client(address.scheduler)
        try:
            yield client
        finally:
            client.close()
        return
    with (
        dask.config.set({PROFILER: False}),  # read by the nannies, handed to their workers
        LocalCluster(
            n_workers=address.workers,
            threads_per_worker=1,
            processes=True,  # nanny workers, each its own spawned process
            dashboard_address=None,
            silence_logs=logging.CRITICAL,  # the workers' log level
        ) as cluster,
        Client(cluster, set_as_default=False) as client,
    ):
        yield client


def _client(scheduler: str) -> Client:
    from distributed import Client

    try:
        return Client(scheduler, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ConfigError(
            f"no Dask scheduler answers at {scheduler} within {CONNECT_TIMEOUT_S:g} s "
            f"({type(exc).__name__}; start one with `dask scheduler`)"
        ) from None


def run_points(
    address: Address, tasks: list[PointTask], finished: Finished
) -> dict[int, dict[str, Any]]:
    """Every task on the cluster at `address`, each reported to `finished` as its future ends
    (distributed.as_completed); returns {point index: error summary} of the points lost with
    their workers (module docstring). Ctrl-C or SIGTERM cancels the futures and closes the
    client; the points finished so far have been reported."""
    from distributed import as_completed

    from coop.run.sweep import run_point

    lost: dict[int, dict[str, Any]] = {}
    with _quiet_logs(), connect(address) as client, _sigterm_interrupts():
        futures = {
            client.submit(
                run_point, *task.args(), key=f"coop-point-{task.index}-{uuid.uuid4().hex}"
            ): task.index
            for task in tasks
        }
        try:
            for future in as_completed(futures, loop=client.loop):
                index = futures[future]
                if future.status == "finished":
                    finished(index, future.result())
                else:
                    lost[index] = _failed(address, index, future)
        except BaseException:
            try:
                client.cancel(list(futures))
            except Exception:  # the scheduler may be gone: nothing left to cancel
                pass
            raise
    return lost


def _failed(address: Address, index: int, future: Any) -> dict[str, Any]:
    """The error summary of a point lost with its workers; any other failure of a future ends
    the sweep (CoopError: the scheduler went away, a worker cannot run a point at all)."""
    from distributed.scheduler import KilledWorker

    if future.status == "cancelled":
        raise RunFailed(
            f"the Dask scheduler at {address} went away (point {index} cancelled): the "
            "finished points are in the journal; run the same sweep into the same --out to resume"
        )
    exc = future.exception()
    if isinstance(exc, KilledWorker):
        return {"error": f"its workers died while running it ({type(exc).__name__})"}
    raise CoopError(
        f"point {index} could not run on the Dask cluster at {address}: "
        f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''} (is the project "
        f"installed, the same version, on every worker? {INSTALL_HINT})"
    )


@contextmanager
def _sigterm_interrupts() -> Iterator[None]:
    """SIGTERM takes Ctrl-C's path (Terminated) while the points run, so that the client
    cancels its futures and closes; only in the main thread, and only where nothing else
    handles SIGTERM (cli.py's run commands do); the handler before is put back."""
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL
    ):
        yield
        return

    def terminated(_signum: int, _frame: FrameType | None) -> None:
        raise Terminated()

    before = signal.signal(signal.SIGTERM, terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, before)


@contextmanager
def _quiet_logs() -> Iterator[None]:
    """Dask's log lines in this process (its handler on the `distributed` logger: the
    scheduler's of a LocalCluster, the client's traceback when its scheduler goes away) held
    below CRITICAL while the points run: what a sweep must say, it says in one line."""
    handlers = logging.getLogger("distributed").handlers
    before = [h.level for h in handlers]
    for handler in handlers:
        handler.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        for handler, level in zip(handlers, before, strict=True):
            handler.setLevel(level)
