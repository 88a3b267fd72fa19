"""The two kinds of process of a distributed run, each typer command beside its body: `coop
server` (the physics server: the lockstep, the record, the policy on a lost agent) and `coop
agent` (one robot's controller). The launcher (coop.run.launcher) starts them as `python -m cli
server|agent ...`; on other hosts they are started by hand or by compose.

`coop agent` imports agents, coop.scenario and coop.wire only, never the physics (an agent
process never loads mujoco: tests/test_architecture.py); the physics server's imports are in
its body.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import typer

from coop.cli import lifecycle
from coop.cli.call import call
from coop.cli.options import (
    AgentLoss,
    AgentLossOpt,
    ConnectOpt,
    DeadlineOpt,
    FoxgloveOpt,
    HoldStepsOpt,
    HoldWaitOpt,
    JsonOpt,
    ListenOpt,
    OutOpt,
    PortOpt,
    RealtimeOpt,
    RecordOpt,
    RtPriorityOpt,
    RunOpt,
    ScenarioArgs,
    TlsOpt,
    ZenohConfigOpt,
    ZenohModeOpt,
    ZenohProfileOpt,
    scenario_options,
    value,
)
from coop.core.errors import ConfigError, CoopError
from coop.run import console


@scenario_options(process=True)
def server(
    ctx: typer.Context,
    args: ScenarioArgs,
    run_name: RunOpt = "coop",
    port: PortOpt = 7650,
    deadline: DeadlineOpt = 5.0,
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    zenoh_mode: ZenohModeOpt = None,
    zenoh_profile: ZenohProfileOpt = None,
    tls: TlsOpt = None,
    on_agent_loss: AgentLossOpt = AgentLoss.abort,
    hold_steps: HoldStepsOpt = 1000,
    realtime: RealtimeOpt = 0.0,
    hold_wait: HoldWaitOpt = 0.0,
    rt_priority: RtPriorityOpt = None,
    as_json: JsonOpt = False,
    jsonl: Annotated[bool, typer.Option("--jsonl", hidden=True)] = False,
    record: RecordOpt = True,
    out: OutOpt = None,
    foxglove: FoxgloveOpt = None,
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
    call(
        ctx,
        _server,
        args,
        run_name=run_name,
        port=port,
        deadline=deadline,
        connect=connect,
        listen=listen,
        zenoh_config=zenoh_config,
        zenoh_mode=value(zenoh_mode),
        zenoh_profile=value(zenoh_profile),
        tls_dir=tls,
        on_agent_loss=on_agent_loss.value,
        hold_steps=hold_steps,
        realtime=realtime,
        hold_wait=hold_wait,
        rt_priority=rt_priority,
        as_json=as_json,
        jsonl=jsonl,
        record=record,
        record_dir=record_dir,
        out=out,
        foxglove=foxglove,
    )


def _server(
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
    rt_priority: int | None = None,
    as_json: bool,
    jsonl: bool,
    record: bool,
    record_dir: Path | None,
    out: Path | None,
    foxglove: str | None = None,
) -> int:
    """`coop server`: the physics server of a distributed run. With `record`, its own run
    directory (at `out` or under runs/); with `record_dir` (the launcher's), only the record,
    into that existing directory. `jsonl`: progress and result as JSON lines (the launcher's).
    SIGINT or SIGTERM ends the run at its current step (physics_server.process): the summary
    of the steps that ran, marked `interrupted_at_step`, exit code 128 + the signal (130 /
    143). Kept from the start of this body (a signal while the physics loads ends the run at
    step 0, with its summary): the launcher forwards its interrupt to a server that may still
    be starting."""
    from coop.run import priority

    priority.apply(rt_priority)  # first: Zenoh's threads inherit it
    with lifecycle.signals_stop_the_run() as stop:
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
        address = lifecycle.foxglove_address(foxglove)
        scenario = build_scenario(opts)
        run_dir = None  # the directory this process makes, and writes the summary into
        if record_dir is None:
            quiet = as_json or jsonl
            run_dir = record_dir = lifecycle.open_run_dir(
                out, resolved_options(scenario), "server", record, quiet
            )

        class JsonProgress:
            """Progress and start-up phases as the launcher's JSON lines."""

            def __call__(self, k: int, n: int) -> None:
                console.echo_json({"progress": [k, n]})

            def phase(self, text: str) -> None:
                console.echo_json({"phase": text})

        progress = JsonProgress()

        try:
            with (
                lifecycle.step_recorder(record_dir) as recorder,
                lifecycle.live_view(scenario, address, recorder, record_dir) as sink,
            ):
                result = run_server(
                    scenario,
                    settings,
                    run_name,
                    deadline=deadline,
                    progress=progress if jsonl else None,
                    recorder=sink,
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
        lifecycle.close_run_dir(run_dir, result.summary)
        if jsonl:
            console.echo_json({"summary": result.summary, "error": result.error})
        else:
            console.emit(result.summary, as_json)
        if result.error is None:
            return 0
        if not jsonl:
            console.echo(f"error: {result.error}", err=True)
        return 1 if result.interrupted is None else 128 + result.interrupted


@scenario_options(process=True)
def agent(
    ctx: typer.Context,
    agent_id: Annotated[
        int, typer.Option("--id", envvar="COOP_AGENT_ID", help="this robot's topology id")
    ],
    args: ScenarioArgs,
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
    rt_priority: RtPriorityOpt = None,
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
) -> None:
    """One robot's controller process.

    It subscribes to its own sensing and its neighbours' estimates only."""
    call(
        ctx,
        _agent,
        args,
        agent_id=agent_id,
        run_name=run_name,
        port=port,
        server_timeout=server_timeout,
        connect=connect,
        listen=listen,
        zenoh_config=zenoh_config,
        zenoh_mode=value(zenoh_mode),
        zenoh_profile=value(zenoh_profile),
        tls_dir=tls,
        rt_priority=rt_priority,
        rejoin=rejoin,
        fail_at_step=fail_at_step,
    )


def _agent(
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
    rt_priority: int | None = None,
    rejoin: bool,
    fail_at_step: int | None,
) -> int:
    """`coop agent`: robot `agent_id`'s controller process until the server ends the run.
    Imports agents, coop.scenario and coop.wire only: never the physics."""
    from coop.run import priority

    priority.apply(rt_priority)  # first: Zenoh's threads inherit it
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
