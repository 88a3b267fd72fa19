"""TLS with mutual authentication (`coop certs`, `--tls DIR`; coop.wire.tls, coop.run.certs).

The certificates are checked with the `cryptography` package's own X.509 verifier (chain,
names, usages); the Zenoh configuration a process gets is read back from zenoh.Config; the
router's ACL keyed on certificate common names grants exactly what the password ACL grants.
The slow tests start real processes: a TLS run of ring4 through `coop run --tls` equals the
in-process run and no process but the router listens; a TLS router with the ACL refuses
clients without a certificate of the run's CA and stops a valid agent certificate publishing
on another agent's key (tests/coop/zenoh_intruder.py probe, as for the password ACL).
"""

from __future__ import annotations

import datetime as dt
import json
import os
import socket
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID
from cryptography.x509.verification import PolicyBuilder, Store
from procs import probe
from typer.testing import CliRunner

from cli import app
from coop.core.errors import ConfigError
from coop.run import routers
from coop.run.certs import make_certs
from coop.run.inprocess import run_inprocess
from coop.run.launcher import ports_needed, run_distributed
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, build_scenario
from coop.scenario.topology import load_topology
from coop.wire import acl, keys, tls
from coop.wire.ports import free_port_block
from coop.wire.zenoh_transport import agent_settings, server_settings, settings_from_options

RUN = "tlst"
RING4 = TOPOLOGY_DIR / "ring4.yaml"
PORTS = (7300, 7400)  # this file's port range
RING4_PROCESSES = {"server", "router", "agent-1", "agent-2", "agent-3", "agent-4", "monitor"}


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    """`coop certs ring4` (the module's CA and certificates)."""
    out = tmp_path_factory.mktemp("tls") / "certs"
    make_certs(tls.processes(load_topology(RING4)), out)
    return out


def _load(path: Path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


def _cn(cert: x509.Certificate) -> str:
    return str(cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value)


# ---- coop certs -----------------------------------------------------------------------------
def test_coop_certs_makes_a_ca_and_a_verified_certificate_per_process(tmp_path):
    out = tmp_path / "certs"
    result = CliRunner().invoke(
        app, ["certs", str(RING4), "--out", str(out), "--host", "robots.lan", "--host", "10.1.2.3"]
    )
    assert result.exit_code == 0, result.output
    names = {p.name for p in out.iterdir()}
    expected = {tls.CA_CERT, tls.CA_KEY} | {
        f for p in RING4_PROCESSES for f in (tls.cert_name(p), tls.key_name(p))
    }
    assert names == expected
    for name in names:
        mode = stat.S_IMODE((out / name).stat().st_mode)
        assert (mode == 0o600) if name.endswith("-key.pem") else not mode & 0o022, (name, mode)
    ca = _load(out / tls.CA_CERT)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    store = Store([ca])
    now = dt.datetime.now(dt.UTC)
    for process in RING4_PROCESSES:
        cert = _load(out / tls.cert_name(process))
        assert _cn(cert) == tls.common_name(process) == f"coop-{process}"
        cert.verify_directly_issued_by(ca)
        key = (out / tls.key_name(process)).read_bytes()
        from cryptography.hazmat.primitives.serialization import load_pem_private_key

        assert load_pem_private_key(key, None).public_key() == cert.public_key()
        usages = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert set(usages) == {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH}
        # The verifier a TLS client and a TLS server would run: chain, validity, names, usage
        for name in ("localhost", "robots.lan"):
            verifier = (
                PolicyBuilder().store(store).time(now).build_server_verifier(x509.DNSName(name))
            )
            verifier.verify(cert, [])
        import ipaddress

        for ip in ("127.0.0.1", "10.1.2.3"):
            verifier = (
                PolicyBuilder()
                .store(store)
                .time(now)
                .build_server_verifier(x509.IPAddress(ipaddress.ip_address(ip)))
            )
            verifier.verify(cert, [])
        PolicyBuilder().store(store).time(now).build_client_verifier().verify(cert, [])
        with pytest.raises(x509.verification.VerificationError):
            PolicyBuilder().store(store).time(now).build_server_verifier(
                x509.DNSName("elsewhere.lan")
            ).verify(cert, [])
    # another CA's certificate does not verify against this one
    other = tmp_path / "other"
    make_certs(["agent-1"], other)
    with pytest.raises(x509.verification.VerificationError):
        PolicyBuilder().store(store).time(now).build_client_verifier().verify(
            _load(other / tls.cert_name("agent-1")), []
        )


def test_coop_certs_refuses_a_non_empty_directory_and_bad_hosts(tmp_path):
    runner = CliRunner()
    out = tmp_path / "certs"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    result = runner.invoke(app, ["certs", str(RING4), "--out", str(out)])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        f"error: --out {out}: not empty (--force overwrites its certificates)"
    ]
    assert {p.name for p in out.iterdir()} == {"notes.txt"}
    result = runner.invoke(app, ["certs", str(RING4), "--out", str(out), "--force"])
    assert result.exit_code == 0, result.output
    assert (out / tls.cert_name("agent-4")).is_file() and (out / "notes.txt").is_file()
    result = runner.invoke(
        app, ["certs", str(RING4), "--out", str(tmp_path / "x"), "--host", "a b"]
    )
    assert result.exit_code == 2 and "--host 'a b'" in result.output
    assert not (tmp_path / "x").exists()


# ---- the Zenoh configuration of a process -----------------------------------------------------
def test_a_tls_process_is_a_client_of_the_router_with_its_own_certificate(certs):
    files = tls.tls_files(certs, tls.agent_process(2))
    settings = settings_from_options(
        agent_settings(2, (1, 3)), ["tcp/10.0.0.1:7447"], None, None, tls=files
    )
    assert (settings.mode, settings.listen, settings.connect) == (
        "client",
        (),
        ("tls/10.0.0.1:7447",),
    )
    config = settings.to_config()
    link = json.loads(config.get_json("transport/link"))
    assert link["protocols"] == ["tls"]
    assert link["tls"]["root_ca_certificate"] == str((certs / tls.CA_CERT).resolve())
    for side in ("listen", "connect"):
        assert link["tls"][f"{side}_certificate"] == str((certs / "agent-2.pem").resolve())
        assert link["tls"][f"{side}_private_key"] == str((certs / "agent-2-key.pem").resolve())
    assert link["tls"]["enable_mtls"] is True and link["tls"]["verify_name_on_connect"] is True
    assert json.loads(config.get_json("mode")) == "client"
    assert json.loads(config.get_json("connect/endpoints")) == ["tls/10.0.0.1:7447"]


def test_tls_refuses_listening_peers_and_other_protocols(certs, monkeypatch):
    files = tls.tls_files(certs, tls.SERVER)
    role = server_settings(7650)
    with pytest.raises(ConfigError, match="accepts no links"):
        settings_from_options(role, ["tls/127.0.0.1:7447"], ["tls/0.0.0.0:7460"], None, tls=files)
    with pytest.raises(ConfigError, match="valid with --tls: client"):
        settings_from_options(role, ["tls/127.0.0.1:7447"], None, None, "peer", tls=files)
    with pytest.raises(ConfigError, match="needs --connect ROUTER"):
        settings_from_options(role, None, None, None, tls=files)
    with pytest.raises(ConfigError, match="'udp/127.0.0.1:7447' is not tcp"):
        settings_from_options(role, ["udp/127.0.0.1:7447"], None, None, tls=files)
    # the password path's variables would make Zenoh refuse the link: they are not used
    monkeypatch.setenv("COOP_ZENOH_USER", "server")
    monkeypatch.setenv("COOP_ZENOH_PASSWORD", "pw")
    settings = settings_from_options(role, ["tls/127.0.0.1:7447"], None, None, tls=files)
    assert settings.user is None and settings.password is None
    settings.to_config()


def test_the_tls_acl_keys_the_password_acls_rules_on_certificate_common_names(certs):
    topo = load_topology(RING4)
    files = tls.tls_files(certs, tls.ROUTER)
    config = acl.tls_router_config(topo, RUN, files, ["tcp/0.0.0.0:7447"])
    assert config["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert config["transport"] == {"link": files.link()}
    control = config["access_control"]
    by_password = acl.access_control(topo, RUN)
    assert control["rules"] == by_password["rules"]
    assert control["policies"] == by_password["policies"]
    assert control["default_permission"] == "deny"
    names = {s["id"]: s["cert_common_names"] for s in control["subjects"]}
    assert all(set(s) == {"id", "cert_common_names"} for s in control["subjects"])
    assert names == {
        acl.SERVER_USER: ["coop-server"],
        **{acl.agent_user(i): [f"coop-agent-{i}"] for i in topo.ids},
        acl.MONITOR_USER: ["coop-monitor"],
    }
    # every common name the ACL names is one `coop certs` makes (and the router has none)
    made = {_cn(_load(certs / tls.cert_name(p))) for p in tls.processes(topo)}
    assert set(acl.common_names(topo)) == made - {"coop-router"}
    # agent 2's subject may put on its own keys only
    policy = next(p for p in control["policies"] if p["subjects"] == [acl.agent_user(2)])
    puts = {
        k
        for r in control["rules"]
        if r["id"] in policy["rules"] and "put" in r["messages"] and r["flows"] == ["ingress"]
        for k in r["key_exprs"]
    }
    assert keys.step_key(RUN, 2) in puts and keys.step_key(RUN, 1) not in puts


# ---- bad input: one line, exit 2, before anything is made --------------------------------------
def test_tls_options_with_missing_files_fail_in_one_line_before_a_run_directory(tmp_path, certs):
    runner = CliRunner()
    out = tmp_path / "run"
    missing = tmp_path / "nowhere"
    result = runner.invoke(app, ["run", "case2", "--tls", str(missing), "--out", str(out)])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        f"error: --tls {missing}: no such directory (make one with `coop certs`)"
    ]
    partial = tmp_path / "partial"
    partial.mkdir()
    for f in certs.iterdir():
        if f.name != "agent-3-key.pem":
            (partial / f.name).write_bytes(f.read_bytes())
    result = runner.invoke(app, ["run", "case2", "--tls", str(partial), "--out", str(out)])
    assert result.exit_code == 2
    assert result.output.strip().splitlines() == [
        f"error: --tls {partial}: no agent-3-key.pem for the agent-3 (make them with `coop certs`)"
    ]
    assert not out.exists()
    for argv, message in (
        (
            ["agent", "--id", "3", "case2", "--tls", str(partial), "--connect", "tls/h:1"],
            "agent-3-key",
        ),
        (["server", "case2", "--tls", str(certs), "--no-record"], "needs --connect ROUTER"),
        (
            [
                "agent",
                "--id",
                "1",
                "case2",
                "--tls",
                str(certs),
                "--connect",
                "tls/h:1",
                "--listen",
                "tls/h:2",
            ],
            "accepts no links",
        ),
        (["router", "--tls", str(partial.parent / "none")], "no such directory"),
        (
            ["router", "--tls", str(certs), "--acl-from", str(RING4), "--credentials", "c"],
            "password path",
        ),
        (["health", "--tls", str(missing)], "no such directory"),
    ):
        result = runner.invoke(app, argv)
        assert result.exit_code == 2, (argv, result.output)
        assert len(result.output.strip().splitlines()) == 1 and message in result.output, argv


def test_the_tls_router_prints_its_config_with_certificate_subjects(certs):
    result = CliRunner().invoke(
        app, ["router", "--tls", str(certs), "--acl-from", str(RING4), "--run", RUN, "--print-acl"]
    )
    assert result.exit_code == 0, result.output
    config = json.loads(result.stdout)
    assert config["listen"]["endpoints"] == ["tls/0.0.0.0:7447"]
    assert "auth" not in config["transport"]  # no password anywhere
    assert config["transport"]["link"]["tls"]["enable_mtls"] is True
    assert {s["cert_common_names"][0] for s in config["access_control"]["subjects"]} == {
        "coop-server",
        "coop-agent-1",
        "coop-agent-2",
        "coop-agent-3",
        "coop-agent-4",
        "coop-monitor",
    }


# ---- real processes -----------------------------------------------------------------------------
def _listening_inodes() -> dict[int, int]:
    """{socket inode: local port} of every TCP socket in LISTEN state on this host."""
    found = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            fields = line.split()
            if fields[3] == "0A":  # TCP_LISTEN
                found[int(fields[9])] = int(fields[1].rsplit(":", 1)[1], 16)
    return found


def _socket_inodes(pid: int) -> set[int]:
    inodes = set()
    fd_dir = Path(f"/proc/{pid}/fd")
    for fd in fd_dir.iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(int(target[8:-1]))
    return inodes


@pytest.mark.slow
def test_a_tls_run_of_ring4_is_the_inprocess_run_and_only_the_router_listens(certs):
    topo = load_topology(RING4)
    opts = ScenarioOptions(scenario="case2", topology=str(RING4), seconds=0.5)
    block = free_port_block(ports_needed(topo), *PORTS)
    port = int(block)
    children: dict[str, int] = {}
    looked: dict[str, object] = {}

    def look(_k: int, _n: int) -> None:
        """At the server's first progress report every session is open: who listens?"""
        if looked:
            return
        listening = _listening_inodes()
        looked["router_port"] = [i for i, p in listening.items() if p == port]
        looked["listeners"] = {
            name: sorted(listening[i] for i in _socket_inodes(pid) if i in listening)
            for name, pid in children.items()
        }
        refused = {}
        for i in topo.ids:  # agent i's listen port in the embedded layout
            with socket.socket() as s:
                refused[i] = s.connect_ex(("127.0.0.1", port + i)) != 0
        looked["refused"] = refused

    summary = run_distributed(
        opts, port=block, run=RUN, tls_dir=certs, progress=look, on_children=children.update
    )
    block.release()
    inprocess = run_inprocess(build_scenario(opts)).summary
    assert summary["steps"] == inprocess["steps"] == 500
    assert summary["state_hash"] == inprocess["state_hash"]
    assert set(children) == {"server", "router", *(f"agent {i}" for i in topo.ids)}
    assert looked["router_port"], "the router's TLS listener was not found (the check is blind)"
    # the router listens on the run's port (the positive control), no other process anywhere
    assert looked["listeners"] == {name: [] for name in children} | {"router": [port]}
    assert looked["refused"] == {i: True for i in topo.ids}


@pytest.fixture(scope="module")
def tls_router(certs):
    """`coop router --tls certs --acl-from ring4` on loopback (coop.run.routers.tls_router:
    RunFailed if it does not listen): its endpoint."""
    with (
        free_port_block(1, *PORTS) as port,
        routers.tls_router(certs, str(RING4), RUN, int(port)),
    ):
        yield f"tls/127.0.0.1:{port}"


@pytest.mark.slow
def test_the_tls_router_refuses_strangers_and_stops_a_valid_agent_forging(
    certs, tls_router, tmp_path
):
    other = tmp_path / "other-ca"
    make_certs([tls.agent_process(1)], other)  # same names, another CA
    got = probe(RUN, tls_router, "--tls", str(certs), "--other-ca", str(other), timeout=180)
    # agent 2 (a valid certificate) publishing on agent 1's estimate key and as the server:
    # only agent 1's own message arrives, while agent 2's own key works (the marker)
    assert got["a4_e1"] == ["legit"]
    assert got["a1_s1"] == ["sensing"]
    assert got["a3_e2"] == ["marker"]
    assert got["forger_matched"] is False
    # agent 3 subscribing to a non-neighbour's estimate and to another agent's sensing
    assert got["a3_e1"] == [] and got["a3_s1"] == []
    assert got["a3_e4"] == ["after"]
    assert got["refused"] == {"other_ca": True, "no_certificate": True, "plain_tcp": True}


@pytest.mark.slow
def test_coop_health_over_tls_with_the_monitors_certificate(certs, tls_router):
    def health(*extra: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "cli", "health", "--connect", tls_router, *extra],
            capture_output=True,
            text=True,
            timeout=60,
        )

    ok = health("--tls", str(certs))
    assert ok.returncode == 0, ok.stderr
    plain = health("--timeout", "1")  # no certificate: the router does not answer
    assert plain.returncode == 1 and "unhealthy" in plain.stderr
