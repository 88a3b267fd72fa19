"""`coop`: the command line of the cooperative-manipulation project.

Typer wiring only: each command declares its options and calls its body in coop.run.commands.
Project errors become one-line messages with an exit code (2 for bad input, 1 for a failed
run); `--debug` shows the traceback instead. Help is plain click text, reflowed to the
terminal's width (rich markup would take the units in brackets, `[s]`, `[px]`, for tags).

Signals. Ctrl-C (SIGINT) is Python's KeyboardInterrupt; in the commands that run a scenario
(INTERRUPTIBLE) SIGTERM takes the same path (Terminated), its handler set before the command's
body starts. A run stops between two steps with the summary of the steps that ran
(coop.core.errors.Interrupted); anywhere else an interrupt is one line, `error: interrupted
(SIGINT)`. The exit code is 128 + the signal's number: 130 for SIGINT, 143 for SIGTERM.
"""

from __future__ import annotations

import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import Annotated, ParamSpec

import typer

from coop.core.errors import CoopError, Interrupted, Terminated, signal_of
from coop.run import commands
from coop.run.commands import ScenarioArgs

P = ParamSpec("P")
HELP_MAX_WIDTH = 120  # [columns] help fills the terminal up to this width (click: 80)

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_show_locals=False,
    rich_markup_mode=None,
    context_settings={"max_content_width": HELP_MAX_WIDTH},
    help="Distributed adaptive control of networked cooperative mobile manipulators.",
)
topology_app = typer.Typer(
    no_args_is_help=True, rich_markup_mode=None, help="Inspect topology files."
)
app.add_typer(topology_app, name="topology")
bench_app = typer.Typer(rich_markup_mode=None, help="Benchmarks: commands that print figures.")
app.add_typer(bench_app, name="bench")


# The commands in which SIGTERM is Ctrl-C's KeyboardInterrupt (module docstring). Not the
# agent and router processes: the launcher stops those with SIGTERM, which ends them at once.
INTERRUPTIBLE = ("simulate", "run", "demo", "server")


@app.callback()
def _main(
    ctx: typer.Context,
    debug: Annotated[bool, typer.Option("--debug", help="show tracebacks")] = False,
) -> None:
    del debug  # read from the root context where an error is handled (_errors)
    if ctx.invoked_subcommand in INTERRUPTIBLE:
        signal.signal(signal.SIGTERM, _terminated)


def _terminated(_signum: int, _frame: FrameType | None) -> None:
    raise Terminated()


@contextmanager
def _errors(ctx: typer.Context) -> Iterator[None]:
    """Project errors -> one line on stderr and the error's exit code, an interrupt that no
    run handled (Ctrl-C, SIGTERM: module docstring) -> `error: interrupted (SIGINT)`, exit
    code 130 / 143 (with --debug: the traceback). Numpy's floating-point warnings are off:
    the explicit checks (coop.core.errors.NumericalFault) name a non-finite value, robot,
    quantity and step, in one line."""
    import numpy as np

    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            yield
    except CoopError as exc:
        if ctx.find_root().params.get("debug"):
            raise
        typer.echo(f"error: {exc}", err=True)
        logs = getattr(exc, "logs", "")
        if logs:
            typer.echo(logs, err=True)
        raise typer.Exit(exc.exit_code) from None
    except KeyboardInterrupt as interrupt:  # Ctrl-C, or SIGTERM (Terminated) outside a run
        if ctx.find_root().params.get("debug"):
            raise
        stopped = Interrupted(signal_of(interrupt))
        typer.echo(f"error: {stopped}", err=True)
        raise typer.Exit(stopped.exit_code) from None


def _call(ctx: typer.Context, command: Callable[P, int], *args: P.args, **kwargs: P.kwargs) -> None:
    """Run a command's body under _errors and exit with the code it returns."""
    with _errors(ctx):
        code = command(*args, **kwargs)
    if code:
        raise typer.Exit(code)


def _sources(ctx: typer.Context) -> dict[str, str]:
    """Where each parameter's value came from: COMMANDLINE, ENVIRONMENT, DEFAULT, ..."""
    out = {}
    for name in ctx.params:
        source = ctx.get_parameter_source(name)
        out[name] = source.name if source is not None else "DEFAULT"
    return out


# ---- options shared by simulate / run / server / agent ---------------------------------------
ScenarioArg = Annotated[str, typer.Argument(help="case1 (pick and place) or case2 (squeeze)")]
ProcessScenarioArg = Annotated[str | None, typer.Argument(help="case1 or case2")]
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
GainsOpt = Annotated[
    str,
    typer.Option(
        "--gains",
        help="default: the paper's gains with K_pi = 1 I (they converge on these robots); "
        "paper: exactly the printed values (K_pi = 150 I)",
    ),
]
EstimatorOpt = Annotated[
    str | None,
    typer.Option(
        "--estimator",
        help="each robot's estimate of its own joint state from its noisy sensing: kalman "
        "(default; agents/estimator.py) | lowpass | none (the raw sensing)",
    ),
]
ZenohProfileOpt = Annotated[
    str | None,
    typer.Option(
        "--zenoh-profile",
        help="tuned (default: shared memory off, the lowlatency transport, a lock-free "
        "receive) | default (Zenoh's own configuration); coop/wire/zenoh_transport.py",
    ),
]
BackendOpt = Annotated[
    str | None,
    typer.Option(
        "--backend",
        help="the controller step: numba (default, compiled; $COOP_BACKEND overrides it) | "
        "numpy (the readable reference)",
    ),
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
TlsOpt = Annotated[
    Path | None,
    typer.Option(
        "--tls",
        envvar="COOP_TLS",
        help="directory of `coop certs`: TLS with mutual authentication on every Zenoh link, "
        "this process's own certificate from it (coop/wire/tls.py)",
    ),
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
HoldWaitOpt = Annotated[
    float,
    typer.Option(
        "--hold-wait",
        help="policy hold: hold a lost robot exactly --hold-steps steps, the lockstep waiting "
        "up to this long [s] for its rejoiner (while it starts, and for its Ready at the hold's "
        "end); the agents' --server-timeout must be longer (0: off)",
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
RecordOpt = Annotated[
    bool,
    typer.Option(
        "--record/--no-record",
        help="make a run directory (per-step record, config, summary) at --out or under runs/; "
        "--no-record leaves none (e.g. to time the loop alone)",
    ),
]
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
RunDirArg = Annotated[Path, typer.Argument(help="a run directory (from simulate, run or demo)")]


# ---- runs ---------------------------------------------------------------------------------------
@app.command()
def simulate(
    ctx: typer.Context,
    scenario: ScenarioArg,
    topology: TopologyOpt = None,
    seconds: SecondsOpt = None,
    control: ControlOpt = None,
    noise: NoiseOpt = True,
    seed: SeedOpt = 0,
    geometry_error: GeomOpt = 0.0,
    gains: GainsOpt = "default",
    estimator: EstimatorOpt = None,
    backend: BackendOpt = None,
    as_json: JsonOpt = False,
    out: OutOpt = None,
    record: RecordOpt = True,
) -> None:
    """Run a scenario in one process.

    The server and every agent run over the in-memory transport; every step is recorded
    into a run directory."""
    _call(
        ctx,
        commands.simulate,
        ScenarioArgs(
            scenario,
            topology,
            seconds,
            control,
            noise,
            seed,
            geometry_error,
            gains=gains,
            estimator=estimator,
            backend=backend,
        ),
        as_json=as_json,
        out=out,
        record=record,
    )


@app.command()
def run(
    ctx: typer.Context,
    scenario: ScenarioArg,
    topology: TopologyOpt = None,
    seconds: SecondsOpt = None,
    control: ControlOpt = None,
    noise: NoiseOpt = True,
    seed: SeedOpt = 0,
    geometry_error: GeomOpt = 0.0,
    gains: GainsOpt = "default",
    estimator: EstimatorOpt = None,
    backend: BackendOpt = None,
    as_json: JsonOpt = False,
    deadline: DeadlineOpt = 5.0,
    out: OutOpt = None,
    record: RecordOpt = True,
    sets: SetOpt = None,
    mode: ModeOpt = "distributed",
    on_agent_loss: AgentLossOpt = "abort",
    hold_steps: HoldStepsOpt = 1000,
    realtime: RealtimeOpt = 0.0,
    zenoh_profile: ZenohProfileOpt = None,
    tls: Annotated[
        Path | None,
        typer.Option(
            "--tls",
            help="directory of `coop certs`: the processes are TLS clients (one certificate "
            "each) of a router with certificate-keyed access control; none listens",
        ),
    ] = None,
    router: Annotated[
        bool,
        typer.Option(
            "--router",
            help="through a Zenoh router of the run's own (`coop router` on the first port): "
            "the processes are its clients; the router's death ends the run, named",
        ),
    ] = False,
) -> None:
    """Run a scenario distributed: a server and one process per robot.

    The physics server and one OS process per robot, over Zenoh on loopback. The result
    equals `coop simulate`'s bit for bit (same state_hash). The server records every step
    into the run directory. SCENARIO may be an experiment file (experiments/*.yaml): its
    options, first seed, no sweep; --set KEY=VALUE overrides any of them, --mode inprocess
    runs it in this process."""
    _call(
        ctx,
        commands.run,
        ScenarioArgs(
            scenario,
            topology,
            seconds,
            control,
            noise,
            seed,
            geometry_error,
            gains=gains,
            estimator=estimator,
            backend=backend,
        ),
        as_json=as_json,
        deadline=deadline,
        out=out,
        record=record,
        sets=sets,
        mode=mode,
        on_agent_loss=on_agent_loss,
        hold_steps=hold_steps,
        realtime=realtime,
        zenoh_profile=zenoh_profile,
        tls_dir=tls,
        router=router,
        given=_sources(ctx),
    )


@app.command()
def demo(ctx: typer.Context, out: OutOpt = None) -> None:
    """Case 2 as five processes, then the paper's figures.

    `coop run case2` with the paper's settings: 4 robots, 5 processes; prints the summary,
    then draws the paper's figures from the run's record and says where they are."""
    _call(ctx, commands.demo, out)


# ---- the processes of a distributed run ---------------------------------------------------------
@app.command()
def server(
    ctx: typer.Context,
    scenario: ProcessScenarioArg = None,
    topology: TopologyOpt = None,
    seconds: SecondsOpt = None,
    control: ControlOpt = None,
    noise: NoiseOpt = True,
    seed: SeedOpt = 0,
    geometry_error: GeomOpt = 0.0,
    gains: GainsOpt = "default",
    estimator: EstimatorOpt = None,
    backend: BackendOpt = None,
    run_name: RunOpt = "coop",
    port: PortOpt = 7650,
    deadline: DeadlineOpt = 5.0,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    zenoh_mode: ZenohModeOpt = None,
    zenoh_profile: ZenohProfileOpt = None,
    tls: TlsOpt = None,
    on_agent_loss: AgentLossOpt = "abort",
    hold_steps: HoldStepsOpt = 1000,
    realtime: RealtimeOpt = 0.0,
    hold_wait: HoldWaitOpt = 0.0,
    as_json: JsonOpt = False,
    jsonl: Annotated[bool, typer.Option("--jsonl", hidden=True)] = False,
    options_json: OptionsJsonOpt = None,
    record: RecordOpt = True,
    out: OutOpt = None,
    record_dir: Annotated[
        Path | None,
        typer.Option(
            "--record-dir",
            hidden=True,
            help="the launcher's: write the record into this existing run directory",
        ),
    ] = None,
) -> None:
    """The physics server of a distributed run.

    It waits for every agent of the topology, then steps the physics in lockstep, recording
    every step into a run directory as `coop run` does."""
    _call(
        ctx,
        commands.server,
        ScenarioArgs(
            scenario,
            topology,
            seconds,
            control,
            noise,
            seed,
            geometry_error,
            options_json,
            gains,
            estimator,
            backend,
        ),
        run_name=run_name,
        port=port,
        deadline=deadline,
        connect=connect,
        listen=listen,
        zenoh_config=zenoh_config,
        zenoh_mode=zenoh_mode,
        zenoh_profile=zenoh_profile,
        tls_dir=tls,
        on_agent_loss=on_agent_loss,
        hold_steps=hold_steps,
        realtime=realtime,
        hold_wait=hold_wait,
        as_json=as_json,
        jsonl=jsonl,
        record=record,
        record_dir=record_dir,
        out=out,
    )


@app.command()
def agent(
    ctx: typer.Context,
    agent_id: Annotated[
        int, typer.Option("--id", envvar="COOP_AGENT_ID", help="this robot's topology id")
    ],
    scenario: ProcessScenarioArg = None,
    topology: TopologyOpt = None,
    seconds: SecondsOpt = None,
    control: ControlOpt = None,
    noise: NoiseOpt = True,
    seed: SeedOpt = 0,
    geometry_error: GeomOpt = 0.0,
    gains: GainsOpt = "default",
    estimator: EstimatorOpt = None,
    backend: BackendOpt = None,
    run_name: RunOpt = "coop",
    port: PortOpt = 7650,
    server_timeout: Annotated[
        float, typer.Option("--server-timeout", help="exit if the server is silent this long [s]")
    ] = 5.0,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    zenoh_mode: ZenohModeOpt = None,
    zenoh_profile: ZenohProfileOpt = None,
    tls: TlsOpt = None,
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
    """One robot's controller process.

    It subscribes to its own sensing and its neighbours' estimates only."""
    _call(
        ctx,
        commands.agent,
        ScenarioArgs(
            scenario,
            topology,
            seconds,
            control,
            noise,
            seed,
            geometry_error,
            options_json,
            gains,
            estimator,
            backend,
        ),
        agent_id=agent_id,
        run_name=run_name,
        port=port,
        server_timeout=server_timeout,
        connect=connect,
        listen=listen,
        zenoh_config=zenoh_config,
        zenoh_mode=zenoh_mode,
        zenoh_profile=zenoh_profile,
        tls_dir=tls,
        rejoin=rejoin,
        fail_at_step=fail_at_step,
    )


@app.command()
def router(
    ctx: typer.Context,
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
    zenoh_profile: ZenohProfileOpt = None,
    tls: Annotated[
        Path | None,
        typer.Option(
            "--tls",
            envvar="COOP_TLS",
            help="directory of `coop certs`: TLS links only (tcp/ endpoints become tls/), "
            "every process authenticated by its certificate; with --acl-from the rules key "
            "on the certificates' common names, no passwords",
        ),
    ] = None,
) -> None:
    """A Zenoh router for processes on other hosts.

    It listens on tcp/0.0.0.0:7447 by default; Ctrl-C stops it."""
    _call(
        ctx,
        commands.router,
        listen=listen,
        acl_from=acl_from,
        run_name=run_name,
        credentials=credentials,
        write_acl=write_acl,
        print_acl=print_acl,
        zenoh_profile=zenoh_profile,
        tls_dir=tls,
    )


@app.command()
def health(
    ctx: typer.Context,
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
    tls: Annotated[
        Path | None,
        typer.Option("--tls", envvar="COOP_TLS", help="over TLS, with the monitor's certificate"),
    ] = None,
) -> None:
    """Exit 0 if a router (and a liveliness token) answers.

    Exit 0 if a Zenoh router answers at --connect (default tcp/127.0.0.1:7447) and, with
    --id or --key, a matching liveliness token is alive there; else 1 (a container
    healthcheck)."""
    _call(
        ctx,
        commands.health,
        connect=connect,
        agent_id=agent_id,
        key=key,
        run_name=run_name,
        timeout=timeout,
        tls_dir=tls,
    )


@app.command()
def certs(
    ctx: typer.Context,
    topology: Annotated[Path, typer.Argument(help="topology YAML: one certificate per agent")],
    out: Annotated[Path, typer.Option("--out", help="directory to write into (new or empty)")],
    hosts: Annotated[
        list[str] | None,
        typer.Option(
            "--host",
            help="another DNS name or IP address the router is reached at (repeatable; "
            "localhost, 127.0.0.1 and ::1 always)",
        ),
    ] = None,
    days: Annotated[int, typer.Option("--days", help="validity [days]")] = 365,
    force: Annotated[
        bool, typer.Option("--force", help="write into a non-empty --out, replacing its files")
    ] = False,
) -> None:
    """A CA and one key + certificate per process, for --tls.

    With the `cryptography` package: a CA (ca.pem, ca-key.pem) and, for the server, the
    router, each agent of TOPOLOGY and the monitor (`coop health`), <name>.pem and
    <name>-key.pem (mode 0600), subject CN coop-<name>: what the router's access control
    keys on. Copy ca.pem and a process's two files to its host."""
    _call(ctx, commands.certs, topology, out=out, hosts=hosts or (), days=days, force=force)


# ---- experiments --------------------------------------------------------------------------------
@app.command()
def sweep(
    ctx: typer.Context,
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
    """Run an experiment's sweep grid, in parallel.

    The grid x seeds, --jobs at a time; write results.csv, every
    summary (summaries.jsonl) and heatmaps of the final errors and settle times (PNG).
    Finished runs go to OUT/journal.jsonl as they end: run again with the same --out to resume
    an interrupted sweep."""
    _call(
        ctx, commands.sweep, experiment, jobs=jobs, mode=mode, sets=sets, out=out, as_json=as_json
    )


@app.command()
def compare(
    ctx: typer.Context,
    sweep_dirs: Annotated[list[Path], typer.Argument(help="finished sweep directories")],
    out: Annotated[Path, typer.Option("--out", help="the figure to write (PNG)")] = Path(
        "compare.png"
    ),
    dpi: Annotated[int, typer.Option("--dpi", min=20, help="PNG resolution")] = 90,
    as_json: JsonOpt = False,
) -> None:
    """Finished sweeps side by side, with layer 0's predicted delay margin.

    Sweeps over the same grid (e.g. --set gains.reference_law=paper against the default) on
    shared colour scales: heatmaps of the final errors and torque saturations for two axes, each
    seed against the delay for one axis; the first delay the linearised layer 0 is unstable at
    (coop topology check) is drawn dashed."""
    _call(ctx, commands.compare, sweep_dirs, out=out, dpi=dpi, as_json=as_json)


# ---- results: figures, export, video, replay ---------------------------------------------------
@app.command()
def plot(
    ctx: typer.Context,
    run_dir: RunDirArg,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="where figures/ and report.md go (default: the run directory)"),
    ] = None,
    dpi: Annotated[int, typer.Option("--dpi", min=20, help="PNG resolution")] = 80,
) -> None:
    """The paper's figures from a run's record.

    PNGs in figures/ and an index report.md."""
    _call(ctx, commands.plot, run_dir, out=out, dpi=dpi)


@app.command()
def export(
    ctx: typer.Context,
    run_dir: RunDirArg,
    csv: Annotated[bool, typer.Option("--csv", help="one CSV file per recorded field")] = False,
    mcap: Annotated[
        bool,
        typer.Option(
            "--mcap",
            help="an MCAP file for Foxglove and PlotJuggler: one channel per recorded series, "
            "per-robot pose and wrench channels (JSON, Foxglove schemas)",
        ),
    ] = False,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="output directory (default: <run>/csv for --csv; the run directory for --mcap's "
            "record.mcap); with --mcap alone, a path ending in .mcap names the file",
        ),
    ] = None,
) -> None:
    """Write a run's record in formats other tools read."""
    _call(ctx, commands.export, run_dir, csv=csv, mcap=mcap, out=out)


@app.command()
def render(
    ctx: typer.Context,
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
    """A video and snapshots of a run's recorded motion.

    The recorded motion replayed in MuJoCo offscreen: a video and four snapshots (Figure 4)."""
    _call(
        ctx,
        commands.render,
        run_dir,
        fps=fps,
        video_format=video_format,
        width=width,
        height=height,
        out=out,
    )


@app.command()
def replay(
    ctx: typer.Context,
    run_dir: RunDirArg,
    as_json: JsonOpt = False,
    tolerance: Annotated[
        float | None,
        typer.Option(
            help="on another platform: the largest difference allowed, as a fraction of each "
            "field's range [default: 1e-6]"
        ),
    ] = None,
) -> None:
    """Re-run a run directory and compare it with its record.

    Its configuration re-run in-process. On the platform it was recorded on (versions.json):
    exit 0 if the state hash (or every recorded step) is equal bit for bit, 1 if not, saying at
    which step and field the records part. On another CPU or with other wheels the bits differ
    by design: exit 0 if every recorded step is within --tolerance, and it says so."""
    _call(ctx, commands.replay, run_dir, as_json=as_json, tolerance=tolerance)


@topology_app.command("check")
def topology_check(
    ctx: typer.Context, path: Annotated[Path, typer.Argument(help="topology YAML")]
) -> None:
    """Validate a topology; its spectrum and gain report.

    The Laplacian spectrum, lambda_L and the report of the gain conditions (31), (42)."""
    _call(ctx, commands.topology_check, path)


# ---- benchmarks ---------------------------------------------------------------------------------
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


@bench_app.callback(invoke_without_command=True)
def bench(
    ctx: typer.Context,
    agents: Annotated[int, typer.Option("--agents", min=2, help="robots in a ring")] = 4,
    seconds: Annotated[float, typer.Option("--seconds", help="simulated time [s]")] = 2.0,
    backend: Annotated[
        list[str] | None,
        typer.Option("--backend", help="a backend to measure (repeatable; default: both)"),
    ] = None,
    zenoh_profile: Annotated[
        str | None,
        typer.Option(
            "--zenoh-profile", help="the distributed runs' Zenoh profile (default: tuned)"
        ),
    ] = None,
    floor_seconds: Annotated[
        float, typer.Option("--floor-seconds", min=0.5, help="wall time of each floor run [s]")
    ] = 3.0,
    as_json: JsonOpt = False,
) -> None:
    """Speed: case 2 in-process and distributed, per backend, and the floors.

    Without a command: case 2 in-process and distributed in one invocation, for each backend
    (numpy, numba): steps/s of each, their ratio, the real-time factor, the agents'
    control-step time (median, p99), the CPU per step of each process and the server's step
    [us]; then the native floor (the compiled libraries' calls of a step, replayed alone) and
    the Zenoh floor (the same message exchange with no compute) for each Zenoh profile.
    `load` and `soak` watch one long distributed run for lost steps, memory growth and
    step-time drift."""
    if ctx.invoked_subcommand is None:
        _call(
            ctx,
            commands.bench,
            agents,
            seconds,
            backends=tuple(backend or ("numpy", "numba")),
            zenoh_profile=zenoh_profile,
            floor_seconds=floor_seconds,
            as_json=as_json,
        )


@bench_app.command("load")
def bench_load(
    ctx: typer.Context,
    topology: BenchTopologyOpt = None,
    seconds: Annotated[float, typer.Option("--seconds", help="simulated time [s]")] = 60.0,
    window: WindowOpt = 30.0,
    port: BenchPortOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """A large team's long distributed run: lost steps, memory.

    One distributed case-2 run of a large team (default topologies/ring16.yaml, 60 s
    simulated): steps done against expected, steps/s, and per process the peak RSS, RSS at
    10 % of the steps against the end, and its slope over the second half [MB/min] beside the
    growth the per-step series explain. Exit 1 on a lost step."""
    _call(ctx, commands.bench_load, topology, seconds, window=window, port=port, as_json=as_json)


@bench_app.command("soak")
def bench_soak(
    ctx: typer.Context,
    topology: BenchTopologyOpt = None,
    seconds: Annotated[
        float,
        typer.Option("--seconds", help="simulated time [s]; case 2's reference holds after 6 s"),
    ] = 600.0,
    window: WindowOpt = 30.0,
    port: BenchPortOpt = None,
    wall: Annotated[
        float | None,
        typer.Option(
            "--wall",
            min=1.0,
            help="stop after this much wall time [s] (e.g. 1800 with a --seconds that "
            "outlasts it); its steps so far are the run",
        ),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """The demo's run kept going: step-time drift, memory.

    The demo's run (case 2, default topologies/ring4.yaml, no impairments: nothing held)
    kept going: the lockstep step-time median per --window of wall time, the drift (last
    window / first), and the memory figures of `bench load`: per process (server, agent i)
    the RSS slope over the second half [MB/min]. Exit 1 on a lost step."""
    _call(
        ctx,
        commands.bench_soak,
        topology,
        seconds,
        window=window,
        port=port,
        as_json=as_json,
        wall=wall,
    )


@bench_app.command("chaos")
def bench_chaos(
    ctx: typer.Context,
    faults: Annotated[int, typer.Option("--faults", min=1, help="runs, one fault each")] = 50,
    seed: Annotated[int, typer.Option("--seed", help="seed of the faults' plan")] = 0,
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="runs at once")] = 1,
    kinds: Annotated[
        list[str] | None,
        typer.Option("--kind", help="only this fault kind (repeatable; default: every kind)"),
    ] = None,
    backend: BackendOpt = None,
    out: OutOpt = None,
    as_json: JsonOpt = False,
) -> None:
    """A chaos drill: N short distributed runs, one seeded random fault each.

    Case 2 on ring4, recording on; each run gets one fault at a random observed step: an
    agent or the server SIGKILLed or SIGSTOPped, garbage on an agent's key, one agent or
    two neighbours lost and rejoining under hold, the router of a router-mode run killed.
    Checks: the run ends as its policy says, no process is left, the record reads back up
    to the fault, the summary names it. Prints a table (--json: the object). Exit 1 on any
    failed check."""
    _call(
        ctx,
        commands.bench_chaos,
        faults,
        seed=seed,
        jobs=jobs,
        kinds=kinds,
        backend=backend,
        out=out,
        as_json=as_json,
    )


if __name__ == "__main__":
    app()
