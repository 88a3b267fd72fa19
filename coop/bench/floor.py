"""The wire's floor: what the messages and the Zenoh transport cost with no compute at all.

- codec_costs(): encode and decode of each message type of the lockstep, with the array sizes
  of a ring of N UR5s on bases (case 2), in one process [us per call, medians of rounds].
- zenoh_floor(): 1 server + N agent processes in the embedded loopback layout, exchanging
  payloads of the real message sizes of a ring topology through ZenohTransport: per step the
  server publishes each agent's Sensing, each agent waits for it and for its two neighbours'
  estimates of the step before, publishes, and the server waits for every Command. Nothing is
  encoded, decoded or computed in the loop: steps/s is the most a distributed run can reach
  with this transport and profile. Per process CPU time per step too (CPU time, not wall time:
  what the machine's other load takes does not count).

The processes are started with subprocess (`python -m coop.bench.floor server|agent ...`,
fork + exec: this process opens no Zenoh session) in one process group, killed at the end
whatever happens. Readiness, never sleeps: each agent announces itself on a hello key until it
has heard every neighbour's hello (then their estimates reach each other: a subscription is
declared before the hello subscription on the same link), then says Ready; the server starts
when every agent is Ready and its Sensing reaches every agent; the caller waits for the
processes to exit.

DESIGNS, measured side by side (`coop bench`): how an agent publishes, one Command per step
that the server and the neighbours both read (the protocol's: keys.step_key) or an Estimate
for the neighbours and a Command for the server (the protocol before schema 7); and how a
process receives the lockstep keys, Zenoh FIFO channels its loop waits on one at a time (the
transport's lockstep subscriptions) or zenoh-python's callbacks, each on a Python thread of its
own, signalling the loop (the transport's control-plane subscriptions).
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import timeit
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

from coop.core.errors import CoopError, LockstepTimeout
from coop.model.regressor import parameter_count
from coop.wire import keys
from coop.wire.messages import SERVER_ID, Command, Control, Estimate, Ready, Sensing, _Message
from coop.wire.ports import free_port_block
from coop.wire.zenoh_transport import (
    ZenohProfile,
    ZenohTransport,
    agent_settings,
    profile_named,
    server_settings,
)

# The array sizes of case 2's messages for a ring of UR5s on X-Y bases
DOF = 8  # joints of ur5_base (2 prismatic + 6) = nq = nv
POSE = 6  # a wrench, an internal wrench, a pose error
TASK = 6  # rows of J_sigma (the object's pose)
WARMUP_STEPS = 200  # lockstep steps before the timed window
HANDSHAKE_PERIOD = 0.05  # [s] hello and Ready are re-sent this often until the run starts
STEP_TIMEOUT = 10.0  # [s] longest wait for one step's messages before a process gives up


def ring_neighbours(agent_id: int, n: int) -> tuple[int, ...]:
    """Agent `agent_id`'s neighbours in a ring of agents 1..n."""
    return tuple(sorted({(agent_id - 2) % n + 1, agent_id % n + 1} - {agent_id}))


def lockstep_messages(n_agents: int) -> dict[str, _Message]:
    """One message of each lockstep type with case 2's sizes for a ring of `n_agents`."""
    degree = len(ring_neighbours(1, n_agents))
    x = np.zeros(POSE * n_agents)
    return {
        "sensing": Sensing(
            sender=SERVER_ID,
            step=10**6,
            q=np.zeros(DOF),
            q_dot=np.zeros(DOF),
            wrench=np.zeros(POSE),
        ),
        "estimate": Estimate(
            sender=1, step=10**6, x_hat=x, zeta_hat=np.zeros(TASK), zeta_hat_dot=np.zeros(TASK)
        ),
        "command": Command(
            sender=1,
            step=10**6,
            tau=np.zeros(DOF),
            x_hat=x,
            zeta_hat=np.zeros(TASK),
            h_int_hat=np.zeros(POSE),
            u_f=np.zeros(POSE),
            pi_hat=np.zeros(parameter_count(DOF)),
            q_hat=np.zeros(DOF),
            next_x_hat=x,
            next_zeta_hat=np.zeros(TASK),
            next_zeta_hat_dot=np.zeros(TASK),
            kappa=1.5,
            s_norm=0.5,
            estimate_step=np.full(degree, 10.0**6),
            estimate_dropped=np.zeros(degree),
        ),
    }


# ---- the codec ---------------------------------------------------------------------------------
def codec_costs(n_agents: int = 4, rounds: int = 21, calls: int = 1000) -> dict[str, Any]:
    """Encode and decode of each lockstep message type [us per call]: the median over `rounds`
    of the mean over `calls`, CPU time of this process; the payload sizes [bytes]; and the
    codec time of one agent's step (decode its Sensing and 2 Estimates, encode its Estimate
    and Command) and the server's share per agent (encode a Sensing, decode a Command)."""
    out: dict[str, Any] = {"n_agents": n_agents, "rounds": rounds, "calls": calls}
    for name, msg in lockstep_messages(n_agents).items():
        payload = msg.encode()
        cls = type(msg)
        enc, dec = [], []
        for _ in range(rounds):
            enc.append(timeit.timeit(msg.encode, number=calls, timer=time.process_time))
            decode = partial(cls.decode, payload)
            dec.append(timeit.timeit(decode, number=calls, timer=time.process_time))
        out[name] = {
            "bytes": len(payload),
            "encode_us": statistics.median(enc) / calls * 1e6,
            "decode_us": statistics.median(dec) / calls * 1e6,
        }
    s, c = out["sensing"], out["command"]
    degree = len(ring_neighbours(1, n_agents))
    out["agent_step_us"] = s["decode_us"] + degree * c["decode_us"] + c["encode_us"]
    out["server_per_agent_us"] = s["encode_us"] + c["decode_us"]
    return out


# ---- the Zenoh floor: the caller ---------------------------------------------------------------
@dataclass(frozen=True)
class Design:
    """How the floor's processes exchange the lockstep (module docstring)."""

    name: str
    channels: bool  # FIFO channels waited on (else callbacks on Python threads)
    one_put: bool  # one Command per agent step for all readers (else an Estimate and a Command)


DESIGNS = {
    d.name: d
    for d in (
        Design("channels, 1 put", channels=True, one_put=True),  # the protocol's
        Design("channels, 2 puts", channels=True, one_put=False),
        Design("callbacks, 1 put", channels=False, one_put=True),
        Design("callbacks, 2 puts", channels=False, one_put=False),  # before schema 7
    )
}
PROTOCOL_DESIGN = "channels, 1 put"


def _estimate_key(run: str, agent_id: int) -> str:
    """The 2-put designs' second key: an agent's Estimate for its neighbours alone."""
    return f"{keys.step_key(run, agent_id)}/estimate"


def zenoh_floor(
    n_agents: int = 4,
    profile: str | ZenohProfile = "tuned",
    seconds: float = 3.0,
    *,
    design: str = PROTOCOL_DESIGN,
    port: int | None = None,
    timeout: float = 60.0,
    on_started: Callable[[dict[str, int]], None] | None = None,
) -> dict[str, Any]:
    """Run the floor (module docstring) for `seconds` after WARMUP_STEPS and return steps/s,
    the steps timed, the server's CPU time per step [us], the agents' (median, max) and the
    1-minute load average before and after. `profile`: a PROFILES name or a ZenohProfile;
    `design`: a DESIGNS name.
    on_started({"server": pid, "agent <i>": pid, ...}) is called once the processes exist.
    Raises CoopError if a process fails or the run does not end within `timeout` [s]."""
    chosen = profile_named(profile) if isinstance(profile, str) else profile
    if design not in DESIGNS:
        raise CoopError(f"floor design '{design}' (valid: {', '.join(DESIGNS)})")
    block = None
    if port is None:
        port = block = free_port_block(n_agents + 1)  # its locks held until the end
    run = f"floor{os.getpid()}x{secrets.token_hex(3)}"
    common = [
        "--agents", str(n_agents),
        "--run", run,
        "--port", str(port),
        "--profile-json", json.dumps(asdict(chosen)),
        "--design", design,
    ]  # fmt: skip
    logdir = Path(tempfile.mkdtemp(prefix="coop-floor-"))
    children: list[tuple[str, subprocess.Popen[bytes], Path]] = []
    load_before = os.getloadavg()
    try:
        for name, argv in [("server", ["server", "--seconds", str(seconds)])] + [
            (f"agent {i}", ["agent", "--id", str(i)]) for i in range(1, n_agents + 1)
        ]:
            log = logdir / f"{name.replace(' ', '')}.jsonl"
            with log.open("wb") as out:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "coop.bench.floor", *argv, *common],
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    process_group=children[0][1].pid if children else 0,
                )
            children.append((name, proc, log))
        if on_started is not None:
            on_started({name: proc.pid for name, proc, _ in children})
        t_end = time.monotonic() + timeout
        for name, proc, log in children:
            try:
                proc.wait(max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                raise LockstepTimeout(
                    f"Zenoh floor: {name} did not finish within {timeout:g} s\n{_tail(log)}"
                ) from None
            if proc.returncode != 0:
                raise CoopError(f"Zenoh floor: {name} exited with {proc.returncode}\n{_tail(log)}")
        reports = [_report(log) for _, _, log in children]
    finally:
        _kill_group(children)
        shutil.rmtree(logdir, ignore_errors=True)  # a failure's tail is in its error
        if block is not None:
            block.release()
    server, agents = reports[0], reports[1:]
    agent_cpu = [a["cpu_s"] / a["steps"] * 1e6 for a in agents]
    return {
        "profile": chosen.name,
        "design": design,
        "port": int(port),
        "n_agents": n_agents,
        "seconds": server["wall_s"],
        "steps": server["steps"],
        "steps_per_s": server["steps"] / server["wall_s"],
        "server_cpu_us_per_step": server["cpu_s"] / server["steps"] * 1e6,
        "agent_cpu_us_per_step_median": statistics.median(agent_cpu),
        "agent_cpu_us_per_step_max": max(agent_cpu),
        "payload_bytes": server["payload_bytes"],
        "load_average_1min": [load_before[0], os.getloadavg()[0]],
    }


def _report(log: Path) -> dict[str, Any]:
    for line in reversed(log.read_text(errors="replace").splitlines()):
        if line.startswith("{"):
            report: dict[str, Any] = json.loads(line)
            return report
    raise CoopError(f"Zenoh floor: no report in {log}\n{_tail(log)}")


def _tail(log: Path, lines: int = 20) -> str:
    try:
        return "\n".join(log.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return ""


def _kill_group(children: list[tuple[str, subprocess.Popen[bytes], Path]]) -> None:
    if not children:
        return
    pgid = children[0][1].pid
    for sig in (signal.SIGTERM, signal.SIGKILL):
        if all(proc.poll() is not None for _, proc, _ in children):
            return
        try:
            os.killpg(pgid, sig)
        except ProcessLookupError:
            return
        for _, proc, _ in children:
            try:
                proc.wait(2.0)
            except subprocess.TimeoutExpired:
                pass


# ---- the Zenoh floor: the processes ------------------------------------------------------------
# The end of the run is a Control "finish" on each agent's sensing key: a payload of another
# length than a Sensing's.


class _Receiver:
    """The payloads of the data keys, in the design's way: FIFO channels (waited on one at a
    time) or callbacks signalling the loop."""

    def __init__(self, transport: ZenohTransport, data_keys: list[str], channels: bool):
        self.transport = transport
        self.channels = channels
        self._inboxes = [transport.subscribe(k, lockstep=channels) for k in data_keys]
        self.received: list[list[bytes]] = [[] for _ in data_keys]  # not used yet, per key

    def wait_for(self, index: int, timeout: float) -> bool:
        """Until a payload of key `index` is in (False: `timeout` [s] passed first)."""
        t_end = time.monotonic() + timeout
        got = self.received[index]
        while not got:
            remaining = t_end - time.monotonic()
            if remaining <= 0:
                return False
            if self.channels:
                self.transport.wait(remaining, self._inboxes[index])
                got += self._inboxes[index].drain()
            else:
                self.transport.wait(remaining)
                self.poll()
        return True

    def poll(self) -> None:
        """Take in whatever arrived, without waiting."""
        for got, inbox in zip(self.received, self._inboxes, strict=True):
            got += inbox.drain()


def _serve(args: argparse.Namespace, profile: ZenohProfile) -> dict[str, Any]:
    n, run = args.agents, args.run
    design = DESIGNS[args.design]
    ids = range(1, n + 1)
    transport = ZenohTransport(replace(server_settings(args.port), profile=profile))
    try:
        ready = [transport.subscribe(keys.ready_key(run, i)) for i in ids]
        byes = [transport.subscribe(keys.final_key(run, i)) for i in ids]
        commands = _Receiver(transport, [keys.step_key(run, i) for i in ids], design.channels)
        sensing_keys = [keys.sensing_key(run, i) for i in ids]
        for key in sensing_keys:
            transport.publisher(key)
        payloads = {k: m.encode() for k, m in lockstep_messages(n).items()}
        sensing = payloads["sensing"]
        # start barrier: every agent Ready, every Sensing publisher reaching its agent
        heard: set[int] = set()
        t_give_up = time.monotonic() + 3 * STEP_TIMEOUT
        while len(heard) < n or not all(transport.matched(k) for k in sensing_keys):
            if time.monotonic() > t_give_up:
                raise LockstepTimeout(f"floor server: agents {sorted(set(ids) - heard)} not ready")
            transport.wait(HANDSHAKE_PERIOD)
            heard |= {i for i, inbox in zip(ids, ready, strict=True) if inbox.drain()}
        k = 0
        t0 = cpu0 = 0.0
        while True:
            if k == WARMUP_STEPS:
                t0, cpu0 = time.perf_counter(), time.process_time()
            elif k > WARMUP_STEPS and time.perf_counter() - t0 >= args.seconds:
                break
            for key in sensing_keys:
                transport.publish(key, sensing)
            for index in range(n):
                if not commands.wait_for(index, STEP_TIMEOUT):
                    raise LockstepTimeout(
                        f"floor server: step {k}: no command of agent {index + 1}"
                    )
                commands.received[index].pop(0)
            k += 1
        wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
        finish = Control(sender=SERVER_ID, step=k, command="finish").encode()
        done: set[int] = set()
        t_give_up = time.monotonic() + STEP_TIMEOUT
        while len(done) < n:
            if time.monotonic() > t_give_up:
                raise LockstepTimeout(f"floor server: agents {sorted(set(ids) - done)} not done")
            for key in sensing_keys:
                transport.publish(key, finish)
            transport.wait(HANDSHAKE_PERIOD)
            done |= {i for i, inbox in zip(ids, byes, strict=True) if inbox.drain()}
        return {
            "role": "server",
            "steps": k - WARMUP_STEPS,
            "wall_s": wall,
            "cpu_s": cpu,
            "payload_bytes": {name: len(p) for name, p in payloads.items()},
        }
    finally:
        transport.close()


def _agent(args: argparse.Namespace, profile: ZenohProfile) -> dict[str, Any]:
    n, run, me = args.agents, args.run, args.id
    design = DESIGNS[args.design]
    neighbours = ring_neighbours(me, n)
    transport = ZenohTransport(replace(agent_settings(me, neighbours, args.port), profile=profile))
    try:
        # data keys first: a neighbour's hello heard means it knows these subscriptions
        estimate_key = keys.step_key if design.one_put else _estimate_key
        data = _Receiver(
            transport,
            [keys.sensing_key(run, me)] + [estimate_key(run, j) for j in neighbours],
            design.channels,
        )
        hellos = {j: transport.subscribe(keys.hello_key(run, j)) for j in neighbours}
        payloads = {k: m.encode() for k, m in lockstep_messages(n).items()}
        step_key = keys.step_key(run, me)
        puts = [(step_key, payloads["command"])]
        if not design.one_put:
            puts.insert(0, (_estimate_key(run, me), payloads["estimate"]))
        sensing_size = len(payloads["sensing"])
        for key, _ in puts:
            transport.publisher(key)
        hello = Ready(sender=me, step=-1).encode()
        heard: set[int] = set()
        t_give_up = time.monotonic() + 3 * STEP_TIMEOUT
        while not data.received[0]:  # until the first Sensing: hello, then Ready
            transport.publish(keys.hello_key(run, me), hello)
            if heard == set(neighbours) and transport.matched(step_key):
                transport.publish(keys.ready_key(run, me), hello)
            if time.monotonic() > t_give_up:
                raise LockstepTimeout(f"floor agent {me}: the run did not start")
            data.wait_for(0, HANDSHAKE_PERIOD)
            heard |= {j for j, inbox in hellos.items() if inbox.drain()}
        k = 0
        cpu0 = time.process_time()
        while True:
            if k == WARMUP_STEPS:
                cpu0 = time.process_time()
            # step k: Sensing(k), then each neighbour's estimate of step k - 1
            for index in range(1 + len(neighbours) if k > 0 else 1):
                if not data.wait_for(index, STEP_TIMEOUT):
                    raise LockstepTimeout(f"floor agent {me}: step {k} did not come")
            if len(data.received[0].pop(0)) != sensing_size:
                break
            if k > 0:
                for got in data.received[1:]:
                    got.pop(0)
            for key, payload in puts:
                transport.publish(key, payload)
            k += 1
        cpu = time.process_time() - cpu0
        transport.publish(keys.final_key(run, me), hello)
        return {"role": "agent", "id": me, "steps": k - WARMUP_STEPS, "cpu_s": cpu}
    finally:
        transport.close()


def _child(argv: list[str] | None = None) -> int:
    """`python -m coop.bench.floor server|agent ...`: one process of zenoh_floor's run (it
    starts them; no command of its own: `coop bench` measures the floor). Prints its report as
    one JSON line."""
    parser = argparse.ArgumentParser(prog="python -m coop.bench.floor")
    parser.add_argument("role", choices=("server", "agent"))
    parser.add_argument("--agents", type=int, required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--profile-json", required=True)
    parser.add_argument("--design", choices=tuple(DESIGNS), default=PROTOCOL_DESIGN)
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--id", type=int, default=0)
    args = parser.parse_args(argv)
    profile = ZenohProfile(**json.loads(args.profile_json))
    report = _serve(args, profile) if args.role == "server" else _agent(args, profile)
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(_child())
