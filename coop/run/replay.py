"""`coop replay`: re-run a run directory's configuration in-process and compare.

The verdict is the state hash (sha256 over the final physics and agent states) against the one
in summary.json. The replay is recorded too, and compared with the recorded steps field by
field, bit for bit, to say where two runs part (the first differing step and field). A run
without a state hash (killed, or ended on a fault) is judged on its recorded steps alone.
Distributed runs replay in-process: the two are bit-identical by design.
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coop.results.record import RECORD_FILE, StepRecorder, read_record
from coop.results.rundir import Run, package_versions, replay_options


@dataclass(frozen=True)
class ReplayResult:
    match: bool
    recorded_hash: str | None
    replayed_hash: str | None
    compared_steps: int
    first_difference: tuple[int, str] | None  # (step k, field) where the records first differ
    version_changes: dict[str, tuple[str | None, str | None]]  # package: (recorded, now)

    @property
    def basis(self) -> str:
        return "state hash" if self.recorded_hash is not None else "recorded steps"


def first_difference(
    recorded: dict[str, np.ndarray], replayed: dict[str, np.ndarray]
) -> tuple[int, int, str | None]:
    """(steps compared, first differing step or -1, its field) over the common steps; values
    compare bit for bit (NaN equals NaN)."""
    n = min(recorded["k"].shape[0], replayed["k"].shape[0])
    first, where = -1, None
    if n == 0:
        return 0, first, where
    for name, a in recorded.items():
        b = replayed.get(name)
        if b is None or b.shape[1:] != a.shape[1:]:
            return n, 0, name
        diff = a[:n].reshape(n, -1).view(np.uint8) != b[:n].reshape(n, -1).view(np.uint8)
        rows = np.flatnonzero(diff.any(axis=1))
        if rows.size and (first < 0 or rows[0] < first):
            first, where = int(rows[0]), name
    return n, first, where


def replay_run(run: Run, progress: Callable[[int, int], None] | None = None) -> ReplayResult:
    from coop.run.inprocess import run_inprocess
    from coop.scenario.scenarios import build_scenario

    scenario = build_scenario(replay_options(run))
    with tempfile.TemporaryDirectory(prefix="coop-replay-") as tmp:
        with StepRecorder(Path(tmp) / RECORD_FILE) as recorder:
            summary = run_inprocess(scenario, progress=progress, recorder=recorder).summary
        replayed = read_record(Path(tmp) / RECORD_FILE).arrays
    n, step, field = first_difference(run.arrays, replayed)
    recorded_hash = (run.summary or {}).get("state_hash")
    replayed_hash = summary.get("state_hash")
    if recorded_hash is not None:
        match = recorded_hash == replayed_hash
    else:
        match = step < 0 and n == run.n
    now = package_versions()
    before = (run.versions or {}).get("versions", {})
    changes = {k: (before.get(k), now.get(k)) for k in now if before and before.get(k) != now[k]}
    return ReplayResult(
        match=match,
        recorded_hash=recorded_hash,
        replayed_hash=replayed_hash,
        compared_steps=n,
        # field is None exactly when no step differs (step < 0)
        first_difference=None if step < 0 or field is None else (int(run["k"][step]), field),
        version_changes=changes,
    )
