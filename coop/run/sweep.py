"""Running experiments: one point (in-process or distributed), a sweep over its grid x seeds in
parallel (a pool of worker processes here, or tasks on a Dask cluster: coop.run.cluster), each
point's run directory kept with `records`, its journal, its results table (CSV) and figures
(coop.results.sweep_plots: line plots or heatmaps of the final errors and settle times versus
the swept axes). Shell-level code: the math lives below it.

Pool workers are spawned processes (concurrent.futures, spawn context: no forked Zenoh or
MuJoCo state); each runs whole points (run_point), so the numbers are those of `coop run
EXPERIMENT --set ...` for that point (same seed, same bits), on either executor. Distributed
points start their processes on their own port block (from a start that depends on the point
index), so parallel points do not collide. The journal (Journal) is the one record of what
finished, written by this process as each point ends, whichever executor ran it.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, cast

from coop.core.errors import ConfigError, CoopError
from coop.results.sweep_plots import METRICS, SweepData, decoded, write_figures
from coop.scenario.experiment import Experiment, Point
from coop.scenario.scenarios import ScenarioOptions

if TYPE_CHECKING:
    from coop.evaluation.summary import RunSummary
    from physics_server.node import StepSink

MODES = ("inprocess", "distributed")
# Scalars of the summary that go into the results table, in this order.
COLUMNS = (
    "observer_error_final",
    "task_error_final",
    "task_rate_error_final",
    "internal_force_error_final",
    "internal_force_estimation_error_final",
    "internal_force_peak",
    "kappa_peak",
    "observer_settle_s",
    "task_settle_s",
    "force_settle_s",
    "messages_delivered",
    "messages_dropped",
    "messages_stale",
    "estimate_age_mean",
    "estimate_age_max",
    "sensing_dropped",
    "sensing_age_mean",
    "command_dropped",
    "torque_reused",
    "messages_dropped_nonneighbour",
    "torque_saturations",
    "steps",
    "wall_s",
    "state_hash",
)
HEATMAPS = METRICS  # the metrics of the figures (coop.results.sweep_plots)
PORT_BASE = 7650
PORT_STRIDE = 40  # ports per concurrently running distributed point


def run_options(
    options: ScenarioOptions,
    mode: str = "inprocess",
    *,
    port_start: int = PORT_BASE,
    progress: Callable[[int, int], None] | None = None,
    recorder: StepSink | None = None,
    record_dir: Path | None = None,
    stop: Callable[[], int | None] | None = None,
) -> RunSummary:
    """One run of `options`; its summary. `stop` (in process): coop.run.inprocess.lockstep's."""
    if mode == "inprocess":
        from coop.run.inprocess import run_inprocess
        from coop.scenario.scenarios import build_scenario

        scenario = build_scenario(options)
        return run_inprocess(scenario, progress=progress, recorder=recorder, stop=stop).summary
    if mode == "distributed":
        from coop.run.launcher import run_distributed
        from coop.scenario.topology import load_topology
        from coop.wire.ports import free_port_block

        n = max(load_topology(options.topology).ids) + 1
        port = free_port_block(n, start=port_start)
        summary = run_distributed(options, port=port, progress=progress, record_dir=record_dir)
        return cast("RunSummary", summary)
    raise ConfigError(f"unknown mode '{mode}' (valid: {', '.join(MODES)})")


def run_point(
    options_json: str, mode: str, port_start: int, record_dir: str | None = None
) -> dict[str, Any]:
    """A sweep point in a worker process (of the pool or a Dask worker): its summary, or
    {'error': ...}. With a `record_dir`,
    the point's run directory (config, topology, versions, record, summary) is made there."""
    from coop.core.config import validated

    summary: dict[str, Any]
    try:
        options = validated(ScenarioOptions, json.loads(options_json), "options")
        if record_dir is None:
            return dict(run_options(options, mode, port_start=port_start))
        summary = _recorded_point(options, mode, port_start, Path(record_dir))
    except CoopError as exc:
        summary = {"error": str(exc).splitlines()[0], **(getattr(exc, "summary", None) or {})}
    except Exception as exc:  # a point that blows up (e.g. diverges) must not end the sweep
        summary = {"error": f"{type(exc).__name__}: {exc}".splitlines()[0]}
    if record_dir is not None and Path(record_dir).is_dir():
        from coop.results.rundir import write_summary

        write_summary(Path(record_dir), cast("RunSummary", summary))
    return summary


def _recorded_point(
    options: ScenarioOptions, mode: str, port_start: int, run_dir: Path
) -> dict[str, Any]:
    """A point run into its own run directory, as `coop run EXPERIMENT --set ...` would: what
    a killed earlier attempt left there is replaced (the journal did not have the point)."""
    import shutil

    from coop.results.record import RECORD_FILE, StepRecorder
    from coop.results.rundir import create_run_dir, resolved_options
    from coop.scenario.scenarios import build_scenario

    if run_dir.exists():
        shutil.rmtree(run_dir)
    resolved = resolved_options(build_scenario(options))
    create_run_dir(run_dir, resolved, "sweep")
    if mode == "distributed":
        return dict(run_options(resolved, mode, port_start=port_start, record_dir=run_dir))
    with StepRecorder(run_dir / RECORD_FILE) as recorder:
        return dict(run_options(resolved, mode, recorder=recorder))


@dataclass
class SweepResult:
    experiment: Experiment
    rows: list[dict[str, Any]]  # one per point, in point order
    summaries: list[dict[str, Any]]


@dataclass(frozen=True)
class PointTask:
    """One point to run, as `run_point` takes it: where the pool and the cluster send it."""

    index: int
    options_json: str
    mode: str
    port_start: int  # where its port block is looked for (distributed mode)
    record_dir: str | None  # its run directory, with --keep-records

    def args(self) -> tuple[str, str, int, str | None]:
        """`run_point`'s arguments."""
        return (self.options_json, self.mode, self.port_start, self.record_dir)


Finished = Callable[[int, dict[str, Any]], None]  # (point index, summary): a point ended
# Runs the tasks, each reported to `finished` as it ends; returns the summaries of those lost
# without a result of their own (the cluster's KilledWorker), which the journal does not keep.
Executor = Callable[[list[PointTask], Finished], dict[int, dict[str, Any]]]


class Journal:
    """A sweep's journal (JSON lines, one per finished point: index, mode, options, summary):
    what both executors append to as each point ends, and what a resumed sweep skips."""

    def __init__(self, path: Path | None, specs: list[str], mode: str) -> None:
        self.path, self.specs, self.mode = path, specs, mode
        self._log: IO[str] | None = None

    def finished(self) -> dict[int, dict[str, Any]]:
        """{point index: summary} of the journal's runs that match this sweep's points and
        mode (a torn last line, from a kill mid-write, is ignored)."""
        if self.path is None or not self.path.exists():
            return {}
        found = {}
        for line in self.path.read_text().splitlines():
            try:
                entry = json.loads(line)
                index = int(entry["point"])
            except (ValueError, KeyError, TypeError):
                continue
            if (
                0 <= index < len(self.specs)
                and entry.get("options") == self.specs[index]
                and entry.get("mode") == self.mode
            ):
                found[index] = entry["summary"]
        return found

    def __enter__(self) -> Journal:
        """Open for appending (no journal: nothing to open), a torn last line ended first."""
        if self.path is not None:
            torn = self.path.exists() and not self.path.read_bytes().endswith(b"\n")
            self._log = self.path.open("a")
            if torn and self._log.tell():
                self._log.write("\n")  # end a torn last line so the next entry stands alone
        return self

    def __exit__(self, *exc: object) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None

    def append(self, index: int, summary: dict[str, Any]) -> None:
        """Point `index` ended with `summary`: one line, flushed at once."""
        if self._log is None:
            return
        entry = {"point": index, "mode": self.mode, "options": self.specs[index]}
        self._log.write(json.dumps({**entry, "summary": summary}) + "\n")
        self._log.flush()


def run_sweep(
    experiment: Experiment,
    mode: str = "inprocess",
    jobs: int = 2,
    progress: Callable[[int, int], None] | None = None,
    journal: Path | None = None,
    records: Path | None = None,
    dask: str | None = None,
) -> SweepResult:
    """Every point of the experiment's grid x seeds, `jobs` at a time in a process pool, or
    each a task on the Dask cluster at `dask` (an address, or local:N: coop.run.cluster).

    With a `journal` (JSON lines), each finished point is appended to it at once, so an
    interrupted sweep loses no finished run; points already in the journal with the same options
    are not run again (resume by running the same sweep into the same directory). With
    `records`, each point run keeps its run directory as records/<point index>/ (on the
    cluster, written by the workers: a path they share with this machine)."""
    if mode not in MODES:
        raise ConfigError(f"unknown mode '{mode}' (valid: {', '.join(MODES)})")
    if jobs < 1:
        raise ConfigError("--jobs must be >= 1")
    execute = _pool(jobs) if dask is None else _cluster(dask)
    points = experiment.points()
    specs = [p.options.model_dump_json(exclude_unset=True) for p in points]
    log = Journal(journal, specs, mode)
    summaries: list[dict[str, Any] | None] = [None] * len(points)
    for index, summary in log.finished().items():
        summaries[index] = summary
    tasks = [
        PointTask(
            p.index,
            specs[p.index],
            mode,
            PORT_BASE + PORT_STRIDE * (p.index % 256),
            None if records is None else str(records.absolute() / str(p.index)),
        )
        for p in points
        if summaries[p.index] is None
    ]
    done = len(points) - len(tasks)
    if progress is not None:
        progress(done, len(points))
    if not tasks:
        return _result(experiment, points, summaries)

    def finished(index: int, summary: dict[str, Any]) -> None:
        nonlocal done
        summaries[index] = summary
        log.append(index, summary)
        done += 1
        if progress is not None:
            progress(done, len(points))

    with log:
        for index, summary in execute(tasks, finished).items():
            summaries[index] = summary  # lost with its workers: in the table, not the journal
    return _result(experiment, points, summaries)


def _pool(jobs: int) -> Executor:
    """The points in `jobs` spawned worker processes (no forked Zenoh or MuJoCo state); an
    interrupt cancels those not started."""

    def execute(tasks: list[PointTask], finished: Finished) -> dict[int, dict[str, Any]]:
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=ctx) as pool:
            futures = {pool.submit(run_point, *task.args()): task.index for task in tasks}
            try:
                for fut in as_completed(futures):
                    finished(futures[fut], fut.result())
            except BaseException:
                for fut in futures:
                    fut.cancel()
                raise
        return {}

    return execute


def _cluster(dask: str) -> Executor:
    """The points as tasks on the Dask cluster at `dask` (coop.run.cluster), the address
    checked (and the extra installed) before anything runs."""
    from coop.run import cluster

    address = cluster.parse_address(dask)
    cluster.require_distributed()
    return lambda tasks, finished: cluster.run_points(address, tasks, finished)


def _result(
    experiment: Experiment, points: list[Point], summaries: list[dict[str, Any] | None]
) -> SweepResult:
    """The result of a sweep whose every point has its summary."""
    done = cast(list[dict[str, Any]], summaries)  # no None left: every point has run
    rows = [result_row(experiment, p, s) for p, s in zip(points, done, strict=True)]
    return SweepResult(experiment, rows, done)


def result_row(
    experiment: Experiment, point: Point, summary: RunSummary | dict[str, Any]
) -> dict[str, Any]:
    row: dict[str, Any] = {"point": point.index}
    for axis in experiment.axes:
        row[axis] = _cell(point.values[axis])
    row["seed"] = point.seed
    for key in COLUMNS:
        row[key] = summary.get(key)
    row["error"] = summary.get("error")
    return row


def _cell(value: Any) -> Any:
    return json.dumps(value, sort_keys=True) if isinstance(value, dict | list) else value


def write_csv(rows: list[dict], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow({k: "" if v is None else v for k, v in row.items()})
    return path


def write_sweep(result: SweepResult, out_dir: Path, overrides: tuple[str, ...] = ()) -> dict:
    """results.csv, summaries.jsonl (every run's full summary), sweep.json (what ran) and the
    figures (coop.results.sweep_plots) into `out_dir`; returns {name: path}."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"csv": write_csv(result.rows, out_dir / "results.csv")}
    with (out_dir / "summaries.jsonl").open("w") as f:
        for s in result.summaries:
            f.write(json.dumps(s) + "\n")
    exp = result.experiment
    (out_dir / "sweep.json").write_text(
        json.dumps(
            {
                "experiment": exp.source,
                "name": exp.name,
                "overrides": list(overrides),
                "axes": {a: list(v) for a, v in exp.sweep},
                "seeds": list(exp.seeds),
                "points": len(result.rows),
            },
            indent=1,
        )
    )
    paths["summaries"] = out_dir / "summaries.jsonl"
    for p in write_figures(sweep_data(result), out_dir).paths:
        paths[p.stem] = p
    return paths


def sweep_data(result: SweepResult) -> SweepData:
    """What the sweep's figures are drawn from (coop.results.sweep_plots)."""
    exp = result.experiment
    return SweepData(exp.name, exp.axes, exp.seeds, decoded(result.rows, exp.axes))
