"""`coop bench`: benchmarks are commands that print figures. Each typer command beside its body
and its tables: `coop bench` (speed, coop.bench.speed), `load` and `soak` (one long watched
run, coop.bench.load), `chaos` (the fault drill, coop.bench.chaos) and `server` (the physics
server's own work and memory, coop.bench.profile). cli.py adds the group (`app`) to the root.

The benchmarks are imported inside the bodies: `coop --help` stays quick.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from coop.cli.call import call
from coop.cli.options import (
    Backend,
    BackendOpt,
    JsonOpt,
    OutOpt,
    ScenarioArgs,
    ZenohProfile,
    value,
)
from coop.run import console

app = typer.Typer(rich_markup_mode=None, help="Benchmarks: commands that print figures.")


class ChaosKind(StrEnum):
    """coop.bench.chaos.KINDS"""

    agent_kill = "agent-kill"
    agent_stop = "agent-stop"
    server_kill = "server-kill"
    server_stop = "server-stop"
    garbage = "garbage"
    rejoin = "rejoin"
    rejoin2 = "rejoin2"
    router_kill = "router-kill"


LOAD_TOPOLOGY = "ring16.yaml"  # `coop bench load`'s default team (in topologies/)


SOAK_TOPOLOGY = "ring4.yaml"  # `coop bench soak`'s: the demo's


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


@app.callback(invoke_without_command=True)
def bench(
    ctx: typer.Context,
    agents: Annotated[int, typer.Option("--agents", min=2, help="robots in a ring")] = 4,
    seconds: Annotated[float, typer.Option("--seconds", help="simulated time [s]")] = 2.0,
    backend: Annotated[
        list[Backend] | None,
        typer.Option("--backend", help="a backend to measure (repeatable; default: both)"),
    ] = None,
    zenoh_profile: Annotated[
        ZenohProfile | None,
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
        call(
            ctx,
            _bench,
            agents,
            seconds,
            backends=tuple(b.value for b in backend) if backend else ("numpy", "numba"),
            zenoh_profile=value(zenoh_profile),
            floor_seconds=floor_seconds,
            as_json=as_json,
        )


def _bench(
    agents: int,
    seconds: float,
    *,
    backends: Sequence[str],
    zenoh_profile: str | None,
    floor_seconds: float,
    as_json: bool,
) -> int:
    """`coop bench`: case 2 in-process and distributed per backend, the Zenoh floor."""
    from coop.bench.speed import bench as run_bench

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
        _print_bench(result)
    return 0


# The columns of `coop bench`'s table: (key of coop.bench.speed.bench's per-backend figures, title)
_BENCH_COLUMNS = (
    ("inprocess_steps_per_s", "in-process [steps/s]"),
    ("distributed_steps_per_s", "distributed [steps/s]"),
    ("ratio", "ratio"),
    ("realtime_factor", "real-time factor"),
    ("agent_step_us_median", "agent step median [us]"),
    ("agent_step_us_p99", "agent step p99 [us]"),
    ("distributed_step_us_median", "lockstep step median [us]"),
    ("same_state_hash", "distributed == in-process"),
)


def _print_bench(result: Mapping[str, Any]) -> None:
    """`coop bench`'s figures: one row per backend, the Zenoh floor per profile, the machine."""
    from rich.console import Console
    from rich.table import Table

    screen = Console()
    table = Table(title=f"case 2, ring of {result['agents']}, {result['seconds']:g} s simulated")
    table.add_column("backend")
    for _, title in _BENCH_COLUMNS:
        table.add_column(title, justify="right")
    for backend, figures in result["backends"].items():
        table.add_row(backend, *(console.figure(figures[key]) for key, _ in _BENCH_COLUMNS))
    screen.print(table)
    for backend, figures in result["backends"].items():
        cpu = figures.get("distributed_cpu_us_per_step")
        if cpu:
            screen.print(
                f"{backend}, distributed, CPU per step: server {cpu['server']:.0f} us, agents "
                f"{cpu['agent_median']:.0f} us median ({cpu['agent_max']:.0f} max), all "
                f"{cpu['total']:.0f} us: the cores allow {cpu['cores_bound_steps_per_s']:.0f} "
                "steps/s"
            )
    server = result["server_step_us"]
    screen.print(
        f"server's own work per step, in-process: median {server['median']:.1f} us, "
        f"p90 {server['p90']:.1f} us (CPU time median {server['cpu_median']:.1f} us)"
    )
    native = result["native_floor"]
    if "skipped" in native:
        screen.print(f"native floor: not measured ({native['skipped']})")
    else:
        sweep = (
            f"; {native['sweep']} at that rate: {native['sweep_bound_min']:.1f} min with "
            f"{native['sweep_jobs']} jobs"
            if "sweep_bound_min" in native
            else ""
        )
        screen.print(
            f"native floor per step (the compiled calls alone, replayed): MuJoCo "
            f"{native['mujoco_us']:.0f} us ({native['mujoco_in_run_us']:.0f} in the run) + "
            f"Pinocchio {native['pinocchio_us']:.0f} us (all agents) = "
            f"{native['native_us']:.0f} us, at most {native['native_bound_steps_per_s']:.0f} "
            f"steps/s in-process on one core; + numba kernels {native['kernels_us']:.0f} us = "
            f"{native['compiled_us']:.0f} us, at most "
            f"{native['compiled_bound_steps_per_s']:.0f} steps/s{sweep}"
        )
    for backend, figures in result["backends"].items():
        _print_critical_path(screen, backend, figures["critical_path"])
    floor = Table(title="Zenoh floor: the same exchange, no compute")
    for column in ("profile", "design"):
        floor.add_column(column)
    for column in ("steps/s", "server CPU/step [us]", "agent CPU/step [us]"):
        floor.add_column(column, justify="right")
    for f in result["zenoh_floor"]:
        floor.add_row(
            f["profile"],
            f["design"],
            *(
                console.figure(f[key])
                for key in ("steps_per_s", "server_cpu_us_per_step", "agent_cpu_us_per_step_median")
            ),
        )
    screen.print(floor)
    for backend, figures in result["backends"].items():
        if figures.get("floor_ratio") is not None:
            screen.print(
                f"{backend}: distributed / tuned Zenoh floor (this run) = "
                f"{figures['floor_ratio']:.2f}"
            )
    for when in ("machine_before", "machine_after"):
        m = result[when]
        screen.print(
            f"{when.replace('_', ' ')}: {m['cpu']}, {m['cores']} cores, "
            f"load {' / '.join(map(str, m['load_average_1_5_15']))} (1/5/15 min)"
        )


def _print_critical_path(screen: Any, backend: str, path: Mapping[str, Any]) -> None:
    """The critical path's segments (coop.bench.timeline) and the projected rate."""
    from rich.table import Table

    table = Table(
        title=f"{backend}, distributed: the critical path of a step ({path['steps']} steps)"
    )
    table.add_column("segment")
    for column in ("wall median [us]", "wall p99 [us]", "CPU median [us]"):
        table.add_column(column, justify="right")
    for name, row in path["segments"].items():
        cpu = row.get("cpu_median_us")
        table.add_row(
            name,
            console.figure(row["wall_median_us"]),
            console.figure(row["wall_p99_us"]),
            "-" if cpu is None else console.figure(cpu),
        )
    table.add_row(
        "step",
        console.figure(path["step_wall_median_us"]),
        console.figure(path["step_wall_p99_us"]),
        "",
    )
    screen.print(table)
    screen.print(
        f"one core per process: the path's own CPU {path['path_cpu_median_us']:.0f} us + two "
        f"hops {path['two_hops_us']:.0f} us = {path['projected_step_us']:.0f} us a step, "
        f"{path['projected_steps_per_s']:.0f} steps/s (coop.bench.timeline)"
    )


@app.command("load")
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
    call(ctx, _bench_load, topology, seconds, window=window, port=port, as_json=as_json)


def _bench_load(
    topology: Path | None, seconds: float, *, window: float, port: int | None, as_json: bool
) -> int:
    """`coop bench load`: one watched distributed run of a large team (default ring16)."""
    return _bench_watched(topology, LOAD_TOPOLOGY, seconds, window, port, as_json)


@app.command("soak")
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
    call(
        ctx,
        _bench_soak,
        topology,
        seconds,
        window=window,
        port=port,
        as_json=as_json,
        wall=wall,
    )


def _bench_soak(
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
    """One case-2 run watched (coop.bench.load); exit code 1 on a lost step."""
    from coop.bench.load import load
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


_MEMORY_COLUMNS = {  # header: key of a process's memory figures (coop.bench.load.memory_figures)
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


@app.command("chaos")
def bench_chaos(
    ctx: typer.Context,
    faults: Annotated[int, typer.Option("--faults", min=1, help="runs, one fault each")] = 50,
    seed: Annotated[int, typer.Option("--seed", help="seed of the faults' plan")] = 0,
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="runs at once")] = 1,
    kinds: Annotated[
        list[ChaosKind] | None,
        typer.Option(
            "--kind",
            metavar="<kind>",
            help="only this fault kind (repeatable; default: every kind): " + ", ".join(ChaosKind),
        ),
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
    call(
        ctx,
        _bench_chaos,
        faults,
        seed=seed,
        jobs=jobs,
        kinds=[k.value for k in kinds] if kinds else None,
        backend=value(backend),
        out=out,
        as_json=as_json,
    )


def _bench_chaos(
    faults: int,
    *,
    seed: int,
    jobs: int,
    kinds: Sequence[str] | None,
    backend: str | None,
    out: Path | None,
    as_json: bool,
) -> int:
    """`coop bench chaos`: the drill (coop.bench.chaos); exit code 1 on any failed check."""
    from coop.bench import chaos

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


@app.command("server")
def bench_server(
    ctx: typer.Context,
    topology: Annotated[
        str | None,
        typer.Option(
            "--topology",
            help="a name in topologies/ or a topology YAML (default ring4; --footprint: ring16)",
        ),
    ] = None,
    seconds: Annotated[
        float | None,
        typer.Option("--seconds", help="simulated time [s] (default 2; with --footprint 120)"),
    ] = None,
    phases: Annotated[
        bool, typer.Option("--phases", help="the mean time per step of each part of the step")
    ] = False,
    footprint: Annotated[
        bool,
        typer.Option(
            "--footprint",
            help="the server's resident memory over a long run instead, its agents stand-ins "
            "that hold their robots still",
        ),
    ] = False,
    keep_series: Annotated[
        bool,
        typer.Option(
            "--keep-series", help="with --footprint: keep the metrics' full series in memory"
        ),
    ] = False,
) -> None:
    """The physics server's own work per step, or its memory.

    Case 2 in-process, the agents' compute left out: the server's wall time per lockstep
    step (median, mean, p90) and its CPU time [us], with --phases per part of the step. With
    --footprint: the server alone over a long run (agents replaced by stand-ins holding their
    robots still): its resident memory, the growth and the slope over the second half
    [MB/min]. Prints one JSON object."""
    call(
        ctx,
        _bench_server,
        topology,
        seconds,
        phases=phases,
        footprint=footprint,
        keep_series=keep_series,
    )


def _bench_server(
    topology: str | None, seconds: float | None, *, phases: bool, footprint: bool, keep_series: bool
) -> int:
    """`coop bench server`: coop.bench.profile's server_step_us, or its server_footprint."""
    from coop.bench.profile import server_footprint, server_step_us

    out: dict[str, Any]
    if footprint:
        out = server_footprint(topology or "ring16", seconds or 120.0, keep_series=keep_series)
        out.pop("samples")
    else:
        out = server_step_us(topology or "ring4", seconds or 2.0, phases=phases)
    console.echo(json.dumps(out, indent=1))
    return 0


@app.command("foxglove")
def bench_foxglove(
    ctx: typer.Context,
    seconds: Annotated[float, typer.Option("--seconds", help="simulated time per run [s]")] = 4.0,
    repeat: Annotated[int, typer.Option("--repeat", min=1, help="rounds of runs")] = 3,
    mode: Annotated[
        str,
        typer.Option(
            "--mode", help="inprocess or distributed (the live view then in the server process)"
        ),  # fmt: skip
    ] = "inprocess",
    backend: BackendOpt = Backend.numba,
    rate: Annotated[
        float,
        typer.Option("--rate", min=0.1, help="in process: the view's publications per second"),
    ] = 30.0,
    as_json: JsonOpt = False,
) -> None:
    """What --foxglove costs the lockstep.

    Case 2 runs without the live view, with a client of the Foxglove layout's topics and with a
    client of every channel (in its own process), interleaved (--repeat rounds): steps/s of
    each run, medians and their ratio to off, the steps published, and in process the CPU
    per step (every thread) and the difference per publication."""
    call(ctx, _bench_foxglove, seconds, repeat, mode, value(backend) or "numba", rate, as_json)


def _bench_foxglove(
    seconds: float, repeat: int, mode: str, backend: str, rate: float, as_json: bool
) -> int:
    """`coop bench foxglove`: coop.bench.live's bench_foxglove, printed."""
    from coop.bench.live import MODES, bench_foxglove
    from coop.core.errors import ConfigError
    from coop.results.live import require_sdk

    if mode not in MODES:
        raise ConfigError(f"--mode {mode!r} (valid: {', '.join(MODES)})")
    require_sdk()
    result = bench_foxglove(seconds, repeat, mode, backend, rate)
    if as_json:
        console.echo_json(result)
        return 0
    console.echo(
        f"case 2, {seconds:g} s simulated, {mode}, {backend}, view at {result['rate_hz']:g} Hz "
        "at most; off: no view, layout: a client of the layout's "
        f"{len(result['layout_topics'])} topics, all: of every channel"
    )
    runs = result["runs"]
    for n in range(repeat):
        row = ", ".join(f"{v} {runs[v][n]['steps_per_s']:.0f}" for v in runs)
        got = ", ".join(
            f"{v} {runs[v][n]['published']} published / {runs[v][n]['received']} received"
            for v in ("layout", "all")
        )
        console.echo(f"  round {n + 1}: steps/s {row} ({got})")
    med, ratio = result["median_steps_per_s"], result["ratio"]
    console.echo(
        f"median steps/s: off {med['off']:.0f}, layout {med['layout']:.0f} "
        f"({ratio['layout']:.3f} of off), all {med['all']:.0f} ({ratio['all']:.3f})"
    )
    if "median_cpu_us_per_step" in result:
        cpu, per = result["median_cpu_us_per_step"], result["cpu_us_per_publication"]
        extra = ", ".join(f"{v} {per[v]:.0f} us per publication" for v in per if per[v] is not None)
        console.echo(
            f"CPU per step (every thread): off {cpu['off']:.0f}, layout {cpu['layout']:.0f}, "
            f"all {cpu['all']:.0f} us; {extra}"
        )
    return 0
