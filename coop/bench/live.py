"""`coop bench foxglove`: what `--foxglove` costs the lockstep. Runs of case 2 without the live
view and with it, interleaved (off, layout, all, off, layout, all, ...: the same load for
each), in process or distributed. With the view on, a subscriber in a process of its own
(coop.bench.foxglove_client, as the Foxglove app would be), connected before the run starts:
`layout` subscribes to what the export's Foxglove layout shows (coop.results.foxglove.
layout_topics: the 3D scene, the URDFs, three plotted series), `all` to every channel.
Figures: the steps/s of each run and their medians, each against off; the steps published and
the messages received; in process the process's CPU time per step (every thread: the live
view's and foxglove-sdk's) and, against off, per publication. A distributed run's view is in
its server process. `rate`: the view's publications per second of wall time at most (in
process; a distributed server uses LIVE_HZ).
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
VARIANTS = ("off", "layout", "all")  # no view; a client of the layout's topics; of every one


def _topics(options: ScenarioOptions, variant: str) -> list[str]:
    """The subscriber's topics of `variant` ([]: every channel)."""
    if variant != "layout":
        return []
    from coop.results.foxglove import TeamView, layout_topics
    from coop.results.record import header_for

    scenario = build_scenario(options)
    return layout_topics(TeamView(header_for(scenario), scenario))


def _subscriber(url: str, topics: list[str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "coop.bench.foxglove_client", url, *topics],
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


def _inprocess(options: ScenarioOptions, topics: list[str] | None, rate: float) -> dict[str, Any]:
    """One in-process run; `topics` None: no view."""
    from coop.results.live import LiveView
    from coop.run.inprocess import run_inprocess

    scenario = build_scenario(options)
    if topics is None:
        cpu = _cpu()
        summary = run_inprocess(scenario).summary
        return {"steps_per_s": summary["steps_per_s"], "cpu_s": _cpu() - cpu}
    with LiveView(scenario, port=0, rate=rate) as view:
        sub = _subscriber(view.url, topics)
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


def _distributed(options: ScenarioOptions, topics: list[str] | None, rate: float) -> dict[str, Any]:
    """One distributed run; `topics` None: no view."""
    from coop.results.live import free_port
    from coop.run.launcher import run_distributed

    if topics is None:
        return {"steps_per_s": run_distributed(options)["steps_per_s"]}
    port = free_port("127.0.0.1")
    sub = _subscriber(f"ws://127.0.0.1:{port}", topics)  # it connects once the server listens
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
    """`repeat` interleaved rounds of runs of case 2 (`seconds` simulated), one per VARIANTS;
    module docstring."""
    if mode not in MODES:
        raise ValueError(f"mode {mode!r} (valid: {', '.join(MODES)})")
    options = validated(
        ScenarioOptions, {"scenario": "case2", "seconds": seconds, "backend": backend}, "options"
    )
    run = _inprocess if mode == "inprocess" else _distributed
    topics = {v: None if v == "off" else _topics(options, v) for v in VARIANTS}
    run(options, None, rate)  # a first run compiles and caches: out of the figures
    runs: dict[str, list[dict[str, Any]]] = {v: [] for v in VARIANTS}
    for _ in range(repeat):
        for v in VARIANTS:
            runs[v].append(run(options, topics[v], rate))
    median = {v: statistics.median(r["steps_per_s"] for r in runs[v]) for v in VARIANTS}
    out: dict[str, Any] = {
        "mode": mode,
        "backend": backend,
        "seconds": seconds,
        "rate_hz": rate if mode == "inprocess" else LIVE_HZ,
        "layout_topics": topics["layout"],
        "runs": runs,
        "median_steps_per_s": median,
        "ratio": {v: median[v] / median["off"] for v in VARIANTS[1:]},
    }
    if mode == "inprocess":
        steps = options.steps
        cpu = {v: statistics.median(1e6 * r["cpu_s"] / steps for r in runs[v]) for v in VARIANTS}
        out["median_cpu_us_per_step"] = cpu
        out["cpu_us_per_publication"] = {}
        for v in VARIANTS[1:]:
            published = statistics.median(r["published"] for r in runs[v])
            out["cpu_us_per_publication"][v] = (
                (cpu[v] - cpu["off"]) * steps / published if published else None
            )
    return out
