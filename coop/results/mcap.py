"""`coop export RUN --mcap`: a run's record as an MCAP file, which Foxglove and PlotJuggler open.

The channels are the team's as Foxglove sees it (coop.results.foxglove: the recorded series,
/tf with every URDF joint, joint states, the URDFs, poses, the box, the wrenches), the same the
live view serves (`--foxglove`). The series are written at every recorded step; the 3D view
(/tf, joint states, poses) at VIEW_HZ of simulated time (every step of a run with a larger dt)
and the constant channels (URDFs, the box) once, at the first step. Log and publish time: the
step's simulated time k dt from 0, in ns; `sequence`: k.

Written with the `mcap` package (pure Python; its dependencies lz4 and zstandard are wheels),
every channel JSON-encoded ("json" messages, "jsonschema" schemas: Foxglove's published ones
for its types), chunks zstd-compressed. Not foxglove-sdk's MCAP writer: the export then needs
no optional extra, and writes the same bytes the live view's channels carry.

With foxglove-sdk installed (the `foxglove` extra), a Foxglove layout of these channels is
written beside the file (foxglove-layout.json: the robots' URDFs in the 3D panel, plots of the
errors and kappa).

File metadata `coop`: scenario, control, dt, ids, robots, nv, links, and the summary's state_hash
when the run has one.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from coop.core.errors import RecordError
from coop.results.foxglove import (
    LATCHED,
    LAYOUT_FILE,
    NS_PER_S,
    SERIES,
    VIEW,
    TeamView,
    layout_json,
)
from coop.results.rundir import Run

MCAP_FILE = "record.mcap"
VIEW_HZ = 100.0  # [Hz] of simulated time: the 3D view's rate in a file
__all__ = ["MCAP_FILE", "NS_PER_S", "VIEW_HZ", "McapExport", "export_mcap", "view_stride"]


@dataclass(frozen=True)
class McapExport:
    path: Path
    channels: int
    messages: int
    layout: Path | None  # the Foxglove layout beside it (None: foxglove-sdk is not installed)


def view_stride(dt: float) -> int:
    """Steps between two messages of the 3D view in a file (VIEW_HZ of simulated time)."""
    return max(1, round(1.0 / (dt * VIEW_HZ)))


def export_mcap(run: Run, path: Path | None = None) -> McapExport:
    """Write `run` as an MCAP file (default <run dir>/record.mcap); see the module docstring."""
    from mcap.writer import CompressionType, Writer

    from coop.results.rundir import replay_options
    from coop.scenario.scenarios import build_scenario

    if run.n == 0:
        raise RecordError(f"{run.path}: the record has no steps to export")
    path = Path(path) if path is not None else run.path / MCAP_FILE
    try:
        view = TeamView(run.header, build_scenario(replay_options(run)))
    except ValueError as exc:
        raise RecordError(f"{run.path}: {exc}") from None
    dt_ns = round(run.dt * NS_PER_S)
    arrays = {f.name: run[f.name] for f in run.header.fields}
    k = arrays["k"].tolist()
    stride = view_stride(run.dt)
    path.parent.mkdir(parents=True, exist_ok=True)
    messages = 0
    try:
        with path.open("wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            writer.start(profile="", library="coop-manipulation (mcap-python)")
            schema_ids: dict[str, int] = {}
            ids = []
            for channel in view.channels:
                if channel.schema_name not in schema_ids:
                    schema_ids[channel.schema_name] = writer.register_schema(
                        name=channel.schema_name,
                        encoding="jsonschema",
                        data=channel.schema,
                    )
                ids.append(
                    writer.register_channel(
                        topic=channel.topic,
                        message_encoding="json",
                        schema_id=schema_ids[channel.schema_name],
                        metadata=channel.metadata,
                    )
                )
            for s in range(run.n):
                ns = k[s] * dt_ns
                kinds: tuple[str, ...] = (SERIES,)
                if s % stride == 0:
                    kinds = (SERIES, VIEW, LATCHED) if s == 0 else (SERIES, VIEW)
                values = {name: a[s] for name, a in arrays.items()}
                for c, message in view.messages(values, ns, kinds):
                    writer.add_message(
                        channel_id=ids[c],
                        log_time=ns,
                        publish_time=ns,
                        sequence=k[s],
                        data=json.dumps(message, allow_nan=False).encode(),
                    )
                    messages += 1
            writer.add_metadata("coop", _file_metadata(run))
            writer.finish()
    except OSError as exc:
        raise RecordError(f"cannot write {path}: {exc}") from None
    return McapExport(path, len(view.channels), messages, write_layout(view, path.parent))


def write_layout(view: TeamView, directory: Path) -> Path | None:
    """`directory`/foxglove-layout.json (coop.results.foxglove.layout_json), if foxglove-sdk is
    installed (else None)."""
    try:
        text = layout_json(view)
    except ImportError:
        return None
    path = directory / LAYOUT_FILE
    try:
        path.write_text(text)
    except OSError as exc:
        raise RecordError(f"cannot write {path}: {exc}") from None
    return path


def _file_metadata(run: Run) -> dict[str, str]:
    h = run.header
    out = {
        "scenario": h.scenario,
        "control": h.control,
        "dt": repr(h.dt),
        "ids": json.dumps(list(h.ids)),
        "robots": json.dumps(list(h.robots)),
        "nv": json.dumps(list(h.nv)),
        "links": json.dumps([list(link) for link in h.links]),
        "steps": str(run.n),
    }
    if run.summary and run.summary.get("state_hash"):
        out["state_hash"] = str(run.summary["state_hash"])
    return out
