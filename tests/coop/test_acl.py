"""Non-neighbours and forged senders: the receiver filter, and the router's access control.

Unit tests read the access-control list that `coop router --acl-from` generates (coop.wire.acl) the
way Zenoh applies it: a message passes only if a rule of its user allows it, on the way in
(ingress) from its sender and on the way out (egress) to its receiver; everything else is denied.
The slow tests start real processes: a router with that list, with clients that try forged and
unauthorised traffic (tests/coop/zenoh_intruder.py probe); a full run through it; and an intruder
peer inside an embedded-layout run without any access control.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys

import pytest
import zenoh
from procs import INTRUDER, kill_group, probe
from typer.testing import CliRunner

from cli import app
from coop.core.errors import ConfigError
from coop.run.inprocess import run_inprocess
from coop.run.launcher import run_distributed
from coop.run.routers import _router
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, build_scenario
from coop.scenario.topology import load_topology
from coop.wire import acl, keys
from coop.wire.ports import free_port_block
from coop.wire.zenoh_transport import ZenohSettings

RUN = "aclt"
RING4 = TOPOLOGY_DIR / "ring4.yaml"
PORTS = (7400, 7500)  # this file's port range


# ---- the generated list, read as Zenoh applies it --------------------------------------------
def _allowed(config: dict, user: str, flow: str, message: str, key: str) -> bool:
    control = config["access_control"]
    assert control["default_permission"] == "deny"
    subjects = {s["id"] for s in control["subjects"] if user in s.get("usernames", ())}
    rule_ids = {r for p in control["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    k = zenoh.KeyExpr(key)
    return any(
        r["permission"] == "allow"
        and flow in r["flows"]
        and message in r["messages"]
        and any(zenoh.KeyExpr(e).includes(k) for e in r["key_exprs"])
        for r in control["rules"]
        if r["id"] in rule_ids
    )


def _all_keys(run: str, ids) -> set[str]:
    per_id = (
        keys.sensing_key,
        keys.step_key,
        keys.step_key,
        keys.final_key,
        keys.ready_key,
        keys.fault_key,
    )
    found = {f(run, i) for f in per_id for i in (0, *ids)}
    found |= {keys.liveliness_key(run, i) for i in (0, *ids)}
    return found | {keys.control_key(run), keys.liveliness_key(run, "*")}


def _where(config: dict, user: str, flow: str, message: str, universe) -> set[str]:
    return {k for k in universe if _allowed(config, user, flow, message, k)}


def _own_keys(i: int) -> set[str]:
    return {
        keys.step_key(RUN, i),
        keys.step_key(RUN, i),
        keys.final_key(RUN, i),
        keys.ready_key(RUN, i),
        keys.fault_key(RUN, i),
    }


def test_in_ring4_each_agent_may_publish_only_its_own_keys():
    topo = load_topology(RING4)
    config = acl.router_config(topo, RUN, "creds.txt", ["tcp/127.0.0.1:7447"])
    universe = _all_keys(RUN, topo.ids)
    assert not any(r["permission"] == "deny" for r in config["access_control"]["rules"])
    for i in topo.ids:
        user = acl.agent_user(i)
        assert _where(config, user, "ingress", "put", universe) == _own_keys(i)
        assert _where(config, user, "ingress", "delete", universe) == set()
        assert _where(config, user, "ingress", "liveliness_token", universe) == {
            keys.liveliness_key(RUN, i)
        }
    assert _where(config, acl.MONITOR_USER, "ingress", "put", universe) == set()
    assert not _allowed(config, "intruder", "ingress", "put", keys.step_key(RUN, 1))


def test_in_ring4_each_agent_may_subscribe_only_to_its_neighbours_and_its_own_sensing():
    topo = load_topology(RING4)
    config = acl.router_config(topo, RUN, "creds.txt", ["tcp/127.0.0.1:7447"])
    universe = _all_keys(RUN, topo.ids)
    for i in topo.ids:
        user = acl.agent_user(i)
        reads = {keys.sensing_key(RUN, i), keys.control_key(RUN)} | {
            keys.step_key(RUN, j) for j in topo.neighbours(i)
        }
        assert _where(config, user, "ingress", "declare_subscriber", universe) == reads
        assert _where(config, user, "egress", "put", universe) == reads
        assert _where(config, user, "ingress", "declare_liveliness_subscriber", universe) == {
            keys.liveliness_key(RUN, 0)
        }
    # ring 1-2-3-4-1: 1 and 3 are not neighbours
    assert not _allowed(config, "agent1", "ingress", "declare_subscriber", keys.step_key(RUN, 3))
    assert not _allowed(config, "agent1", "egress", "put", keys.step_key(RUN, 3))


def test_the_server_may_publish_sensing_and_control_and_read_the_agents_reports():
    topo = load_topology(RING4)
    config = acl.router_config(topo, RUN, "creds.txt", ["tcp/127.0.0.1:7447"])
    universe = _all_keys(RUN, topo.ids)
    server = acl.SERVER_USER
    assert _where(config, server, "ingress", "put", universe) == (
        {keys.sensing_key(RUN, i) for i in topo.ids} | {keys.control_key(RUN)}
    )
    assert _where(config, server, "ingress", "declare_subscriber", universe) == {
        f(RUN, i)
        for i in topo.ids
        for f in (keys.step_key, keys.final_key, keys.ready_key, keys.fault_key)
    }
    assert _where(config, server, "ingress", "liveliness_token", universe) == {
        keys.liveliness_key(RUN, 0)
    }


@pytest.mark.parametrize("path", sorted(TOPOLOGY_DIR.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_message_of_the_protocol_passes(path):
    """The list must not block legit traffic: each key's publisher may put it and see its
    subscribers (matching), each of its receivers may subscribe and get it."""
    topo = load_topology(path)
    config = acl.router_config(topo, RUN, "creds.txt", ["tcp/127.0.0.1:7447"])
    server, agent = acl.SERVER_USER, acl.agent_user
    flows = [(server, keys.control_key(RUN), [agent(i) for i in topo.ids])]
    for i in topo.ids:
        flows += [
            (server, keys.sensing_key(RUN, i), [agent(i)]),
            (agent(i), keys.step_key(RUN, i), [agent(j) for j in topo.neighbours(i)]),
        ]
        flows += [
            (agent(i), f(RUN, i), [server])
            for f in (keys.step_key, keys.final_key, keys.ready_key, keys.fault_key)
        ]
    for publisher, key, receivers in flows:
        assert _allowed(config, publisher, "ingress", "put", key), (publisher, key)
        assert _allowed(config, publisher, "egress", "declare_subscriber", key), (publisher, key)
        for receiver in receivers:
            assert _allowed(config, receiver, "ingress", "declare_subscriber", key), receiver
            assert _allowed(config, receiver, "egress", "put", key), (receiver, key)
    alive_all = keys.liveliness_key(RUN, "*")
    for watcher, pattern, owners in [
        (server, alive_all, list(topo.ids)),
        (acl.MONITOR_USER, alive_all, [0, *topo.ids]),
    ] + [(agent(i), keys.liveliness_key(RUN, 0), [0]) for i in topo.ids]:
        assert _allowed(config, watcher, "ingress", "declare_liveliness_subscriber", pattern)
        for owner in owners:
            token = keys.liveliness_key(RUN, owner)
            assert _allowed(
                config, server if owner == 0 else agent(owner), "ingress", "liveliness_token", token
            )
            assert _allowed(config, watcher, "egress", "liveliness_token", token)


def test_credentials_are_generated_once_owner_only_and_checked(tmp_path):
    topo = load_topology(RING4)
    path = tmp_path / "creds.txt"
    creds, created = acl.ensure_credentials(path, topo)
    assert created and set(creds) == set(acl.users(topo))
    assert len(set(creds.values())) == len(creds)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    assert acl.ensure_credentials(path, topo) == (creds, False)
    path.write_text("server:x\nagent1:y\n")
    with pytest.raises(ConfigError, match="no password for agent2, agent3, agent4, monitor"):
        acl.ensure_credentials(path, topo)
    path.write_text("server\n")
    with pytest.raises(ConfigError, match="line 1: expected 'user:password'"):
        acl.read_credentials(path)


def test_credentials_reach_the_zenoh_config_only_for_a_router(monkeypatch):
    """From COOP_ZENOH_USER / COOP_ZENOH_PASSWORD with --connect; never in the embedded peer
    layout, whose links Zenoh refuses when one side sends credentials nobody checks."""
    from coop.wire.zenoh_transport import agent_settings, settings_from_options

    config = ZenohSettings(mode="client", user="agent1", password="pw").to_config()
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "agent1"
    assert "pw" not in repr(ZenohSettings(user="agent1", password="pw"))
    monkeypatch.setenv("COOP_ZENOH_USER", "agent2")
    monkeypatch.setenv("COOP_ZENOH_PASSWORD", "pw2")
    embedded = agent_settings(2, (1, 3))
    routed = settings_from_options(embedded, ["tcp/127.0.0.1:7447"], None, None)
    assert (routed.mode, routed.user, routed.password) == ("client", "agent2", "pw2")
    config = routed.to_config()
    assert json.loads(config.get_json("transport/auth/usrpwd/password")) == "pw2"
    assert settings_from_options(embedded, None, None, None).user is None
    monkeypatch.delenv("COOP_ZENOH_PASSWORD")
    with pytest.raises(ConfigError, match="both a user and a password"):
        settings_from_options(embedded, ["tcp/127.0.0.1:7447"], None, None).to_config()


def test_cli_router_prints_the_acl_and_rejects_acl_options_without_a_topology(tmp_path):
    runner = CliRunner()
    creds = tmp_path / "creds.txt"
    result = runner.invoke(
        app,
        [
            "router",
            "--acl-from",
            str(RING4),
            "--run",
            RUN,
            "--credentials",
            str(creds),
            "--print-acl",
        ],
    )
    assert result.exit_code == 0, result.output
    config = json.loads(result.stdout)
    assert config["mode"] == "router"
    assert config["access_control"]["default_permission"] == "deny"
    assert config["transport"]["auth"]["usrpwd"]["dictionary_file"] == str(creds.resolve())
    assert not creds.exists()  # printing creates no passwords
    result = runner.invoke(app, ["router", "--credentials", str(creds)])
    assert result.exit_code == 2 and "need --acl-from" in result.output


# ---- real processes -----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def acl_router(tmp_path_factory):
    """`coop router --acl-from ring4` on loopback: (endpoint, credentials file, config)."""
    tmp = tmp_path_factory.mktemp("acl")
    creds, written = tmp / "creds.txt", tmp / "router.json"
    argv = ["router", "--acl-from", str(RING4), "--run", RUN]
    argv += ["--credentials", str(creds), "--write-acl", str(written)]
    with free_port_block(1, *PORTS) as port:
        endpoint = f"tcp/127.0.0.1:{port}"
        # coop.run.routers' router start-up: RunFailed if it does not listen
        with _router("the ACL router", endpoint, argv, [], RUN, []):
            yield endpoint, creds, json.loads(written.read_text())


@pytest.mark.slow
def test_acl_router_stops_forged_and_unauthorised_traffic(acl_router):
    endpoint, creds, config = acl_router
    assert config["listen"]["endpoints"] == [endpoint]
    got = probe(RUN, endpoint, "--credentials", str(creds), timeout=120)
    # agent 2 publishing on agent 1's estimate key, and on agent 1's sensing key as the server
    assert got["a4_e1"] == ["legit"]  # agent 4, 1's neighbour, gets only agent 1's own
    assert got["a1_s1"] == ["sensing"]  # agent 1 gets only the server's
    assert got["forger_matched"] is False  # the router does not even show it the subscribers
    # agent 3 subscribing to a non-neighbour's estimate and to another agent's sensing
    assert got["a3_e1"] == [] and got["a3_s1"] == []
    assert got["a3_e2"] == ["marker"] and got["a3_e4"] == ["after"]  # its neighbours: yes
    # agent 2 declaring agent 3's liveliness token: only its own reaches the server
    assert set(got["server_saw_alive"]) == {keys.liveliness_key(RUN, 2)}
    assert got["monitor_saw_alive"] == [keys.liveliness_key(RUN, 2)]
    assert got["refused"] == {"wrong_password": True, "no_credentials": True}


def _options(seconds: float) -> ScenarioOptions:
    return ScenarioOptions(scenario="case2", topology=str(RING4), seconds=seconds)


@pytest.mark.slow
def test_a_run_through_the_acl_router_is_bit_identical_to_the_inprocess_run(acl_router, tmp_path):
    endpoint, creds_file, _ = acl_router
    creds = acl.read_credentials(creds_file)
    opts = _options(0.2)
    common = [
        "--options-json",
        opts.model_dump_json(exclude_unset=True),
        "--run",
        RUN,
        "--connect",
        endpoint,
    ]

    def env(user: str) -> dict:
        return {**os.environ, "COOP_ZENOH_USER": user, "COOP_ZENOH_PASSWORD": creds[user]}

    server = subprocess.Popen(
        [sys.executable, "-m", "cli", "server", *common, "--jsonl", "--no-record"],
        stdout=subprocess.PIPE,
        stderr=(tmp_path / "server.log").open("w"),
        stdin=subprocess.DEVNULL,
        env=env(acl.SERVER_USER),
        text=True,
        process_group=0,
    )
    agents = []
    try:
        for i in load_topology(RING4).ids:
            agents.append(
                subprocess.Popen(
                    [sys.executable, "-m", "cli", "agent", "--id", str(i), *common],
                    stdout=(tmp_path / f"agent{i}.log").open("w"),
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    env=env(acl.agent_user(i)),
                    process_group=server.pid,
                )
            )
        out, _ = server.communicate(timeout=240)
        result = [json.loads(line) for line in out.splitlines() if '"summary"' in line]
        logs = "\n".join(
            f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(tmp_path.glob("*.log"))
        )
        assert result and result[-1]["error"] is None, logs
        summary = result[-1]["summary"]
    finally:
        kill_group(server)
    inprocess = run_inprocess(build_scenario(opts)).summary
    assert summary["steps"] == inprocess["steps"] == 200
    assert summary["state_hash"] == inprocess["state_hash"]


def _drops(summary: dict, reason: str) -> int:
    """Messages dropped for `reason` (coop.wire.messages.DROP_REASONS) by the run's receivers."""
    return summary["messages_dropped_by_reason"][reason]


@pytest.mark.slow
def test_an_intruder_without_acl_changes_nothing_and_its_forgeries_are_counted(tmp_path):
    """Forged senders on every estimate and sensing key, and far-future steps: dropped at the
    receivers, so the run is the in-process run to the bit."""
    topo = load_topology(RING4)
    opts = _options(0.5)
    port = free_port_block(max(topo.ids) + 1, *PORTS)
    run = f"intruded{os.getpid()}"
    intruder: list[subprocess.Popen] = []
    log = tmp_path / "intruder.log"

    def start(_pids: dict[int, int]) -> None:
        endpoints = [f"tcp/127.0.0.1:{port + i}" for i in (0, *topo.ids)]
        intruder.append(
            subprocess.Popen(
                [
                    sys.executable,
                    str(INTRUDER),
                    "intrude",
                    "--run",
                    run,
                    "--connect",
                    *endpoints,
                    "--ids",
                    *map(str, topo.ids),
                ],
                stdout=subprocess.PIPE,
                stderr=log.open("w"),
                stdin=subprocess.DEVNULL,
                text=True,
                process_group=0,
            )
        )

    try:
        distributed = run_distributed(opts, port=port, run=run, on_started=start)
        proc = intruder[0]
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, log.read_text()[-3000:]
    finally:
        for proc in intruder:
            kill_group(proc)
    sent = json.loads(out)
    inprocess = run_inprocess(build_scenario(opts)).summary
    assert sent["forged"] > 0 and sent["future"] > 0
    assert distributed["state_hash"] == inprocess["state_hash"]
    assert distributed["messages_dropped_nonneighbour"] > 0  # the agents, sender reason
    assert _drops(distributed, "sender") > 0
    assert _drops(distributed, "future") > 0
    assert _drops(inprocess, "sender") == _drops(inprocess, "future") == 0
