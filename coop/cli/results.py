"""What is done with a finished run or sweep, each typer command beside its body: `coop plot`
(the paper's figures and report.md, or a sweep's figures), `coop export` (CSV, MCAP), `coop
render` (a video and snapshots), `coop replay` (re-run and compare with the record) and `coop
compare` (finished sweeps side by side). The figures, MuJoCo and the record are imported
inside the bodies.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer

from coop.cli.call import call
from coop.cli.options import JsonOpt, RunDirArg
from coop.core.errors import ConfigError
from coop.run import console


class VideoFormat(StrEnum):
    """coop.results.render.FORMATS"""

    auto = "auto"
    mp4 = "mp4"
    gif = "gif"


def plot(
    ctx: typer.Context,
    run_dir: Annotated[
        Path,
        typer.Argument(
            help="a run directory (from simulate, run or demo) or a sweep directory (coop sweep)"
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="where figures/ and report.md go, or a sweep's figures (default: the directory)",
        ),
    ] = None,
    dpi: Annotated[int, typer.Option("--dpi", min=20, help="PNG resolution")] = 80,
) -> None:
    """The paper's figures from a run's record, or a sweep's figures.

    A run: PNGs in figures/ and an index report.md. A sweep (its sweep.json and results.csv):
    a line plot per metric for one swept axis, heatmaps for two, as `coop sweep` drew them."""
    call(ctx, _plot, run_dir, out=out, dpi=dpi)


def _plot(run_dir: Path, *, out: Path | None, dpi: int) -> int:
    """`coop plot`: the paper's figures of a run and their index report.md; a sweep
    directory's figures again (coop.results.sweep_plots)."""
    from coop.results.plots import plot_run
    from coop.results.rundir import load_run

    if (run_dir / "sweep.json").is_file():
        from coop.results.sweep_plots import load_sweep_data, write_figures

        figures = write_figures(load_sweep_data(run_dir), out or run_dir, dpi=dpi)
        for path in figures.paths:
            console.echo(str(path))
        for text in figures.notes:
            console.echo(f"no plot: {text}", err=True)
        return 0

    result = plot_run(load_run(run_dir), out, dpi=dpi)
    for path in result.figures.values():
        console.echo(str(path))
    for text in result.skipped:
        console.echo(f"skipped: {text}", err=True)
    console.echo(f"report: {result.report}")
    return 0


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
    call(ctx, _export, run_dir, csv=csv, mcap=mcap, out=out)


def _export(run_dir: Path, *, csv: bool, mcap: bool = False, out: Path | None) -> int:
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
        console.echo(
            f"{result.layout}: Foxglove's layout of it (Import layout)"
            if result.layout is not None
            else "no Foxglove layout: it needs foxglove-sdk (pip install -e '.[foxglove]')"
        )
    return 0


def render(
    ctx: typer.Context,
    run_dir: RunDirArg,
    fps: Annotated[float, typer.Option("--fps", min=0.1, help="video frame rate")] = 30.0,
    video_format: Annotated[
        VideoFormat,
        typer.Option(
            "--format", help="auto (mp4 if imageio-ffmpeg is installed, else gif) | mp4 | gif"
        ),
    ] = VideoFormat.auto,
    width: Annotated[int | None, typer.Option("--width", min=16, help="[px]")] = None,
    height: Annotated[int | None, typer.Option("--height", min=16, help="[px]")] = None,
    out: Annotated[
        Path | None, typer.Option("--out", help="output directory (default: the run directory)")
    ] = None,
) -> None:
    """A video and snapshots of a run's recorded motion.

    The recorded motion replayed in MuJoCo offscreen: a video and four snapshots (Figure 4)."""
    call(
        ctx,
        _render,
        run_dir,
        fps=fps,
        video_format=video_format.value,
        width=width,
        height=height,
        out=out,
    )


def _render(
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
    call(ctx, _replay, run_dir, as_json=as_json, tolerance=tolerance)


def _replay(run_dir: Path, *, as_json: bool, tolerance: float | None = None) -> int:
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
    call(ctx, _compare, sweep_dirs, out=out, dpi=dpi, as_json=as_json)


def _compare(sweep_dirs: Sequence[Path], *, out: Path, dpi: int, as_json: bool) -> int:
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
