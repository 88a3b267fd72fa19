"""The per-step record: it holds what the run computed, survives a kill, and its reader stops
cleanly at a torn or corrupt chunk."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from cli import app
from coop.core.config import Gains, NoiseConfig
from coop.core.errors import RecordError
from coop.results.record import MAGIC, RECORD_FILE, StepRecorder, directed_links, read_record
from coop.results.rundir import (
    CONFIG_FILE,
    SUMMARY_FILE,
    TOPOLOGY_FILE,
    VERSIONS_FILE,
    config_yaml,
    create_run_dir,
    load_run,
    read_config,
)
from coop.run.inprocess import run_inprocess
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, build_scenario

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 0.2 s case-2 run recorded in chunks of 10 steps, with the run's own metrics."""
    path = tmp_path_factory.mktemp("rec") / RECORD_FILE
    scenario = build_scenario(ScenarioOptions(scenario="case2", seconds=0.2))
    with StepRecorder(path, block_steps=10, flush_interval=1e9) as recorder:
        result = run_inprocess(scenario, recorder=recorder, keep_series=True)
    return scenario, result, path


def test_the_record_holds_what_the_run_computed(recorded):
    scenario, result, path = recorded
    rec = read_record(path)
    m = result.metrics
    a = rec.arrays
    n = scenario.options.steps
    assert rec.n == n and not rec.torn_tail
    assert np.array_equal(a["k"], np.arange(n))
    for name in (
        "t",
        "observer_error",
        "task_error",
        "task_rate_error",
        "reference_error",
        "h_int_true",
        "h_int_hat",
        "kappa",
        "pi_error",
    ):
        assert np.array_equal(a[name], getattr(m, name)), name
    for k, i in enumerate(scenario.topology.ids):
        assert np.allclose(np.linalg.norm(a[f"tau/{i}"], axis=1), m.tau_norm[:, k], rtol=1e-12)
        assert np.array_equal(a[f"q/{i}"][0], scenario.layout.robots[k].q_start)
        assert np.array_equal(a[f"q_dot/{i}"][0], np.zeros_like(scenario.layout.robots[k].q_start))
    assert np.array_equal(a["box_pos"][0], scenario.layout.box.center)
    assert np.allclose(np.linalg.norm(a["box_quat"], axis=1), 1.0)
    assert a["x_hat"].shape == (n, scenario.n, 6 * scenario.n)
    # lockstep: at step k, agent i used Estimate(k-1) of each neighbour j, none dropped
    assert rec.header.links == directed_links(scenario)
    assert len(rec.header.links) == 2 * len(scenario.topology.edges)
    assert np.array_equal(a["link_sent"], np.repeat(a["k"][:, None] - 1, 8, axis=1))
    assert np.array_equal(a["link_used"], np.repeat(a["k"][:, None], 8, axis=1))
    assert not a["link_dropped"].any()
    assert np.array_equal(rec.header.h_int_d, scenario.h_int_d)
    # the summary's numbers from the record (0.2 s: the "last second" is the whole run)
    s = result.summary
    for name in ("observer_error", "task_error", "task_rate_error", "reference_error"):
        w = a[name]
        assert s[f"{name}_final"] == w.max() and s[f"{name}_rms"] == np.sqrt(w.dot(w) / w.size)
    assert s["kappa_peak"] == a["kappa"].max() and s["pi_error_max"] == a["pi_error"].max()
    assert s["gravity_mismatch_initial"] == a["gravity_mismatch"][0].max()
    assert s["internal_force_final"] == a["h_int_true"][-1].tolist()


def test_the_reader_stops_at_the_first_torn_or_corrupt_chunk(recorded, tmp_path):
    _, _, path = recorded
    data = path.read_bytes()
    full = read_record(path)
    cut_path = tmp_path / RECORD_FILE
    rng = np.random.default_rng(1)
    seen = set()
    for cut in sorted(set(rng.integers(len(MAGIC) + 600, len(data), 40).tolist())):
        cut_path.write_bytes(data[:cut])
        rec = read_record(cut_path)
        assert rec.n % 10 == 0  # whole chunks only
        assert rec.torn_tail == (rec.n < full.n or cut < len(data))
        for name, a in rec.arrays.items():
            assert a.shape[0] == rec.n
            assert np.array_equal(a, full.arrays[name][: rec.n]), name
        seen.add(rec.n)
    assert len(seen) > 5  # the cuts fell in many different chunks
    # one flipped byte in the middle of the file: everything before its chunk is kept
    bad = bytearray(data)
    bad[len(data) // 2] ^= 0xFF
    cut_path.write_bytes(bytes(bad))
    rec = read_record(cut_path)
    assert 0 < rec.n < full.n and rec.torn_tail
    assert np.array_equal(rec.arrays["x_hat"], full.arrays["x_hat"][: rec.n])


def test_a_record_without_a_complete_header_or_magic_is_refused(recorded, tmp_path):
    _, _, path = recorded
    p = tmp_path / "r.bin"
    p.write_bytes(path.read_bytes()[: len(MAGIC) + 20])
    with pytest.raises(RecordError, match="no complete header"):
        read_record(p)
    p.write_bytes(b"PNG....." + path.read_bytes()[8:])
    with pytest.raises(RecordError, match="bad magic"):
        read_record(p)
    with pytest.raises(RecordError, match="no record at"):
        read_record(tmp_path / "nothing.bin")


def test_records_are_never_overwritten(recorded, tmp_path):
    _, _, path = recorded
    before = path.read_bytes()
    with pytest.raises(RecordError, match="never overwritten"):
        run_inprocess(build_scenario(ScenarioOptions(seconds=0.002)), recorder=StepRecorder(path))
    assert path.read_bytes() == before
    (tmp_path / RECORD_FILE).write_bytes(b"")
    with pytest.raises(RecordError, match="already holds a run record"):
        create_run_dir(tmp_path, ScenarioOptions(), "simulate")


def test_the_configuration_round_trips_through_yaml(tmp_path):
    opts = ScenarioOptions(
        scenario="case1",
        topology=str(TOPOLOGY_DIR / "mixed4.yaml"),
        seconds=1.25,
        control="interaction",
        seed=7,
        geometry_error=0.01,
        dt=5e-4,
        param_error=1 / 3,
        prior_error=1e-10,
        noise=NoiseConfig(enabled=False, q_sd=0.1 / 3),
        gains=Gains(k_pi=1.0, k_f=0.3 / 7, eps=1e-12),
    )
    path = tmp_path / CONFIG_FILE
    path.write_text(config_yaml(opts))
    back = read_config(path)
    assert back == opts
    assert back.model_dump_json() == opts.model_dump_json()


def test_simulate_leaves_a_complete_run_directory(tmp_path):
    out = tmp_path / "run"
    result = runner.invoke(
        app, ["simulate", "case2", "--seconds", "0.05", "--json", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    for name in (CONFIG_FILE, TOPOLOGY_FILE, VERSIONS_FILE, RECORD_FILE, SUMMARY_FILE):
        assert (out / name).is_file(), name
    assert (out / TOPOLOGY_FILE).read_bytes() == (TOPOLOGY_DIR / "ring4.yaml").read_bytes()
    versions = json.loads((out / VERSIONS_FILE).read_text())["versions"]
    assert {"numpy", "pin", "mujoco", "eclipse-zenoh", "msgpack", "python"} <= set(versions)
    run = load_run(out)
    assert run.summary == summary
    assert run.options.seconds == 0.05 and run.n == 50 and run.complete
    assert set(run.q) == {1, 2, 3, 4} and run.q[1].shape == (50, 8)
    again = runner.invoke(app, ["simulate", "case2", "--seconds", "0.05", "--out", str(out)])
    assert again.exit_code == 2 and "already holds a run record" in again.output


def test_no_record_leaves_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["simulate", "case2", "--seconds", "0.02", "--json", "--no-record"])
    assert result.exit_code == 0, result.output
    assert list(tmp_path.iterdir()) == []


def test_the_default_run_directory_is_under_runs(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["simulate", "case2", "--seconds", "0.02", "--json"])
    assert result.exit_code == 0, result.output
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert run_dir.name.endswith("-case2-simulate") and run_dir.name[8] == "T"
    assert load_run(run_dir).n == 20


@pytest.mark.slow
def test_a_killed_run_leaves_a_record_readable_up_to_the_kill(tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "simulate", "case2", "--seconds", "5", "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        process_group=0,
    )
    try:
        t_end = time.monotonic() + 120.0
        n = 0
        while n < 300:  # a few chunks in, well before the 5000 steps end
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < t_end, "no steps recorded within 120 s"
            try:
                n = load_run(out).n
            except RecordError:  # the directory or the header is not there yet
                n = 0
            time.sleep(0.05)  # polling interval, not a wait for readiness
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        proc.stdout.close()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL
    run = load_run(out)
    assert 300 <= run.n < 5000
    assert run.summary is None  # it never finished
    for name, a in run.arrays.items():
        assert a.shape[0] == run.n, name
        assert np.isfinite(a).all(), name
    assert np.array_equal(run["k"], np.arange(run.n))
    dt = np.diff(run.t)
    assert (dt > 0).all() and np.allclose(dt, run.dt, rtol=0, atol=1e-12)


def test_the_recorder_writes_only_between_begin_and_close(tmp_path):
    from coop.evaluation.metrics import MetricsRecorder

    scenario = build_scenario(ScenarioOptions(seconds=0.002))
    recorder = StepRecorder(tmp_path / RECORD_FILE)
    block = MetricsRecorder(scenario).flush()  # no steps: nothing to write
    assert block is None and not (tmp_path / RECORD_FILE).exists()
    assert not recorder.due(0) and recorder.due(recorder.block_steps)
    result = run_inprocess(scenario, recorder=recorder)  # begins at step 0, written at the end
    recorder.close()
    assert read_record(tmp_path / RECORD_FILE).n == result.summary["steps"] == 2
    with pytest.raises(RecordError, match="after close"):
        recorder.write(_one_block(scenario))
    with pytest.raises(RecordError, match="before begin"):
        StepRecorder(tmp_path / "other.bin").write(_one_block(scenario))


def _one_block(scenario):
    """A block of the first step of `scenario` (its physics and agents in process)."""
    from agents.controller import Agent
    from agents.node import AgentNode
    from coop.scenario.scenarios import agent_config
    from coop.wire.transport import InMemoryTransport
    from physics_server.node import ServerNode

    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, "one")
    nodes = [AgentNode(Agent(agent_config(scenario, i)), transport, "one") for i in server.ids]
    for node in nodes:
        node.announce()
    server.publish_sensing()
    for node in nodes:
        node.poll()
    assert server.try_advance()
    block = server.metrics.flush()
    assert block is not None and block.n == 1
    return block
