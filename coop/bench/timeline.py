"""The lockstep's critical path, from each process's step timeline (coop.core.timeline).

A distributed step k runs, in series: the server publishes every Sensing(k); each agent takes its
own, waits for its neighbours' estimates of step k - 1, steps its controller and publishes
Command(k); the server takes the last Command(k), records the step and advances the physics,
then turns to step k + 1. The path of step k goes through the agent whose Command(k) went out
last (the one the server waited for), in seven segments:

    sensing out      the server publishes -> that agent took its Sensing(k)  (server's puts, hop)
    neighbour wait   -> its neighbours' estimates of step k - 1 in     (agent, receiving, waiting)
    agent compute    -> the controller's step done                     (agent, CPU)
    agent publish    -> its Command(k) encoded                          (agent, CPU)
    command hop      -> its put, the server took it          (agent's put, Zenoh, both processes)
    server step      -> record, physics: step k done                    (server, CPU)
    server turn      -> the server begins step k + 1                    (server, CPU)

Their sum is the step's wall time. On a machine with fewer cores than processes every segment
also holds the time a process waited for a core; the projection says what a machine with one
core per process would reach: the server's and that agent's own CPU time on the path (their
main threads' CPU between the marks, the server's every put included; with a core each, a
neighbour's estimate of step k - 1 is in long before step k, so no wait) plus two hops, each
taken as the command hop's 10th percentile in this run (the server waits on its channel for
that command: the least contended hop the run measures; an estimate, stated as such).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from coop.core.errors import CoopError
from coop.core.timeline import AGENT_POINTS, SERVER_POINTS

SEGMENTS = (
    "sensing out",
    "neighbour wait",
    "agent compute",
    "agent publish",
    "command hop",
    "server step",
    "server turn",
)
WARMUP_FRACTION = 0.1  # the first steps (compilation, caches) are left out
HOP_PERCENTILE = 10


def _load(path: Path, points: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path) as data:
        if tuple(str(p) for p in data["points"]) != points:
            raise CoopError(f"{path}: the points of another timeline version")
        return data["wall"], data["cpu"]


def critical_path(directory: str | Path) -> dict[str, Any]:
    """Per segment (SEGMENTS), the median and p99 [us] of the wall time over the steps, and of
    the CPU time where one process works; the step's wall time; the projected step time and
    rate of one core per process (module docstring). Reads `directory`'s server.npz and
    agent<i>.npz (coop.core.timeline)."""
    directory = Path(directory)
    agent_files = sorted(directory.glob("agent*.npz"))
    if not (directory / "server.npz").exists() or not agent_files:
        raise CoopError(f"{directory}: no server and agent timelines")
    s_wall, s_cpu = _load(directory / "server.npz", SERVER_POINTS)
    agents = [_load(p, AGENT_POINTS) for p in agent_files]
    n = min(len(s_wall), *(len(w) for w, _ in agents)) - 1  # step k + 1 ends step k's turn
    a_wall = np.stack([w[:n] for w, _ in agents])  # (agents, steps, points)
    a_cpu = np.stack([c[:n] for _, c in agents])
    nxt = s_wall[1 : n + 1, 0]
    nxt_cpu = s_cpu[1 : n + 1, 0]
    s_wall, s_cpu = s_wall[:n], s_cpu[:n]
    done = np.isfinite(s_wall).all(axis=1) & np.isfinite(nxt) & np.isfinite(a_wall).all(axis=(0, 2))
    done[: int(WARMUP_FRACTION * n)] = False
    steps = np.flatnonzero(done)
    if steps.size < 10:
        raise CoopError(f"{directory}: {steps.size} complete steps in the timelines")
    last = np.argmax(a_wall[:, steps, 3], axis=0)  # the agent whose command went out last
    aw = a_wall[last, steps]  # (steps, points) of that agent
    ac = a_cpu[last, steps]
    sw, sc = s_wall[steps], s_cpu[steps]
    wall = {
        "sensing out": aw[:, 0] - sw[:, 0],
        "neighbour wait": aw[:, 1] - aw[:, 0],
        "agent compute": aw[:, 2] - aw[:, 1],
        "agent publish": aw[:, 3] - aw[:, 2],
        "command hop": sw[:, 2] - aw[:, 3],
        "server step": sw[:, 3] - sw[:, 2],
        "server turn": nxt[steps] - sw[:, 3],
    }
    cpu = {  # each process's main thread; "sensing out": the server's puts, all of them
        "sensing out": sc[:, 1] - sc[:, 0],
        "neighbour wait": ac[:, 1] - ac[:, 0],  # its receiving (the rest of it is waiting)
        "agent compute": ac[:, 2] - ac[:, 1],
        "agent publish": ac[:, 3] - ac[:, 2],
        "server step": sc[:, 3] - sc[:, 2],
        "server turn": nxt_cpu[steps] - sc[:, 3],
    }
    step_wall = nxt[steps] - sw[:, 0]
    segments = {}
    for name in SEGMENTS:
        row = {
            "wall_median_us": float(np.median(wall[name]) * 1e6),
            "wall_p99_us": float(np.percentile(wall[name], 99) * 1e6),
        }
        if name in cpu:
            row["cpu_median_us"] = float(np.median(cpu[name]) * 1e6)
        segments[name] = row
    work = sum(cpu.values())  # per step, the path's own CPU time [s]
    hops = 2 * np.percentile(wall["command hop"], HOP_PERCENTILE)
    projected = float(np.median(work) + hops)
    return {
        "steps": int(steps.size),
        "agents": len(agent_files),
        "segments": segments,
        "step_wall_median_us": float(np.median(step_wall) * 1e6),
        "step_wall_p99_us": float(np.percentile(step_wall, 99) * 1e6),
        "path_cpu_median_us": float(np.median(work) * 1e6),
        "two_hops_us": float(hops * 1e6),
        "projected_step_us": projected * 1e6,
        "projected_steps_per_s": 1.0 / projected,
    }
