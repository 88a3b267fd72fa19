"""The step timelines (coop.core.timeline) and the critical path read from them
(coop.bench.timeline): on synthetic marks whose segments are known exactly."""

import numpy as np
import pytest

from coop.bench.timeline import SEGMENTS, critical_path
from coop.core import timeline
from coop.core.errors import CoopError

STEPS = 200
# One step: the server publishes at 0 us; agent a takes its sensing at 100 + 10 a us, has its
# inputs 20 us later, computes for 300 + 50 a us, encodes for 10 us; the server has the last
# command 40 us after the last agent's put began, steps for 200 us, turns for 15 us.
SERVER_CPU_PUBLISH, SERVER_STEP, SERVER_TURN = 30e-6, 200e-6, 15e-6


def _write(directory, agents=3):
    server = timeline.Timeline("server", timeline.SERVER_POINTS, STEPS)
    others = [timeline.Timeline(f"agent{a}", timeline.AGENT_POINTS, STEPS) for a in (1, 2, 3)]
    t = 1.0
    c_server, c_agent = 0.0, [0.0, 0.0, 0.0]  # CPU clocks: they only add up
    for k in range(STEPS):
        ends = []
        for a, tl in enumerate(others[:agents], start=1):
            sensing = t + 100e-6 + 10e-6 * a
            inputs = sensing + 20e-6
            computed = inputs + 300e-6 + 50e-6 * a
            sending = computed + 10e-6
            tl.wall[k] = (sensing, inputs, computed, sending)
            c = c_agent[a - 1]
            tl.cpu[k] = (c, c + 5e-6, c + 5e-6 + 300e-6 + 50e-6 * a, c + 15e-6 + 300e-6 + 50e-6 * a)
            c_agent[a - 1] = c + 1e-3
            ends.append(sending)
        commands = max(ends) + 40e-6
        stepped = commands + SERVER_STEP
        server.wall[k] = (t, t + 50e-6, commands, stepped)
        c = c_server
        server.cpu[k] = (c, c + SERVER_CPU_PUBLISH, c + SERVER_CPU_PUBLISH + 1e-6,
                         c + SERVER_CPU_PUBLISH + 1e-6 + SERVER_STEP)  # fmt: skip
        c_server = c + SERVER_CPU_PUBLISH + 1e-6 + SERVER_STEP + SERVER_TURN
        t = stepped + SERVER_TURN
    for tl in [server, *others[:agents]]:
        tl.save(directory)


def test_the_critical_path_goes_through_the_last_agent_and_adds_up_to_the_step(tmp_path):
    _write(tmp_path)
    path = critical_path(tmp_path)
    seg = {name: row["wall_median_us"] for name, row in path["segments"].items()}
    assert list(seg) == list(SEGMENTS)
    # agent 3 is the last: sensing at 130 us, compute 450 us
    assert seg["sensing out"] == pytest.approx(130.0)
    assert seg["neighbour wait"] == pytest.approx(20.0)
    assert seg["agent compute"] == pytest.approx(450.0)
    assert seg["agent publish"] == pytest.approx(10.0)
    assert seg["command hop"] == pytest.approx(40.0)
    assert seg["server step"] == pytest.approx(200.0)
    assert seg["server turn"] == pytest.approx(15.0)
    assert sum(seg.values()) == pytest.approx(path["step_wall_median_us"])
    assert path["steps"] == STEPS - 1 - int(0.1 * (STEPS - 1))  # the last has no next step
    # one core per process: the path's CPU, the server's (publish 30, step 200, turn 15; the
    # 1 us between its publish and its last command is not on the path) and agent 3's (5 + 450
    # + 10)
    cpu = 30 + 200 + 15 + 5 + 450 + 10
    assert path["path_cpu_median_us"] == pytest.approx(cpu, abs=1.0)
    assert path["two_hops_us"] == pytest.approx(80.0)
    assert path["projected_steps_per_s"] == pytest.approx(1e6 / (cpu + 80.0), rel=1e-3)


def test_a_timeline_keeps_its_steps_in_fixed_memory_and_is_off_without_the_variable(
    tmp_path, monkeypatch
):
    tl = timeline.Timeline("server", timeline.SERVER_POINTS, 10**9)
    assert tl.wall.shape == (timeline.MAX_STEPS, len(timeline.SERVER_POINTS))
    tl.mark(timeline.MAX_STEPS, 0)  # past the end: ignored
    tl.mark(3, 1)
    assert np.isfinite(tl.wall[3, 1]) and np.isnan(tl.wall[3, 0])
    monkeypatch.delenv(timeline.ENV, raising=False)
    assert timeline.from_env("server", timeline.SERVER_POINTS, 10) is None
    timeline.save_to_env(tl)  # nowhere to write: nothing written
    monkeypatch.setenv(timeline.ENV, str(tmp_path))
    timeline.save_to_env(timeline.from_env("agent1", timeline.AGENT_POINTS, 10))
    assert (tmp_path / "agent1.npz").exists()


def test_a_directory_without_timelines_is_refused(tmp_path):
    with pytest.raises(CoopError, match="no server and agent timelines"):
        critical_path(tmp_path)
