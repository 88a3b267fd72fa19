"""`coop export RUN --mcap`: a run's record as an MCAP file, which Foxglove and PlotJuggler open.

Written with the `mcap` package (pure Python; its dependencies lz4 and zstandard are wheels),
every channel JSON-encoded ("json" messages, "jsonschema" schemas), chunks zstd-compressed. Not
foxglove-sdk nor foxglove-schemas-protobuf: their Foxglove schemas are protobuf (or flatbuffer)
encoded, which would bring protobuf and a compiled SDK for what JSON does as well here, and a
reader would need the protobuf descriptors to decode them; Foxglove recognises its well-known
schemas by name in JSON too (the schema's JSON Schema describes the message), and
PlotJuggler's MCAP loader parses JSON messages into plottable series.

Channels (log and publish time: the step's simulated time k dt from 0, in ns; `sequence`: k):

- `/record/<field>` for every recorded series of record.bin (coop.results.record), schema
  `coop.record.<field>`: {"k", "t" [s], and the step's values}: `value` (a number or a list in
  the field's shape) for a field over components; {"agent<id>": ...} for a field over the
  agents; {"link_<j>_to_<i>": ...} for a field over the links j -> i. Every value is the
  recorded float64 or int64 exactly (JSON numbers written with repr); a non-finite float is
  written as null.
- `/box/pose` (foxglove.PoseInFrame, frame "world"): the recorded box pose (the centre of mass;
  the quaternion reordered from the record's w, x, y, z to Foxglove's x, y, z, w).
- `/robot<id>/tool_pose` (foxglove.PoseInFrame, frame "world"): each robot's tool-centre point,
  from its recorded q through the server's own work-cell (MuJoCo kinematics, as `coop render`
  replays it; nothing is simulated).
- `/tf` (foxglove.FrameTransforms): world -> box and world -> robot<id>_tool, for the 3D panel.
- `/robot<id>/h_int_true`, `/robot<id>/h_int_hat` (coop.Wrench: timestamp, frame_id, force and
  torque as x, y, z, the layout of ROS's geometry_msgs/Wrench; Foxglove has no wrench schema):
  the true internal wrench (eq. 34) and the agent's estimate (38) [N, N m], world axes, moment
  about the box's centre of mass.

File metadata `coop`: scenario, control, dt, ids, robots, nv, links, and the summary's state_hash
when the run has one.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from coop.core.errors import RecordError
from coop.core.rotations import quat_from_matrix
from coop.results.record import field_axis
from coop.results.rundir import Run

MCAP_FILE = "record.mcap"
WORLD = "world"
BOX_FRAME = "box"
NS_PER_S = 1_000_000_000

_NUMBER = {"type": "number"}
_TIME = {
    "title": "time",
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}
_VECTOR3 = {
    "title": "foxglove.Vector3",
    "type": "object",
    "properties": {axis: _NUMBER for axis in "xyz"},
}
_QUATERNION = {
    "title": "foxglove.Quaternion",
    "type": "object",
    "properties": {axis: _NUMBER for axis in "xyzw"},
}
# Foxglove's well-known schemas, as JSON Schemas (the field names and nesting of
# foxglove.PoseInFrame, foxglove.FrameTransform(s)).
POSE_IN_FRAME = {
    "title": "foxglove.PoseInFrame",
    "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "pose": {
            "title": "foxglove.Pose",
            "type": "object",
            "properties": {"position": _VECTOR3, "orientation": _QUATERNION},
        },
    },
}
FRAME_TRANSFORM = {
    "title": "foxglove.FrameTransform",
    "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "parent_frame_id": {"type": "string"},
        "child_frame_id": {"type": "string"},
        "translation": _VECTOR3,
        "rotation": _QUATERNION,
    },
}
FRAME_TRANSFORMS = {
    "title": "foxglove.FrameTransforms",
    "description": "An array of FrameTransform messages",
    "type": "object",
    "properties": {"transforms": {"type": "array", "items": FRAME_TRANSFORM}},
}
WRENCH = {
    "title": "coop.Wrench",
    "description": "A timestamped wrench [N, N m] in a frame (ROS geometry_msgs/Wrench's fields)",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "force": _VECTOR3,
        "torque": _VECTOR3,
    },
}


@dataclass(frozen=True)
class McapExport:
    path: Path
    channels: int
    messages: int


def robot_frame(agent_id: int) -> str:
    return f"robot{agent_id}_tool"


def _link_name(link: tuple[int, int]) -> str:
    j, i = link
    return f"link_{j}_to_{i}"


def _items(shape: tuple[int, ...], kind: str) -> dict[str, Any]:
    """The JSON Schema of one value of `shape` (numbers: float or int)."""
    out: dict[str, Any] = {"type": kind}
    for n in reversed(shape):
        out = {"type": "array", "items": out, "minItems": n, "maxItems": n}
    return out


def _rows(a: np.ndarray) -> list[Any]:
    """The per-step values of array `a` (first axis: step) as Python numbers, non-finite floats
    as None."""
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        obj = a.astype(object)
        obj[~np.isfinite(a)] = None
        return obj.tolist()
    return a.tolist()


def _series(run: Run, name: str) -> tuple[dict[str, Any], Callable[[int], dict[str, Any]]]:
    """The value part of channel /record/<name>: its JSON Schema properties and, per step, the
    values."""
    spec = next(f for f in run.header.fields if f.name == name)
    kind = "integer" if np.dtype(spec.dtype).kind == "i" else "number"
    rows = _rows(run[name])
    axis = field_axis(name)
    if axis == "component" or not spec.shape:
        return {"value": _items(spec.shape, kind)}, lambda s: {"value": rows[s]}
    labels = (
        [f"agent{i}" for i in run.ids]
        if axis == "agent"
        else [_link_name(link) for link in run.header.links]
    )
    props = {label: _items(spec.shape[1:], kind) for label in labels}
    return props, lambda s: dict(zip(labels, rows[s], strict=True))


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // NS_PER_S, "nsec": ns % NS_PER_S}


def _xyz(v: Any) -> dict[str, float]:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _xyzw(wxyz: Any) -> dict[str, float]:
    return {"x": wxyz[1], "y": wxyz[2], "z": wxyz[3], "w": wxyz[0]}


def tool_poses(run: Run) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{agent id: (n, 3) positions [m], (n, 4) quaternions w, x, y, z} of each robot's
    tool-centre point at every recorded step: the recorded q set in the server's work-cell
    (physics_server.workcell; kinematics only)."""
    from coop.results.rundir import replay_options
    from coop.scenario.scenarios import build_scenario
    from physics_server.core import cell_config
    from physics_server.workcell import WorkCell

    scenario = build_scenario(replay_options(run))
    if tuple(scenario.topology.ids) != run.ids:
        raise RecordError(
            f"{run.path}: the record's agents {run.ids} are not its topology's "
            f"{scenario.topology.ids}"
        )
    cell = WorkCell(cell_config(scenario))
    out = {i: (np.empty((run.n, 3)), np.empty((run.n, 4))) for i in run.ids}
    q, q_dot, box_pos, box_quat = run.q, run.q_dot, run["box_pos"], run["box_quat"]
    for s in range(run.n):
        for i in run.ids:
            cell.set_robot_state(i, q[i][s], q_dot[i][s])
        cell.set_box_pose(box_pos[s], box_quat[s])
        cell.forward()
        for i in run.ids:
            pose = cell.tool_pose(i)
            out[i][0][s] = pose.pos
            out[i][1][s] = quat_from_matrix(pose.R)
    return out


def export_mcap(run: Run, path: Path | None = None) -> McapExport:
    """Write `run` as an MCAP file (default <run dir>/record.mcap); see the module docstring."""
    from mcap.writer import CompressionType, Writer

    if run.n == 0:
        raise RecordError(f"{run.path}: the record has no steps to export")
    path = Path(path) if path is not None else run.path / MCAP_FILE
    dt_ns = round(run.dt * NS_PER_S)
    k = run["k"].tolist()
    t = run.t.tolist()

    # Every channel: topic -> (schema name, JSON Schema, metadata, per-step message builder).
    channels: dict[str, tuple[str, dict[str, Any], dict[str, str], Callable[[int], Any]]] = {}
    for spec in run.header.fields:
        if spec.name in ("k", "t"):
            continue
        props, values = _series(run, spec.name)
        title = f"coop.record.{spec.name.replace('/', '_')}"
        schema: dict[str, Any] = {
            "title": title,
            "description": f"the recorded series '{spec.name}' of coop.results.record",
            "type": "object",
            "properties": {"k": {"type": "integer"}, "t": _NUMBER, **props},
            "required": ["k", "t", *props],
        }
        meta = {"field": spec.name, "dtype": spec.dtype, "shape": json.dumps(list(spec.shape))}

        def message(s: int, values: Callable[[int], dict[str, Any]] = values) -> Any:
            return {"k": k[s], "t": t[s], **values(s)}

        channels[f"/record/{spec.name}"] = (title, schema, meta, message)

    box_pos, box_quat = _rows(run["box_pos"]), _rows(run["box_quat"])
    tools = {i: (_rows(p), _rows(q)) for i, (p, q) in tool_poses(run).items()}

    def pose(position: Any, wxyz: Any, ns: int) -> dict[str, Any]:
        return {
            "timestamp": _stamp(ns),
            "frame_id": WORLD,
            "pose": {"position": _xyz(position), "orientation": _xyzw(wxyz)},
        }

    channels["/box/pose"] = (
        "foxglove.PoseInFrame",
        POSE_IN_FRAME,
        {"source": "record: box_pos, box_quat"},
        lambda s: pose(box_pos[s], box_quat[s], k[s] * dt_ns),
    )
    for i, (pos, quat) in tools.items():

        def tool(s: int, pos: list[Any] = pos, quat: list[Any] = quat) -> dict[str, Any]:
            return pose(pos[s], quat[s], k[s] * dt_ns)

        channels[f"/robot{i}/tool_pose"] = (
            "foxglove.PoseInFrame",
            POSE_IN_FRAME,
            {"source": f"record: q/{i} through the work-cell's kinematics"},
            tool,
        )

    def transforms(s: int) -> dict[str, Any]:
        stamp = _stamp(k[s] * dt_ns)
        frames = [(BOX_FRAME, box_pos[s], box_quat[s])]
        frames += [(robot_frame(i), pos[s], quat[s]) for i, (pos, quat) in tools.items()]
        return {
            "transforms": [
                {
                    "timestamp": stamp,
                    "parent_frame_id": WORLD,
                    "child_frame_id": child,
                    "translation": _xyz(p),
                    "rotation": _xyzw(q),
                }
                for child, p, q in frames
            ]
        }

    channels["/tf"] = ("foxglove.FrameTransforms", FRAME_TRANSFORMS, {}, transforms)
    for name in ("h_int_true", "h_int_hat"):
        rows = _rows(run[name])
        for a, i in enumerate(run.ids):

            def wrench(s: int, rows: list[Any] = rows, a: int = a) -> dict[str, Any]:
                h = rows[s][a]
                return {
                    "timestamp": _stamp(k[s] * dt_ns),
                    "frame_id": WORLD,
                    "force": _xyz(h[:3]),
                    "torque": _xyz(h[3:]),
                }

            meta = {"source": f"record: {name}, agent {i}", "point": "the box's centre of mass"}
            channels[f"/robot{i}/{name}"] = ("coop.Wrench", WRENCH, meta, wrench)

    path.parent.mkdir(parents=True, exist_ok=True)
    messages = 0
    try:
        with path.open("wb") as f:
            writer = Writer(f, compression=CompressionType.ZSTD)
            writer.start(profile="", library="coop-manipulation (mcap-python)")
            schema_ids: dict[str, int] = {}
            ids: dict[str, int] = {}
            for topic, (name, schema, meta, _) in channels.items():
                if name not in schema_ids:
                    schema_ids[name] = writer.register_schema(
                        name=name, encoding="jsonschema", data=json.dumps(schema).encode()
                    )
                ids[topic] = writer.register_channel(
                    topic=topic,
                    message_encoding="json",
                    schema_id=schema_ids[name],
                    metadata=meta,
                )
            for s in range(run.n):
                ns = k[s] * dt_ns
                for topic, (_, _, _, build) in channels.items():
                    writer.add_message(
                        channel_id=ids[topic],
                        log_time=ns,
                        publish_time=ns,
                        sequence=k[s],
                        data=json.dumps(build(s), allow_nan=False).encode(),
                    )
                    messages += 1
            writer.add_metadata("coop", _file_metadata(run))
            writer.finish()
    except OSError as exc:
        raise RecordError(f"cannot write {path}: {exc}") from None
    return McapExport(path=path, channels=len(channels), messages=messages)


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
