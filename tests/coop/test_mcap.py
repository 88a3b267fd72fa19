"""`coop export RUN --mcap` (coop.results.mcap, coop.results.foxglove): the MCAP file read back
with the mcap reader, value for value against the record of a case-2 run.

Every recorded series has its channel with every step's values exactly (floats and ints as
recorded); the 3D view every view_stride steps: the box pose is the recorded one (quaternion
reordered to x, y, z, w), the joint states are the recorded q, q_dot and tau, and the /tf tree
(Pinocchio's forward kinematics of the recorded q) puts every URDF link where the MuJoCo
work-cell puts its body at that q (two engines), the tool poses too; the URDFs and the box are
written once; the wrench channels are the recorded internal wrenches. Every message validates
against its channel's JSON Schema, and the channels of Foxglove's types carry Foxglove's
published JSON Schemas unchanged (their SHA-256 sums at foxglove-sdk ca8a1ce).
"""

import hashlib
import json
import xml.etree.ElementTree as ET
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from cli import app
from coop.core.robots import get_robot_type
from coop.core.rotations import matrix_from_quat
from coop.results.foxglove import FORCE_SCALE
from coop.results.live import _mesh_asset
from coop.results.mcap import MCAP_FILE, NS_PER_S, view_stride
from coop.results.rundir import load_run, replay_options
from coop.scenario.scenarios import build_scenario
from physics_server.cell_spec import robot_prefix
from physics_server.core import cell_config
from physics_server.workcell import WorkCell

runner = CliRunner()
# Foxglove's published JSON Schemas (github.com/foxglove/foxglove-sdk schemas/jsonschema at
# ca8a1ced73b2737d03e2e3f282b57359a1a4cb72): their SHA-256 sums there.
PUBLISHED = {
    "foxglove.FrameTransforms": "95a598789fd7e5a588448cd527fce6a90830a64613ed0daa514a954f7c597099",
    "foxglove.JointStates": "70a3edfcadfe651b04d9cde9f24b3b72fc5b430c8d5503f600501806b6fe41b2",
    "foxglove.PoseInFrame": "608bb6dfe9fc59cd285b71756304b9ed27a412f9612031d88e81b9821d213d42",
    "foxglove.SceneUpdate": "d06db9b671fee79f44bade5853a76e4ac3dce1902b6f619a241c802b7d06d138",
}


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> tuple[Path, Path]:
    """A recorded case-2 run (0.3 s, noise on) and its `coop export --mcap`."""
    out = tmp_path_factory.mktemp("mcap") / "case2"
    result = runner.invoke(
        app, ["simulate", "case2", "--seconds", "0.3", "--json", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["export", str(out), "--mcap"])
    assert result.exit_code == 0, result.output
    # 31 series, tf, box pose, scene, forces; per robot joint states, URDF, tool pose, 2 wrenches
    assert "55 channels" in result.output
    return out, out / MCAP_FILE


def _read(path: Path):
    """{topic: [decoded messages in log-time order]}, {topic: (channel, schema)}, the
    (log_time, publish_time, sequence) of each message, the file metadata."""
    messages, channels, times = defaultdict(list), {}, defaultdict(list)
    with path.open("rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            messages[channel.topic].append(json.loads(message.data))
            channels[channel.topic] = (channel, schema)
            times[channel.topic].append((message.log_time, message.publish_time, message.sequence))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return messages, channels, times, metadata


def test_every_recorded_series_reads_back_value_for_value(exported):
    run_dir, path = exported
    run = load_run(run_dir)
    messages, channels, times, metadata = _read(path)
    dt_ns = round(run.dt * NS_PER_S)
    series = [f for f in run.header.fields if f.name not in ("k", "t")]
    assert len(series) == 31
    for spec in series:
        topic = f"/record/{spec.name}"
        msgs = messages[topic]
        assert len(msgs) == run.n, topic
        assert [m["k"] for m in msgs] == run["k"].tolist()
        assert np.array_equal([m["t"] for m in msgs], run.t)
        assert times[topic] == [(k * dt_ns, k * dt_ns, k) for k in run["k"].tolist()]
        recorded = run[spec.name]
        if "value" in msgs[0]:
            got = np.array([m["value"] for m in msgs])
        else:  # per agent or per link: one key each, in the record's order
            labels = [name for name in msgs[0] if name not in ("k", "t")]
            assert len(labels) == recorded.shape[1], topic
            got = np.array([[m[label] for label in labels] for m in msgs])
        assert got.dtype.kind == recorded.dtype.kind, topic
        assert np.array_equal(got, recorded), topic
    assert list(messages["/record/kappa"][0]) == ["k", "t", "agent1", "agent2", "agent3", "agent4"]
    assert "link_2_to_1" in messages["/record/link_sent"][0]
    assert metadata["coop"]["state_hash"] == run.summary["state_hash"]
    assert json.loads(metadata["coop"]["ids"]) == list(run.ids)


def _ns(stamp: dict) -> int:
    return stamp["sec"] * NS_PER_S + stamp["nsec"]


def test_box_pose_joint_states_and_wrenches_are_the_recorded_ones(exported):
    run_dir, path = exported
    run = load_run(run_dir)
    messages, channels, _, _ = _read(path)
    stride = view_stride(run.dt)
    assert stride == 10  # 100 Hz of a 1 kHz run
    view = slice(0, None, stride)
    box = messages["/box/pose"]
    pos = np.array([[m["pose"]["position"][a] for a in "xyz"] for m in box])
    quat = np.array([[m["pose"]["orientation"][a] for a in "wxyz"] for m in box])
    assert np.array_equal(pos, run["box_pos"][view])
    assert np.array_equal(quat, run["box_quat"][view])
    assert {m["frame_id"] for m in box} == {"world"}
    dt_ns = round(run.dt * NS_PER_S)
    assert [_ns(m["timestamp"]) for m in box] == [k * dt_ns for k in run["k"][view].tolist()]
    for a, i in enumerate(run.ids):
        for name in ("h_int_true", "h_int_hat"):
            msgs = messages[f"/robot{i}/{name}"]
            got = np.array([[m[part][ax] for part in ("force", "torque") for ax in "xyz"]
                            for m in msgs])  # fmt: skip
            assert np.array_equal(got, run[name][:, a]), (i, name)
            assert channels[f"/robot{i}/{name}"][1].name == "coop.Wrench"
        joints = messages[f"/robot{i}/joint_states"]
        names = get_robot_type(run.header.robots[a]).joint_names
        for part, field in (("position", "q"), ("velocity", "q_dot"), ("effort", "tau")):
            got = np.array([[j[part] for j in m["joints"]] for m in joints])
            assert np.array_equal(got, run[f"{field}/{i}"][view]), (i, part)
        assert all([j["name"] for j in m["joints"]] == list(names) for m in joints)


def _world_frames(transforms: list[dict]) -> dict[str, pin.SE3]:
    """Every frame's world pose, composed along the /tf tree of one message."""
    parent = {t["child_frame_id"]: t for t in transforms}
    out: dict[str, pin.SE3] = {"world": pin.SE3.Identity()}

    def pose(frame: str) -> pin.SE3:
        if frame not in out:
            t = parent[frame]
            r, p = t["rotation"], t["translation"]
            R = matrix_from_quat(np.array([r["w"], r["x"], r["y"], r["z"]]))
            out[frame] = pose(t["parent_frame_id"]) * pin.SE3(R, np.array([p[a] for a in "xyz"]))
        return out[frame]

    for frame in parent:
        pose(frame)
    return out


def test_the_tf_tree_puts_every_urdf_link_where_mujoco_puts_its_body(exported):
    run_dir, path = exported
    run = load_run(run_dir)
    messages, channels, _, _ = _read(path)
    scenario = build_scenario(replay_options(run))
    cell = WorkCell(cell_config(scenario))
    stride = view_stride(run.dt)
    tf = messages["/tf"]
    assert len(tf) == len(range(0, run.n, stride))
    links = {
        r.agent_id: [
            el.get("name") for el in ET.fromstring(get_robot_type(r.robot).urdf()).findall("link")
        ]  # fmt: skip
        for r in scenario.layout.robots
    }
    checked = 0
    for n, s in enumerate(range(0, run.n, stride)):
        for i in run.ids:
            cell.set_robot_state(i, run.q[i][s], run.q_dot[i][s])
        cell.set_box_pose(run["box_pos"][s], run["box_quat"][s])
        cell.forward()
        frames = _world_frames(tf[n]["transforms"])
        box = frames["box"]
        assert np.array_equal(box.translation, run["box_pos"][s])
        for i, names in links.items():
            for link in names:
                body = cell.model.body(robot_prefix(i) + link)
                T = frames[f"robot{i}/{link}"]
                assert np.allclose(T.translation, cell.data.xpos[body.id], rtol=0, atol=1e-9)
                R = cell.data.xmat[body.id].reshape(3, 3)
                assert np.allclose(T.rotation, R, rtol=0, atol=1e-9), (i, link)
                checked += 1
            tool = messages[f"/robot{i}/tool_pose"][n]["pose"]
            T = frames[f"robot{i}/tool"]
            assert [tool["position"][a] for a in "xyz"] == pytest.approx(
                T.translation.tolist(), abs=1e-12
            )
            pose = cell.tool_pose(i)
            assert np.allclose(T.translation, pose.pos, rtol=0, atol=1e-9)
    assert checked == len(tf) * sum(map(len, links.values()))


def test_the_force_arrows_are_the_recorded_internal_forces_at_the_tools(exported):
    run_dir, path = exported
    run = load_run(run_dir)
    messages, _, _, _ = _read(path)
    stride = view_stride(run.dt)
    forces, tools = messages["/forces"], {i: messages[f"/robot{i}/tool_pose"] for i in run.ids}
    assert len(forces) == len(range(0, run.n, stride))
    for n, s in enumerate(range(0, run.n, stride)):
        for a, i in enumerate(run.ids):
            entity = forces[n]["entities"][a]
            assert entity["id"] == f"robot{i}_internal_force" and entity["frame_id"] == "world"
            for arrow, name in zip(entity["arrows"], ("h_int_true", "h_int_hat"), strict=True):
                o = arrow["pose"]["orientation"]
                R = matrix_from_quat(np.array([o["w"], o["x"], o["y"], o["z"]]))
                drawn = R[:, 0] * arrow["shaft_length"] / FORCE_SCALE  # arrows point along +x
                assert np.allclose(drawn, run[name][s, a, :3], rtol=1e-9, atol=1e-9), (i, name)
                assert arrow["pose"]["position"] == tools[i][n]["pose"]["position"]


def test_the_urdfs_and_the_box_are_written_once_and_load(exported):
    run_dir, path = exported
    run = load_run(run_dir)
    messages, channels, times, _ = _read(path)
    for a, i in enumerate(run.ids):
        (description,) = messages[f"/robot{i}/robot_description"]
        assert times[f"/robot{i}/robot_description"][0][2] == 0  # at step 0
        model = pin.buildModelFromXML(description["data"])
        assert tuple(model.names[1:]) == get_robot_type(run.header.robots[a]).joint_names
        meshes = [m.get("filename") for m in ET.fromstring(description["data"]).iter("mesh")]
        assert meshes and all(m.startswith("package://example-robot-data/") for m in meshes)
        assert all(_mesh_asset(m) for m in meshes)  # what the live server serves for each
        assert channels[f"/robot{i}/robot_description"][0].metadata["frame_prefix"] == (
            f"robot{i}/"
        )
    (scene,) = messages["/scene"]
    (cube,) = scene["entities"][0]["cubes"]
    size = build_scenario(replay_options(run)).layout.box.size
    assert [cube["size"][a] for a in "xyz"] == list(size)
    assert scene["entities"][0]["frame_id"] == "box"


def test_every_message_validates_against_its_channel_s_schema(exported):
    _, path = exported
    messages, channels, _, _ = _read(path)
    names = {schema.name for _, schema in channels.values()}
    assert names >= set(PUBLISHED)
    for topic, (channel, schema) in channels.items():
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        if schema.name in PUBLISHED:  # Foxglove's own, byte for byte as published
            assert hashlib.sha256(schema.data).hexdigest() == PUBLISHED[schema.name], topic
        validator = jsonschema.Draft202012Validator(json.loads(schema.data))
        for m in messages[topic]:
            validator.validate(m)


def test_the_foxglove_layout_draws_each_urdf_from_its_channel_and_plots_existing_series(
    exported,
):
    run_dir, path = exported
    run = load_run(run_dir)
    _, channels, _, _ = _read(path)
    layout = json.loads((path.parent / "foxglove-layout.json").read_text())
    scene, plots = (item["content"] for item in layout["content"]["items"])
    assert scene["panelType"] == "ThreeDee" and scene["config"]["fixedFrame"] == "world"
    urdfs = [v for v in scene["config"]["layers"].values() if v["layerId"] == "foxglove.Urdf"]
    assert len(urdfs) == len(run.ids)
    for layer in urdfs:
        assert layer["sourceType"] == "topic"
        channel, schema = channels[layer["topic"]]
        assert schema.name == "std_msgs/String"
        assert layer["framePrefix"] == channel.metadata["frame_prefix"]
    series = [p["value"] for item in plots["items"] for p in item["content"]["config"]["paths"]]
    assert series
    for value in series:
        topic, _, field = value.partition(".")
        props = json.loads(channels[topic][1].data)["properties"]
        assert field in props, value


def test_export_mcap_to_a_named_file_and_with_csv(exported, tmp_path):
    run_dir, _ = exported
    target = tmp_path / "named.mcap"
    result = runner.invoke(app, ["export", str(run_dir), "--mcap", "--out", str(target)])
    assert result.exit_code == 0 and target.is_file(), result.output
    both = tmp_path / "both"
    result = runner.invoke(app, ["export", str(run_dir), "--mcap", "--csv", "--out", str(both)])
    assert result.exit_code == 0, result.output
    assert (both / MCAP_FILE).is_file() and (both / "kappa.csv").is_file()


@pytest.mark.parametrize(
    "force", [[10, 0, 0], [-10, 0, 0], [0, 3, 0], [0, 0, -7], [1e-9, -2, 5], [0, 0, 0]]
)
def test_an_arrow_points_along_its_force_and_is_as_long(force):
    from coop.results.foxglove import _arrow

    arrow = _arrow([0.1, 0.2, 0.3], np.array(force, float), {"r": 1, "g": 0, "b": 0, "a": 1})
    o = arrow["pose"]["orientation"]
    q = np.array([o["w"], o["x"], o["y"], o["z"]])
    assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-12)
    drawn = matrix_from_quat(q)[:, 0] * arrow["shaft_length"] / FORCE_SCALE
    assert np.allclose(drawn, force, rtol=0, atol=1e-9)
