"""`coop sweep`: an experiment's grid x seeds, in parallel (a local process pool, or a Dask
cluster with --dask: coop.run.cluster), resumable from its journal; the results table, every
summary and heatmaps (coop.run.sweep). The typer command beside its body.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import typer

from coop.cli.call import call, sources
from coop.cli.options import JsonOpt, Mode, ModeOpt, SetOpt
from coop.run import console

POINTS_DIR = "points"  # OUT/points/<point index>/: --keep-records


def sweep(
    ctx: typer.Context,
    experiment: Annotated[Path, typer.Argument(help="experiment YAML with a sweep: section")],
    jobs: Annotated[int, typer.Option("--jobs", min=1, help="parallel runs")] = 2,
    mode: ModeOpt = Mode.inprocess,
    sets: SetOpt = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="output directory (default sweeps/<name>-<UTC time>/)"),
    ] = None,
    keep_records: Annotated[
        bool,
        typer.Option(
            "--keep-records",
            help="keep each point's run directory (record, summary, config) as OUT/points/<index>/,"
            " for coop plot and coop replay",
        ),
    ] = False,
    dask: Annotated[
        str | None,
        typer.Option(
            "--dask",
            metavar="ADDRESS|local:N",
            help="run each point as a task on the Dask cluster whose scheduler is at ADDRESS"
            " (tcp://HOST:8786), or on a local cluster of N worker processes (local:N), instead"
            " of --jobs processes here; needs pip install -e '.[cluster]'",
        ),
    ] = None,
    as_json: JsonOpt = False,
) -> None:
    """Run an experiment's sweep grid, in parallel.

    The grid x seeds, --jobs at a time; write results.csv, every
    summary (summaries.jsonl) and figures of the final errors and settle times (PNG): a line
    plot (each seed and their mean) for one swept axis, heatmaps for two; `coop plot OUT`
    draws them again. --keep-records keeps every point's run directory in OUT/points/.
    Finished runs go to OUT/journal.jsonl as they end: run again with the same --out to resume
    an interrupted sweep. With --dask the points run on a Dask cluster (this process writes
    OUT; with --keep-records the workers write OUT/points/, so OUT must be a path they share)."""
    jobs_given = sources(ctx).get("jobs") != "DEFAULT"
    call(
        ctx,
        _sweep,
        experiment,
        jobs,
        mode.value,
        sets,
        out,
        as_json,
        keep_records,
        dask,
        jobs_given,
    )


def _sweep(
    experiment: Path,
    jobs: int,
    mode: str,
    sets: Sequence[str] | None,
    out: Path | None,
    as_json: bool,
    keep_records: bool = False,
    dask: str | None = None,
    jobs_given: bool = False,
) -> int:
    """`coop sweep`: an experiment's grid x seeds, `jobs` at a time or on the Dask cluster at
    `dask`, resumable from its journal; the results table, summaries and figures; with
    `keep_records`, OUT/points/<index>/ too. A bad --dask (malformed, local:0, beside --jobs,
    no scheduler answering, the extra not installed) is refused before anything runs."""
    from datetime import UTC, datetime

    from coop.run.sweep import run_sweep, write_sweep
    from coop.scenario.experiment import load_experiment

    if dask is not None:
        _check_dask(dask, jobs_given)
    exp = load_experiment(experiment, sets or [])
    n = len(exp.points())
    out = out or Path("sweeps") / f"{exp.name}-{datetime.now(UTC):%Y%m%dT%H%M%SZ}"
    if not as_json:
        console.echo(
            f"{exp.name}: {_count(n, 'run')} ({' x '.join(f'{len(v)} {a}' for a, v in exp.sweep)}"
            f"{' x ' if exp.sweep else ''}{_count(len(exp.seeds), 'seed')}), "
            f"{_count(jobs, 'job') if dask is None else f'on Dask {dask}'}, {mode}",
            err=True,
        )
    out.mkdir(parents=True, exist_ok=True)
    journal = out / "journal.jsonl"
    with console.progress(f"{exp.name} sweep", n, True) as progress:
        result = run_sweep(
            exp,
            mode,
            jobs,
            progress=progress,
            journal=journal,
            records=out / POINTS_DIR if keep_records else None,
            dask=dask,
        )
    paths = write_sweep(result, out, tuple(sets or ()))
    failed = [r for r in result.rows if r["error"]]
    if as_json:
        console.echo_json(
            {
                "out": str(out),
                "runs": len(result.rows),
                "failed": len(failed),
                "files": {k: str(v) for k, v in paths.items()},
                "points": str(out / POINTS_DIR) if keep_records else None,
            }
        )
    else:
        for path in paths.values():
            console.echo(str(path))
        if keep_records:
            console.echo(f"{out / POINTS_DIR}/<point>: each point's run directory")
        if failed:
            console.echo(
                f"{len(failed)} of {_count(len(result.rows), 'run')} failed (column 'error')",
                err=True,
            )
    return 0


def _check_dask(dask: str, jobs_given: bool) -> None:
    """--dask's address well formed, the extra installed and the scheduler answering
    (coop.run.cluster), and no --jobs beside it: the cluster's workers are its parallelism."""
    from coop.core.errors import ConfigError
    from coop.run import cluster

    if jobs_given:
        raise ConfigError(
            "--jobs and --dask exclude each other: the cluster's workers run the points"
            " (--dask local:N for N local workers)"
        )
    address = cluster.parse_address(dask)
    cluster.require_distributed()
    cluster.check_reachable(address)


def _count(n: int, noun: str) -> str:
    """'1 job', '2 jobs'."""
    return f"{n} {noun}{'' if n == 1 else 's'}"
