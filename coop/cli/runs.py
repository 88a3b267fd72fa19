"""The commands that run a scenario here and now: `coop simulate` (in this process), `coop run`
(distributed, or one point of an experiment file, in either mode) and `coop demo` (case 2
distributed, then its figures); each typer command beside its body.

The imports of the physics, the launcher and the figures are inside the bodies: `coop --help`
stays quick.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, TypeGuard, cast

import typer

from coop.cli import lifecycle
from coop.cli.call import call, sources
from coop.cli.options import (
    AgentLoss,
    AgentLossOpt,
    DeadlineOpt,
    FoxgloveOpt,
    HoldStepsOpt,
    JsonOpt,
    Mode,
    ModeOpt,
    OutOpt,
    RealtimeOpt,
    RecordOpt,
    RtPriorityOpt,
    ScenarioArgs,
    SecondsOpt,
    SetOpt,
    ZenohProfileOpt,
    scenario_options,
    value,
)
from coop.core.errors import ConfigError
from coop.run import console

if TYPE_CHECKING:
    from coop.evaluation.summary import RunSummary


@scenario_options()
def simulate(
    ctx: typer.Context,
    args: ScenarioArgs,
    as_json: JsonOpt = False,
    out: OutOpt = None,
    record: RecordOpt = True,
    foxglove: FoxgloveOpt = None,
) -> None:
    """Run a scenario in one process.

    The server and every agent run over the in-memory transport; every step is recorded
    into a run directory; --foxglove serves the run live to Foxglove as it steps."""
    call(
        ctx,
        _simulate,
        args,
        as_json=as_json,
        out=out,
        record=record,
        foxglove=foxglove,
    )


def _simulate(
    args: ScenarioArgs, *, as_json: bool, out: Path | None, record: bool, foxglove: str | None
) -> int:
    """`coop simulate`: the scenario in this process, recorded into a run directory, served
    live at `foxglove` ([HOST:]PORT) if given. SIGINT (Ctrl-C) or SIGTERM stops it before its
    next step: Interrupted, with the summary of the steps that ran (`interrupted_at_step`) in
    the run directory (exit code 130 / 143)."""
    if _is_experiment(args.scenario):
        from coop.scenario.scenarios import SCENARIOS

        raise ConfigError(
            f"{args.scenario}: an experiment file; `coop simulate` runs a scenario "
            f"({', '.join(SCENARIOS)}); fix: `coop run {args.scenario} --mode inprocess` runs "
            "it in this process"
        )
    from coop.results.rundir import resolved_options
    from coop.run.inprocess import run_inprocess
    from coop.scenario.scenarios import build_scenario

    address = lifecycle.foxglove_address(foxglove)  # before a run directory is made
    opts = args.options()
    scenario = build_scenario(opts)
    run_dir = lifecycle.open_run_dir(
        out, resolved_options(scenario), "simulate", record, quiet=as_json
    )
    with (
        console.progress(f"{args.scenario} in-process", opts.steps, not as_json) as progress,
        lifecycle.step_recorder(run_dir) as recorder,
        lifecycle.live_view(scenario, address, recorder, run_dir) as sink,
        lifecycle.summary_on_fault(run_dir, as_json),
        lifecycle.signals_stop_the_run() as stop,
    ):
        summary = run_inprocess(scenario, progress=progress, recorder=sink, stop=stop).summary
    lifecycle.close_run_dir(run_dir, summary)
    console.emit(summary, as_json)
    return 0


@scenario_options()
def run(
    ctx: typer.Context,
    args: ScenarioArgs,
    as_json: JsonOpt = False,
    deadline: DeadlineOpt = 5.0,
    out: OutOpt = None,
    record: RecordOpt = True,
    sets: SetOpt = None,
    mode: ModeOpt = Mode.distributed,
    on_agent_loss: AgentLossOpt = AgentLoss.abort,
    hold_steps: HoldStepsOpt = 1000,
    realtime: RealtimeOpt = 0.0,
    rt_priority: RtPriorityOpt = None,
    zenoh_profile: ZenohProfileOpt = None,
    foxglove: FoxgloveOpt = None,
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
    run_name: Annotated[
        str | None,
        typer.Option(
            "--run",
            help="the run's name, the key prefix coop/<run>/ of its messages (default: a "
            "random one; a run behind --router or --tls prints it with a `coop health` line)",
        ),
    ] = None,
) -> None:
    """Run a scenario distributed: a server and one process per robot.

    The physics server and one OS process per robot, over Zenoh on loopback. The result
    equals `coop simulate`'s bit for bit (same state_hash). The server records every step
    into the run directory. SCENARIO may be an experiment file (experiments/*.yaml): its
    options, first seed, no sweep; --set KEY=VALUE overrides any of them, --mode inprocess
    runs it in this process."""
    call(
        ctx,
        _run,
        args,
        as_json=as_json,
        deadline=deadline,
        out=out,
        record=record,
        sets=sets,
        mode=mode.value,
        on_agent_loss=on_agent_loss.value,
        hold_steps=hold_steps,
        realtime=realtime,
        rt_priority=rt_priority,
        zenoh_profile=value(zenoh_profile),
        tls_dir=tls,
        router=router,
        run_name=run_name,
        foxglove=foxglove,
        given=sources(ctx),
    )


def _run(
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
    rt_priority: int | None = None,
    zenoh_profile: str | None = None,
    tls_dir: Path | None = None,
    router: bool = False,
    run_name: str | None = None,
    foxglove: str | None = None,
    given: Mapping[str, str] | None = None,
) -> int:
    """`coop run`: the scenario distributed (server and one process per robot), or one point
    of an experiment file (args.scenario ends in .yaml), in the given mode. `tls_dir`
    (`--tls`): through a TLS router with certificate-keyed access control (coop.wire.tls).
    `foxglove` ([HOST:]PORT): the server process serves the run live there (coop.results.live).
    `given`: where each option's value came from ("COMMANDLINE", "ENVIRONMENT", "DEFAULT"):
    an experiment takes the options given, and refuses the distributed ones typed with
    --mode inprocess."""
    given = given or {}
    from coop.wire.keys import check_run
    from physics_server.team import check_policy

    if run_name is not None:
        check_run(run_name)  # before a run directory is made
    check_policy(on_agent_loss, hold_steps, realtime)  # before a run directory is made
    if rt_priority is not None:
        from coop.run import priority

        priority.check(rt_priority)  # before anything runs; the processes read it from $ENV
        os.environ[priority.ENV] = str(rt_priority)
    server_args: tuple[str, ...] = (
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
        if foxglove is not None:
            raise ConfigError(
                "--foxglove serves a scenario's run, not an experiment file's; fix: `coop run "
                "SCENARIO --foxglove ...` or `coop simulate SCENARIO --foxglove ...`"
            )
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
            distributed=(server_args, zenoh_profile, router, run_name),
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

    opts = lifecycle.resolved(args.options())
    topology = load_topology(opts.topology)
    check_distributed(topology, deadline)
    if tls_dir is not None:
        from coop.wire.tls import check_tls_dir, run_processes

        check_tls_dir(tls_dir, run_processes(topology), opts.topology)  # before a run dir
    address = lifecycle.foxglove_address(foxglove, free=True)
    if address is not None:
        server_args += ("--foxglove", f"{address[0]}:{address[1]}")
    run_dir = lifecycle.open_run_dir(out, opts, "run", record, quiet=as_json)
    if address is not None and not as_json:
        console.echo(
            f"foxglove: ws://{address[0]}:{address[1]} (the server's; the Foxglove app: Open "
            "connection)",
            err=True,
        )
    with console.progress(f"{args.scenario} distributed", opts.steps, not as_json) as progress:
        summary = lifecycle.run_distributed_recorded(
            opts,
            deadline,
            progress,
            run_dir,
            as_json,
            server_args,
            zenoh_profile,
            tls_dir,
            router,
            run_name,
        )
    lifecycle.close_run_dir(run_dir, summary)
    console.emit(summary, as_json)
    return 0


def _is_experiment(arg: str | None) -> TypeGuard[str]:
    return arg is not None and arg.endswith((".yaml", ".yml"))


DISTRIBUTED_OPTIONS = (
    "on_agent_loss",
    "hold_steps",
    "realtime",
    "rt_priority",
    "zenoh_profile",
    "router",
    "run_name",
)


def _flag(name: str) -> str:
    return "--run" if name == "run_name" else "--" + name.replace("_", "-")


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
    distributed: tuple[tuple[str, ...], str | None, bool, str | None],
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
    opts = lifecycle.resolved(exp.options(seed=seed))
    if mode == "distributed":
        from coop.run.launcher import check_distributed
        from coop.scenario.topology import load_topology

        check_distributed(load_topology(opts.topology), deadline)  # before the run directory
    run_dir = lifecycle.open_run_dir(out, opts, "run", record, quiet=as_json, name=exp.name)
    with console.progress(f"{exp.name} {mode}", opts.steps, not as_json) as progress:
        if mode == "inprocess":
            with (
                lifecycle.step_recorder(run_dir) as recorder,
                lifecycle.summary_on_fault(run_dir, as_json),
                lifecycle.signals_stop_the_run() as stop,
            ):
                summary = run_options(opts, mode, progress=progress, recorder=recorder, stop=stop)
        else:
            server_args, zenoh_profile, router, run_name = distributed
            summary = lifecycle.run_distributed_recorded(
                opts,
                deadline,
                progress,
                run_dir,
                as_json,
                server_args,
                zenoh_profile,
                None,
                router,
                run_name,
            )
    summary = cast("RunSummary", {"experiment": exp.name, **summary})
    lifecycle.close_run_dir(run_dir, summary)
    console.emit(summary, as_json)
    return 0


def demo(ctx: typer.Context, out: OutOpt = None, seconds: SecondsOpt = None) -> None:
    """Case 2 as five processes, then the paper's figures.

    `coop run case2` with the paper's settings: 4 robots, 5 processes; prints the summary,
    then draws the paper's figures from the run's record and says where they are.
    `--seconds`: a shorter (or longer) run than the paper's 20 s."""
    call(ctx, _demo, out, seconds)


def _demo(out: Path | None, seconds: float | None = None) -> int:
    """`coop demo`: `coop run case2` with the paper's settings, then its figures."""
    from coop.results.plots import plot_run
    from coop.results.rundir import load_run
    from coop.run.launcher import run_distributed

    opts = lifecycle.resolved(ScenarioArgs("case2", seconds=seconds).options())
    run_dir = lifecycle.new_run_dir(out, opts, "demo")
    with (
        console.progress("case2 distributed (demo)", opts.steps, True) as progress,
        lifecycle.summary_on_fault(run_dir, False),  # a failed or interrupted run: its summary
    ):
        summary = cast("RunSummary", run_distributed(opts, progress=progress, record_dir=run_dir))
    lifecycle.close_run_dir(run_dir, summary)
    console.print_summary(summary)
    result = plot_run(load_run(run_dir))
    console.echo(
        f"figures: {result.report} ({len(result.figures)} PNGs in "
        f"{result.report.parent / 'figures'})"
    )
    return 0
