"""`coop`: the command line of the cooperative-manipulation project.

Project errors become one-line messages with an exit code (2 for bad input, 1 for a failed
run); `--debug` shows the traceback instead.
"""

from __future__ import annotations

import json
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated

import typer

from coop.core.errors import ConfigError, CoopError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    help="Distributed adaptive control of networked cooperative mobile manipulators.",
)
topology_app = typer.Typer(no_args_is_help=True, help="Inspect topology files.")
app.add_typer(topology_app, name="topology")

_state = {"debug": False}


@app.callback()
def _main(debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False):
    _state["debug"] = debug


@contextmanager
def _errors():
    """Project errors -> one line on stderr and the error's exit code. Numpy's floating-point
    warnings are off: the explicit checks (coop.core.errors.NumericalFault) name a non-finite value,
    robot, quantity and step, in one line."""
    import numpy as np

    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            yield
    except CoopError as exc:
        if _state["debug"]:
            raise
        typer.echo(f"error: {exc}", err=True)
        logs = getattr(exc, "logs", "")
        if logs:
            typer.echo(logs, err=True)
        raise typer.Exit(exc.exit_code) from None


# ---- options shared by simulate / run / server / agent ---------------------------------------
ScenarioArg = Annotated[str, typer.Argument(help="case1 (pick and place) or case2 (squeeze)")]
TopologyOpt = Annotated[
    Path | None,
    typer.Option(
        "--topology", envvar="COOP_TOPOLOGY", help="topology YAML (default topologies/ring4.yaml)"
    ),
]
SecondsOpt = Annotated[
    float | None, typer.Option("--seconds", envvar="COOP_SECONDS", help="simulated time [s]")
]
ControlOpt = Annotated[str | None, typer.Option("--control", help="kinematic | interaction")]
NoiseOpt = Annotated[bool, typer.Option("--noise/--no-noise", help="the paper's sensor noise")]
SeedOpt = Annotated[int, typer.Option("--seed", help="seed of noise and parameter errors")]
GeomOpt = Annotated[
    float, typer.Option("--geometry-error", help="case1: planned box size error along x [m]")
]
JsonOpt = Annotated[bool, typer.Option("--json", help="print one JSON object")]
DeadlineOpt = Annotated[
    float, typer.Option("--deadline", help="wall-clock deadline per lockstep step [s]")
]
RunOpt = Annotated[
    str, typer.Option("--run", envvar="COOP_RUN", help="run name: the key prefix coop/<run>/")
]
PortOpt = Annotated[
    int,
    typer.Option(
        "--port", help="embedded Zenoh layout: server on PORT, agent i on PORT + i (loopback)"
    ),
]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--connect",
        envvar="COOP_CONNECT",
        help="Zenoh endpoint to connect to (repeatable; in "
        "the variable: space-separated), e.g. a router",
    ),
]
ListenOpt = Annotated[
    list[str] | None,
    typer.Option("--listen", envvar="COOP_LISTEN", help="Zenoh endpoint to listen on (repeatable)"),
]
ZenohModeOpt = Annotated[
    str | None,
    typer.Option(
        "--zenoh-mode",
        envvar="COOP_ZENOH_MODE",
        help="peer | client (default: client when "
        "--connect is given without --listen, as through a router; else peer)",
    ),
]
ZenohConfigOpt = Annotated[
    Path | None, typer.Option("--zenoh-config", help="Zenoh JSON5 config (or set ZENOH_CONFIG)")
]
OptionsJsonOpt = Annotated[str | None, typer.Option("--options-json", hidden=True)]
AgentLossOpt = Annotated[
    str,
    typer.Option(
        "--on-agent-loss",
        envvar="COOP_ON_AGENT_LOSS",
        help="abort: end the run naming the lost "
        "agent; hold: reuse its last torque for up to --hold-steps steps (a `coop agent --rejoin` "
        "takes it back), then abort",
    ),
]
HoldStepsOpt = Annotated[
    int,
    typer.Option(
        "--hold-steps",
        help="policy hold: steps a lost robot's torque is held before the run aborts",
    ),
]
RealtimeOpt = Annotated[
    float,
    typer.Option(
        "--realtime",
        help="pace the steps to wall-clock time at this rate (1: real time, 0.1: ten "
        "times slower; 0: as fast as lockstep allows); a command later than its step's slot keeps "
        "the previous torque and is counted",
    ),
]
OutOpt = Annotated[
    Path | None,
    typer.Option(
        "--out",
        help="run directory for the record, "
        "config and summary (default runs/<UTC time>-"
        "<scenario>-<command>/)",
    ),
]
NoRecordOpt = Annotated[
    bool, typer.Option("--no-record", help="leave no run directory (e.g. to time the loop alone)")
]
RunDirArg = Annotated[Path, typer.Argument(help="a run directory (from simulate, run or demo)")]


def _options(
    scenario: str | None,
    topology: Path | None,
    seconds: float | None,
    control: str | None,
    noise: bool,
    seed: int,
    geometry_error: float,
    options_json: str | None = None,
):
    from coop.core.config import NoiseConfig, validated
    from coop.scenario.scenarios import SCENARIOS, ScenarioOptions

    if options_json is not None:
        try:
            data = json.loads(options_json)
        except json.JSONDecodeError as exc:
            raise ConfigError(
                f"--options-json: not JSON: {exc.msg} at line {exc.lineno} column {exc.colno}"
            ) from None
        return validated(ScenarioOptions, data, "options")
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario '{scenario}' (valid: {', '.join(SCENARIOS)})")
    data = {
        "scenario": scenario,
        "noise": NoiseConfig(enabled=noise).model_dump(),
        "seed": seed,
        "geometry_error": geometry_error,
    }
    if topology is not None:
        data["topology"] = str(topology.resolve())
    if seconds is not None:
        data["seconds"] = seconds
    if control is not None:
        data["control"] = control
    return validated(ScenarioOptions, data, "options")


def _zenoh_settings(role_settings, connect, listen, zenoh_config, mode=None):
    """Explicit endpoints or a config file replace the embedded loopback layout.

    A process that only connects (`--connect ROUTER`, no `--listen`) is a Zenoh client: a
    router does not forward between the peers attached to it (they are meant to reach each
    other directly), so peers behind one router never hear each other, while the router
    routes everything for its clients. COOP_ZENOH_USER / COOP_ZENOH_PASSWORD authenticate the
    process to a router with access control (`coop router --acl-from`); the embedded layout
    has no router and ignores them."""
    from coop.wire.zenoh_transport import ZenohSettings, credentials_from_env

    if mode is not None and mode not in ("peer", "client"):
        raise ConfigError(f"--zenoh-mode '{mode}' (valid: peer, client)")
    if connect or listen or zenoh_config:
        if mode is None:
            mode = "client" if connect and not listen else "peer"
        user, password = credentials_from_env()
        return ZenohSettings(
            mode=mode,
            connect=tuple(connect or ()),
            listen=tuple(listen or ()),
            config_file=str(zenoh_config) if zenoh_config else None,
            user=user,
            password=password,
        )
    if mode is not None and mode != role_settings.mode:
        raise ConfigError(
            "--zenoh-mode needs --connect, --listen or --zenoh-config (the "
            "embedded loopback layout is peer-to-peer)"
        )
    return role_settings


def _print_summary(summary: dict) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=f"{summary['scenario']} ({summary['control']}, "
        f"{summary['n_agents']} agents, {summary['topology']})"
    )
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        if key in (
            "scenario",
            "control",
            "n_agents",
            "topology",
            "internal_force_final",
            "internal_force_carry_mean",
        ) or isinstance(value, dict):
            continue
        text = (
            f"{value:.4g}" if isinstance(value, float) else ("-" if value is None else str(value))
        )
        table.add_row(key, text)
    Console().print(table)


@contextmanager
def _progress(label: str, total: int, enabled: bool):
    if not enabled or not sys.stderr.isatty():
        yield None
        return
    from rich.progress import Progress

    with Progress(transient=True) as bar:
        task = bar.add_task(label, total=total)
        yield lambda k, n: bar.update(task, completed=k)


def _emit(summary: dict, as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(summary))
    else:
        _print_summary(summary)


def _open_run_dir(
    out: Path | None, opts, command: str, no_record: bool = False, quiet: bool = False
) -> Path | None:
    """Create the run directory (config, topology copy, versions) unless --no-record, and say
    where it is (on stderr; not with --json). `opts` are resolved options (_resolved)."""
    from coop.results.rundir import create_run_dir, default_run_dir

    if no_record:
        if out is not None:
            raise ConfigError("--out and --no-record exclude each other")
        return None
    run_dir = create_run_dir(out or default_run_dir(opts.scenario, command), opts, command)
    if not quiet:
        typer.echo(f"run directory: {run_dir}", err=True)
    return run_dir


def _resolved(opts):
    """The options with the defaults their scenario resolves written out: what the run dir
    records, and what a distributed run hands its processes, so that both describe the run
    `coop simulate` makes of `opts`."""
    from coop.results.rundir import resolved_options
    from coop.scenario.scenarios import build_scenario

    return resolved_options(build_scenario(opts))


@contextmanager
def _recorder(run_dir: Path | None):
    """The per-step recorder writing into `run_dir` (None: no record); closed, with its
    last chunk written, however the run ends."""
    if run_dir is None:
        yield None
        return
    from coop.results.record import RECORD_FILE, StepRecorder

    with StepRecorder(run_dir / RECORD_FILE) as recorder:
        yield recorder


def _close_run_dir(run_dir: Path | None, summary: dict | None) -> None:
    if run_dir is None or summary is None:
        return
    from coop.results.rundir import write_summary

    write_summary(run_dir, summary)


SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        help="override an experiment "
        "option: KEY=VALUE (YAML value, dotted key; "
        "repeatable), e.g. --set loss=0.2",
    ),
]
ModeOpt = Annotated[str, typer.Option("--mode", help="inprocess | distributed")]


def _is_experiment(arg: str | None) -> bool:
    return arg is not None and arg.endswith((".yaml", ".yml"))


def _experiment_sets(sets, topology, seconds, control) -> list[str]:
    """--set options, plus the scenario options given the usual way (they win)."""
    out = list(sets or [])
    if topology is not None:
        out.append(f"topology={topology.resolve()}")
    if seconds is not None:
        out.append(f"seconds={seconds}")
    if control is not None:
        out.append(f"control={control}")
    return out


def _run_experiment(
    path: Path,
    sets: list[str],
    mode: str,
    as_json: bool,
    deadline: float,
    out: Path | None,
    no_record: bool,
) -> None:
    """`coop run EXPERIMENT.yaml`: one run of the experiment (its first seed, no sweep)."""
    from coop.run.sweep import MODES, run_options
    from coop.scenario.experiment import load_experiment

    with _errors():
        if mode not in MODES:
            raise ConfigError(f"unknown mode '{mode}' (valid: {', '.join(MODES)})")
        exp = load_experiment(path, sets)
        if exp.sweep and not as_json:
            typer.echo(
                f"note: {path} has a sweep; running its base point (coop sweep runs the grid)",
                err=True,
            )
        opts = _resolved(exp.options())
        run_dir = _open_run_dir(out, opts, "run", no_record, quiet=as_json)
        label = f"{exp.name} {mode}"
        with _progress(label, opts.steps, not as_json) as progress:
            if mode == "inprocess":
                with _recorder(run_dir) as recorder, _summary_on_fault(run_dir, as_json):
                    summary = run_options(opts, mode, progress=progress, recorder=recorder)
            else:
                summary = _run_distributed_recorded(opts, deadline, progress, run_dir, as_json)
        summary = {"experiment": exp.name, **summary}
        _close_run_dir(run_dir, summary)
    _emit(summary, as_json)


# ---- commands -----------------------------------------------------------------------------------
@contextmanager
def _summary_on_fault(run_dir, as_json: bool):
    """A run that ends on a fault still leaves its summary (up to the fault, with `error`) in
    the run directory, and on stdout with --json, before the error line."""
    try:
        yield
    except CoopError as exc:
        summary = getattr(exc, "summary", None)
        _close_run_dir(run_dir, summary)
        if as_json and summary is not None:
            typer.echo(json.dumps(summary))
        raise


def _run_distributed_recorded(
    opts, deadline: float, progress, run_dir, as_json: bool, server_args: tuple[str, ...] = ()
) -> dict:
    """run_distributed into `run_dir`; on a fault the run dir keeps the partial summary and
    --json still prints it before the error."""
    from coop.run.launcher import run_distributed

    with _summary_on_fault(run_dir, as_json):
        return run_distributed(
            opts, deadline=deadline, progress=progress, record_dir=run_dir, server_args=server_args
        )


@app.command()
def simulate(
    scenario: ScenarioArg,
    topology: TopologyOpt = None,
    seconds: SecondsOpt = None,
    control: ControlOpt = None,
    noise: NoiseOpt = True,
    seed: SeedOpt = 0,
    geometry_error: GeomOpt = 0.0,
    as_json: JsonOpt = False,
    out: OutOpt = None,
    no_record: NoRecordOpt = False,
) -> None:
    """Run a scenario in one process (server and agents over the in-memory transport), recording
    every step into a run directory."""
    from coop.results.rundir import resolved_options
    from coop.run.inprocess import run_inprocess
    from coop.scenario.scenarios import build_scenario

    with _errors():
        opts = _options(scenario, topology, seconds, control, noise, seed, geometry_error)
        sc = build_scenario(opts)
        run_dir = _open_run_dir(out, resolved_options(sc), "simulate", no_record, quiet=as_json)
        with (
            _progress(f"{scenario} in-process", opts.steps, not as_json) as progress,
            _recorder(run_dir) as recorder,
            _summary_on_fault(run_dir, as_json),
        ):
            summary = run_inprocess(sc, progress=progress, recorder=recorder).summary
        _close_run_dir(run_dir, summary)
    _emit(summary, as_json)


@app.command()
def run(
    scenario: ScenarioArg,
    topology: TopologyOpt = None,
    seconds: SecondsOpt = None,
    control: ControlOpt = None,
    noise: NoiseOpt = True,
    seed: SeedOpt = 0,
    geometry_error: GeomOpt = 0.0,
    as_json: JsonOpt = False,
    deadline: DeadlineOpt = 5.0,
    out: OutOpt = None,
    no_record: NoRecordOpt = False,
    sets: SetOpt = None,
    mode: ModeOpt = "distributed",
    on_agent_loss: AgentLossOpt = "abort",
    hold_steps: HoldStepsOpt = 1000,
    realtime: RealtimeOpt = 0.0,
) -> None:
    """Run a scenario distributed: the physics server and one OS process per robot, over Zenoh
    on loopback. The result equals `coop simulate`'s bit for bit (same state_hash). The server
    records every step into the run directory. SCENARIO may be an experiment file
    (experiments/*.yaml): its options, first seed, no sweep; --set KEY=VALUE overrides any of
    them, --mode inprocess runs it in this process."""

    if _is_experiment(scenario):
        _run_experiment(
            Path(scenario),
            _experiment_sets(sets, topology, seconds, control),
            mode,
            as_json,
            deadline,
            out,
            no_record,
        )
        return
    with _errors():
        opts = _resolved(
            _options(scenario, topology, seconds, control, noise, seed, geometry_error)
        )
        run_dir = _open_run_dir(out, opts, "run", no_record, quiet=as_json)
        from physics_server.team import check_policy

        check_policy(on_agent_loss, hold_steps, realtime)
        server_args = (
            "--on-agent-loss",
            on_agent_loss,
            "--hold-steps",
            str(hold_steps),
            "--realtime",
            str(realtime),
        )
        with _progress(f"{scenario} distributed", opts.steps, not as_json) as progress:
            summary = _run_distributed_recorded(
                opts, deadline, progress, run_dir, as_json, server_args
            )
        _close_run_dir(run_dir, summary)
    _emit(summary, as_json)


@app.command()
def demo(out: OutOpt = None) -> None:
    """`coop run case2` with the paper's settings: 4 robots, 5 processes; prints the summary,
    then draws the paper's figures from the run's record and says where they are."""
    from coop.results.plots import plot_run
    from coop.results.rundir import load_run
    from coop.run.launcher import RunFailed, run_distributed

    with _errors():
        opts = _resolved(_options("case2", None, None, None, True, 0, 0.0))
        run_dir = _open_run_dir(out, opts, "demo")
        with _progress("case2 distributed (demo)", opts.steps, True) as progress:
            try:
                summary = run_distributed(opts, progress=progress, record_dir=run_dir)
            except RunFailed as exc:
                _close_run_dir(run_dir, exc.summary)
                raise
        _close_run_dir(run_dir, summary)
        _print_summary(summary)
        result = plot_run(load_run(run_dir))
    typer.echo(
        f"figures: {result.report} ({len(result.figures)} PNGs in "
        f"{result.report.parent / 'figures'})"
    )


@app.command()
def server(
    scenario: Annotated[str | None, typer.Argument(help="case1 or case2")] = None,
    topology: TopologyOpt = None,
    seconds: SecondsOpt = None,
    control: ControlOpt = None,
    noise: NoiseOpt = True,
    seed: SeedOpt = 0,
    geometry_error: GeomOpt = 0.0,
    run_name: RunOpt = "coop",
    port: PortOpt = 7650,
    deadline: DeadlineOpt = 5.0,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    zenoh_mode: ZenohModeOpt = None,
    on_agent_loss: AgentLossOpt = "abort",
    hold_steps: HoldStepsOpt = 1000,
    realtime: RealtimeOpt = 0.0,
    as_json: JsonOpt = False,
    jsonl: Annotated[bool, typer.Option("--jsonl", hidden=True)] = False,
    options_json: OptionsJsonOpt = None,
    record_dir: Annotated[
        Path | None,
        typer.Option(
            "--record-dir", help="write the per-step record into this existing run directory"
        ),
    ] = None,
    record: Annotated[
        bool,
        typer.Option(
            "--record",
            help="make a run directory (record, config, summary) under runs/ "
            "(or at --out), as `coop run` does",
        ),
    ] = False,
    out: OutOpt = None,
) -> None:
    """Run the physics server of a distributed run (waits for every agent of the topology)."""
    from coop.scenario.scenarios import build_scenario
    from coop.wire.zenoh_transport import server_settings
    from physics_server.process import run_server

    with _errors():
        opts = _options(
            scenario, topology, seconds, control, noise, seed, geometry_error, options_json
        )
        settings = _zenoh_settings(server_settings(port), connect, listen, zenoh_config, zenoh_mode)
        run_dir = None
        if record or out is not None:
            if record_dir is not None:
                raise ConfigError("--record-dir excludes --record and --out")
            run_dir = record_dir = _open_run_dir(
                out, _resolved(opts), "server", quiet=as_json or jsonl
            )

        def progress(k: int, n: int) -> None:
            print(json.dumps({"progress": [k, n]}), flush=True)

        try:
            with _recorder(record_dir) as recorder:
                result = run_server(
                    build_scenario(opts),
                    settings,
                    run_name,
                    deadline=deadline,
                    progress=progress if jsonl else None,
                    recorder=recorder,
                    on_agent_loss=on_agent_loss,
                    hold_steps=hold_steps,
                    realtime=realtime,
                )
        except CoopError as exc:
            if jsonl:
                print(json.dumps({"summary": None, "error": str(exc)}), flush=True)
            raise
        _close_run_dir(run_dir, result.summary)
        if jsonl:
            print(json.dumps({"summary": result.summary, "error": result.error}), flush=True)
        else:
            _emit(result.summary, as_json)
        if result.error is not None:
            if not jsonl:
                typer.echo(f"error: {result.error}", err=True)
            raise typer.Exit(1)


@app.command()
def agent(
    agent_id: Annotated[
        int, typer.Option("--id", envvar="COOP_AGENT_ID", help="this robot's topology id")
    ],
    scenario: Annotated[str | None, typer.Argument(help="case1 or case2")] = None,
    topology: TopologyOpt = None,
    seconds: SecondsOpt = None,
    control: ControlOpt = None,
    noise: NoiseOpt = True,
    seed: SeedOpt = 0,
    geometry_error: GeomOpt = 0.0,
    run_name: RunOpt = "coop",
    port: PortOpt = 7650,
    server_timeout: Annotated[
        float, typer.Option("--server-timeout", help="exit if the server is silent this long [s]")
    ] = 5.0,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    zenoh_mode: ZenohModeOpt = None,
    rejoin: Annotated[
        bool,
        typer.Option(
            "--rejoin",
            help="take this robot back in a running run whose server holds it "
            "(--on-agent-loss hold): start from the server's current step and the "
            "neighbours' estimates",
        ),
    ] = False,
    fail_at_step: Annotated[
        int | None,
        typer.Option(
            "--fail-at-step", hidden=True, help="fault drill: the controller raises at this step"
        ),
    ] = None,
    options_json: OptionsJsonOpt = None,
) -> None:
    """Run one robot's controller process (subscribes to its neighbours only)."""
    from agents.process import run_agent
    from coop.scenario.scenarios import agent_config, build_scenario
    from coop.scenario.topology import load_topology
    from coop.wire.zenoh_transport import agent_settings

    with _errors():
        opts = _options(
            scenario, topology, seconds, control, noise, seed, geometry_error, options_json
        )
        topo = load_topology(opts.topology)
        if agent_id not in topo.ids:
            raise ConfigError(
                f"agent id {agent_id} is not in topology '{topo.name}' "
                f"(ids: {', '.join(map(str, topo.ids))})"
            )
        settings = _zenoh_settings(
            agent_settings(agent_id, topo.neighbours(agent_id), port),
            connect,
            listen,
            zenoh_config,
            zenoh_mode,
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
    typer.echo(f"agent {agent_id}: {outcome.reason} after {outcome.steps} steps", err=True)
    if outcome.reason != "finished":
        raise typer.Exit(1)


@app.command()
def router(
    listen: ListenOpt = None,
    acl_from: Annotated[
        Path | None,
        typer.Option(
            "--acl-from",
            help="topology YAML: only authenticated processes may connect, "
            "each may publish only its own keys and subscribe only to its neighbours' "
            "(coop.wire.acl); processes set COOP_ZENOH_USER / COOP_ZENOH_PASSWORD",
        ),
    ] = None,
    run_name: RunOpt = "coop",
    credentials: Annotated[
        Path | None,
        typer.Option(
            "--credentials",
            help="with --acl-from: the user:password file, created with "
            "fresh passwords if missing (default coop-<run>-credentials.txt)",
        ),
    ] = None,
    write_acl: Annotated[
        Path | None,
        typer.Option(
            "--write-acl",
            help="with --acl-from: also write the router's Zenoh config "
            "(JSON, usable with zenohd -c) to this file",
        ),
    ] = None,
    print_acl: Annotated[
        bool,
        typer.Option(
            "--print-acl", help="with --acl-from: print the router's Zenoh config and exit"
        ),
    ] = False,
) -> None:
    """Open a Zenoh router (default tcp/0.0.0.0:7447) for agents on other hosts; Ctrl-C stops."""
    import time

    from coop.wire.zenoh_transport import ROUTER_LISTEN, ZenohSettings, ZenohTransport

    with _errors():
        endpoints = tuple(listen or [ROUTER_LISTEN])
        extra: tuple[tuple[str, str], ...] = ()
        if acl_from is None:
            if credentials is not None or write_acl is not None or print_acl:
                raise ConfigError("--credentials, --write-acl and --print-acl need --acl-from")
        else:
            from coop.scenario.topology import load_topology
            from coop.wire import acl

            topo = load_topology(acl_from)
            credentials = credentials or Path(f"coop-{run_name}-credentials.txt")
            config = acl.router_config(topo, run_name, credentials, endpoints)
            if print_acl:
                typer.echo(json.dumps(config, indent=2))
                return
            _, created = acl.ensure_credentials(credentials, topo)
            if write_acl is not None:
                write_acl.write_text(json.dumps(config, indent=2) + "\n")
            extra = acl.router_entries(topo, run_name, credentials)
            typer.echo(
                f"access control: run '{run_name}', topology '{topo.name}', users "
                f"{', '.join(acl.users(topo))}; passwords "
                f"{'written to' if created else 'from'} {credentials}",
                err=True,
            )
        settings = ZenohSettings(mode="router", listen=endpoints, extra=extra)
        transport = ZenohTransport(settings)
        typer.echo(f"router listening on {', '.join(settings.listen)}", err=True)
        try:
            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        finally:
            transport.close()


@app.command()
def health(
    connect: ConnectOpt = None,
    agent_id: Annotated[
        int | None,
        typer.Option(
            "--id",
            envvar="COOP_AGENT_ID",
            help="the process whose liveliness token "
            "coop/<run>/@/alive/<id> to look for (0: the physics server)",
        ),
    ] = None,
    key: Annotated[
        str | None,
        typer.Option("--key", help="a liveliness key expression to look for instead of --id"),
    ] = None,
    run_name: RunOpt = "coop",
    timeout: Annotated[
        float, typer.Option("--timeout", min=0.1, help="[s] to connect and to query")
    ] = 3.0,
) -> None:
    """Exit 0 if a Zenoh router answers at --connect (default tcp/127.0.0.1:7447) and, with
    --id or --key, a matching liveliness token is alive there; else 1 (a container
    healthcheck)."""
    from coop.wire.keys import liveliness_key
    from coop.wire.zenoh_transport import DEFAULT_ROUTER, probe_liveliness

    with _errors():
        if key is None and agent_id is not None:
            key = liveliness_key(run_name, agent_id)
        endpoints = tuple(connect or (DEFAULT_ROUTER,))
        ok, detail = probe_liveliness(endpoints, key, timeout)
    typer.echo(("healthy: " if ok else "unhealthy: ") + detail, err=not ok)
    if not ok:
        raise typer.Exit(1)


bench_app = typer.Typer(help="Benchmarks: commands that print figures.")
app.add_typer(bench_app, name="bench")


@bench_app.callback(invoke_without_command=True)
def bench(
    ctx: typer.Context,
    agents: Annotated[int, typer.Option("--agents", min=2, help="robots in a ring")] = 4,
    seconds: Annotated[float, typer.Option("--seconds", help="simulated time [s]")] = 2.0,
    as_json: JsonOpt = False,
) -> None:
    """Without a command: case 2 in-process and distributed in one invocation: steps/s of
    each, their ratio, per-agent control-step and lockstep step times [us]. `load` and `soak`
    watch one long distributed run for lost steps, memory growth and step-time drift."""
    if ctx.invoked_subcommand is not None:
        return
    from coop.run.bench import bench as run_bench

    with _errors():
        result = run_bench(agents, seconds)
    if as_json:
        typer.echo(json.dumps(result))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"case 2, ring of {agents}, {seconds:g} s simulated")
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key, value in result.items():
        table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
    Console().print(table)


BenchTopologyOpt = Annotated[Path | None, typer.Option("--topology", help="topology YAML")]
WindowOpt = Annotated[
    float, typer.Option("--window", min=1.0, help="wall time per step-time window [s]")
]
BenchPortOpt = Annotated[
    int | None,
    typer.Option(
        "--port",
        help="embedded Zenoh layout: server "
        "on PORT, agent i on PORT + i (default: the "
        "first free block from 7650)",
    ),
]


@bench_app.command("load")
def bench_load(
    topology: BenchTopologyOpt = None,
    seconds: Annotated[float, typer.Option("--seconds", help="simulated time [s]")] = 60.0,
    window: WindowOpt = 30.0,
    port: BenchPortOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """One distributed case-2 run of a large team (default topologies/ring16.yaml, 60 s
    simulated): steps done against expected, steps/s, and per process the peak RSS, RSS at
    10 % of the steps against the end, and its slope over the second half [MB/min] beside the
    growth the per-step series explain. Exit 1 on a lost step."""
    from coop.scenario.scenarios import TOPOLOGY_DIR

    _bench_watched(topology or TOPOLOGY_DIR / "ring16.yaml", seconds, window, port, as_json)


@bench_app.command("soak")
def bench_soak(
    topology: BenchTopologyOpt = None,
    seconds: Annotated[
        float,
        typer.Option("--seconds", help="simulated time [s]; case 2's reference holds after 6 s"),
    ] = 600.0,
    window: WindowOpt = 30.0,
    port: BenchPortOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """The demo's run (case 2, default topologies/ring4.yaml, no impairments: nothing held)
    kept going: the lockstep step-time median per --window of wall time, the drift (last
    window / first), and the memory figures of `bench load`. Exit 1 on a lost step."""
    from coop.scenario.scenarios import TOPOLOGY_DIR

    _bench_watched(topology or TOPOLOGY_DIR / "ring4.yaml", seconds, window, port, as_json)


def _bench_watched(
    topology: Path, seconds: float, window: float, port: int | None, as_json: bool
) -> None:
    from coop.run.bench import load

    with _errors():
        opts = _options("case2", topology, seconds, None, True, 0, 0.0)
        result = load(opts, port=port, window=window)
    if as_json:
        typer.echo(json.dumps(result))
    else:
        from rich.console import Console
        from rich.table import Table

        console = Console()
        table = Table(title=f"case 2 distributed, {result['topology']}, {seconds:g} s simulated")
        table.add_column("figure")
        table.add_column("value", justify="right")
        for key, value in result.items():
            if key in ("memory", "step_us_window_medians", "logs"):
                continue
            table.add_row(key, f"{value:.4g}" if isinstance(value, float) else str(value))
        console.print(table)
        console.print(
            f"step time median per {window:g} s window (us): "
            + " ".join(f"{v:.0f}" for v in result["step_us_window_medians"])
        )
        memory = Table(
            title=f"memory (MB; {result['memory_samples']} samples, about 1 a "
            "second; slopes over the second half, MB/min)"
        )
        columns = {
            "peak RSS": "peak_rss_mb",
            "at 10 %": "rss_early_mb",
            "end": "rss_end_mb",
            "growth": "growth_mb",
            "growth %": "growth_pct",
            "slope": "slope_mb_per_min",
            "series slope": "expected_mb_per_min",
        }
        memory.add_column("process")
        for header in columns:
            memory.add_column(header, justify="right")
        for name, fig in result["memory"].items():
            memory.add_row(
                name, *("-" if fig[c] is None else f"{fig[c]:.3g}" for c in columns.values())
            )
        console.print(memory)
    if result["error"] or result["lost_steps"]:
        typer.echo(
            f"error: {result['error'] or 'lost steps'}: {result['steps']} of "
            f"{result['steps_expected']} steps",
            err=True,
        )
        if result["logs"]:
            typer.echo(result["logs"], err=True)
        raise typer.Exit(1)


@app.command()
def sweep(
    experiment: Annotated[Path, typer.Argument(help="experiment YAML with a sweep: section")],
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="parallel runs")] = 2,
    mode: ModeOpt = "inprocess",
    sets: SetOpt = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="output directory (default sweeps/<name>-<UTC time>/)"),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Run an experiment's sweep grid x seeds, --jobs at a time; write results.csv, every
    summary (summaries.jsonl) and heatmaps of the final errors and settle times (PNG).
    Finished runs go to OUT/journal.jsonl as they end: run again with the same --out to resume
    an interrupted sweep."""
    from datetime import UTC, datetime

    from coop.run.sweep import run_sweep, write_sweep
    from coop.scenario.experiment import load_experiment

    with _errors():
        exp = load_experiment(experiment, sets or [])
        n = len(exp.points())
        out = out or Path("sweeps") / f"{exp.name}-{datetime.now(UTC):%Y%m%dT%H%M%SZ}"
        if not as_json:
            typer.echo(
                f"{exp.name}: {n} runs ({' x '.join(f'{len(v)} {a}' for a, v in exp.sweep)}"
                f"{' x ' if exp.sweep else ''}{len(exp.seeds)} seeds), {jobs} jobs, "
                f"{mode}",
                err=True,
            )
        out.mkdir(parents=True, exist_ok=True)
        journal = out / "journal.jsonl"
        with _progress(f"{exp.name} sweep", n, True) as progress:
            result = run_sweep(exp, mode, jobs, progress=progress, journal=journal)
        paths = write_sweep(result, out, tuple(sets or ()))
    failed = [r for r in result.rows if r["error"]]
    if as_json:
        typer.echo(
            json.dumps(
                {
                    "out": str(out),
                    "runs": len(result.rows),
                    "failed": len(failed),
                    "files": {k: str(v) for k, v in paths.items()},
                }
            )
        )
    else:
        for path in paths.values():
            typer.echo(str(path))
        if failed:
            typer.echo(
                f"{len(failed)} of {len(result.rows)} runs failed (column 'error')", err=True
            )


# ---- results: figures, export, video, replay ---------------------------------------------------
@app.command()
def plot(
    run_dir: RunDirArg,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="where figures/ and report.md go (default: the run directory)"),
    ] = None,
    dpi: Annotated[int, typer.Option("--dpi", min=20, help="PNG resolution")] = 80,
) -> None:
    """Draw the paper's figures from a run's record: PNGs in figures/ and an index report.md."""
    from coop.results.plots import plot_run
    from coop.results.rundir import load_run

    with _errors():
        result = plot_run(load_run(run_dir), out, dpi=dpi)
    for path in result.figures.values():
        typer.echo(str(path))
    for text in result.skipped:
        typer.echo(f"skipped: {text}", err=True)
    typer.echo(f"report: {result.report}")


@app.command()
def export(
    run_dir: RunDirArg,
    csv: Annotated[bool, typer.Option("--csv", help="one CSV file per recorded field")] = False,
    out: Annotated[
        Path | None, typer.Option("--out", help="output directory (default <run>/csv)")
    ] = None,
) -> None:
    """Write a run's record in formats other tools read."""
    from coop.results.export import export_csv
    from coop.results.rundir import load_run

    with _errors():
        if not csv:
            raise ConfigError("choose an export format (valid: --csv)")
        paths = export_csv(load_run(run_dir), out)
    typer.echo(f"{len(paths)} CSV files in {paths[0].parent if paths else out}")


@app.command()
def render(
    run_dir: RunDirArg,
    fps: Annotated[float, typer.Option("--fps", min=0.1, help="video frame rate")] = 30.0,
    video_format: Annotated[
        str,
        typer.Option(
            "--format", help="auto (mp4 if imageio-ffmpeg is installed, else gif) | mp4 | gif"
        ),
    ] = "auto",
    width: Annotated[int | None, typer.Option("--width", min=16, help="[px]")] = None,
    height: Annotated[int | None, typer.Option("--height", min=16, help="[px]")] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="output directory (default: the run directory)")
    ] = None,
) -> None:
    """Replay a run's recorded motion in MuJoCo offscreen: a video and four snapshots (Fig. 4)."""
    with _errors():
        from coop.results.render import select_gl_backend

        select_gl_backend()  # before MuJoCo is imported
        from coop.results.render import render_run
        from coop.results.rundir import load_run

        result = render_run(
            load_run(run_dir), out, fps=fps, width=width, height=height, fmt=video_format
        )
    typer.echo(
        f"video: {result.video} ({result.frames} frames at {result.fps:g} fps, "
        f"MUJOCO_GL={result.gl})"
    )
    typer.echo(f"snapshots ({result.snapshot_note}):")
    for path in result.snapshots:
        typer.echo(f"  {path}")


@app.command()
def replay(run_dir: RunDirArg, as_json: JsonOpt = False) -> None:
    """Re-run a run directory's configuration in-process; exit 0 if its state hash matches the
    recorded one, 1 if not (and say at which step and field the records part)."""
    from coop.results.rundir import load_run
    from coop.run.replay import replay_run

    with _errors():
        run_ = load_run(run_dir)
        total = run_.options.steps if run_.options is not None else 0
        with _progress("replay", total, not as_json) as progress:
            result = replay_run(run_, progress=progress)
    if as_json:
        typer.echo(
            json.dumps(
                {
                    "match": result.match,
                    "basis": result.basis,
                    "recorded_hash": result.recorded_hash,
                    "replayed_hash": result.replayed_hash,
                    "compared_steps": result.compared_steps,
                    "first_difference": result.first_difference,
                    "version_changes": result.version_changes,
                }
            )
        )
    else:
        verdict = "match" if result.match else "MISMATCH"
        typer.echo(
            f"{verdict} ({result.basis}): recorded {result.recorded_hash}, replayed "
            f"{result.replayed_hash}"
        )
        if result.first_difference is None:
            typer.echo(f"the {result.compared_steps} recorded steps are identical")
        else:
            k, name = result.first_difference
            typer.echo(f"the records first differ at step {k}, field '{name}'")
        for pkg, (before, now) in result.version_changes.items():
            typer.echo(f"note: {pkg} was {before} when recorded, is {now} now", err=True)
    if not result.match:
        raise typer.Exit(1)


@topology_app.command("check")
def topology_check(path: Annotated[Path, typer.Argument(help="topology YAML")]) -> None:
    """Validate a topology file; print its Laplacian spectrum, lambda_L and the gain report."""
    from agents.gains import gain_report
    from coop.core.config import Gains
    from coop.scenario.topology import load_topology, spectrum

    with _errors():
        topo = load_topology(path)
        alpha, friction = _jacobian_bound(topo)
        report = gain_report(Gains(), topo.laplacian(), alpha, friction)
    typer.echo(
        f"{topo.name}: {topo.n} agents, {len(topo.edges)} edges, leaders "
        f"{[a.id for a in topo.agents if a.leader]}"
    )
    typer.echo(
        "Laplacian spectrum: "
        + " ".join(f"{abs(v):.4f}" if abs(v) < 1e-12 else f"{v:.4f}" for v in spectrum(topo))
    )
    typer.echo(f"lambda_L = {report.lambda_L:.4f}, alpha = {alpha:.3f}")
    for line in report.warnings() or ["all gain conditions met"]:
        typer.echo(line)


def _jacobian_bound(topo):
    """alpha of Assumption 3.1 (max ||J_i|| over the team, sampled) and the friction diagonal."""
    import numpy as np
    import pinocchio as pin

    from agents.model import build_model, tool_frame_id
    from coop.core.robots import get_robot_type

    rng = np.random.default_rng(0)
    alpha = 0.0
    friction = []
    for spec in topo.agents:
        rt = get_robot_type(spec.robot)
        friction.extend(rt.damping)
    for name in sorted({a.robot for a in topo.agents}):
        model = build_model(name)
        data = model.createData()
        fid = tool_frame_id(model)
        for _ in range(200):
            q = rng.uniform(
                np.maximum(model.lowerPositionLimit, -np.pi),
                np.minimum(model.upperPositionLimit, np.pi),
            )
            J = pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL_WORLD_ALIGNED)
            alpha = max(alpha, float(np.linalg.norm(J, 2)))
    return alpha, np.array(friction)


if __name__ == "__main__":
    app()
