"""`coop bench`: benchmarks are commands that print figures.

- bench(): case 2 in-process and distributed in one invocation, so that the two speeds are
  measured on the same machine under the same load and compared as a ratio.
- load(): one distributed case-2 run watched from the launching process (`coop bench load`,
  `coop bench soak`): steps done against steps expected, every process's resident memory
  sampled from /proc about once a second (peak, early against end, the slope over the second
  half [MB/min]) and the lockstep step time per wall-clock window (its drift: last window
  against first); with `wall`, stopped after that much wall time (a soak of a set length).

The statistics (window medians, slopes, the memory figures) are pure functions of the samples,
below the IO. Memory is in MB = 2**20 bytes, as /proc reports it (kB = 1024 bytes).
"""

from __future__ import annotations

import os
import platform
import tempfile
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from numpy.typing import ArrayLike

from agents import compiled
from agents.compiled import BACKENDS
from coop.core.config import validated
from coop.core.errors import ConfigError
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, build_scenario

SAMPLE_INTERVAL = 1.0  # [s] wall time between memory samples
STEP_WINDOW = 30.0  # [s] wall time per step-time window
EARLY_FRACTION = 0.1  # the "early" memory figure is the first sample past this share of steps
MB = 1024  # [kB]
# the sweep whose wall time the native floor bounds, and its jobs (README, issue 13)
ROBUSTNESS_SWEEP = Path(__file__).resolve().parents[2] / "experiments" / "robustness_case2.yaml"
SWEEP_JOBS = 2
NATIVE_SECONDS = 1.0  # [s] simulated, at most, of the native floor's run (coop.run.native)


def ring_topology(n: int) -> Path:
    """topologies/ring<n>.yaml if shipped, else a generated ring of n UR5s (robot 1 leads)."""
    shipped = TOPOLOGY_DIR / f"ring{n}.yaml"
    if shipped.is_file():
        return shipped
    data = {
        "version": 1,
        "name": f"ring{n}",
        "agents": [{"id": i, "robot": "ur5_base", "leader": i == 1} for i in range(1, n + 1)],
        "edges": [[i, i % n + 1] for i in range(1, n + 1)] if n > 2 else [[1, 2]],
    }
    path = Path(tempfile.mkdtemp(prefix="coop-bench-")) / f"ring{n}.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def machine() -> dict[str, object]:
    """The machine a figure comes from: CPU model, cores, load averages at the time."""
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": model or platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(),
    }


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of process `pid` so far [s] (/proc/<pid>/stat), None once gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat.rsplit(")", 1)[1].split()  # after the command name: field 3 (state) on
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@dataclass
class CpuPerStep:
    """The CPU time each process of a distributed run spends per lockstep step: read from /proc
    at the server's progress reports (every 100 steps), between the first report after the
    start and the last before the end, so the start-up (imports, compiling) is left out."""

    pids: dict[str, int] = field(default_factory=dict)
    first: tuple[int, dict[str, float]] | None = None
    last: tuple[int, dict[str, float]] | None = None

    def watch(self, pids: dict[str, int]) -> None:
        self.pids = dict(pids)

    def progress(self, k: int, steps: int) -> None:
        if k <= 0 or k >= steps or not self.pids:
            return  # the start barrier's report, or the last one (processes may be exiting)
        cpu = {name: cpu_seconds(pid) for name, pid in self.pids.items()}
        sample = (k, {name: s for name, s in cpu.items() if s is not None})
        if self.first is None:
            self.first = sample
        else:
            self.last = sample

    def figures(self, cores: int) -> dict[str, float] | None:
        """CPU [us] per step of the server, the agents' median and max, all processes together,
        and the steps/s that total allows on `cores` cores (None: fewer than two reports)."""
        if self.first is None or self.last is None or self.last[0] <= self.first[0]:
            return None
        (k0, cpu0), (k1, cpu1) = self.first, self.last
        per_step = {
            name: (cpu1[name] - cpu0[name]) * 1e6 / (k1 - k0) for name in cpu1 if name in cpu0
        }
        agents = [us for name, us in per_step.items() if name.startswith("agent")]
        total = sum(per_step.values())
        return {
            "server": per_step.get("server", float("nan")),
            "agent_median": float(np.median(agents)) if agents else float("nan"),
            "agent_max": max(agents, default=float("nan")),
            "total": total,
            "cores_bound_steps_per_s": cores * 1e6 / total if total > 0 else float("inf"),
            "steps_timed": float(k1 - k0),
        }


def bench(
    agents: int = 4,
    seconds: float = 2.0,
    noise: bool = True,
    backends: Sequence[str] = BACKENDS,
    zenoh_profile: str | None = None,
    floor_profiles: Sequence[str] = ("default", "tuned"),
    floor_seconds: float = 3.0,
) -> dict:
    """Case 2 on a ring of `agents`, per backend: steps/s in-process and distributed, their
    ratio, the agents' control-step time (median, p99), the server's step, the real-time factor
    (distributed steps/s x dt); and the Zenoh floor (coop.wire.floor: the same exchange with no
    compute) per Zenoh profile, the server's own work per step in-process
    (coop.run.profile), and the native floor (coop.run.native: the compiled libraries'
    calls of a step alone, the bound they put on any design that keeps them). All in one
    invocation, so that every figure comes from the same machine under the same load
    (`machine`, before and after)."""
    from coop.run.inprocess import run_inprocess
    from coop.run.launcher import run_distributed
    from coop.run.native import native_floor
    from coop.run.profile import server_step_us
    from coop.scenario.experiment import load_experiment
    from coop.wire.floor import zenoh_floor
    from coop.wire.zenoh_transport import profile_named

    result: dict = {
        "agents": agents,
        "seconds": seconds,
        "machine_before": machine(),
        "backends": {},
    }
    for backend in backends:
        if backend not in BACKENDS:
            raise ConfigError(f"--backend '{backend}' (valid: {', '.join(BACKENDS)})")
    chosen = [
        validated(
            ScenarioOptions,
            {
                "scenario": "case2",
                "topology": str(ring_topology(agents)),
                "seconds": seconds,
                "noise": {"enabled": noise},
                "backend": backend,
            },
            "--backend",
        )
        for backend in backends
    ]  # every option checked before anything runs
    if zenoh_profile is not None:
        profile_named(zenoh_profile)
    sweep_points = load_experiment(ROBUSTNESS_SWEEP).points()
    numba_ok, why_not = compiled.available()  # the native floor times the numba kernels
    for profile in floor_profiles:
        profile_named(profile)
    for opts in chosen:
        local = run_inprocess(build_scenario(opts)).summary
        cpu = CpuPerStep()
        dist = run_distributed(
            opts, zenoh_profile=zenoh_profile, on_children=cpu.watch, progress=cpu.progress
        )
        result["backends"][local["backend"]] = {
            "inprocess_steps_per_s": local["steps_per_s"],
            "distributed_steps_per_s": dist["steps_per_s"],
            "ratio": dist["steps_per_s"] / local["steps_per_s"],
            "realtime_factor": dist["steps_per_s"] * opts.dt,
            "agent_step_us_median": local["agent_step_us_median"],
            "agent_step_us_p99": local["agent_step_us_p99"],
            "distributed_agent_step_us_median": dist["agent_step_us_median"],
            "distributed_agent_step_us_p99": dist["agent_step_us_p99"],
            "distributed_step_us_median": dist["step_us_median"],
            "distributed_step_us_p99": dist["step_us_p99"],
            "same_state_hash": local["state_hash"] == dist["state_hash"],
            # where the distributed run's time goes: CPU per step of each process, against
            # what the machine's cores can give (a run is CPU-bound when near that bound)
            "distributed_cpu_us_per_step": cpu.figures(os.cpu_count() or 1),
        }
    server = server_step_us(ring_topology(agents), seconds, noise)
    result["server_step_us"] = {
        "median": server["server_us_median"],
        "p90": server["server_us_p90"],
        "cpu_median": server["server_cpu_us_median"],
    }
    if numba_ok:  # the sweep's wall time at the floor: for a team of the sweep's size only
        same_team = build_scenario(sweep_points[0].options).n == agents
        result["native_floor"] = native_floor(
            ring_topology(agents),
            min(seconds, NATIVE_SECONDS),
            noise,
            sweep_steps=sum(p.options.steps for p in sweep_points) if same_team else 0,
            jobs=SWEEP_JOBS,
        )
        result["native_floor"]["sweep"] = f"{ROBUSTNESS_SWEEP.parent.name}/{ROBUSTNESS_SWEEP.name}"
    else:
        result["native_floor"] = {"skipped": why_not}
    result["zenoh_floor_steps_per_s"] = {
        profile: zenoh_floor(agents, profile, floor_seconds)["steps_per_s"]
        for profile in floor_profiles
    }
    result["machine_after"] = machine()
    return result


# ---- statistics: pure functions of the samples ------------------------------------------------


def parse_status(text: str) -> dict[str, int]:
    """VmRSS (resident now) and VmHWM (resident peak) [kB] from a /proc/<pid>/status text; a
    key is absent where the kernel gives none (a zombie)."""
    out = {}
    for line in text.splitlines():
        name, _, rest = line.partition(":")
        if name in ("VmRSS", "VmHWM"):
            out[name] = int(rest.split()[0])
    return out


def slope(x: ArrayLike, y: ArrayLike) -> float:
    """Least-squares slope dy/dx of the points (x, y); 0.0 with fewer than two distinct x."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.size < 2 or np.ptp(x) == 0.0:
        return 0.0
    dx = x - x.mean()
    return float(dx.dot(y - y.mean()) / dx.dot(dx))


def window_medians(
    t: ArrayLike, values: ArrayLike, window: float, t0: float | None = None
) -> list[float]:
    """Medians of `values` over consecutive windows [t0 + i w, t0 + (i + 1) w) of their times
    `t` (default t0: t[0]): complete windows only, so that the last is comparable with the
    first; a series shorter than one window gives one median over all of it, an empty one
    none."""
    t = np.asarray(t, dtype=float)
    values = np.asarray(values, dtype=float)
    if t.size == 0:
        return []
    t0 = t[0] if t0 is None else t0
    index = np.floor((t - t0) / window).astype(int)
    complete = int((t[-1] - t0) // window)
    if complete == 0:
        return [float(np.median(values))]
    return [float(np.median(values[index == i])) for i in range(complete) if (index == i).any()]


def step_windows(step_us: ArrayLike, window: float = STEP_WINDOW) -> list[float]:
    """Window medians (window_medians) of per-step wall times [us], each step placed at its
    end, the running sum of the step times from 0: what a server can report from its own."""
    us = np.asarray(step_us, dtype=float)
    return window_medians(np.cumsum(us) / 1e6, us, window, t0=0.0)


def step_times(progress: list[tuple[float, int]]) -> tuple[np.ndarray, np.ndarray]:
    """From the server's progress reports (wall time [s], steps done), in order: the end time
    [s, from the first report] and the mean step time [us] of every block between two reports."""
    if len(progress) < 2:
        return np.zeros(0), np.zeros(0)
    t = np.array([p[0] for p in progress], dtype=float)
    k = np.array([p[1] for p in progress], dtype=float)
    dk = np.diff(k)
    ok = dk > 0
    return (t[1:] - t[0])[ok], (np.diff(t)[ok] / dk[ok]) * 1e6


@dataclass(frozen=True)
class MemorySample:
    """One look at every watched process: wall time [s], steps done then, and per process name
    the resident set now and its peak so far [kB]."""

    t: float
    k: int
    rss: dict[str, int]
    hwm: dict[str, int]


def memory_figures(
    samples: list[MemorySample], steps: int, early: float = EARLY_FRACTION
) -> dict[str, dict]:
    """Per process (in order of first appearance): peak_rss_mb (the kernel's high-water mark),
    rss_early_mb (the first sample at or past `early` of the steps) and rss_end_mb (its last
    sample), growth_mb and growth_pct between the two, and slope_mb_per_min: the least-squares
    slope of the resident set over the samples of the second half of the steps [MB/min]
    (None with fewer than two: a run that ended early)."""
    names = list(dict.fromkeys(n for s in samples for n in s.rss))
    out = {}
    for name in names:
        own = [s for s in samples if name in s.rss]
        past = [s for s in own if s.k >= early * steps] or own
        second = [s for s in own if s.k >= steps / 2]
        start, end = past[0].rss[name] / MB, own[-1].rss[name] / MB
        out[name] = {
            "peak_rss_mb": max(s.hwm.get(name, s.rss[name]) for s in own) / MB,
            "rss_early_mb": start,
            "rss_end_mb": end,
            "growth_mb": end - start,
            "growth_pct": 100.0 * (end - start) / start if start > 0 else 0.0,
            "slope_mb_per_min": slope(
                [s.t / 60.0 for s in second], [s.rss[name] / MB for s in second]
            )
            if len(second) >= 2
            else None,
        }
    return out


# ---- the watched run ------------------------------------------------------------------------


@dataclass
class MemorySampler:
    """Samples VmRSS and VmHWM of the processes given to watch() every `interval` seconds, in a
    thread of this process; `k` (steps done) is stamped on each sample."""

    interval: float = SAMPLE_INTERVAL
    k: int = 0
    samples: list[MemorySample] = field(default_factory=list)
    _pids: dict[str, int] = field(default_factory=dict)
    _stop: threading.Event = field(default_factory=threading.Event)

    def watch(self, pids: dict[str, int]) -> None:
        self._pids = dict(pids)

    def sample(self) -> None:
        rss, hwm = {}, {}
        for name, pid in self._pids.items():
            try:
                status = parse_status(Path(f"/proc/{pid}/status").read_text())
            except OSError:  # exited
                continue
            if "VmRSS" in status:
                rss[name] = status["VmRSS"]
                hwm[name] = status.get("VmHWM", status["VmRSS"])
        if rss:
            self.samples.append(MemorySample(time.monotonic(), self.k, rss, hwm))

    def _loop(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def __enter__(self) -> MemorySampler:
        self._thread = threading.Thread(target=self._loop, name="memory-sampler", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


class _WallTimeUp(Exception):
    """load(wall=...): the watched run has had its wall time (raised in its progress report:
    the launcher stops its processes on the way out)."""


def load(
    options: ScenarioOptions,
    *,
    port: int | None = None,
    interval: float = SAMPLE_INTERVAL,
    window: float = STEP_WINDOW,
    wall: float | None = None,
) -> dict:
    """Run `options` distributed and watch it: steps done against expected (a lost step: the
    run ended short or on an error), steps/s, the lockstep step time median per `window` of
    wall time and its drift (last window / first), the messages that were lost or held, and
    per process the memory figures (memory_figures). `wall` [s]: stop the run once that much
    wall time has passed since it started (its first progress report, step 0), if it has not
    ended by then: its steps so far are the run (none is lost; there is no summary, so the
    step times are the launcher's clock on the progress reports, and no messages are counted).

    expected_mb_per_min is the growth explained by what the processes keep per step: nothing
    (the distributed server keeps no series, keep_series=False; the server's and the agents'
    step times are fixed-size histograms, coop.core.stats), so a slope is all excess."""
    from coop.core.errors import RunFailed
    from coop.run.launcher import run_distributed

    scenario = build_scenario(options)
    steps_expected = options.steps
    progress_log: list[tuple[float, int]] = []
    sampler = MemorySampler(interval)

    def progress(k: int, n: int) -> None:
        now = time.monotonic()
        progress_log.append((now, k))
        sampler.k = k
        if wall is not None and now - progress_log[0][0] >= wall and k < n:
            raise _WallTimeUp

    error, logs, stopped = None, "", False
    with sampler:
        try:
            summary = run_distributed(
                options, port=port, progress=progress, on_children=sampler.watch
            )
        except RunFailed as exc:
            summary, error, logs = exc.summary or {}, str(exc), exc.logs
        except _WallTimeUp:
            summary, stopped = {}, True
    steps = summary.get("steps", 0)
    if stopped:  # the run is the steps up to the stop
        steps = steps_expected = progress_log[-1][1]
        span = progress_log[-1][0] - progress_log[0][0]
        summary = {"wall_s": span, "steps_per_s": steps / span if span > 0 else 0.0}
    t_block, us_block = step_times(progress_log)
    # The server's own per-step medians where its summary has them; else the launcher's clock
    # on its progress reports (every 100 steps): medians of 100-step means.
    windows = summary.get("step_us_window_medians") or window_medians(
        t_block, us_block, window, t0=0.0
    )
    steps_per_s = summary.get("steps_per_s") or 0.0
    server_bytes = agent_bytes = 0  # kept per step: nothing (the docstring)
    memory = memory_figures(sampler.samples, steps_expected)
    for name, fig in memory.items():
        per_step = server_bytes if name == "server" else agent_bytes
        fig["expected_mb_per_min"] = per_step * steps_per_s * 60.0 / 2**20
        fig["excess_mb_per_min"] = (
            None
            if fig["slope_mb_per_min"] is None
            else fig["slope_mb_per_min"] - fig["expected_mb_per_min"]
        )
    return {
        "topology": scenario.topology.name,
        "agents": scenario.n,
        "seconds": options.duration,
        "wall_limit_s": wall,
        "stopped_at_wall_limit": stopped,
        "steps_expected": steps_expected,
        "steps": steps,
        "lost_steps": steps_expected - steps,
        "error": error,
        "wall_s": summary.get("wall_s"),
        "steps_per_s": steps_per_s,
        "step_us_median": summary.get("step_us_median"),
        "step_us_p99": summary.get("step_us_p99"),
        "step_window_s": window,
        "step_us_window_medians": windows,
        "step_drift": windows[-1] / windows[0] if windows else None,
        "step_us_slope_per_min": slope(t_block / 60.0, us_block),
        "messages_dropped": summary.get("messages_dropped"),
        "messages_stale": summary.get("messages_stale"),
        "sensing_dropped": summary.get("sensing_dropped"),
        "command_dropped": summary.get("command_dropped"),
        "torque_reused": summary.get("torque_reused"),
        "memory_samples": len(sampler.samples),
        "memory": memory,
        "logs": logs,  # the tails of the children's logs when the run failed
    }
