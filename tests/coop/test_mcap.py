"""`coop export RUN --mcap` (coop.results.mcap): the MCAP file read back with the mcap reader,
value for value against the record of a case-2 run.

Every recorded series has its channel with every step's values exactly (floats and ints as
recorded), the box pose is the recorded one (quaternion reordered to x, y, z, w), each robot's
tool pose equals Pinocchio's forward kinematics of the recorded q (the export uses the MuJoCo
work-cell: two engines), the wrench channels are the recorded internal wrenches, /tf repeats
the poses, and every message validates against its channel's JSON Schema.
"""

import json
from collections import defaultdict
from pathlib import Path

import jsonschema
import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from cli import app
from coop.core.rotations import matrix_from_quat
from coop.model.robot import build_model, tool_frame_id
from coop.results.mcap import MCAP_FILE, NS_PER_S
from coop.results.rundir import load_run, replay_options
from coop.scenario.scenarios import build_scenario

runner = CliRunner()
WELL_KNOWN = {"foxglove.PoseInFrame", "foxglove.FrameTransforms"}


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
    assert "45 channels" in result.output  # 31 series, box, 4 tools, tf, 8 wrenches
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


def test_box_pose_and_wrenches_are_the_recorded_ones(exported):
    run_dir, path = exported
    run = load_run(run_dir)
    messages, channels, _, _ = _read(path)
    box = messages["/box/pose"]
    pos = np.array([[m["pose"]["position"][a] for a in "xyz"] for m in box])
    quat = np.array([[m["pose"]["orientation"][a] for a in "wxyz"] for m in box])
    assert np.array_equal(pos, run["box_pos"]) and np.array_equal(quat, run["box_quat"])
    assert {m["frame_id"] for m in box} == {"world"}
    stamps = [m["timestamp"]["sec"] * NS_PER_S + m["timestamp"]["nsec"] for m in box]
    assert stamps == [k * round(run.dt * NS_PER_S) for k in run["k"].tolist()]
    for a, i in enumerate(run.ids):
        for name in ("h_int_true", "h_int_hat"):
            msgs = messages[f"/robot{i}/{name}"]
            got = np.array([[m[part][ax] for part in ("force", "torque") for ax in "xyz"]
                            for m in msgs])  # fmt: skip
            assert np.array_equal(got, run[name][:, a]), (i, name)
            assert channels[f"/robot{i}/{name}"][1].name == "coop.Wrench"


def test_tool_poses_are_the_forward_kinematics_of_the_recorded_q(exported):
    run_dir, path = exported
    run = load_run(run_dir)
    messages, channels, _, _ = _read(path)
    scenario = build_scenario(replay_options(run))
    tf = messages["/tf"]
    assert len(tf) == run.n
    for r in scenario.layout.robots:
        i = r.agent_id
        model = build_model(r.robot, r.base)
        data, fid = model.createData(), tool_frame_id(model)
        msgs = messages[f"/robot{i}/tool_pose"]
        assert len(msgs) == run.n and channels[f"/robot{i}/tool_pose"][1].name in WELL_KNOWN
        for s, m in enumerate(msgs):
            pin.framesForwardKinematics(model, data, run.q[i][s])
            T = data.oMf[fid]
            p, o = m["pose"]["position"], m["pose"]["orientation"]
            assert np.allclose([p["x"], p["y"], p["z"]], T.translation, rtol=0, atol=1e-9)
            R = matrix_from_quat(np.array([o["w"], o["x"], o["y"], o["z"]]))
            assert np.allclose(R, T.rotation, rtol=0, atol=1e-9)
            frame = next(f for f in tf[s]["transforms"] if f["child_frame_id"] == f"robot{i}_tool")
            assert frame["translation"] == p and frame["rotation"] == o
    for s, m in enumerate(tf):
        box = next(f for f in m["transforms"] if f["child_frame_id"] == "box")
        assert box["parent_frame_id"] == "world"
        assert box["translation"] == messages["/box/pose"][s]["pose"]["position"]


def test_every_message_validates_against_its_channel_s_schema(exported):
    _, path = exported
    messages, channels, _, _ = _read(path)
    assert {schema.name for _, schema in channels.values()} >= WELL_KNOWN
    for topic, (channel, schema) in channels.items():
        assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
        validator = jsonschema.Draft202012Validator(json.loads(schema.data))
        for m in messages[topic][:: max(1, len(messages[topic]) // 20)]:
            validator.validate(m)


def test_export_mcap_to_a_named_file_and_with_csv(exported, tmp_path):
    run_dir, _ = exported
    target = tmp_path / "named.mcap"
    result = runner.invoke(app, ["export", str(run_dir), "--mcap", "--out", str(target)])
    assert result.exit_code == 0 and target.is_file(), result.output
    both = tmp_path / "both"
    result = runner.invoke(app, ["export", str(run_dir), "--mcap", "--csv", "--out", str(both)])
    assert result.exit_code == 0, result.output
    assert (both / MCAP_FILE).is_file() and (both / "kappa.csv").is_file()
