"""The team as Foxglove sees it: a run's channels and each step's messages, made from the
record's values of that step (coop.results.record's field names). `coop export --mcap` writes
them for the recorded steps (coop.results.mcap); `coop run|simulate --foxglove` serves them live
while the run steps (coop.results.live). One set of channels, so the file and the live view
are the same.

Channels (JSON messages; the time of a step is its simulated time k dt from 0):

- `/record/<field>` (schema `coop.record.<field>`) for every recorded series: {"k", "t" [s],
  and the step's values}: `value` (a number or a list in the field's shape) for a field over
  components; {"agent<id>": ...} over the agents; {"link_<j>_to_<i>": ...} over the links
  j -> i. The errors, kappa, the adaptation and the link statistics as plottable series. Every
  value is the recorded float64 or int64 exactly (JSON numbers are written with repr); a
  non-finite float is null.
- `/tf` (foxglove.FrameTransforms): world -> box; world -> robot<id>/base_origin (the base's
  place in the cell); and every joint of each robot's URDF, parent link -> child link, from
  its recorded q (Pinocchio's forward kinematics of the URDF both engines load), the frames
  prefixed robot<id>/: what Foxglove's 3D panel needs to draw each URDF as it moves.
- `/robot<id>/joint_states` (foxglove.JointStates): every joint's position, velocity (true)
  and effort (the commanded torque) [m, rad, m/s, rad/s, N, N m].
- `/robot<id>/robot_description` (std_msgs/String's shape, {"data": URDF text}): the URDF of
  the robot, its meshes as package://example-robot-data/... URLs (the live server serves
  them; for a file, point Foxglove's ROS_PACKAGE_PATH setting at example-robot-data's
  share/example-robot-data/robots); the 3D panel's URDF layer reads it (source: topic, frame
  prefix robot<id>/).
- `/box/pose`, `/robot<id>/tool_pose` (foxglove.PoseInFrame, frame "world"): the box's centre
  of mass (the record's quaternion reordered from w, x, y, z to x, y, z, w) and each tool-centre
  point.
- `/scene` (foxglove.SceneUpdate): the box as a cube in frame "box".
- `/forces` (foxglove.SceneUpdate): each robot's internal force as arrows from its tool, the
  true one (34) red, the estimate (38) blue, FORCE_SCALE m per N.
- `/robot<id>/h_int_true`, `/robot<id>/h_int_hat` (coop.Wrench: timestamp, frame_id, force and
  torque as x, y, z, ROS geometry_msgs/Wrench's fields; Foxglove has no wrench type): the true
  internal wrench (eq. 34) and the agent's estimate (38) [N, N m], world axes, moment about
  the box's centre of mass.

`layout_json` is a Foxglove layout for these channels (foxglove-sdk's typed layouts): the 3D
panel with each robot's URDF layer (source: its topic, frame prefix robot<id>/) following the
box, and plots of the errors and of kappa; Foxglove's "Import layout" reads it.

Foxglove's types use Foxglove's published JSON Schemas, as published (foxglove_schemas/, from
github.com/foxglove/foxglove-sdk schemas/jsonschema, MIT licence); coop's own types are written
here.
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from collections.abc import Callable, Collection, Iterator, Mapping
from dataclasses import dataclass
from functools import cache
from importlib import resources
from typing import TYPE_CHECKING, Any

import numpy as np

from coop.results.record import RecordHeader, field_axis

if TYPE_CHECKING:
    from coop.scenario.scenarios import Scenario

WORLD = "world"
BOX_FRAME = "box"
BASE_LINK = "base_origin"  # the root link of every generated URDF (coop.core.robots)
NS_PER_S = 1_000_000_000
MESH_PACKAGE = "package://example-robot-data/"  # + the path below example-robot-data/robots/
Values = Mapping[str, np.ndarray]  # one step: the record's field name -> its value

_NUMBER = {"type": "number"}
_TIME = {
    "title": "time",
    "type": "object",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
}
_VECTOR3 = {"type": "object", "properties": {axis: _NUMBER for axis in "xyz"}}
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
    "required": ["timestamp", "frame_id", "force", "torque"],
}
ROBOT_DESCRIPTION = {
    "title": "std_msgs/String",
    "description": "A robot's URDF (the `data` field of ROS std_msgs/String)",
    "type": "object",
    "properties": {"data": {"type": "string"}},
    "required": ["data"],
}


@cache
def published_schema(name: str) -> bytes:
    """Foxglove's published JSON Schema of its type `name` (e.g. "FrameTransforms"), the
    file's bytes."""
    return resources.files("coop.results").joinpath(f"foxglove_schemas/{name}.json").read_bytes()


SERIES, VIEW, LATCHED = "series", "view", "latched"  # when a channel has a message (TeamView)


@dataclass(frozen=True)
class Channel:
    """A channel: its topic, schema name and JSON Schema (its bytes), metadata, its kind and
    the builder of its message at a step (the step's values and time [ns]). Kinds: `series`
    (every step), `view` (the 3D scene: a file takes it at a lower rate, coop.results.mcap),
    `latched` (constant: a file takes it once, the live view repeats it for clients that join
    late)."""

    topic: str
    schema_name: str
    schema: bytes
    metadata: dict[str, str]
    kind: str
    message: Callable[[Values, int], dict[str, Any]]


def _encoded(schema: dict[str, Any]) -> bytes:
    return json.dumps(schema).encode()


def robot_frame(agent_id: int, link: str) -> str:
    return f"robot{agent_id}/{link}"


def stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // NS_PER_S, "nsec": ns % NS_PER_S}


def plain(a: np.ndarray) -> Any:
    """`a` as Python numbers (lists in its shape), a non-finite float as None."""
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        obj = a.astype(object)
        obj[~np.isfinite(a)] = None
        return obj.tolist()
    return a.tolist()


def _xyz(v: Any) -> dict[str, float]:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _xyzw(wxyz: Any) -> dict[str, float]:
    return {"x": wxyz[1], "y": wxyz[2], "z": wxyz[3], "w": wxyz[0]}


def _transform(parent: str, child: str, p: Any, wxyz: Any, ts: dict[str, int]) -> dict[str, Any]:
    return {
        "timestamp": ts,
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": _xyz(p),
        "rotation": _xyzw(wxyz),
    }


def _pose(p: Any, wxyz: Any, ts: dict[str, int]) -> dict[str, Any]:
    return {
        "timestamp": ts,
        "frame_id": WORLD,
        "pose": {"position": _xyz(p), "orientation": _xyzw(wxyz)},
    }


def _link_label(link: tuple[int, int]) -> str:
    j, i = link
    return f"link_{j}_to_{i}"


def _items(shape: tuple[int, ...], kind: str) -> dict[str, Any]:
    """The JSON Schema of one value of `shape` (numbers: float or int)."""
    out: dict[str, Any] = {"type": kind}
    for n in reversed(shape):
        out = {"type": "array", "items": out, "minItems": n, "maxItems": n}
    return out


def series_channel(header: RecordHeader, name: str) -> Channel:
    """/record/<name>: the recorded series `name`, every step (module docstring)."""
    spec = next(f for f in header.fields if f.name == name)
    kind = "integer" if np.dtype(spec.dtype).kind == "i" else "number"
    axis = field_axis(name)
    labels: list[str] = []
    if axis == "component" or not spec.shape:
        props = {"value": _items(spec.shape, kind)}
    else:
        labels = (
            [f"agent{i}" for i in header.ids]
            if axis == "agent"
            else [_link_label(link) for link in header.links]
        )
        props = {label: _items(spec.shape[1:], kind) for label in labels}
    title = f"coop.record.{name.replace('/', '_')}"
    schema = {
        "title": title,
        "description": f"the recorded series '{name}' of coop.results.record",
        "type": "object",
        "properties": {"k": {"type": "integer"}, "t": _NUMBER, **props},
        "required": ["k", "t", *props],
    }

    def message(values: Values, _ns: int) -> dict[str, Any]:
        value = plain(values[name])
        body = dict(zip(labels, value, strict=True)) if labels else {"value": value}
        return {"k": int(values["k"]), "t": float(values["t"]), **body}

    meta = {"field": name, "dtype": spec.dtype, "shape": json.dumps(list(spec.shape))}
    return Channel(f"/record/{name}", title, _encoded(schema), meta, SERIES, message)


def _xyzquat(T: Any) -> tuple[list[float], list[float]]:
    """A Pinocchio SE3 as its translation and quaternion (w, x, y, z), lists of floats."""
    import pinocchio as pin

    x, y, z, qx, qy, qz, qw = pin.SE3ToXYZQUAT(T).tolist()
    return [x, y, z], [qw, qx, qy, qz]


def _link(joint: ET.Element, end: str) -> str:
    """The link at `end` ("parent" or "child") of a URDF joint element."""
    el = joint.find(end)
    name = None if el is None else el.get("link")
    if name is None:
        raise ValueError(f"URDF joint {joint.get('name')!r} has no {end} link")
    return name


class RobotKinematics:
    """One robot's URDF tree and its forward kinematics (Pinocchio, the URDF both engines
    load, coop.core.robots): the parent -> child transform of every URDF joint and the tool's
    world pose at a configuration q."""

    def __init__(
        self, index: int, agent_id: int, robot: str, base_p: np.ndarray, base_R: np.ndarray
    ):
        import pinocchio as pin

        from coop.core.robots import TOOL_LINK, get_robot_type
        from coop.model.robot import build_model

        self.index = index  # in topology order: the row of the team fields
        self.id = agent_id
        self.rt = get_robot_type(robot)
        self.model = build_model(self.rt)  # in the robot's own frame: the base is the /tf root
        self.data = self.model.createData()
        self.base = pin.SE3(base_R, base_p)
        root = ET.fromstring(self.rt.urdf())
        joints = [
            (j.get("type"), _link(j, "parent"), _link(j, "child")) for j in root.findall("joint")
        ]
        frame = {name: self.model.getFrameId(name) for _, *pair in joints for name in pair}
        self.tool = self.model.getFrameId(TOOL_LINK)
        # the joints that move, as frame ids; a fixed joint's transform, once (at q = 0)
        self.moving = [
            (robot_frame(agent_id, p), robot_frame(agent_id, c), frame[p], frame[c])
            for kind, p, c in joints
            if kind != "fixed"
        ]
        pin.framesForwardKinematics(self.model, self.data, pin.neutral(self.model))
        oMf = self.data.oMf
        self.fixed = [(WORLD, robot_frame(agent_id, BASE_LINK), _xyzquat(self.base))] + [
            (
                robot_frame(agent_id, p),
                robot_frame(agent_id, c),
                _xyzquat(oMf[frame[p]].actInv(oMf[frame[c]])),
            )
            for kind, p, c in joints
            if kind == "fixed"
        ]

    def forward(self, q: np.ndarray) -> None:
        """The frames at configuration `q`, for `transforms` and `tool_pose`."""
        import pinocchio as pin

        pin.framesForwardKinematics(self.model, self.data, q)

    def transforms(self, ts: dict[str, int]) -> Iterator[dict[str, Any]]:
        """world -> robot<id>/base_origin, then every joint's parent -> child (at `forward`'s
        q)."""
        for parent, child, (p, quat) in self.fixed:
            yield _transform(parent, child, p, quat, ts)
        oMf = self.data.oMf
        for parent, child, i, j in self.moving:
            yield _transform(parent, child, *_xyzquat(oMf[i].actInv(oMf[j])), ts)

    def tool_pose(self) -> tuple[list[float], list[float]]:
        """The tool-centre point's world position and quaternion (w, x, y, z) (at `forward`'s
        q)."""
        p, wxyz = _xyzquat(self.base * self.data.oMf[self.tool])
        return p, wxyz

    def urdf(self) -> str:
        """The robot's URDF with its mesh files as package://example-robot-data/ URLs."""
        from coop.core.robots import example_robot_data_dir

        robots = str(example_robot_data_dir()) + "/"
        root = ET.fromstring(self.rt.urdf())
        for mesh in root.iter("mesh"):
            name = mesh.get("filename", "")
            if name.startswith(robots):
                mesh.set("filename", MESH_PACKAGE + name[len(robots) :])
        return ET.tostring(root, encoding="unicode")


class TeamView:
    """Every channel of a run of `scenario` recorded with `header` (module docstring), and
    their messages at a step."""

    def __init__(self, header: RecordHeader, scenario: Scenario):
        robots = [
            RobotKinematics(n, r.agent_id, r.robot, r.base.translation(), r.base.rotation())
            for n, r in enumerate(scenario.layout.robots)
        ]
        if tuple(r.id for r in robots) != header.ids:
            raise ValueError(f"the record's agents {header.ids} are not the scenario's")
        self.robots = robots
        names = [f.name for f in header.fields if f.name not in ("k", "t")]
        self.channels = [series_channel(header, name) for name in names]
        self.channels += [
            Channel(
                "/tf",
                "foxglove.FrameTransforms",
                published_schema("FrameTransforms"),
                {},
                VIEW,
                self._tf,
            ),
            Channel(
                "/box/pose",
                "foxglove.PoseInFrame",
                published_schema("PoseInFrame"),
                {"source": "record: box_pos, box_quat"},
                VIEW,
                lambda v, ns: _pose(plain(v["box_pos"]), plain(v["box_quat"]), stamp(ns)),
            ),
        ]
        size = list(scenario.layout.box.size)
        self.channels.append(
            Channel(
                "/scene",
                "foxglove.SceneUpdate",
                published_schema("SceneUpdate"),
                {"source": "the box's size (the scenario's layout), in frame box"},
                LATCHED,
                lambda _v, ns: _box_scene(size, stamp(ns)),
            )
        )
        self.channels.append(
            Channel(
                "/forces",
                "foxglove.SceneUpdate",
                published_schema("SceneUpdate"),
                {
                    "source": "record: h_int_true, h_int_hat; tool poses",
                    "scale": f"{FORCE_SCALE} m/N",
                },
                VIEW,
                self._forces,
            )
        )
        for r in robots:
            self.channels += _robot_channels(r)

    def messages(
        self,
        values: Values,
        ns: int,
        kinds: tuple[str, ...] = (SERIES, VIEW, LATCHED),
        only: Collection[int] | None = None,
    ) -> Iterator[tuple[int, dict[str, Any]]]:
        """(channel index, message) of every channel of one of `kinds` (and in `only`, channel
        indices, if given) at the step of `values` (the record's field name -> its value at
        that step), at time `ns`."""
        wanted = [
            (c, ch)
            for c, ch in enumerate(self.channels)
            if ch.kind in kinds and (only is None or c in only)
        ]
        if any(ch.kind == VIEW for _, ch in wanted):
            for r in self.robots:
                r.forward(values[f"q/{r.id}"])
        for c, channel in wanted:
            yield c, channel.message(values, ns)

    def _forces(self, values: Values, ns: int) -> dict[str, Any]:
        """Each robot's internal force, true (34) and estimated (38), as arrows from its tool
        [FORCE_SCALE m per N]; frame world."""
        ts = stamp(ns)
        entities = []
        for r in self.robots:
            tool = r.tool_pose()[0]
            arrows = [
                _arrow(tool, np.asarray(values[name][r.index][:3]), color)
                for name, color in (("h_int_true", _TRUE), ("h_int_hat", _ESTIMATE))
            ]
            entities.append(_entity(f"robot{r.id}_internal_force", WORLD, ts, arrows=arrows))
        return {"deletions": [], "entities": entities}

    def _tf(self, values: Values, ns: int) -> dict[str, Any]:
        ts = stamp(ns)
        out = [
            _transform(WORLD, BOX_FRAME, plain(values["box_pos"]), plain(values["box_quat"]), ts)
        ]
        for r in self.robots:
            out += r.transforms(ts)
        return {"transforms": out}


def _robot_channels(r: RobotKinematics) -> list[Channel]:
    """The channels of robot `r` (its frames at the step: TeamView.messages ran `forward`)."""
    i, names = r.id, r.rt.joint_names

    def joint_states(values: Values, ns: int) -> dict[str, Any]:
        q, q_dot, tau = (plain(values[f"{f}/{i}"]) for f in ("q", "q_dot", "tau"))
        joints = [
            {"name": n, "position": a, "velocity": b, "effort": c}
            for n, a, b, c in zip(names, q, q_dot, tau, strict=True)
        ]
        return {"timestamp": stamp(ns), "joints": joints}

    def tool(_values: Values, ns: int) -> dict[str, Any]:
        return _pose(*r.tool_pose(), stamp(ns))

    urdf = {"data": r.urdf()}
    out = [
        Channel(
            f"/robot{i}/joint_states",
            "foxglove.JointStates",
            published_schema("JointStates"),
            {"source": f"record: q/{i}, q_dot/{i}, tau/{i}"},
            VIEW,
            joint_states,
        ),
        Channel(
            f"/robot{i}/robot_description",
            "std_msgs/String",
            _encoded(ROBOT_DESCRIPTION),
            {"robot": r.rt.name, "frame_prefix": robot_frame(i, "")},
            LATCHED,
            lambda _v, _ns: urdf,
        ),
        Channel(
            f"/robot{i}/tool_pose",
            "foxglove.PoseInFrame",
            published_schema("PoseInFrame"),
            {"source": f"record: q/{i} through the URDF's forward kinematics"},
            VIEW,
            tool,
        ),
    ]
    for name in ("h_int_true", "h_int_hat"):

        def wrench(values: Values, ns: int, name: str = name) -> dict[str, Any]:
            h = plain(values[name][r.index])
            return {
                "timestamp": stamp(ns),
                "frame_id": WORLD,
                "force": _xyz(h[:3]),
                "torque": _xyz(h[3:]),
            }

        meta = {"source": f"record: {name}, agent {i}", "point": "the box's centre of mass"}
        out.append(
            Channel(f"/robot{i}/{name}", "coop.Wrench", _encoded(WRENCH), meta, SERIES, wrench)
        )
    return out


FORCE_SCALE = 0.01  # [m/N] the arrows of /forces
_TRUE = {"r": 0.85, "g": 0.15, "b": 0.15, "a": 1.0}
_ESTIMATE = {"r": 0.15, "g": 0.45, "b": 0.9, "a": 0.6}
_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


def _entity(id_: str, frame: str, ts: dict[str, int], **primitives: Any) -> dict[str, Any]:
    """A foxglove.SceneEntity in `frame` that lasts until replaced, with `primitives`."""
    entity = {
        "timestamp": ts,
        "frame_id": frame,
        "id": id_,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": True,
        "metadata": [],
    }
    return entity | {kind: primitives.get(kind, []) for kind in _PRIMITIVES}


def _arrow(tail: list[float], force: np.ndarray, color: dict[str, float]) -> dict[str, Any]:
    """A foxglove.ArrowPrimitive from `tail` along `force` [N], FORCE_SCALE m per N (an arrow
    points along its +x axis)."""
    length = float(np.linalg.norm(force))
    wxyz = [1.0, 0.0, 0.0, 0.0]
    if length > 0.0:
        d = force / length
        axis = np.cross([1.0, 0.0, 0.0], d)
        s, c = float(np.linalg.norm(axis)), float(d[0])  # sin and cos of the angle from +x
        if s > 1e-12:
            half = np.arctan2(s, c) / 2
            wxyz = [float(np.cos(half)), *(np.sin(half) * axis / s).tolist()]
        elif c < 0.0:
            wxyz = [0.0, 0.0, 0.0, 1.0]  # along -x: half a turn about z
    shaft = FORCE_SCALE * length
    return {
        "pose": {"position": _xyz(tail), "orientation": _xyzw(wxyz)},
        "shaft_length": shaft,
        "shaft_diameter": 0.01,
        "head_length": 0.03,
        "head_diameter": 0.03,
        "color": color,
    }


def _box_scene(size: list[float], ts: dict[str, int]) -> dict[str, Any]:
    identity = {"position": _xyz([0.0, 0.0, 0.0]), "orientation": _xyzw([1.0, 0.0, 0.0, 0.0])}
    cube = {"pose": identity, "size": _xyz(size), "color": {"r": 0.8, "g": 0.5, "b": 0.2, "a": 1}}
    return {"deletions": [], "entities": [_entity("box", BOX_FRAME, ts, cubes=[cube])]}


LAYOUT_FILE = "foxglove-layout.json"
LAYOUT_ERRORS = ("task_error", "observer_error")  # the layout's plot of errors


def layout_topics(view: TeamView) -> list[str]:
    """The topics the layout's panels show: what the Foxglove app subscribes to with it."""
    out = ["/tf", "/scene", "/forces", "/record/kappa"]
    out += [f"/record/{name}" for name in LAYOUT_ERRORS]
    return out + [f"/robot{r.id}/robot_description" for r in view.robots]


def layout_json(view: TeamView) -> str:
    """A Foxglove layout of `view`'s channels (module docstring); needs foxglove-sdk."""
    import foxglove.layouts as fl

    layers: dict[str, Any] = {"grid": fl.BaseRendererGridLayerSettings(layer_id="foxglove.Grid")}
    for r in view.robots:
        layers[f"robot{r.id}"] = fl.BaseRendererUrdfLayerSettings(
            layer_id="foxglove.Urdf",
            label=f"robot {r.id} ({r.rt.name})",
            source_type="topic",
            topic=f"/robot{r.id}/robot_description",
            frame_prefix=robot_frame(r.id, ""),
            display_mode="auto",
        )
    scene = fl.ThreeDeePanel(
        title="the team and the box",
        config=fl.ThreeDeeConfig(fixed_frame=WORLD, follow_tf=BOX_FRAME, layers=layers),
    )

    def plot(title: str, paths: list[tuple[str, str]]) -> Any:
        series = [fl.PlotSeries(value=value, label=label) for value, label in paths]
        return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=series, show_legend=True))

    errors = plot("errors", [(f"/record/{name}.value", name) for name in LAYOUT_ERRORS])
    kappa = plot("kappa", [(f"/record/kappa.agent{r.id}", f"agent {r.id}") for r in view.robots])
    plots = fl.SplitContainer(
        direction="column",
        items=[fl.SplitItem(content=errors), fl.SplitItem(content=kappa)],
    )
    layout = fl.Layout(
        content=fl.SplitContainer(
            direction="row",
            items=[fl.SplitItem(proportion=2, content=scene), fl.SplitItem(content=plots)],
        )
    )
    text: str = layout.to_json()
    return text
