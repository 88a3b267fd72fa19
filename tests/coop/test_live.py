"""`--foxglove` (coop.results.live): a run served live on Foxglove's WebSocket protocol, watched
by a client of the protocol written from its specification (coop.bench.foxglove_client, on
`websockets`, not the SDK).

The client is advertised every channel of the MCAP export (coop.results.foxglove) with its
schema, subscribes, and decodes messages whose values equal the run's record at the same
steps: the series exactly, the joint states and the box pose, and every message equal to the
one the export builds from the record at that step. In process the client subscribes before
the run starts (LiveView.subscribed); distributed, the server process serves its own record and
the agents start only once the client has subscribed (the start barrier waits for them). The
URDFs' meshes come through the protocol's fetchAsset, nothing outside example-robot-data does;
--foxglove changes nothing of the run (state hash); bad addresses are one line each.
"""

import json
import subprocess
import threading
import time

import pytest
from procs import kill_group
from typer.testing import CliRunner

from cli import app
from coop.bench.foxglove_client import FoxgloveClient, connect_when_listening
from coop.core.errors import ConfigError
from coop.core.robots import example_robot_data_dir, get_robot_type
from coop.results.foxglove import MESH_PACKAGE, NS_PER_S, TeamView
from coop.results.live import LiveView, parse_address
from coop.results.record import RECORD_FILE, StepRecorder
from coop.results.rundir import load_run, replay_options
from coop.run.children import cli_command
from coop.run.inprocess import run_inprocess
from coop.run.launcher import agent_argv
from coop.scenario.scenarios import ScenarioOptions, build_scenario
from coop.wire.ports import free_port_block

runner = CliRunner()


def _watch(url: str) -> tuple[FoxgloveClient, threading.Thread, dict]:
    """A client connected to `url`, reading in a thread until the server closes."""
    client = FoxgloveClient(url)
    out: dict = {}
    thread = threading.Thread(target=lambda: out.setdefault("got", client.receive()), daemon=True)
    thread.start()
    return client, thread, out


def _check_against_record(got, run, view: TeamView) -> int:
    """Every live message equals the record's at its step (module docstring); the number of
    messages checked."""
    dt_ns = round(run.dt * NS_PER_S)
    arrays = {f.name: run[f.name] for f in run.header.fields}
    step_of = {k: s for s, k in enumerate(arrays["k"].tolist())}
    channels = {c.topic: c for c in view.channels}
    assert {ch["topic"] for ch in got.channels.values()} == set(channels)
    for ch in got.channels.values():
        mine = channels[ch["topic"]]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schemaName"] == mine.schema_name and ch["schema"] == mine.schema.decode()
    assert set(got.messages) == set(channels), set(channels) - set(got.messages)
    checked = 0
    for topic, messages in got.messages.items():
        c = next(n for n, ch in enumerate(view.channels) if ch.topic == topic)
        for log_time, message in messages:
            k, rest = divmod(log_time, dt_ns)
            assert rest == 0 and k in step_of, (topic, log_time)
            s = step_of[k]
            values = {name: a[s] for name, a in arrays.items()}
            expected = dict(view.messages(values, log_time))[c]
            assert message == json.loads(json.dumps(expected)), (topic, k)
            if topic.startswith("/record/"):
                assert message["k"] == k and message["t"] == run.t[s]
            checked += 1
    for i in run.ids:  # the joint states and the box, against the record itself
        for log_time, m in got.messages[f"/robot{i}/joint_states"]:
            s = step_of[log_time // dt_ns]
            assert [j["position"] for j in m["joints"]] == run.q[i][s].tolist()
            assert [j["velocity"] for j in m["joints"]] == run.q_dot[i][s].tolist()
    for log_time, m in got.messages["/box/pose"]:
        s = step_of[log_time // dt_ns]
        assert [m["pose"]["position"][a] for a in "xyz"] == run["box_pos"][s].tolist()
    for log_time, m in got.messages["/record/kappa"]:
        s = step_of[log_time // dt_ns]
        assert [m[f"agent{i}"] for i in run.ids] == run["kappa"][s].tolist()
    assert got.times and got.times == sorted(got.times)
    return checked


@pytest.mark.slow
def test_a_live_in_process_run_is_the_record_at_the_steps_it_shows(tmp_path):
    opts = ScenarioOptions(scenario="case2", seconds=1.0)
    scenario = build_scenario(opts)
    run_dir = tmp_path / "run"
    from coop.results.rundir import create_run_dir, resolved_options

    create_run_dir(run_dir, resolved_options(scenario), "simulate")
    with (
        StepRecorder(run_dir / RECORD_FILE) as recorder,
        LiveView(scenario, port=0, recorder=recorder) as live,
    ):
        client, thread, out = _watch(live.url)
        assert client.got.subprotocol == "foxglove.sdk.v1"
        assert live.subscribed.wait(60)  # the client has subscribed: the run may start
        summary = run_inprocess(scenario, recorder=live).summary
        published = live.published
    thread.join(60)
    client.close()
    got = out["got"]
    run = load_run(run_dir)
    assert run.n == summary["steps"] == 1000
    assert published >= 2  # LIVE_HZ of wall time: how many depends on the machine's speed
    checked = _check_against_record(got, run, TeamView(run.header, scenario))
    assert checked >= published * 0.5 * len(got.channels)
    # the URDFs: once per subscription at least, and the same text as the export's
    (description,) = {m["data"] for _, m in got.messages["/robot1/robot_description"]}
    assert "<robot" in description
    assert summary["state_hash"] == run_inprocess(scenario).summary["state_hash"]


def test_the_meshes_of_the_urdfs_come_through_fetch_asset_and_nothing_else():
    scenario = build_scenario(ScenarioOptions(scenario="case2", seconds=0.01))
    mesh = next(iter((example_robot_data_dir() / "ur_description").rglob("*.stl")))
    relative = mesh.relative_to(example_robot_data_dir())
    with LiveView(scenario, port=0) as live:
        with FoxgloveClient(live.url) as client:
            assert client.fetch_asset(f"{MESH_PACKAGE}{relative}") == mesh.read_bytes()
            for uri in (
                f"{MESH_PACKAGE}../../../../../../etc/passwd",
                f"{MESH_PACKAGE}no/such/mesh.stl",
                "file:///etc/passwd",
                "package://other/robot.urdf",
            ):
                assert isinstance(client.fetch_asset(uri), str), uri  # an error, not data
    assert get_robot_type("ur5_base").urdf()  # the meshes named in the URDFs exist there


def test_foxglove_addresses_are_checked():
    assert parse_address("8765") == ("127.0.0.1", 8765)
    assert parse_address("0.0.0.0:0") == ("0.0.0.0", 0)
    assert parse_address("[::1]:9000") == ("::1", 9000)
    for bad in ("abc", "70000", "host:", ":x", ""):
        with pytest.raises(ConfigError, match="not PORT or HOST:PORT"):
            parse_address(bad)


def test_coop_simulate_foxglove_changes_nothing_and_bad_input_is_one_line(tmp_path):
    args = ["simulate", "case2", "--seconds", "0.2", "--no-record", "--json"]
    plain = runner.invoke(app, args)
    live = runner.invoke(app, [*args, "--foxglove", "0"])
    assert plain.exit_code == 0 and live.exit_code == 0, live.output
    assert "foxglove: ws://127.0.0.1:" in live.stderr
    hashes = [json.loads(r.stdout)["state_hash"] for r in (plain, live)]
    assert hashes[0] == hashes[1]
    bad = runner.invoke(app, [*args, "--foxglove", "localhost:99999"])
    assert bad.exit_code == 2 and bad.stderr.strip().splitlines() == [
        "error: --foxglove 'localhost:99999': not PORT or HOST:PORT (a port is 0-65535)"
    ]
    scenario = build_scenario(ScenarioOptions(scenario="case2", seconds=0.01))
    with LiveView(scenario, port=0) as taken:  # a port in use
        busy = runner.invoke(app, [*args, "--foxglove", str(taken.port)])
    assert busy.exit_code == 2, busy.output
    (line,) = busy.stderr.strip().splitlines()
    assert line.startswith(f"error: --foxglove 127.0.0.1:{taken.port}: cannot listen")
    experiment = runner.invoke(app, ["run", "experiments/robustness_case2.yaml", "--foxglove", "0"])
    assert experiment.exit_code == 2 and "--foxglove serves a scenario's run" in experiment.stderr


@pytest.mark.slow
def test_a_distributed_run_is_served_live_by_its_server_process(tmp_path):
    opts = ScenarioOptions(scenario="case2", seconds=0.5)
    scenario = build_scenario(opts)
    run, run_dir = "live", tmp_path / "run"
    foxglove = free_port_block(1, start=8765)
    port = free_port_block(max(scenario.topology.ids) + 1)
    common = ["--options-json", opts.model_dump_json(exclude_unset=True), "--run", run]
    server = subprocess.Popen(
        cli_command()
        + ["server", *common, "--port", str(port), "--jsonl", "--out", str(run_dir)]
        + ["--foxglove", f"127.0.0.1:{int(foxglove)}"],
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "server.log").open("w"),
        stdin=subprocess.DEVNULL,
        text=True,
        process_group=0,
    )
    agents = []
    try:
        foxglove.release()  # the server listens there now, or soon: connect until it does
        client = connect_when_listening(f"ws://127.0.0.1:{int(foxglove)}", time.monotonic() + 120)
        # readiness: every channel advertised and subscribed, before any agent exists
        client.receive(until=lambda got: len(got.channels) == len(TeamView(
            load_header(scenario), scenario).channels))  # fmt: skip
        thread = threading.Thread(target=client.receive, daemon=True)
        thread.start()
        for i in scenario.topology.ids:
            agents.append(
                subprocess.Popen(
                    agent_argv(opts, i, run, int(port)),
                    stdout=(tmp_path / f"agent{i}.log").open("w"),
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    process_group=server.pid,
                )
            )
        out, _ = server.communicate(timeout=300)
        thread.join(60)
        client.close()
    finally:
        kill_group(server)
    logs = "\n".join(p.read_text()[-2000:] for p in sorted(tmp_path.glob("*.log")))
    (result,) = [json.loads(line) for line in out.splitlines() if '"summary"' in line]
    assert result["error"] is None, logs
    recorded = load_run(run_dir)
    view = TeamView(recorded.header, build_scenario(replay_options(recorded)))
    assert _check_against_record(client.got, recorded, view) > 0
    assert result["summary"]["state_hash"] == run_inprocess(scenario).summary["state_hash"]


def load_header(scenario):
    from coop.results.record import header_for

    return header_for(scenario)


def test_the_live_view_publishes_nothing_while_no_client_subscribes():
    scenario = build_scenario(ScenarioOptions(scenario="case2", seconds=0.2))
    with LiveView(scenario, port=0, rate=1e6) as live:
        run_inprocess(scenario, recorder=live)
        assert live.published == 0


@pytest.mark.slow
def test_coop_bench_foxglove_runs_every_variant_and_says_the_cost():
    result = runner.invoke(
        app, ["bench", "foxglove", "--seconds", "0.2", "--repeat", "1", "--json"]
    )
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    (off,), (layout,), (every,) = (out["runs"][v] for v in ("off", "layout", "all"))
    assert off["steps_per_s"] > 0 and layout["steps_per_s"] > 0 and every["steps_per_s"] > 0
    for on in (layout, every):
        assert on["published"] >= 1  # the first block is published at once: subscribed
        assert on["received"] >= on["published"]
    assert "/tf" in out["layout_topics"] and "/robot1/robot_description" in out["layout_topics"]
    assert out["ratio"]["all"] == every["steps_per_s"] / off["steps_per_s"]
    assert set(out["median_cpu_us_per_step"]) == {"off", "layout", "all"}
