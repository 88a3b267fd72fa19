"""Each lockstep step's timeline in one process: the monotonic time (and the main thread's CPU
time) at fixed points of the step, in fixed memory, for `coop bench`'s critical path
(coop.bench.timeline). Off unless $COOP_TIMELINE names a directory: the processes of a
distributed run (agents.process, physics_server.process) then each write theirs there as
`<role>.npz` when they end. CLOCK_MONOTONIC is one clock for every process of a machine, so
the servers' and the agents' marks compare.

The points, in step order:
- server (SERVER_POINTS): publish (before Sensing(k) goes out), sent (every Sensing(k) out),
  commands (the last Command(k) in), stepped (the physics advanced: step k done);
- agent (AGENT_POINTS): sensing (its Sensing(k) taken from the inbox), inputs (every
  neighbour's estimate of step k - 1 in too: the step can run), computed (the controller's
  step done), sending (Command(k) encoded, its put begins: a mark after the put could come
  after the server has it, if the agent loses its core meanwhile).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

ENV = "COOP_TIMELINE"  # a directory: the processes of a run write their timelines there
SERVER_POINTS = ("publish", "sent", "commands", "stepped")
AGENT_POINTS = ("sensing", "inputs", "computed", "sending")
MAX_STEPS = 200_000  # the steps a timeline keeps (the first ones): 2 x 4 x 8 bytes each


class Timeline:
    """Marks of `points` for steps 0 .. MAX_STEPS - 1: wall (time.monotonic) and the calling
    thread's CPU time (time.thread_time), each [s]; NaN where a step never reached a point."""

    def __init__(self, role: str, points: tuple[str, ...], steps: int):
        self.role = role
        self.points = points
        n = min(steps, MAX_STEPS)
        self.wall = np.full((n, len(points)), np.nan)
        self.cpu = np.full((n, len(points)), np.nan)

    def mark(self, k: int, point: int) -> None:
        if 0 <= k < len(self.wall):
            self.wall[k, point] = time.monotonic()
            self.cpu[k, point] = time.thread_time()

    def save(self, directory: str | os.PathLike[str]) -> Path:
        path = Path(directory) / f"{self.role}.npz"
        np.savez(path, wall=self.wall, cpu=self.cpu, points=np.array(self.points))
        return path


def from_env(role: str, points: tuple[str, ...], steps: int) -> Timeline | None:
    """A Timeline for this process if $COOP_TIMELINE is set, else None (no cost)."""
    return Timeline(role, points, steps) if os.environ.get(ENV) else None


def save_to_env(timeline: Timeline | None) -> None:
    """Write `timeline` into $COOP_TIMELINE (nothing without one)."""
    directory = os.environ.get(ENV)
    if timeline is not None and directory:
        timeline.save(directory)
