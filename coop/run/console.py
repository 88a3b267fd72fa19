"""What the commands print: lines on stdout or stderr, a run's summary (a table, or one JSON
object with --json), tables of figures, and a progress bar on a terminal.

Rich is imported when a table or a bar is drawn, not before.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from typing import Any

Progress = Callable[[int, int], None]  # (steps done, steps in all)

# Summary keys the table leaves out: the title names the first four, the rest are per-robot.
_UNTABLED = (
    "scenario",
    "control",
    "n_agents",
    "topology",
    "internal_force_final",
    "internal_force_carry_mean",
)


def clip(text: str, limit: int = 200) -> str:
    """`text` on one line (runs of whitespace as one space), cut to `limit` characters with
    '...'."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def echo(text: str = "", err: bool = False) -> None:
    """One line on stdout (stderr with `err`), flushed."""
    print(text, file=sys.stderr if err else sys.stdout, flush=True)


def echo_json(value: object) -> None:
    """One JSON object on one line of stdout."""
    echo(json.dumps(value))


def _figure(value: object) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)


def print_summary(summary: Mapping[str, Any]) -> None:
    """A run's summary as a table: its scalar figures, titled by scenario, control and team."""
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=f"{summary['scenario']} ({summary['control']}, "
        f"{summary['n_agents']} agents, {summary['topology']})"
    )
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in summary.items():
        if key in _UNTABLED or isinstance(value, dict):
            continue
        table.add_row(key, "-" if value is None else _figure(value))
    Console().print(table)


def emit(summary: Mapping[str, Any], as_json: bool) -> None:
    """A run's summary: one JSON object with `as_json`, else the table."""
    if as_json:
        echo_json(summary)
    else:
        print_summary(summary)


def print_figures(title: str, figures: Mapping[str, object], skip: tuple[str, ...] = ()) -> None:
    """A two-column table (figure, value) of `figures` but the keys in `skip`."""
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title)
    table.add_column("figure")
    table.add_column("value", justify="right")
    for key, value in figures.items():
        if key not in skip:
            table.add_row(key, _figure(value))
    Console().print(table)


@contextmanager
def progress(label: str, total: int, enabled: bool) -> Iterator[Progress | None]:
    """A transient progress bar on stderr when `enabled` and stderr is a terminal; yields its
    update function (steps done, steps in all), or None when there is no bar."""
    if not enabled or not sys.stderr.isatty():
        yield None
        return
    from rich.progress import Progress as Bar

    with Bar(transient=True) as bar:
        task = bar.add_task(label, total=total)

        def update(k: int, n: int) -> None:
            bar.update(task, completed=k)

        yield update


# The columns of `coop bench`'s table: (key of coop.run.bench.bench's per-backend figures, title)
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


def print_bench(result: Mapping[str, Any]) -> None:
    """`coop bench`'s figures: one row per backend, the Zenoh floor per profile, the machine."""
    from rich.console import Console
    from rich.table import Table

    console = Console()
    table = Table(title=f"case 2, ring of {result['agents']}, {result['seconds']:g} s simulated")
    table.add_column("backend")
    for _, title in _BENCH_COLUMNS:
        table.add_column(title, justify="right")
    for backend, figures in result["backends"].items():
        table.add_row(backend, *(_figure(figures[key]) for key, _ in _BENCH_COLUMNS))
    console.print(table)
    for backend, figures in result["backends"].items():
        cpu = figures.get("distributed_cpu_us_per_step")
        if cpu:
            console.print(
                f"{backend}, distributed, CPU per step: server {cpu['server']:.0f} us, agents "
                f"{cpu['agent_median']:.0f} us median ({cpu['agent_max']:.0f} max), all "
                f"{cpu['total']:.0f} us: the cores allow {cpu['cores_bound_steps_per_s']:.0f} "
                "steps/s"
            )
    server = result["server_step_us"]
    console.print(
        f"server's own work per step, in-process: median {server['median']:.1f} us, "
        f"p90 {server['p90']:.1f} us (CPU time median {server['cpu_median']:.1f} us)"
    )
    native = result["native_floor"]
    if "skipped" in native:
        console.print(f"native floor: not measured ({native['skipped']})")
    else:
        sweep = (
            f"; {native['sweep']} at that rate: {native['sweep_bound_min']:.1f} min with "
            f"{native['sweep_jobs']} jobs"
            if "sweep_bound_min" in native
            else ""
        )
        console.print(
            f"native floor per step (the compiled calls alone, replayed): MuJoCo "
            f"{native['mujoco_us']:.0f} us ({native['mujoco_in_run_us']:.0f} in the run) + "
            f"Pinocchio {native['pinocchio_us']:.0f} us (all agents) = "
            f"{native['native_us']:.0f} us, at most {native['native_bound_steps_per_s']:.0f} "
            f"steps/s in-process on one core; + numba kernels {native['kernels_us']:.0f} us = "
            f"{native['compiled_us']:.0f} us, at most "
            f"{native['compiled_bound_steps_per_s']:.0f} steps/s{sweep}"
        )
    floor = Table(title="Zenoh floor: the same exchange, no compute")
    floor.add_column("profile")
    floor.add_column("steps/s", justify="right")
    for profile, steps_per_s in result["zenoh_floor_steps_per_s"].items():
        floor.add_row(profile, _figure(steps_per_s))
    console.print(floor)
    for when in ("machine_before", "machine_after"):
        m = result[when]
        console.print(
            f"{when.replace('_', ' ')}: {m['cpu']}, {m['cores']} cores, "
            f"load {' / '.join(map(str, m['load_average_1_5_15']))} (1/5/15 min)"
        )
