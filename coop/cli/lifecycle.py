"""The life of a run's directory and of a run under the command line, shared by the commands
that run a scenario (coop.cli.runs, coop.cli.processes): the run directory made at the start
(config, topology copy, versions), the per-step recorder (and the live view around it,
--foxglove), the summary written at the end, and on a fault still (`summary_on_fault`); SIGINT
and SIGTERM kept until the loop's next step (`signals_stop_the_run`).

The physics, the record and the launcher are imported inside the functions: `coop agent`
imports this module's siblings and never loads mujoco.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, cast

from coop.core.errors import ConfigError, CoopError, Terminated
from coop.run import console

if TYPE_CHECKING:
    from coop.evaluation.summary import RunSummary
    from coop.results.record import StepRecorder
    from coop.scenario.scenarios import Scenario, ScenarioOptions
    from physics_server.node import StepSink


def resolved(opts: ScenarioOptions) -> ScenarioOptions:
    """The options with the defaults their scenario resolves written out: what the run dir
    records, and what a distributed run hands its processes, so that both describe the run
    `coop simulate` makes of `opts`."""
    from coop.results.rundir import resolved_options
    from coop.scenario.scenarios import build_scenario

    return resolved_options(build_scenario(opts))


def new_run_dir(
    out: Path | None, opts: ScenarioOptions, command: str, quiet: bool = False, name: str = ""
) -> Path:
    """Create the run directory (config, topology copy, versions) at `out` or
    runs/<UTC time>-<name or scenario>-<command>/ (`name`: an experiment's), and say where it
    is (on stderr; not when `quiet`). `opts` are resolved options (`resolved`)."""
    from coop.results.rundir import create_run_dir, default_run_dir

    default = default_run_dir(name or opts.scenario, command)
    run_dir = create_run_dir(out or default, opts, command)
    if not quiet:
        console.echo(f"run directory: {run_dir}", err=True)
    return run_dir


def open_run_dir(
    out: Path | None,
    opts: ScenarioOptions,
    command: str,
    record: bool,
    quiet: bool = False,
    name: str = "",
) -> Path | None:
    """The run directory of a command with --record/--no-record: created when `record`."""
    if record:
        return new_run_dir(out, opts, command, quiet, name)
    if out is not None:
        raise ConfigError("--out and --no-record exclude each other")
    return None


@contextmanager
def step_recorder(run_dir: Path | None) -> Iterator[StepRecorder | None]:
    """The per-step recorder writing into `run_dir` (None: no record); closed, with its
    last chunk written, however the run ends."""
    if run_dir is None:
        yield None
        return
    from coop.results.record import RECORD_FILE, StepRecorder

    with StepRecorder(run_dir / RECORD_FILE) as recorder:
        yield recorder


def foxglove_address(value: str | None, free: bool = False) -> tuple[str, int] | None:
    """--foxglove's (host, port), checked; foxglove-sdk's presence too. `free`: port 0 becomes
    a free port now (a distributed run's server listens on it, and this process says where)."""
    if value is None:
        return None
    from coop.results.live import free_port, parse_address, require_sdk

    require_sdk()
    host, port = parse_address(value)
    return host, free_port(host) if free and port == 0 else port


@contextmanager
def live_view(
    scenario: Scenario,
    address: tuple[str, int] | None,
    recorder: StepSink | None,
    run_dir: Path | None = None,
    quiet: bool = False,
) -> Iterator[StepSink | None]:
    """The run's step sink: `recorder`, served live on Foxglove's WebSocket protocol at
    `address` (coop.results.live) when one is given, with a Foxglove layout of its channels in
    `run_dir`; its URL on stderr unless `quiet`."""
    if address is None:
        yield recorder
        return
    from coop.results.live import LiveView
    from coop.results.mcap import write_layout

    with LiveView(scenario, *address, recorder=recorder) as live:
        layout = write_layout(live.view, run_dir) if run_dir is not None else None
        if not quiet:
            console.echo(f"foxglove: {live.url} (the Foxglove app: Open connection)", err=True)
            if layout is not None:
                console.echo(f"foxglove: its layout {layout} (Import layout)", err=True)
        yield live


def close_run_dir(run_dir: Path | None, summary: RunSummary | None) -> None:
    if run_dir is None or summary is None:
        return
    from coop.results.rundir import write_summary

    write_summary(run_dir, summary)


@contextmanager
def summary_on_fault(run_dir: Path | None, as_json: bool) -> Iterator[None]:
    """A run that ends on a fault still leaves its summary (up to the fault, with `error`) in
    the run directory where there is room, and on stdout with --json, before the error line.
    A record that could not be written (a full disk: RecordWriteError in process, a server
    summary's `record_error` distributed) ends in that one line, which says where the summary
    went, without the processes' log tails; any fault's line says if its summary was not
    written."""
    from coop.core.errors import RecordWriteError

    try:
        yield
    except CoopError as exc:
        summary = getattr(exc, "summary", None)
        note = None
        try:
            close_run_dir(run_dir, summary)
        except RecordWriteError as failed:
            note = f"summary not written ({failed})"
        if isinstance(exc, RecordWriteError) or (summary or {}).get("record_error"):
            if note is None and run_dir is not None and summary is not None:
                from coop.results.rundir import SUMMARY_FILE

                note = f"summary written to {run_dir / SUMMARY_FILE}"
            if getattr(exc, "logs", ""):
                exc.logs = ""  # type: ignore[attr-defined]  # RunFailed's: not about the disk
        if note is not None:
            exc.args = (f"{exc}; {note}",)  # the one line coop.cli.call prints
        if as_json and summary is not None:
            console.echo_json(summary)
        raise


@contextmanager
def signals_stop_the_run() -> Iterator[Callable[[], int | None]]:
    """While a run's loop goes (coop.run.inprocess, physics_server.process): SIGINT and SIGTERM
    do not raise where they land (inside a step, half recorded) but are kept, and the loop's
    `stop()` returns the first one's number, before its next step; a second signal raises at
    once (KeyboardInterrupt, Terminated: coop.cli.call's one line). A signal this process ignores
    (SIG_IGN: a background job of a shell script ignores SIGINT) stays ignored; outside the
    main thread, where no handler can be set, `stop()` is always None. The handlers before
    are put back."""
    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield lambda: None
        return

    def keep(signum: int, _frame: FrameType | None) -> None:
        if got:
            raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()
        got.append(signum)

    before = {
        s: signal.signal(s, keep)
        for s in (signal.SIGINT, signal.SIGTERM)
        if signal.getsignal(s) is not signal.SIG_IGN
    }
    try:
        yield lambda: got[0] if got else None
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)


def run_distributed_recorded(
    opts: ScenarioOptions,
    deadline: float,
    progress: console.Progress | None,
    run_dir: Path | None,
    as_json: bool,
    server_args: tuple[str, ...] = (),
    zenoh_profile: str | None = None,
    tls_dir: Path | None = None,
    router: bool = False,
    run: str | None = None,
) -> RunSummary:
    """run_distributed into `run_dir`; on a fault the run dir keeps the partial summary and
    --json still prints it before the error."""
    from coop.run.launcher import run_distributed

    with summary_on_fault(run_dir, as_json):
        summary = run_distributed(
            opts,
            deadline=deadline,
            progress=progress,
            record_dir=run_dir,
            server_args=server_args,
            zenoh_profile=zenoh_profile,
            tls_dir=tls_dir,
            router=router,
            run=run,
            announce=lambda line: console.echo(line, err=True),
        )
    return cast("RunSummary", summary)
