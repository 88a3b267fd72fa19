"""Real-time scheduling of the lockstep's processes (`--rt-priority`, coop/run/priority.py):
refused in one line before anything runs when out of range or not permitted; when permitted,
the server's and the agents' threads run under SCHED_FIFO and the run is the in-process one,
bit for bit."""

import os

import pytest
from typer.testing import CliRunner

from cli import app
from coop.core.errors import ConfigError
from coop.run import priority
from coop.run.inprocess import run_inprocess
from coop.run.launcher import run_distributed
from coop.scenario.scenarios import ScenarioOptions, build_scenario

runner = CliRunner()


@pytest.mark.parametrize("value", ["0", "100"])
def test_a_priority_out_of_range_is_one_line_and_exit_2_before_a_run_directory(value, tmp_path):
    out = tmp_path / "run"
    result = runner.invoke(
        app, ["run", "case2", "--seconds", "0.01", "--rt-priority", value, "--out", str(out)]
    )
    assert result.exit_code == 2, result.output
    assert f"--rt-priority {value}: a SCHED_FIFO priority is 1..99" in result.output
    assert len(result.output.strip().splitlines()) == 1 and not out.exists()


def test_a_user_without_the_right_is_told_what_it_needs(monkeypatch):
    monkeypatch.setattr(priority, "_capable", lambda: False)
    monkeypatch.setattr(priority.resource, "getrlimit", lambda _which: (0, 0))
    with pytest.raises(ConfigError, match=r"may not use real-time scheduling .*ulimit -r"):
        priority.check(10)
    monkeypatch.setattr(priority.resource, "getrlimit", lambda _which: (20, 20))
    priority.check(10)  # an rtprio limit of 20 allows 10


def _permitted() -> bool:
    try:
        priority.check(10)
    except ConfigError:
        return False
    return True


@pytest.mark.slow
@pytest.mark.skipif(not _permitted(), reason="this user may not use SCHED_FIFO")
def test_a_run_under_real_time_scheduling_is_the_inprocess_run(monkeypatch):
    """The processes inherit $COOP_RT_PRIORITY as `coop run` hands it to them; each sets its
    policy first thing: once the run steps, every process of it is SCHED_FIFO (from /proc)."""
    monkeypatch.setenv(priority.ENV, "10")
    opts = ScenarioOptions(scenario="case2", seconds=0.3)
    pids: dict[str, int] = {}
    policies: dict[str, int] = {}

    def look(k: int, _n: int) -> None:
        if k >= 100 and not policies:  # stepping: every process has set its policy
            policies.update({name: os.sched_getscheduler(pid) for name, pid in pids.items()})

    distributed = run_distributed(opts, on_children=pids.update, progress=look)
    assert distributed["state_hash"] == run_inprocess(build_scenario(opts)).summary["state_hash"]
    assert set(policies) == {"server", "agent 1", "agent 2", "agent 3", "agent 4"}
    assert set(policies.values()) == {os.SCHED_FIFO}
