"""`coop bench foxglove`: what `--foxglove` costs the lockstep. Runs of case 2 with and without
the live view, interleaved (off, on, off, on, ...: the same load for both), in process or
distributed; with the view on, a subscriber of every channel in a process of its own
(coop.bench.foxglove_client, as the Foxglove app would be), connected before the run starts.
Figures: the steps/s of each run, their medians and ratio, the steps published, and in
process the process's CPU time per step of each run (the live view's threads and foxglove-sdk's
included) and the difference per publication; a distributed run's view is in its server
process. `rate`: the view's publications per second of wall time at most (in process).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
from typing import Any

from coop.core.config import validated
from coop.results.live import LIVE_HZ
from coop.scenario.scenarios import ScenarioOptions, build_scenario

MODES = ("inprocess", "distributed")


def _subscriber(url: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "coop.bench.foxglove_client", url],
        stdout=subprocess.PIPE,
        stdin=subprocess.DEVNULL,
        text=True,
    )


def _received(sub: subprocess.Popen[str]) -> dict[str, Any]:
    out, _ = sub.communicate(timeout=120)
    lines = [line for line in out.splitlines() if line.startswith("{")]
    return json.loads(lines[-1]) if lines else {"channels": 0, "messages": {}}


def _cpu() -> float:
    """[s] this process's CPU time, every thread's."""
    t = os.times()
    return t.user + t.system


def _inprocess(options: ScenarioOptions, live: bool, rate: float) -> dict[str, Any]:
    from coop.results.live import LiveView
    from coop.run.inprocess import run_inprocess

    scenario = build_scenario(options)
    if not live:
        cpu = _cpu()
        summary = run_inprocess(scenario).summary
        return {"steps_per_s": summary["steps_per_s"], "cpu_s": _cpu() - cpu}
    with LiveView(scenario, port=0, rate=rate) as view:
        sub = _subscriber(view.url)
        if not view.subscribed.wait(120):
            raise RuntimeError("the bench's subscriber did not subscribe within 120 s")
        cpu = _cpu()
        summary = run_inprocess(scenario, recorder=view).summary
        cpu = _cpu() - cpu
        published = view.published
    got = _received(sub)
    return {
        "steps_per_s": summary["steps_per_s"],
        "cpu_s": cpu,
        "published": published,
        "received": sum(got["messages"].values()),
    }


def _distributed(options: ScenarioOptions, live: bool, rate: float) -> dict[str, Any]:
    from coop.results.live import free_port
    from coop.run.launcher import run_distributed

    if not live:
        return {"steps_per_s": run_distributed(options)["steps_per_s"]}
    port = free_port("127.0.0.1")
    sub = _subscriber(f"ws://127.0.0.1:{port}")  # it connects once the server listens
    summary = run_distributed(options, server_args=("--foxglove", f"127.0.0.1:{port}"))
    got = _received(sub)
    return {
        "steps_per_s": summary["steps_per_s"],
        "published": got["messages"].get("/tf", 0),  # one /tf per publication
        "received": sum(got["messages"].values()),
    }


def bench_foxglove(
    seconds: float, repeat: int, mode: str, backend: str, rate: float = LIVE_HZ
) -> dict[str, Any]:
    """`repeat` interleaved pairs of runs of case 2 (`seconds` simulated), without and with the
    live view; module docstring."""
    if mode not in MODES:
        raise ValueError(f"mode {mode!r} (valid: {', '.join(MODES)})")
    options = validated(
        ScenarioOptions, {"scenario": "case2", "seconds": seconds, "backend": backend}, "options"
    )
    run = _inprocess if mode == "inprocess" else _distributed
    run(options, False, rate)  # a first run compiles and caches: out of the figures
    runs: dict[str, list[dict[str, Any]]] = {"off": [], "on": []}
    for _ in range(repeat):
        runs["off"].append(run(options, False, rate))
        runs["on"].append(run(options, True, rate))
    median = {k: statistics.median(r["steps_per_s"] for r in v) for k, v in runs.items()}
    out = {
        "mode": mode,
        "backend": backend,
        "seconds": seconds,
        "rate_hz": rate if mode == "inprocess" else LIVE_HZ,
        "runs": runs,
        "median_steps_per_s": median,
        "ratio": median["on"] / median["off"],
    }
    if mode == "inprocess":
        steps = options.steps
        cpu = {k: statistics.median(1e6 * r["cpu_s"] / steps for r in v) for k, v in runs.items()}
        out["median_cpu_us_per_step"] = cpu
        published = statistics.median(r["published"] for r in runs["on"])
        out["cpu_us_per_publication"] = (
            (cpu["on"] - cpu["off"]) * steps / published if published else None
        )
    return out
