"""`coop bench`: case 2 in-process and distributed in one invocation (bench()), so that the
two speeds are measured on the same machine under the same load and compared as a ratio; with
the server's own work per step (coop.bench.profile), the native floor (coop.bench.native) and
the Zenoh floor (coop.bench.floor). Benchmarks are commands that print figures.
"""

from __future__ import annotations

import os
import platform
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from agents import compiled
from agents.compiled import BACKENDS
from coop.core import timeline
from coop.core.config import validated
from coop.core.errors import ConfigError
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions, build_scenario

# the sweep whose wall time the native floor bounds, and its jobs (README, issue 13)
ROBUSTNESS_SWEEP = Path(__file__).resolve().parents[2] / "experiments" / "robustness_case2.yaml"
SWEEP_JOBS = 2
NATIVE_SECONDS = 1.0  # [s] simulated, at most, of the native floor's run (coop.bench.native)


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
    (distributed steps/s x dt); and the Zenoh floor (coop.bench.floor: the same exchange with no
    compute) per Zenoh profile, the server's own work per step in-process
    (coop.bench.profile), and the native floor (coop.bench.native: the compiled libraries'
    calls of a step alone, the bound they put on any design that keeps them). All in one
    invocation, so that every figure comes from the same machine under the same load
    (`machine`, before and after)."""
    from coop.bench.floor import DESIGNS, PROTOCOL_DESIGN, zenoh_floor
    from coop.bench.native import native_floor
    from coop.bench.profile import server_step_us
    from coop.bench.timeline import critical_path
    from coop.run.inprocess import run_inprocess
    from coop.run.launcher import run_distributed
    from coop.scenario.experiment import load_experiment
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
        with tempfile.TemporaryDirectory(prefix="coop-timeline-") as marks:
            os.environ[timeline.ENV] = marks  # the run's processes write their timelines
            try:
                dist = run_distributed(
                    opts, zenoh_profile=zenoh_profile, on_children=cpu.watch, progress=cpu.progress
                )
            finally:
                del os.environ[timeline.ENV]
            path = critical_path(marks)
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
            "critical_path": path,  # coop.bench.timeline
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
    # the protocol's design under each profile; under "tuned", the other designs beside it
    floors = [
        zenoh_floor(agents, profile, floor_seconds, design=design)
        for profile in floor_profiles
        for design in (DESIGNS if profile == "tuned" else (PROTOCOL_DESIGN,))
    ]
    result["zenoh_floor"] = [
        {
            "profile": f["profile"],
            "design": f["design"],
            "steps_per_s": f["steps_per_s"],
            "server_cpu_us_per_step": f["server_cpu_us_per_step"],
            "agent_cpu_us_per_step_median": f["agent_cpu_us_per_step_median"],
        }
        for f in floors
    ]
    result["zenoh_floor_steps_per_s"] = {
        f["profile"]: f["steps_per_s"] for f in floors if f["design"] == PROTOCOL_DESIGN
    }
    tuned = result["zenoh_floor_steps_per_s"].get("tuned")
    for figures in result["backends"].values():  # the run against the floor of the same run
        figures["floor_ratio"] = figures["distributed_steps_per_s"] / tuned if tuned else None
    result["machine_after"] = machine()
    return result
