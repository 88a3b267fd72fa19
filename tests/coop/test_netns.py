"""A multi-host run across Linux network namespaces (scripts/netns_run.py): the router, the
physics server and each agent in its own namespace on a veth-and-bridge network, so every
message crosses real interfaces and TCP. Lockstep is exact over any network: the state_hash
equals the in-process run's. Needs root and iproute2; skipped otherwise.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "netns_run.py"

pytestmark = pytest.mark.slow


def _netns_usable() -> str | None:
    """None if namespaces can be made here, else why not."""
    if os.geteuid() != 0:
        return "needs root"
    if shutil.which("ip") is None:
        return "needs iproute2 (`ip`)"
    probe = "coopns-probe"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"`ip netns add` fails here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


@pytest.fixture(scope="module")
def netns():
    why = _netns_usable()
    if why:
        pytest.skip(why)
    sys.path.insert(0, str(SCRIPT.parent))
    import netns_run

    yield netns_run
    netns_run.cleanup()
    sys.path.remove(str(SCRIPT.parent))


def test_case2_across_namespaces_equals_the_inprocess_run(netns):
    from coop.run.inprocess import run_inprocess
    from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, build_scenario

    # a leftover of a crashed run is removed before the run starts
    subprocess.run(["ip", "netns", "add", f"{netns.PREFIX}-leftover"], check=True)
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "case2", "--seconds", "2", "--json"],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert netns.leftovers() == ([], []), "namespaces or links left behind"
    assert len(result["layout"]) == 6  # router, server, four agents
    opts = ScenarioOptions(scenario="case2", topology=str(TOPOLOGY_DIR / "ring4.yaml"), seconds=2.0)
    inprocess = run_inprocess(build_scenario(opts)).summary
    distributed = result["summary"]
    assert distributed["steps"] == inprocess["steps"] == 2000
    assert distributed["state_hash"] == inprocess["state_hash"]
    assert set(distributed["command_latency"]) == {f"server<->{i}" for i in (1, 2, 3, 4)}
    assert all(0 < v["p50_ms"] <= v["p99_ms"] for v in distributed["command_latency"].values())


@pytest.mark.skipif(shutil.which("nft") is None, reason="needs nftables (`nft`)")
def test_real_packet_loss_on_a_link_changes_timing_not_the_result(netns):
    """nftables drops 5 % of the packets agent 1's namespace sends; TCP retransmits them (rto_min
    5 ms on every route): the run is slower, its result is the in-process run's, bit for bit."""
    from coop.run.inprocess import run_inprocess
    from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, build_scenario

    proc = subprocess.run(
        [
            sys.executable,
            str(SCRIPT),
            "case2",
            "--seconds",
            "1",
            "--drop",
            "a1=0.05",
            "--rto-min-ms",
            "5",
            "--json",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert netns.leftovers() == ([], [])
    assert result["dropped_packets"]["a1"] > 0
    opts = ScenarioOptions(scenario="case2", topology=str(TOPOLOGY_DIR / "ring4.yaml"), seconds=1.0)
    assert (
        result["summary"]["state_hash"] == run_inprocess(build_scenario(opts)).summary["state_hash"]
    )


def test_wall_clock_mode_across_namespaces_reports_late_commands_and_latency(netns):
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "case2", "--seconds", "0.5", "--realtime", "0.25", "--json"],
        capture_output=True,
        text=True,
        timeout=900,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr
    s = json.loads(proc.stdout)["summary"]
    assert s["steps"] == 500 and s["realtime"] == 0.25 and s["wall_s"] >= 0.5 / 0.25 * 0.98
    assert s["commands_late"] == sum(s["commands_late_by_agent"].values())
    assert set(s["command_latency"]) == {f"server<->{i}" for i in (1, 2, 3, 4)}


def test_setup_failure_leaves_nothing_behind(netns):
    """An address outside the subnet's syntax makes `ip` fail half way: all is removed."""
    with pytest.raises(netns.NetnsError):
        with netns.namespaces({"router": "10.77.0.1", "bad": "not-an-address"}):
            pass
    assert netns.leftovers() == ([], [])
