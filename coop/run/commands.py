"""The body of every `coop` command: cli.py declares the options and calls one function here.

Each function takes the command's options as plain values, prints what the command prints
(coop.run.console) and returns its exit code; a project error (coop.core.errors) propagates,
and cli.py turns it into one line and the error's exit code.

The imports of the physics, the figures and the video are inside the functions that need
them: `coop agent` runs `agent` below, and an agent process never loads mujoco
(agents/__init__.py); `coop --help` stays quick.
"""

from __future__ import annotations

import json
import signal
import threading
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any, TypeGuard

from coop.core.errors import ConfigError, CoopError, Terminated
from coop.run import console

if TYPE_CHECKING:
    from coop.results.record import StepRecorder
    from coop.scenario.scenarios import ScenarioOptions

ALPHA_SEED = 0  # seed of the configurations sampled for alpha: the same report every time
LOAD_TOPOLOGY = "ring16.yaml"  # `coop bench load`'s default team (in topologies/)
SOAK_TOPOLOGY = "ring4.yaml"  # `coop bench soak`'s: the demo's


@dataclass(frozen=True)
class ScenarioArgs:
    """A run's options as the command line gives them; `options()` validates them."""

    scenario: str | None
    topology: Path | None = None
    seconds: float | None = None
    control: str | None = None
    noise: bool = True
    seed: int = 0
    geometry_error: float = 0.0
    options_json: str | None = None  # from the launcher: replaces all the others
    gains: str = "default"  # a gain set of coop.core.config.GAIN_SETS
    estimator: str | None = None  # EstimatorConfig.kind; None: the default
    backend: str | None = None  # "numpy" | "numba"; None: $COOP_BACKEND, else numba

    def options(self) -> ScenarioOptions:
        from coop.scenario.scenarios import options_from_args

        return options_from_args(
            self.scenario,
            self.topology,
            self.seconds,
            self.control,
            self.noise,
            self.seed,
            self.geometry_error,
            self.options_json,
            self.gains,
            self.estimator,
            self.backend,
        )


# ---- run directories ----------------------------------------------------------------------------
def _resolved(opts: ScenarioOptions) -> ScenarioOptions:
    """The options with the defaults their scenario resolves written out: what the run dir
    records, and what a distributed run hands its processes, so that both describe the run
    `coop simulate` makes of `opts`."""
    from coop.results.rundir import resolved_options
    from coop.scenario.scenarios import build_scenario

    return resolved_options(build_scenario(opts))


def _create_run_dir(
    out: Path | None, opts: ScenarioOptions, command: str, quiet: bool = False
) -> Path:
    """Create the run directory (config, topology copy, versions) at `out` or
    runs/<UTC time>-<scenario>-<command>/, and say where it is (on stderr; not when `quiet`).
    `opts` are resolved options (_resolved)."""
    from coop.results.rundir import create_run_dir, default_run_dir

    run_dir = create_run_dir(out or default_run_dir(opts.scenario, command), opts, command)
    if not quiet:
        console.echo(f"run directory: {run_dir}", err=True)
    return run_dir


def _open_run_dir(
    out: Path | None, opts: ScenarioOptions, command: str, record: bool, quiet: bool = False
) -> Path | None:
    """The run directory of a command with --record/--no-record: created when `record`."""
    if record:
        return _create_run_dir(out, opts, command, quiet)
    if out is not None:
        raise ConfigError("--out and --no-record exclude each other")
    return None


@contextmanager
def _recorder(run_dir: Path | None) -> Iterator[StepRecorder | None]:
    """The per-step recorder writing into `run_dir` (None: no record); closed, with its
    last chunk written, however the run ends."""
    if run_dir is None:
        yield None
        return
    from coop.results.record import RECORD_FILE, StepRecorder

    with StepRecorder(run_dir / RECORD_FILE) as recorder:
        yield recorder


def _close_run_dir(run_dir: Path | None, summary: dict[str, Any] | None) -> None:
    if run_dir is None or summary is None:
        return
    from coop.results.rundir import write_summary

    write_summary(run_dir, summary)


@contextmanager
def _summary_on_fault(run_dir: Path | None, as_json: bool) -> Iterator[None]:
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
            _close_run_dir(run_dir, summary)
        except RecordWriteError as failed:
            note = f"summary not written ({failed})"
        if isinstance(exc, RecordWriteError) or (summary or {}).get("record_error"):
            if note is None and run_dir is not None and summary is not None:
                from coop.results.rundir import SUMMARY_FILE

                note = f"summary written to {run_dir / SUMMARY_FILE}"
            if getattr(exc, "logs", ""):
                exc.logs = ""  # type: ignore[attr-defined]  # RunFailed's: not about the disk
        if note is not None:
            exc.args = (f"{exc}; {note}",)  # the one line cli.py prints
        if as_json and summary is not None:
            console.echo_json(summary)
        raise


@contextmanager
def _signals_stop_the_run() -> Iterator[Callable[[], int | None]]:
    """While a run's loop goes (coop.run.inprocess, physics_server.process): SIGINT and SIGTERM
    do not raise where they land (inside a step, half recorded) but are kept, and the loop's
    `stop()` returns the first one's number, before its next step; a second signal raises at
    once (KeyboardInterrupt, Terminated: cli.py's one line). A signal this process ignores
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


def _run_distributed_recorded(
    opts: ScenarioOptions,
    deadline: float,
    progress: console.Progress | None,
    run_dir: Path | None,
    as_json: bool,
    server_args: tuple[str, ...] = (),
    zenoh_profile: str | None = None,
    tls_dir: Path | None = None,
    router: bool = False,
) -> dict[str, Any]:
    """run_distributed into `run_dir`; on a fault the run dir keeps the partial summary and
    --json still prints it before the error."""
    from coop.run.launcher import run_distributed

    with _summary_on_fault(run_dir, as_json):
        return run_distributed(
            opts,
            deadline=deadline,
            progress=progress,
            record_dir=run_dir,
            server_args=server_args,
            zenoh_profile=zenoh_profile,
            tls_dir=tls_dir,
            router=router,
        )


# ---- runs: simulate, run, demo ------------------------------------------------------------------
def simulate(args: ScenarioArgs, *, as_json: bool, out: Path | None, record: bool) -> int:
    """`coop simulate`: the scenario in this process, recorded into a run directory. SIGINT
    (Ctrl-C) or SIGTERM stops it before its next step: Interrupted, with the summary of the
    steps that ran (`interrupted_at_step`) in the run directory (exit code 130 / 143)."""
    from coop.results.rundir import resolved_options
    from coop.run.inprocess import run_inprocess
    from coop.scenario.scenarios import build_scenario

    opts = args.options()
    scenario = build_scenario(opts)
    run_dir = _open_run_dir(out, resolved_options(scenario), "simulate", record, quiet=as_json)
    with (
        console.progress(f"{args.scenario} in-process", opts.steps, not as_json) as progress,
        _recorder(run_dir) as recorder,
        _summary_on_fault(run_dir, as_json),
        _signals_stop_the_run() as stop,
    ):
        summary = run_inprocess(scenario, progress=progress, recorder=recorder, stop=stop).summary
    _close_run_dir(run_dir, summary)
    console.emit(summary, as_json)
    return 0


def run(
    args: ScenarioArgs,
    *,
    as_json: bool,
    deadline: float,
    out: Path | None,
    record: bool,
    sets: Sequence[str] | None,
    mode: str,
    on_agent_loss: str,
    hold_steps: int,
    realtime: float,
    zenoh_profile: str | None = None,
    tls_dir: Path | None = None,
    router: bool = False,
    given: Mapping[str, str] | None = None,
) -> int:
    """`coop run`: the scenario distributed (server and one process per robot), or one point
    of an experiment file (args.scenario ends in .yaml), in the given mode. `tls_dir`
    (`--tls`): through a TLS router with certificate-keyed access control (coop.wire.tls).
    `given`: where each option's value came from ("COMMANDLINE", "ENVIRONMENT", "DEFAULT"):
    an experiment takes the options given, and refuses the distributed ones typed with
    --mode inprocess."""
    given = given or {}
    from physics_server.team import check_policy

    check_policy(on_agent_loss, hold_steps, realtime)  # before a run directory is made
    server_args = (
        "--on-agent-loss",
        on_agent_loss,
        "--hold-steps",
        str(hold_steps),
        "--realtime",
        str(realtime),
    )
    if _is_experiment(args.scenario):
        if tls_dir is not None:
            raise ConfigError("--tls runs a scenario, not an experiment file")
        typed = [_flag(name) for name in DISTRIBUTED_OPTIONS if given.get(name) == "COMMANDLINE"]
        if mode == "inprocess" and typed:
            raise ConfigError(
                f"{', '.join(typed)}: options of a distributed run, not --mode inprocess"
            )
        return _run_experiment(
            Path(args.scenario),
            _experiment_sets(sets, args, given),
            mode,
            seed=args.seed if given.get("seed", "DEFAULT") != "DEFAULT" else None,
            as_json=as_json,
            deadline=deadline,
            out=out,
            record=record,
            distributed=(server_args, zenoh_profile, router),
        )
    if mode != "distributed":
        raise ConfigError(
            f"--mode {mode}: `coop run` runs a scenario distributed (--mode chooses for an "
            f"experiment file); `coop simulate {args.scenario}` runs it in this process"
        )
    if sets:
        raise ConfigError(
            f"--set {sets[0]}: --set overrides an experiment file's options; a scenario takes "
            "its options as flags (coop run --help)"
        )
    from coop.run.launcher import check_distributed
    from coop.scenario.topology import load_topology

    opts = _resolved(args.options())
    topology = load_topology(opts.topology)
    check_distributed(topology, deadline)
    if tls_dir is not None:
        from coop.wire.tls import check_tls_dir, run_processes

        check_tls_dir(tls_dir, run_processes(topology))  # before a run directory is made
    run_dir = _open_run_dir(out, opts, "run", record, quiet=as_json)
    with console.progress(f"{args.scenario} distributed", opts.steps, not as_json) as progress:
        summary = _run_distributed_recorded(
            opts, deadline, progress, run_dir, as_json, server_args, zenoh_profile, tls_dir, router
        )
    _close_run_dir(run_dir, summary)
    console.emit(summary, as_json)
    return 0


def _is_experiment(arg: str | None) -> TypeGuard[str]:
    return arg is not None and arg.endswith((".yaml", ".yml"))


# `coop run`'s options that only a distributed run uses (cli.py's parameter names)
DISTRIBUTED_OPTIONS = ("on_agent_loss", "hold_steps", "realtime", "zenoh_profile", "router")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _experiment_sets(
    sets: Sequence[str] | None, args: ScenarioArgs, given: Mapping[str, str]
) -> list[str]:
    """--set options, plus the scenario options given the usual way (they win): each option
    given (`given`: its source, "COMMANDLINE" or "ENVIRONMENT"; not "DEFAULT"), whatever its
    value (--noise, --gains default: back to the defaults the experiment changed)."""
    from coop.core.config import GAIN_SETS, Gains

    def is_given(name: str) -> bool:
        return given.get(name, "DEFAULT") != "DEFAULT"

    out = list(sets or [])
    if is_given("topology") and args.topology is not None:
        out.append(f"topology={args.topology.resolve()}")
    if is_given("seconds") and args.seconds is not None:
        out.append(f"seconds={args.seconds}")
    if is_given("control") and args.control is not None:
        out.append(f"control={args.control}")
    if is_given("estimator") and args.estimator is not None:
        out.append(f"estimator.kind={args.estimator}")
    if is_given("backend") and args.backend is not None:
        out.append(f"backend={args.backend}")
    if is_given("noise"):
        out.append(f"noise={'true' if args.noise else 'false'}")
    if is_given("geometry_error"):
        out.append(f"geometry_error={args.geometry_error}")
    if is_given("gains"):
        if args.gains not in GAIN_SETS:
            raise ConfigError(f"--gains '{args.gains}' (valid: {', '.join(GAIN_SETS)})")
        # every gain some set names: this set's value, else the default
        named = dict.fromkeys(name for values in GAIN_SETS.values() for name in values)
        chosen = GAIN_SETS[args.gains]
        out += [f"gains.{n}={chosen.get(n, getattr(Gains(), n))}" for n in named]
    return out


def _run_experiment(
    path: Path,
    sets: list[str],
    mode: str,
    *,
    as_json: bool,
    deadline: float,
    out: Path | None,
    record: bool,
    distributed: tuple[tuple[str, ...], str | None, bool],
    seed: int | None = None,
) -> int:
    """`coop run EXPERIMENT.yaml`: one run of the experiment (its first seed, or `seed`; no
    sweep). `distributed`: the server's policy options, the Zenoh profile and whether through
    a router of the run's own, for --mode distributed."""
    from coop.run.sweep import MODES, run_options
    from coop.scenario.experiment import load_experiment

    if mode not in MODES:
        raise ConfigError(f"unknown mode '{mode}' (valid: {', '.join(MODES)})")
    exp = load_experiment(path, sets)
    if exp.sweep and not as_json:
        console.echo(
            f"note: {path} has a sweep; running its base point (coop sweep runs the grid)",
            err=True,
        )
    opts = _resolved(exp.options(seed=seed))
    if mode == "distributed":
        from coop.run.launcher import check_distributed
        from coop.scenario.topology import load_topology

        check_distributed(load_topology(opts.topology), deadline)  # before the run directory
    run_dir = _open_run_dir(out, opts, "run", record, quiet=as_json)
    with console.progress(f"{exp.name} {mode}", opts.steps, not as_json) as progress:
        if mode == "inprocess":
            with (
                _recorder(run_dir) as recorder,
                _summary_on_fault(run_dir, as_json),
                _signals_stop_the_run() as stop,
            ):
                summary = run_options(opts, mode, progress=progress, recorder=recorder, stop=stop)
        else:
            server_args, zenoh_profile, router = distributed
            summary = _run_distributed_recorded(
                opts, deadline, progress, run_dir, as_json, server_args, zenoh_profile, None, router
            )
    summary = {"experiment": exp.name, **summary}
    _close_run_dir(run_dir, summary)
    console.emit(summary, as_json)
    return 0


def demo(out: Path | None) -> int:
    """`coop demo`: `coop run case2` with the paper's settings, then its figures."""
    from coop.results.plots import plot_run
    from coop.results.rundir import load_run
    from coop.run.launcher import run_distributed

    opts = _resolved(ScenarioArgs("case2").options())
    run_dir = _create_run_dir(out, opts, "demo")
    with (
        console.progress("case2 distributed (demo)", opts.steps, True) as progress,
        _summary_on_fault(run_dir, False),  # a failed or interrupted run: its summary
    ):
        summary = run_distributed(opts, progress=progress, record_dir=run_dir)
    _close_run_dir(run_dir, summary)
    console.print_summary(summary)
    result = plot_run(load_run(run_dir))
    console.echo(
        f"figures: {result.report} ({len(result.figures)} PNGs in "
        f"{result.report.parent / 'figures'})"
    )
    return 0


# ---- the processes of a distributed run: server, agent, router, health -------------------------
def server(
    args: ScenarioArgs,
    *,
    run_name: str,
    port: int,
    deadline: float,
    connect: Sequence[str] | None,
    listen: Sequence[str] | None,
    zenoh_config: Path | None,
    zenoh_mode: str | None,
    zenoh_profile: str | None = None,
    tls_dir: Path | None = None,
    on_agent_loss: str,
    hold_steps: int,
    realtime: float,
    hold_wait: float = 0.0,
    as_json: bool,
    jsonl: bool,
    record: bool,
    record_dir: Path | None,
    out: Path | None,
) -> int:
    """`coop server`: the physics server of a distributed run. With `record`, its own run
    directory (at `out` or under runs/); with `record_dir` (the launcher's), only the record,
    into that existing directory. `jsonl`: progress and result as JSON lines (the launcher's).
    SIGINT or SIGTERM ends the run at its current step (physics_server.process): the summary
    of the steps that ran, marked `interrupted_at_step`, exit code 128 + the signal (130 /
    143). Kept from the start of this body (a signal while the physics loads ends the run at
    step 0, with its summary): the launcher forwards its interrupt to a server that may still
    be starting."""
    with _signals_stop_the_run() as stop:
        from coop.results.rundir import resolved_options
        from coop.scenario.scenarios import build_scenario
        from coop.wire.tls import SERVER, tls_files
        from coop.wire.zenoh_transport import server_settings, settings_from_options
        from physics_server.process import run_server

        opts = args.options()
        tls = tls_files(tls_dir, SERVER) if tls_dir is not None else None
        settings = settings_from_options(
            server_settings(port), connect, listen, zenoh_config, zenoh_mode, zenoh_profile, tls
        )
        if record_dir is not None and (out is not None or not record):
            raise ConfigError("--record-dir excludes --out and --no-record")
        from coop.run.launcher import check_deadline

        check_deadline(deadline)  # before a run directory is made
        scenario = build_scenario(opts)
        run_dir = None  # the directory this process makes, and writes the summary into
        if record_dir is None:
            quiet = as_json or jsonl
            run_dir = record_dir = _open_run_dir(
                out, resolved_options(scenario), "server", record, quiet
            )

        def progress(k: int, n: int) -> None:
            console.echo_json({"progress": [k, n]})

        try:
            with _recorder(record_dir) as recorder:
                result = run_server(
                    scenario,
                    settings,
                    run_name,
                    deadline=deadline,
                    progress=progress if jsonl else None,
                    recorder=recorder,
                    on_agent_loss=on_agent_loss,
                    hold_steps=hold_steps,
                    realtime=realtime,
                    hold_wait=hold_wait,
                    stop=stop,
                )
        except CoopError as exc:
            if jsonl:
                console.echo_json({"summary": None, "error": str(exc)})
            raise
        _close_run_dir(run_dir, result.summary)
        if jsonl:
            console.echo_json({"summary": result.summary, "error": result.error})
        else:
            console.emit(result.summary, as_json)
        if result.error is None:
            return 0
        if not jsonl:
            console.echo(f"error: {result.error}", err=True)
        return 1 if result.interrupted is None else 128 + result.interrupted


def agent(
    args: ScenarioArgs,
    *,
    agent_id: int,
    run_name: str,
    port: int,
    server_timeout: float,
    connect: Sequence[str] | None,
    listen: Sequence[str] | None,
    zenoh_config: Path | None,
    zenoh_mode: str | None,
    zenoh_profile: str | None = None,
    tls_dir: Path | None = None,
    rejoin: bool,
    fail_at_step: int | None,
) -> int:
    """`coop agent`: robot `agent_id`'s controller process until the server ends the run.
    Imports agents, coop.scenario and coop.wire only: never the physics."""
    from agents.process import run_agent
    from coop.scenario.scenarios import agent_config, build_scenario
    from coop.scenario.topology import load_topology
    from coop.wire.tls import agent_process, tls_files
    from coop.wire.zenoh_transport import agent_settings, settings_from_options

    opts = args.options()
    topo = load_topology(opts.topology)
    if agent_id not in topo.ids:
        raise ConfigError(
            f"agent id {agent_id} is not in topology '{topo.name}' "
            f"(ids: {', '.join(map(str, topo.ids))})"
        )
    tls = tls_files(tls_dir, agent_process(agent_id)) if tls_dir is not None else None
    settings = settings_from_options(
        agent_settings(agent_id, topo.neighbours(agent_id), port),
        connect,
        listen,
        zenoh_config,
        zenoh_mode,
        zenoh_profile,
        tls,
    )
    scenario = build_scenario(opts)
    outcome = run_agent(
        agent_config(scenario, agent_id),
        settings,
        run_name,
        scenario.impairments,
        opts.seed,
        server_timeout=server_timeout,
        rejoin=rejoin,
        fail_at_step=fail_at_step,
    )
    console.echo(f"agent {agent_id}: {outcome.reason} after {outcome.steps} steps", err=True)
    return 0 if outcome.reason == "finished" else 1


def router(
    *,
    listen: Sequence[str] | None,
    acl_from: Path | None,
    run_name: str,
    credentials: Path | None,
    write_acl: Path | None,
    print_acl: bool,
    zenoh_profile: str | None = None,
    tls_dir: Path | None = None,
) -> int:
    """`coop router`: a Zenoh router, with access control from a topology (`acl_from`), until
    Ctrl-C. With `tls_dir` (`--tls`): TLS links only, each process authenticated by its
    certificate, the access control keyed on the certificates' common names."""
    import time

    from coop.wire.zenoh_transport import (
        DEFAULT_PROFILE,
        ROUTER_LISTEN,
        ZenohSettings,
        ZenohTransport,
        profile_named,
    )

    endpoints = tuple(listen or [ROUTER_LISTEN])
    extra: tuple[tuple[str, str], ...] = ()
    tls = None
    if acl_from is None:
        if credentials is not None or write_acl is not None or print_acl:
            raise ConfigError("--credentials, --write-acl and --print-acl need --acl-from")
    if tls_dir is not None:
        from coop.wire import tls as tls_names

        if credentials is not None:
            raise ConfigError(
                "--credentials is the password path: --tls authenticates by certificate"
            )
        tls = tls_names.tls_files(tls_dir, tls_names.ROUTER)
        endpoints = tls_names.tls_endpoints(endpoints)
    if acl_from is not None and tls is not None:
        from coop.scenario.topology import load_topology
        from coop.wire import acl

        topo = load_topology(acl_from)
        config = acl.tls_router_config(topo, run_name, tls, endpoints)
        if print_acl:
            console.echo(json.dumps(config, indent=2))
            return 0
        if write_acl is not None:
            write_acl.write_text(json.dumps(config, indent=2) + "\n")
        extra = (("access_control", json.dumps(config["access_control"])),)
        console.echo(
            f"access control: run '{run_name}', topology '{topo.name}', TLS certificates "
            f"{', '.join(acl.common_names(topo))} of the CA in {tls.ca}",
            err=True,
        )
    elif acl_from is not None:
        from coop.scenario.topology import load_topology
        from coop.wire import acl

        topo = load_topology(acl_from)
        credentials = credentials or Path(f"coop-{run_name}-credentials.txt")
        config = acl.router_config(topo, run_name, credentials, endpoints)
        if print_acl:
            console.echo(json.dumps(config, indent=2))
            return 0
        _, created = acl.ensure_credentials(credentials, topo)
        if write_acl is not None:
            write_acl.write_text(json.dumps(config, indent=2) + "\n")
        extra = acl.router_entries(topo, run_name, credentials)
        console.echo(
            f"access control: run '{run_name}', topology '{topo.name}', users "
            f"{', '.join(acl.users(topo))}; passwords "
            f"{'written to' if created else 'from'} {credentials}",
            err=True,
        )
    settings = ZenohSettings(
        mode="router",
        listen=endpoints,
        extra=extra,
        tls=tls,
        profile=profile_named(zenoh_profile or DEFAULT_PROFILE),
    )
    transport = ZenohTransport(settings)
    console.echo(f"router listening on {', '.join(settings.listen)}", err=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        transport.close()
    return 0


def health(
    *,
    connect: Sequence[str] | None,
    agent_id: int | None,
    key: str | None,
    run_name: str,
    timeout: float,
    tls_dir: Path | None = None,
) -> int:
    """`coop health`: 0 if a router answers (and the liveliness token is alive), else 1.
    `tls_dir`: over TLS, with the monitor's certificate."""
    from coop.wire.keys import liveliness_key
    from coop.wire.tls import MONITOR, tls_files
    from coop.wire.zenoh_transport import DEFAULT_ROUTER, probe_liveliness

    if key is None and agent_id is not None:
        key = liveliness_key(run_name, agent_id)
    endpoints = tuple(connect or (DEFAULT_ROUTER,))
    tls = tls_files(tls_dir, MONITOR) if tls_dir is not None else None
    ok, detail = probe_liveliness(endpoints, key, timeout, tls)
    console.echo(("healthy: " if ok else "unhealthy: ") + detail, err=not ok)
    return 0 if ok else 1


def certs(topology: Path, *, out: Path, hosts: Sequence[str], days: int, force: bool) -> int:
    """`coop certs`: a CA and a key and certificate per process of `topology` into `out`
    (coop.run.certs)."""
    from coop.run.certs import make_certs
    from coop.scenario.topology import load_topology
    from coop.wire.tls import CA_CERT, processes

    made = make_certs(processes(load_topology(topology)), out, hosts=hosts, days=days, force=force)
    console.echo(
        f"certificates in {made.directory}: CA {CA_CERT}, and for {', '.join(made.processes)} "
        f"(keys 0600; the CA's key ca-key.pem signs more: keep it off the robots)",
        err=True,
    )
    return 0


# ---- experiments and results: sweep, plot, export, render, replay -------------------------------
def sweep(
    experiment: Path,
    *,
    jobs: int,
    mode: str,
    sets: Sequence[str] | None,
    out: Path | None,
    as_json: bool,
) -> int:
    """`coop sweep`: an experiment's grid x seeds, `jobs` at a time, resumable from its journal;
    the results table, summaries and heatmaps."""
    from datetime import UTC, datetime

    from coop.run.sweep import run_sweep, write_sweep
    from coop.scenario.experiment import load_experiment

    exp = load_experiment(experiment, sets or [])
    n = len(exp.points())
    out = out or Path("sweeps") / f"{exp.name}-{datetime.now(UTC):%Y%m%dT%H%M%SZ}"
    if not as_json:
        console.echo(
            f"{exp.name}: {n} runs ({' x '.join(f'{len(v)} {a}' for a, v in exp.sweep)}"
            f"{' x ' if exp.sweep else ''}{len(exp.seeds)} seeds), {jobs} jobs, "
            f"{mode}",
            err=True,
        )
    out.mkdir(parents=True, exist_ok=True)
    journal = out / "journal.jsonl"
    with console.progress(f"{exp.name} sweep", n, True) as progress:
        result = run_sweep(exp, mode, jobs, progress=progress, journal=journal)
    paths = write_sweep(result, out, tuple(sets or ()))
    failed = [r for r in result.rows if r["error"]]
    if as_json:
        console.echo_json(
            {
                "out": str(out),
                "runs": len(result.rows),
                "failed": len(failed),
                "files": {k: str(v) for k, v in paths.items()},
            }
        )
    else:
        for path in paths.values():
            console.echo(str(path))
        if failed:
            console.echo(
                f"{len(failed)} of {len(result.rows)} runs failed (column 'error')", err=True
            )
    return 0


def plot(run_dir: Path, *, out: Path | None, dpi: int) -> int:
    """`coop plot`: the paper's figures of a run and their index report.md."""
    from coop.results.plots import plot_run
    from coop.results.rundir import load_run

    result = plot_run(load_run(run_dir), out, dpi=dpi)
    for path in result.figures.values():
        console.echo(str(path))
    for text in result.skipped:
        console.echo(f"skipped: {text}", err=True)
    console.echo(f"report: {result.report}")
    return 0


def export(run_dir: Path, *, csv: bool, mcap: bool = False, out: Path | None) -> int:
    """`coop export`: a run's record as CSV files and/or an MCAP file."""
    from coop.results.export import export_csv
    from coop.results.mcap import MCAP_FILE, export_mcap
    from coop.results.rundir import load_run

    if not csv and not mcap:
        raise ConfigError("choose an export format (valid: --csv, --mcap)")
    run = load_run(run_dir)
    if csv:
        paths = export_csv(run, out)
        console.echo(f"{len(paths)} CSV files in {paths[0].parent if paths else out}")
    if mcap:
        if out is None:
            target = None
        elif Path(out).suffix == ".mcap" and not csv:
            target = Path(out)
        else:
            target = Path(out) / MCAP_FILE
        result = export_mcap(run, target)
        console.echo(
            f"{result.path}: {result.channels} channels, {result.messages} messages "
            "(MCAP, JSON; Foxglove, PlotJuggler)"
        )
    return 0


def render(
    run_dir: Path,
    *,
    fps: float,
    video_format: str,
    width: int | None,
    height: int | None,
    out: Path | None,
) -> int:
    """`coop render`: a video and four snapshots of a run's recorded motion."""
    from coop.results.render import select_gl_backend

    select_gl_backend()  # before MuJoCo is imported
    from coop.results.render import render_run
    from coop.results.rundir import load_run

    result = render_run(
        load_run(run_dir), out, fps=fps, width=width, height=height, fmt=video_format
    )
    console.echo(
        f"video: {result.video} ({result.frames} frames at {result.fps:g} fps, "
        f"MUJOCO_GL={result.gl})"
    )
    console.echo(f"snapshots ({result.snapshot_note}):")
    for path in result.snapshots:
        console.echo(f"  {path}")
    return 0


def replay(run_dir: Path, *, as_json: bool, tolerance: float | None = None) -> int:
    """`coop replay`: re-run a run directory's configuration; 0 if it matches the record (bit
    for bit on the record's platform; within `tolerance` of each field's range on another:
    coop.run.replay), else 1 (naming the first differing step and field)."""
    from coop.results.rundir import load_run
    from coop.run.replay import REPLAY_TOLERANCE, replay_run

    if tolerance is not None and not (0 < tolerance < 1):
        raise ConfigError(f"--tolerance {tolerance:g}: must be > 0 and < 1 (a fraction)")
    recorded = load_run(run_dir)
    total = min(recorded.options.steps, recorded.n) if recorded.options is not None else 0
    with console.progress("replay", total, not as_json) as progress:
        result = replay_run(recorded, progress=progress, tolerance=tolerance or REPLAY_TOLERANCE)
    dev = result.deviation
    assert dev is not None
    if as_json:
        console.echo_json(
            {
                "match": result.match,
                "basis": result.basis,
                "bitwise": result.bitwise,
                "same_platform": result.same_platform,
                "recorded_on": result.recorded_on.describe() if result.recorded_on else None,
                "replayed_on": result.replayed_on.describe() if result.replayed_on else None,
                "recorded_hash": result.recorded_hash,
                "replayed_hash": result.replayed_hash,
                "recorded_steps": result.recorded_steps,
                "compared_steps": result.compared_steps,
                "first_difference": result.first_difference,
                "largest_deviation": dev.largest,
                "tolerance": dev.tolerance,
                "first_step_beyond_tolerance": (
                    int(recorded["k"][dev.first_beyond]) if dev.first_beyond >= 0 else None
                ),
                "version_changes": result.version_changes,
            }
        )
        return 0 if result.match else 1
    for line in _replay_lines(result, recorded):
        console.echo(line)
    for pkg, (before, now) in result.version_changes.items():
        console.echo(f"note: {pkg} was {before} when recorded, is {now} now", err=True)
    return 0 if result.match else 1


def _replay_lines(result: Any, recorded: Any) -> list[str]:
    """What `coop replay` prints of a ReplayResult (coop.run.replay)."""
    dev = result.deviation
    verdict = "match" if result.match else "MISMATCH"
    here = result.replayed_on.describe()
    if result.same_platform is False:
        where = f"recorded on {result.recorded_on.describe()}, replayed on {here}"
    elif result.same_platform is None:
        where = f"replayed on {here}; the record does not say its platform (judged bit for bit)"
    else:
        where = f"recorded and replayed on {here}"
    steps = f"{result.compared_steps} of the {result.recorded_steps} recorded steps"
    if result.bitwise:
        lines = [f"{verdict} (bit for bit, {result.basis}): {where}"]
    elif result.same_platform is False:
        lines = [f"{verdict} ({result.basis}, not bitwise): {where}"]
        if dev.within:
            lines.append(f"equal to {dev.largest:.0e} over {steps}")
        else:
            k = int(recorded["k"][dev.first_beyond])
            lines.append(
                f"beyond {dev.tolerance:.0e} from step {k} (t = {k * recorded.header.dt:g} s), "
                f"field '{dev.first_beyond_field}'; largest {dev.largest:.1e} in "
                f"'{dev.field}' at step {int(recorded['k'][dev.at])}: this run amplifies "
                "rounding (README, Replay); equal bit for bit only on the record's platform"
            )
    else:
        lines = [f"{verdict} ({result.basis}): {where}"]
    if recorded.options is not None and recorded.n < recorded.options.steps:
        why = (recorded.summary or {}).get("error") or "no summary: the run was killed"
        lines.append(
            f"a partial record: {recorded.n} of the run's {recorded.options.steps} steps "
            f"({console.clip(why, 120)}); replayed those steps"
        )
    if result.recorded_hash is not None or result.replayed_hash is not None:
        lines.append(
            f"state hash: recorded {result.recorded_hash}, replayed {result.replayed_hash}"
        )
    if result.first_difference is None:
        lines.append(f"the {result.compared_steps} recorded steps are identical")
    else:
        k, name = result.first_difference
        lines.append(
            f"the records first differ at step {k}, field '{name}'"
            + (
                f" (largest difference {dev.largest:.1e} of a field's range, at step "
                f"{int(recorded['k'][dev.at])} in '{dev.field}')"
                if result.same_platform is not False
                else ""
            )
        )
    return lines


# ---- sweeps side by side -------------------------------------------------------------------------
def compare(sweep_dirs: Sequence[Path], *, out: Path, dpi: int, as_json: bool) -> int:
    """`coop compare`: finished sweeps side by side (coop.results.sweep_compare): heatmaps on
    shared scales for grids of two axes, lines against the delay for one-axis sweeps, each with
    layer 0's predicted break."""
    from coop.results.sweep_compare import load_sweep, write_heatmaps, write_lines

    tables = [load_sweep(d) for d in sweep_dirs]
    shapes = {len(t.experiment.axes) for t in tables}
    if len(shapes) != 1 or not shapes <= {1, 2}:
        raise ConfigError(
            "coop compare: give sweeps of one axis each or of two axes each, got "
            + ", ".join(f"{t.directory} ({len(t.experiment.axes)} axes)" for t in tables)
        )
    path = (write_lines if shapes == {1} else write_heatmaps)(tables, out, dpi)
    if as_json:
        console.echo_json(
            {
                "out": str(path),
                "sweeps": [
                    {"dir": str(t.directory), "label": t.label, "margin_ms": t.margin_ms}
                    for t in tables
                ],
            }
        )
    else:
        console.echo(f"{len(tables)} sweeps compared: {path}")
    return 0


# ---- topology check -----------------------------------------------------------------------------
def topology_check(path: Path) -> int:
    """`coop topology check`: validate a topology file; its Laplacian spectrum, lambda_L and
    the gain report (alpha sampled over the team's robot types)."""
    import numpy as np

    from agents.delay_margin import DELAY_BOUND
    from agents.gains import (
        friction_diagonal,
        gain_report,
        jacobian_bound,
        prediction_horizon_limit,
        reference_delay_margin,
    )
    from coop.core.config import REFERENCE_LAWS, Gains
    from coop.scenario.scenarios import ScenarioOptions
    from coop.scenario.topology import load_topology, spectrum

    topo = load_topology(path)
    robots = [a.robot for a in topo.agents]
    alpha = jacobian_bound(robots, np.random.default_rng(ALPHA_SEED))
    report = gain_report(Gains(), topo.laplacian(), alpha, friction_diagonal(robots))
    console.echo(
        f"{topo.name}: {topo.n} agents, {len(topo.edges)} edges, leaders "
        f"{[a.id for a in topo.agents if a.leader]}"
    )
    console.echo(
        "Laplacian spectrum: "
        + " ".join(f"{abs(v):.4f}" if abs(v) < 1e-12 else f"{v:.4f}" for v in spectrum(topo))
    )
    console.echo(f"lambda_L = {report.lambda_L:.4f}, alpha = {alpha:.3f}")
    for line in report.warnings() or ["all gain conditions met"]:
        console.echo(line)
    in_use = Gains()
    dt = ScenarioOptions.model_fields["dt"].default  # [s] the control period
    console.echo(
        f"layer 0 delay margin (linearised; dt = {dt * 1e3:g} ms; own state current, each "
        f"neighbour d steps old; searched to {DELAY_BOUND} steps):"
    )
    for law in REFERENCE_LAWS:
        gains = in_use.model_copy(update={"reference_law": law})
        margin = reference_delay_margin(topo.laplacian(), topo.leader_mask(), gains, dt, curve=())
        console.echo(f"  {margin.describe()}")
    linear = in_use.model_copy(update={"reference_law": "linear"})
    limit = prediction_horizon_limit(topo.laplacian(), topo.leader_mask(), linear, dt)
    if limit is not None and limit >= 0:
        reach = "every delay searched" if limit >= DELAY_BOUND else f"{limit} steps of delay"
        console.echo(
            f"  linear, neighbours predicted by their age (agents/prediction.py): stable to "
            f"{reach}; gains.prediction_horizon <= {limit} keeps the margin above"
        )
    console.echo(
        f"  in use: {in_use.reference_law} (gains.reference_law), prediction "
        + (f"to {in_use.prediction_horizon} steps" if in_use.prediction_horizon else "off")
        + " (gains.prediction_horizon)"
    )
    return 0


# ---- benchmarks ---------------------------------------------------------------------------------
def bench(
    agents: int,
    seconds: float,
    *,
    backends: Sequence[str],
    zenoh_profile: str | None,
    floor_seconds: float,
    as_json: bool,
) -> int:
    """`coop bench`: case 2 in-process and distributed per backend, the Zenoh floor."""
    from coop.run.bench import bench as run_bench

    result = run_bench(
        agents,
        seconds,
        backends=backends,
        zenoh_profile=zenoh_profile,
        floor_seconds=floor_seconds,
    )
    if as_json:
        console.echo_json(result)
    else:
        console.print_bench(result)
    return 0


def bench_load(
    topology: Path | None, seconds: float, *, window: float, port: int | None, as_json: bool
) -> int:
    """`coop bench load`: one watched distributed run of a large team (default ring16)."""
    return _bench_watched(topology, LOAD_TOPOLOGY, seconds, window, port, as_json)


def bench_soak(
    topology: Path | None,
    seconds: float,
    *,
    window: float,
    port: int | None,
    as_json: bool,
    wall: float | None = None,
) -> int:
    """`coop bench soak`: the demo's run (default ring4) watched for a long time (`wall` [s]:
    stopped after that much wall time)."""
    return _bench_watched(topology, SOAK_TOPOLOGY, seconds, window, port, as_json, wall)


def _bench_watched(
    topology: Path | None,
    default_topology: str,
    seconds: float,
    window: float,
    port: int | None,
    as_json: bool,
    wall: float | None = None,
) -> int:
    """One case-2 run watched (coop.run.bench.load); exit code 1 on a lost step."""
    from coop.run.bench import load
    from coop.scenario.scenarios import TOPOLOGY_DIR

    topology = topology or TOPOLOGY_DIR / default_topology
    options = ScenarioArgs("case2", topology, seconds).options()
    result = load(options, port=port, window=window, wall=wall)
    if as_json:
        console.echo_json(result)
    else:
        _print_load(result, seconds, window)
    if result["error"] or result["lost_steps"]:
        console.echo(
            f"error: {result['error'] or 'lost steps'}: {result['steps']} of "
            f"{result['steps_expected']} steps",
            err=True,
        )
        if result["logs"]:
            console.echo(result["logs"], err=True)
        return 1
    return 0


_MEMORY_COLUMNS = {  # header: key of a process's memory figures (coop.run.bench.memory_figures)
    "peak RSS": "peak_rss_mb",
    "at 10 %": "rss_early_mb",
    "end": "rss_end_mb",
    "growth": "growth_mb",
    "growth %": "growth_pct",
    "slope": "slope_mb_per_min",
    "series slope": "expected_mb_per_min",
}


def _print_load(result: dict[str, Any], seconds: float, window: float) -> None:
    """`bench load` / `soak` figures: the run's, the step-time windows, memory per process."""
    from rich.console import Console
    from rich.table import Table

    stopped = (
        f", stopped at the {result['wall_limit_s']:g} s wall-time limit after "
        f"{result['steps']} steps"
        if result["stopped_at_wall_limit"]
        else ""
    )
    console.print_figures(
        f"case 2 distributed, {result['topology']}, {seconds:g} s simulated{stopped}",
        result,
        skip=("memory", "step_us_window_medians", "logs"),
    )
    console.echo(
        f"step time median per {window:g} s window (us): "
        + " ".join(f"{v:.0f}" for v in result["step_us_window_medians"])
    )
    memory = Table(
        title=f"memory (MB; {result['memory_samples']} samples, about 1 a "
        "second; slopes over the second half, MB/min)"
    )
    memory.add_column("process")
    for header in _MEMORY_COLUMNS:
        memory.add_column(header, justify="right")
    for name, fig in result["memory"].items():
        memory.add_row(
            name, *("-" if fig[c] is None else f"{fig[c]:.3g}" for c in _MEMORY_COLUMNS.values())
        )
    Console().print(memory)
    slopes = {n: f["slope_mb_per_min"] for n, f in result["memory"].items()}
    agents = [v for n, v in slopes.items() if n.startswith("agent") and v is not None]
    if slopes.get("server") is not None and agents:
        console.echo(
            f"RSS slope over the second half [MB/min]: server {slopes['server']:.3f}, agents "
            f"max {max(agents):.3f} (median {sorted(agents)[len(agents) // 2]:.3f})"
        )


def bench_chaos(
    faults: int,
    *,
    seed: int,
    jobs: int,
    kinds: Sequence[str] | None,
    backend: str | None,
    out: Path | None,
    as_json: bool,
) -> int:
    """`coop bench chaos`: the drill (coop.run.chaos); exit code 1 on any failed check."""
    from coop.run import chaos

    def report(r: dict[str, Any]) -> None:
        if not as_json:
            verdict = "ok" if not r["failed"] else "FAILED: " + "; ".join(r["failed"])
            console.echo(f"#{r['index']:>3} {r['label']:<40} {r['wall_s']:>6.1f} s  {verdict}")

    result = chaos.drill(
        faults, seed, jobs, tuple(kinds or chaos.KINDS), out, backend, report=report
    )
    if as_json:
        console.echo(json.dumps(result, indent=2))
    else:
        console.echo(chaos.table(result))
    return 0 if not result["failures"] else 1
