"""A multi-host run on one Linux machine: the Zenoh router, the physics server and every agent
each in its own network namespace, joined by veth links to one bridge, so that every message
crosses real interfaces and real TCP (not loopback).

    sudo python scripts/netns_run.py case2 --seconds 2 [--topology T] [--ping 1000] [--json]

Layout (all inside namespaces this script creates; nothing leaves the machine):
    bridge  coopns-br   in the root namespace, no address
    router  coopns-router   10.77.0.1/24   `coop router --listen tcp/10.77.0.1:7447`
    server  coopns-server   10.77.0.2/24   `coop server ... --connect tcp/10.77.0.1:7447`
    agent i coopns-a<i>     10.77.0.(10+i)/24 `coop agent --id i ... --connect tcp/10.77.0.1:7447`

`--ping N` measures, after the run, the round-trip time of N small Zenoh messages from agent
1's namespace to agent 2's and back through the router (two veth hops each way) and prints
p50/p99 [ms]. Needs root and iproute2. Every namespace and link is removed on every outcome,
and leftovers of an earlier crashed run (same name prefix) are removed first.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PREFIX = "coopns"  # every namespace and link of this script starts with it
BRIDGE = f"{PREFIX}-br"
SUBNET_PREFIX = "10.77.0"  # private, on our own bridge only
PREFIX_LEN = 24
ROUTER_PORT = 7447
HEALTH_WAIT = 30.0  # [s] for the router to answer before giving up
RUN_TIMEOUT = 600.0  # [s] for the whole run
PING_KEY = "coopns/ping"
PONG_KEY = "coopns/pong"


class NetnsError(RuntimeError):
    """The namespaces could not be set up, or the run failed."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {proc.stderr.strip()}")
    return proc


def leftovers(prefix: str = PREFIX) -> tuple[list[str], list[str]]:
    """(namespaces, root-namespace links) whose names start with `prefix`."""
    names = [line.split()[0] for line in _ip("netns", "list").stdout.splitlines() if line]
    links = [
        line.split(":")[1].strip().split("@")[0]
        for line in _ip("-o", "link", "show").stdout.splitlines()
    ]
    return (
        [n for n in names if n.startswith(prefix)],
        [link for link in links if link.startswith(prefix)],
    )


def cleanup(prefix: str = PREFIX) -> None:
    """Remove every namespace and link named with `prefix` (deleting a namespace deletes its
    veth ends, and so their peers on the bridge)."""
    namespaces, links = leftovers(prefix)
    for ns in namespaces:
        for pid in _ip("netns", "pids", ns, check=False).stdout.split():
            try:
                os.kill(int(pid), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
        _ip("netns", "del", ns, check=False)
    for link in leftovers(prefix)[1]:
        _ip("link", "del", link, check=False)


def nodes(agent_ids: list[int]) -> dict[str, str]:
    """name -> address of every namespace of a run."""
    out = {"router": f"{SUBNET_PREFIX}.1", "server": f"{SUBNET_PREFIX}.2"}
    for i in agent_ids:
        out[f"a{i}"] = f"{SUBNET_PREFIX}.{10 + i}"
    return out


def drop_rules(probability: float) -> str:
    """An nftables ruleset that drops each packet leaving eth0 with `probability` (netem is not
    in this kernel); it lives in the namespace and goes with it."""
    per_mille = round(probability * 1000)
    return (
        "table inet cooploss {\n  chain out {\n"
        "    type filter hook output priority 0; policy accept;\n"
        f'    oifname "eth0" numgen random mod 1000 < {per_mille} counter drop\n  }}\n}}\n'
    )


def dropped_packets(name: str) -> int:
    """Packets the drop rule of namespace `name` has dropped so far."""
    out = subprocess.run(
        ["ip", "netns", "exec", f"{PREFIX}-{name}", "nft", "list", "table", "inet", "cooploss"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return int(out.split("counter packets", 1)[1].split()[0])


def setup(
    layout: dict[str, str], rto_min_ms: float | None = None, drop: dict[str, float] | None = None
) -> None:
    _ip("link", "add", BRIDGE, "type", "bridge")
    _ip("link", "set", BRIDGE, "up")
    for name, addr in layout.items():
        ns, host_end = f"{PREFIX}-{name}", f"{PREFIX}v{name}"[:15]  # IFNAMSIZ
        _ip("netns", "add", ns)
        _ip("link", "add", host_end, "type", "veth", "peer", "name", "eth0", "netns", ns)
        _ip("link", "set", host_end, "master", BRIDGE)
        _ip("link", "set", host_end, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", ns, "addr", "add", f"{addr}/{PREFIX_LEN}", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        if (drop or {}).get(name):
            subprocess.run(
                ["ip", "netns", "exec", ns, "nft", "-f", "-"],
                check=True,
                text=True,
                input=drop_rules(drop[name]),
                capture_output=True,
            )
        if rto_min_ms is not None:
            _ip(
                "-n",
                ns,
                "route",
                "change",
                f"{SUBNET_PREFIX}.0/{PREFIX_LEN}",
                "dev",
                "eth0",
                "proto",
                "kernel",
                "scope",
                "link",
                "src",
                addr,
                "rto_min",
                f"{rto_min_ms}ms",
            )


class Processes:
    """Children started in namespaces, each in its own process group, all killed on close."""

    def __init__(self, logdir: Path):
        self.logdir = logdir
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, ns: str, argv: list[str], stdout=None) -> subprocess.Popen:
        log = (self.logdir / f"{name}.log").open("w")
        proc = subprocess.Popen(
            ["ip", "netns", "exec", f"{PREFIX}-{ns}", *argv],
            cwd=ROOT,
            stdout=stdout or log,
            stderr=log if stdout else subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            text=True,
        )
        self.procs[name] = proc
        return proc

    def logs(self) -> str:
        parts = []
        for name in self.procs:
            text = (self.logdir / f"{name}.log").read_text(errors="replace").strip()
            if text:
                parts.append(f"--- {name} ---\n" + "\n".join(text.splitlines()[-20:]))
        return "\n".join(parts)

    def close(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGKILL):
            for proc in self.procs.values():
                if proc.poll() is None:
                    try:
                        os.killpg(proc.pid, sig)
                    except ProcessLookupError:
                        pass
            t_end = time.monotonic() + 3.0
            for proc in self.procs.values():
                try:
                    proc.wait(max(0.0, t_end - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass


@contextmanager
def namespaces(
    layout: dict[str, str], rto_min_ms: float | None = None, drop: dict[str, float] | None = None
):
    cleanup()
    try:
        setup(layout, rto_min_ms, drop)
        yield
    finally:
        cleanup()


def _cli() -> list[str]:
    return [sys.executable, "-m", "cli"]


def _wait_router(procs: Processes, router: str) -> None:
    t_end = time.monotonic() + HEALTH_WAIT
    while True:
        proc = subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                f"{PREFIX}-server",
                *_cli(),
                "health",
                "--connect",
                router,
                "--timeout",
                "1",
            ],
            cwd=ROOT,
            capture_output=True,
            text=True,
        )
        if proc.returncode == 0:
            return
        if time.monotonic() > t_end or procs.procs["router"].poll() is not None:
            raise NetnsError(
                f"the router did not answer at {router}: {proc.stderr.strip()}\n" + procs.logs()
            )


def run(
    scenario: str,
    seconds: float,
    topology: str | None,
    ping: int = 0,
    rto_min_ms: float | None = None,
    realtime: float = 0.0,
    drop: dict[str, float] | None = None,
) -> dict:
    """Run `scenario` across namespaces; return {"summary": ..., "ping_ms": {...} | None}.
    `realtime` > 0 paces the server to wall-clock time (coop server --realtime); `drop`
    {namespace name (router, server, a<i>): probability} drops that share of the packets it
    sends (nftables)."""
    for name, prob in (drop or {}).items():
        if not 0 <= prob <= 1:
            raise NetnsError(f"--drop {name}={prob}: the probability must be in [0, 1]")
    if drop and shutil.which("nft") is None:
        raise NetnsError("--drop needs nftables (`nft`): apt-get install nftables")
    from coop.scenario.scenarios import TOPOLOGY_DIR
    from coop.scenario.topology import load_topology

    topo_path = Path(topology) if topology else TOPOLOGY_DIR / "ring4.yaml"
    ids = list(load_topology(topo_path).ids)
    layout = nodes(ids)
    unknown = sorted(set(drop or {}) - set(layout))
    if unknown:
        raise NetnsError(f"--drop: no node {', '.join(unknown)} (nodes: {', '.join(layout)})")
    router = f"tcp/{layout['router']}:{ROUTER_PORT}"
    common = [
        scenario,
        "--seconds",
        str(seconds),
        "--topology",
        str(topo_path.resolve()),
        "--run",
        f"netns{os.getpid()}",
        "--connect",
        router,
    ]
    logdir = Path(tempfile.mkdtemp(prefix="coop-netns-"))
    with namespaces(layout, rto_min_ms, drop):
        procs = Processes(logdir)
        try:
            procs.start("router", "router", _cli() + ["router", "--listen", router])
            _wait_router(procs, router)
            server = procs.start(
                "server",
                "server",
                _cli() + ["server", *common, "--json", "--no-record", "--realtime", str(realtime)],
                stdout=subprocess.PIPE,
            )
            for i in ids:
                procs.start(f"agent{i}", f"a{i}", _cli() + ["agent", "--id", str(i), *common])
            try:
                out, _ = server.communicate(timeout=RUN_TIMEOUT)
            except subprocess.TimeoutExpired:
                raise NetnsError(f"the run took over {RUN_TIMEOUT:g} s\n" + procs.logs()) from None
            if server.returncode != 0:
                raise NetnsError(f"the server exited {server.returncode}\n" + procs.logs())
            summary = json.loads(out.strip().splitlines()[-1])
            dropped = {name: dropped_packets(name) for name in drop or {}}
            rtt = _ping(procs, router, ids[0], ids[1], ping) if ping else None
            return {
                "summary": summary,
                "ping_ms": rtt,
                "layout": layout,
                "dropped_packets": dropped,
            }
        finally:
            procs.close()
            shutil.rmtree(logdir, ignore_errors=True)


def _ping(procs: Processes, router: str, a: int, b: int, count: int) -> dict:
    me = [sys.executable, str(Path(__file__).resolve())]
    pong = procs.start("pong", f"a{b}", me + ["_pong", "--connect", router])
    pinger = procs.start(
        "ping",
        f"a{a}",
        me + ["_ping", "--connect", router, "--count", str(count)],
        stdout=subprocess.PIPE,
    )
    out, _ = pinger.communicate(timeout=120)
    if pinger.returncode != 0:
        raise NetnsError("ping-pong failed\n" + procs.logs())
    pong.terminate()
    return json.loads(out.strip().splitlines()[-1])


# ---- the ping-pong pair (run inside a namespace) ------------------------------------------------
def _session(connect: str):
    from coop.wire.zenoh_transport import ZenohSettings, ZenohTransport

    return ZenohTransport(ZenohSettings(mode="client", connect=(connect,)))


def _pong_main(connect: str) -> None:
    transport = _session(connect)
    inbox = transport.subscribe(PING_KEY)
    transport.declare_alive(f"{PONG_KEY}/@/alive")
    while True:
        transport.wait(1.0)
        for payload in inbox.drain():
            transport.publish(PONG_KEY, payload)


def _ping_main(connect: str, count: int, warmup: int = 50) -> None:
    import numpy as np

    transport = _session(connect)
    inbox = transport.subscribe(PONG_KEY)
    t_end = time.monotonic() + 30.0
    while not transport.matched(PING_KEY):  # the pong's subscription has reached us
        if time.monotonic() > t_end:
            raise SystemExit("no pong subscriber")
        time.sleep(0.01)
    rtts = []
    for n in range(count + warmup):
        payload = n.to_bytes(8, "little") + bytes(56)  # 64 B
        t0 = time.perf_counter()
        transport.publish(PING_KEY, payload)
        got = False
        while not got:
            if not transport.wait(5.0):
                raise SystemExit(f"no pong for ping {n}")
            got = any(p[:8] == payload[:8] for p in inbox.drain())
        if n >= warmup:
            rtts.append((time.perf_counter() - t0) * 1e3)
    r = np.array(rtts)
    print(
        json.dumps(
            {
                "count": count,
                "p50": float(np.percentile(r, 50)),
                "p99": float(np.percentile(r, 99)),
                "max": float(r.max()),
            }
        ),
        flush=True,
    )
    transport.close()


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] in ("_ping", "_pong"):
        p = argparse.ArgumentParser()
        p.add_argument("role")
        p.add_argument("--connect", required=True)
        p.add_argument("--count", type=int, default=1000)
        a = p.parse_args(argv)
        if a.role == "_pong":
            _pong_main(a.connect)
        else:
            _ping_main(a.connect, a.count)
        return 0
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scenario", nargs="?", default="case2")
    p.add_argument("--seconds", type=float, default=2.0, help="simulated time [s]")
    p.add_argument("--topology", help="topology YAML (default topologies/ring4.yaml)")
    p.add_argument(
        "--ping",
        type=int,
        default=0,
        metavar="N",
        help="then measure N Zenoh round trips agent 1 -> router -> agent 2 -> back",
    )
    p.add_argument("--rto-min-ms", type=float, help="TCP rto_min on every namespace's route")
    p.add_argument(
        "--realtime",
        type=float,
        default=0.0,
        metavar="RATE",
        help="pace the server to wall-clock time at RATE (1: real time; 0: lockstep)",
    )
    p.add_argument(
        "--drop",
        action="append",
        default=[],
        metavar="NODE=P",
        help="drop the share P of the packets NODE sends (router, server, a<i>; "
        "nftables random drop; repeatable)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--cleanup", action="store_true", help="only remove leftovers and exit")
    a = p.parse_args(argv)
    if os.geteuid() != 0 or shutil.which("ip") is None:
        print("error: needs root and iproute2 (`ip`)", file=sys.stderr)
        return 2
    if a.cleanup:
        cleanup()
        return 0
    try:
        drop = {}
        for item in a.drop:
            name, _, prob = item.partition("=")
            try:
                drop[name] = float(prob)
            except ValueError:
                raise NetnsError(f"--drop '{item}': expected NODE=PROBABILITY") from None
        result = run(a.scenario, a.seconds, a.topology, a.ping, a.rto_min_ms, a.realtime, drop)
    except NetnsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if a.json:
        print(json.dumps(result))
    else:
        s = result["summary"]
        print(
            f"{s['scenario']}: {s['steps']} steps over {len(result['layout'])} namespaces, "
            f"{s['steps_per_s']:.0f} steps/s, state_hash {s['state_hash']}"
        )
        for link, lat in s.get("command_latency", {}).items():
            print(
                f"{link}: Sensing(k) -> Command(k) p50 {lat['p50_ms']:.2f} ms, "
                f"p99 {lat['p99_ms']:.2f} ms"
            )
        if s.get("realtime"):
            print(
                f"wall-clock mode at rate {s['realtime']:g}: {s['commands_late']} late "
                "commands (previous torque kept)"
            )
        for name, n in result["dropped_packets"].items():
            print(f"{name}: {n} packets dropped by nftables")
        if result["ping_ms"]:
            r = result["ping_ms"]
            print(
                f"zenoh round trip agent->router->agent ({r['count']} x 64 B): "
                f"p50 {r['p50']:.3f} ms, p99 {r['p99']:.3f} ms, max {r['max']:.3f} ms"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
