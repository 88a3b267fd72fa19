"""Measurements of the server itself: its own work per lockstep step in-process (the agents'
compute excluded), by phase, and its resident memory over a long run. Benchmarks print figures;
the tests do not time things (`coop bench` reports the first, `coop bench server` either).
Here, not in physics_server: it builds the agents too (as coop.run.inprocess), and the physics
server imports nothing of agents.

- `server_step_us`: case 2 in-process (ServerNode and N AgentNodes over the in-memory
  transport, as coop.run.inprocess), the wall time of the server's two calls of each step
  (`publish_sensing`: sensing, links, encoding; `try_advance`: decoding, truth, metrics,
  record, torques, physics) summed per step: median, mean, p90 [us], and the same in this
  thread's CPU time (time.thread_time: on a loaded machine, without the other processes'
  time slices). With `phases`, the mean wall time per step of each part (timers around the
  server's methods; each adds ~0.2 us).
- `server_footprint`: the server alone over many steps, its agents replaced by stand-ins that
  answer each Sensing(k) with a Command(k) holding their robot still (a computed-torque hold
  on the true state, workcell.hold_torques; no controller, so the run is ~10x faster than with
  agents): VmRSS of this process sampled every `sample_s` simulated seconds, its growth and
  least-squares slope over the second half [MB/min of wall time, MB = 2**20 bytes].
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from agents.controller import Agent
from agents.node import AgentNode
from coop.core.config import NoiseConfig
from coop.core.types import POSE
from coop.model.regressor import parameter_count
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, agent_config, build_scenario
from coop.wire import keys
from coop.wire.messages import Command, Sensing
from coop.wire.transport import InMemoryTransport
from physics_server.node import ServerNode, StepSink
from physics_server.summary import finish_summary
from physics_server.workcell import hold_torques

HOLD_OMEGA = 20.0  # [rad/s] the stand-ins' joint hold (critically damped)
FLUSH = "flush: metrics and record of a block (per step)"
MB = 2**20  # [bytes]


def _options(topology: str | Path, seconds: float, noise: bool) -> ScenarioOptions:
    path = Path(topology)
    if not path.suffix:  # a name in topologies/
        path = TOPOLOGY_DIR / f"{topology}.yaml"
    return ScenarioOptions(
        scenario="case2", topology=str(path), seconds=seconds, noise=NoiseConfig(enabled=noise)
    )


def _timed(phases: dict[str, float], label: str, f: Callable[..., Any]) -> Callable[..., Any]:
    def timed(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return f(*args, **kwargs)
        finally:
            phases[label] += time.perf_counter() - t0

    return timed


def _instrument(server: ServerNode, phases: dict[str, float]) -> None:
    """Timers around the server's parts (instance attributes shadow the methods)."""
    core, cell = server.core, server.core.cell
    parts: list[tuple[object, str, str]] = [
        (core, "sense", "sense: truth, noise, messages"),
        (server, "_usable_command", "decode and check commands"),
        (server, "flush", FLUSH),
        (core, "advance", "advance: clip, physics, checks"),
        (cell, "step", "advance: of which MuJoCo"),
    ]
    for obj, name, label in parts:
        setattr(obj, name, _timed(phases, label, getattr(obj, name)))


def server_step_us(
    topology: str | Path = "ring4",
    seconds: float = 2.0,
    noise: bool = True,
    phases: bool = False,
    recorder: StepSink | None = None,
) -> dict[str, Any]:
    """The server's own work per lockstep step of case 2 in-process [us]: median, mean and p90
    over the steps, `phases` the mean per step of each part, and the run's state_hash (the
    measured run is the real one). `topology` a name in topologies/ or a path; `recorder`
    (a coop.results.record.StepRecorder) to include the record's cost."""
    scenario = build_scenario(_options(topology, seconds, noise))
    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, "profile", keep_series=False)
    server.recorder = recorder
    agents = [
        AgentNode(
            Agent(agent_config(scenario, i)),
            transport,
            "profile",
            scenario.impairments,
            scenario.options.seed,
        )
        for i in server.ids
    ]
    for a in agents:
        a.announce()
    parts: dict[str, float] = defaultdict(float)
    if phases:
        _instrument(server, parts)
    steps = scenario.options.steps
    work = np.empty((steps, 2))  # [s] publish_sensing, try_advance (wall time)
    cpu = np.empty(steps)  # [s] both (this thread's CPU time)
    clock, cpu_clock = time.perf_counter, time.thread_time
    for k in range(steps):
        c0, t0 = cpu_clock(), clock()
        server.publish_sensing()
        t1, c1 = clock(), cpu_clock()
        for a in agents:
            a.poll()
        c2, t2 = cpu_clock(), clock()
        if not server.try_advance():
            raise RuntimeError(f"step {k}: the lockstep stalled")
        work[k] = (t1 - t0, clock() - t2)
        cpu[k] = (c1 - c0) + (cpu_clock() - c2)
    summary = finish_summary(server, 0.0, {a.id: a.final() for a in agents})
    publish, advance = work.sum(axis=0)
    if phases:  # what the timed parts leave of the two calls (the flush follows the sensing)
        parts["publish_sensing: the rest (links, encode, publish)"] = (
            publish - parts["sense: truth, noise, messages"] - parts[FLUSH]
        )
        parts["try_advance: the rest (drain, stack tau, keep the step)"] = (
            advance - parts["decode and check commands"] - parts["advance: clip, physics, checks"]
        )
    us = work.sum(axis=1) * 1e6
    return {
        "topology": scenario.topology.name,
        "agents": scenario.n,
        "steps": steps,
        "server_us_median": float(np.median(us)),
        "server_us_mean": float(us.mean()),
        "server_us_p90": float(np.percentile(us, 90)),
        # the same in CPU time: robust to a loaded machine (other processes' time excluded)
        "server_cpu_us_median": float(np.median(cpu) * 1e6),
        "server_cpu_us_mean": float(cpu.mean() * 1e6),
        "phases_us": {name: 1e6 * total / steps for name, total in parts.items()},
        "state_hash": summary["state_hash"],
    }


class _StandIn:
    """Robot i's stand-in for its agent: each Sensing(k) answered by a Command(k) of the right
    sizes whose torque holds the robot at its start posture (no estimates, no controller)."""

    def __init__(self, server: ServerNode, i: int) -> None:
        sc = server.scenario
        self.i = i
        self._cell = server.core.cell
        self._q_hold = sc.layout.robots[sc.topology.index_of(i)].q_start
        self._inbox = server.transport.subscribe(keys.sensing_key(server.run, i))
        self._key = keys.step_key(server.run, i)
        self._degree = len(sc.topology.neighbours(i))
        self._x_hat = np.zeros(sc.n * POSE)
        self._zeta_hat = np.zeros(sc.J_sigma.shape[0])
        self._wrench = np.zeros(POSE)  # h_int_hat and u_f
        self._pi_hat = np.zeros(parameter_count(self._q_hold.size))

    def answer(self, transport: InMemoryTransport) -> None:
        for payload in self._inbox.drain():
            k = Sensing.decode(payload).step
            tau = hold_torques(self._cell, self.i, self._q_hold, HOLD_OMEGA)
            command = Command(
                sender=self.i,
                step=k,
                tau=tau,
                x_hat=self._x_hat,
                zeta_hat=self._zeta_hat,
                h_int_hat=self._wrench,
                u_f=self._wrench,
                pi_hat=self._pi_hat,
                q_hat=self._q_hold,
                next_x_hat=self._x_hat,
                next_zeta_hat=self._zeta_hat,
                next_zeta_hat_dot=self._zeta_hat,
                kappa=0.0,
                s_norm=0.0,
                estimate_step=np.full(self._degree, k - 1.0),
                estimate_dropped=np.zeros(self._degree),
            )
            transport.publish(self._key, command.encode())


def _rss_kb() -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise OSError("no VmRSS in /proc/self/status")


def server_footprint(
    topology: str | Path = "ring16",
    seconds: float = 120.0,
    sample_s: float = 2.0,
    keep_series: bool = False,
    recorder: StepSink | None = None,
) -> dict[str, Any]:
    """The resident memory of a server run of `seconds` of case 2 with stand-in agents
    (module docstring): samples every `sample_s` simulated seconds, rss_start_mb (after the
    first sample's steps) and rss_end_mb, growth_mb, and slope_mb_per_min over the second half
    of the run [MB per minute of wall time] with steps_per_s (so growth per step = slope /
    steps_per_s / 60). `keep_series` as ServerNode's (True: the metrics' full series in memory,
    for comparison); `recorder` a coop.results.record.StepRecorder to include the record."""
    scenario = build_scenario(_options(topology, seconds, noise=True))
    transport = InMemoryTransport()
    server = ServerNode(scenario, transport, "footprint", keep_series=keep_series)
    server.recorder = recorder
    stand_ins = [_StandIn(server, i) for i in server.ids]
    steps = scenario.options.steps
    every = max(1, int(round(sample_s / scenario.options.dt)))
    samples: list[tuple[float, int, int]] = []  # (wall time [s], steps done, VmRSS [kB])
    t0 = time.perf_counter()
    for k in range(steps):
        server.publish_sensing()
        for s in stand_ins:
            s.answer(transport)
        if not server.try_advance():
            raise RuntimeError(f"step {k}: the lockstep stalled")
        if (k + 1) % every == 0:
            samples.append((time.perf_counter() - t0, k + 1, _rss_kb()))
    wall = time.perf_counter() - t0
    second = [s for s in samples if s[1] >= steps / 2]
    slope = math.nan
    if len(second) >= 2:
        t = np.array([s[0] for s in second]) / 60.0
        rss = np.array([s[2] for s in second]) / 1024.0
        slope = float(np.polyfit(t, rss, 1)[0])
    return {
        "topology": scenario.topology.name,
        "agents": scenario.n,
        "steps": steps,
        "keep_series": keep_series,
        "wall_s": wall,
        "steps_per_s": steps / wall,
        "rss_start_mb": samples[0][2] / 1024.0 if samples else None,
        "rss_end_mb": samples[-1][2] / 1024.0 if samples else None,
        "growth_mb": (samples[-1][2] - samples[0][2]) / 1024.0 if samples else None,
        "slope_mb_per_min": slope,
        "samples": [{"wall_s": w, "steps": k, "rss_mb": r / 1024.0} for w, k, r in samples],
    }
