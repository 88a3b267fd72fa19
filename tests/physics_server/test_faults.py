"""Agent faults under the server's policies (physics_server.process): abort names the agent and
the step; hold reuses the lost robot's last torque, a restarted `coop agent --rejoin` takes the
robot back and the team converges again; an exception inside an agent's step is reported by
name; wall-clock mode paces the steps and reports late commands and per-link latency.

Real processes on loopback (slow); each test checks that no child outlives it.
"""

import os
import signal
import subprocess

import pytest

from coop.core.config import Gains, NoiseConfig
from coop.run.launcher import (
    RunFailed,
    agent_argv,
    free_port_block,
    process_alive,
    run_distributed,
)
from coop.scenario.scenarios import TOPOLOGY_DIR, ScenarioOptions

pytestmark = pytest.mark.slow


def _options(seconds: float, **kw) -> ScenarioOptions:
    return ScenarioOptions(
        scenario="case2", topology=str(TOPOLOGY_DIR / "ring4.yaml"), seconds=seconds, **kw
    )


def test_an_exception_in_an_agent_step_aborts_the_run_naming_agent_step_and_error():
    pids = {}
    with pytest.raises(RunFailed) as info:
        run_distributed(
            _options(1.0), on_started=pids.update, agent_args={2: ["--fail-at-step", "300"]}
        )
    message = str(info.value)
    assert "agent 2 failed at step 300" in message and "injected fault" in message, message
    assert info.value.summary["steps"] == 300  # everything up to the fault is in the summary
    assert not any(process_alive(p) for p in pids.values())


def test_hold_without_rejoin_aborts_after_the_hold_steps():
    pids = {}

    def kill_agent_3(k: int, _n: int) -> None:
        if k >= 400 and process_alive(pids[3]):
            os.kill(pids[3], signal.SIGKILL)

    with pytest.raises(RunFailed) as info:
        run_distributed(
            _options(3.0),
            on_started=pids.update,
            progress=kill_agent_3,
            server_args=["--on-agent-loss", "hold", "--hold-steps", "300"],
        )
    message = str(info.value)
    assert "agent 3 died at step" in message and "not back after 300 held steps" in message
    summary = info.value.summary
    (hold,) = summary["agent_holds"]
    assert hold["agent"] == 3 and hold["to_step"] is None
    assert summary["steps"] == hold["from_step"] + 301  # held 300 steps, aborted at the next
    assert summary["torque_reused"] >= 300
    assert not any(process_alive(p) for p in pids.values())


def test_a_killed_agent_restarted_with_rejoin_takes_its_robot_back_and_the_team_converges():
    """Kill agent 3 at t = 2 s of case 2 (K_pi = 1, noise off), restart it with --rejoin: the
    server holds robot 3's torque meanwhile, the new process re-initialises its estimates from
    its neighbours, and by t = 10 s the team is converged again. Measured (16 s): the hold
    lasts ~310 steps; final observer error 5.4e-3 (7.5e-4 without the fault), task 2.0e-3
    (2.8e-4), force 0.06 N (0.11 N): the rejoined robot restarts its adaptation from its prior
    and its estimates from its neighbours', so it converges again, more slowly. At 10 s:
    observer 1.4e-2.

    The numpy step, on purpose: the hold lasts as many steps as the lockstep makes while the
    new process starts, and the thresholds are for a hold of ~310 steps. With the compiled step
    (faster steps, and numba's import and cached kernels in the start-up) the hold measured
    700-1500 steps under load, and the team had not recovered as far (once: 1196 held steps,
    observer 5.0e-2 at 16 s; once ~1000 steps, 3.2e-2 at 10 s): a longer hold is a bigger
    fault, not a different mechanism. Bounding the hold in steps (a faster agent start, or the
    server pacing while it holds) is open."""
    opts = _options(10.0, gains=Gains(k_pi=1.0), noise=NoiseConfig(enabled=False), backend="numpy")
    port = free_port_block(5, start=7900)
    run = f"rejoin{os.getpid()}"
    pids: dict[int, int] = {}
    restarted: dict[int, subprocess.Popen] = {}

    def kill_and_restart(k: int, _n: int) -> None:
        if k >= 2000 and not restarted:
            os.kill(pids[3], signal.SIGKILL)
            restarted[3] = _rejoiner(opts, 3, run, port)

    summary = _run_holding(
        opts, restarted, port=port, run=run, on_started=pids.update, progress=kill_and_restart
    )
    assert restarted[3].returncode == 0  # it finished with the team
    (hold,) = summary["agent_holds"]
    assert hold["agent"] == 3 and 2000 <= hold["from_step"] < hold["to_step"] < 10000
    assert summary["steps"] == 10000 and summary["state_hash"] is not None
    assert summary["torque_reused"] == hold["to_step"] - hold["from_step"]
    assert summary["observer_error_final"] < 3e-2
    assert summary["task_error_final"] < 5e-3
    assert summary["internal_force_error_final"] < 1.0
    assert not any(process_alive(p) for p in pids.values())


def _rejoiner(opts, agent_id: int, run: str, port: int, *endpoints: str) -> subprocess.Popen:
    return subprocess.Popen(
        agent_argv(opts, agent_id, run, port, rejoin=True) + list(endpoints),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )


def _run_holding(opts, rejoiners: dict[int, subprocess.Popen], **kw) -> dict:
    """run_distributed(opts, **kw) under the hold policy (8000 steps at most); the rejoiners the
    test's callbacks started meanwhile (`rejoiners`) are waited for, however the run ends."""
    try:
        return run_distributed(
            opts, server_args=["--on-agent-loss", "hold", "--hold-steps", "8000"], **kw
        )
    finally:
        for proc in rejoiners.values():
            proc.wait(timeout=20)


def test_two_neighbouring_agents_killed_at_once_both_rejoin_and_the_team_converges():
    """Agents 1 (the leader) and 2, neighbours, SIGKILLed at the same observed step (t >= 2 s)
    and both restarted with --rejoin: each is told by the server's Sensing that the other is
    held, so neither waits for the other's estimate (agents.node: the absent neighbour's edge
    adds nothing until its first estimate); both take their robots back and the team
    converges with the one-loss test's thresholds (same options, numpy step: its docstring)."""
    opts = _options(10.0, gains=Gains(k_pi=1.0), noise=NoiseConfig(enabled=False), backend="numpy")
    port = free_port_block(5, start=7900)
    run = f"rejoin2x{os.getpid()}"
    pids: dict[int, int] = {}
    restarted: dict[int, subprocess.Popen] = {}

    def kill_two_and_restart(k: int, _n: int) -> None:
        if k >= 2000 and not restarted:
            os.kill(pids[1], signal.SIGKILL)
            os.kill(pids[2], signal.SIGKILL)
            restarted.update({i: _rejoiner(opts, i, run, port) for i in (1, 2)})

    summary = _run_holding(
        opts, restarted, port=port, run=run, on_started=pids.update, progress=kill_two_and_restart
    )
    assert [p.returncode for p in restarted.values()] == [0, 0]  # both finished with the team
    holds = {h["agent"]: h for h in summary["agent_holds"]}
    assert sorted(holds) == [1, 2] and len(summary["agent_holds"]) == 2
    for h in holds.values():
        assert 2000 <= h["from_step"] < h["to_step"] < 10000, h
    assert summary["steps"] == 10000 and summary["state_hash"] is not None
    held = sum(h["to_step"] - h["from_step"] for h in holds.values())
    # a robot's Command of its first held step may have come before its death was seen: used
    assert held - 2 <= summary["torque_reused"] <= held
    print(
        {h["agent"]: (h["from_step"], h["to_step"]) for h in holds.values()},
        {k: summary[k] for k in ("observer_error_final", "task_error_final")},
        summary["internal_force_error_final"],
    )
    assert summary["observer_error_final"] < 3e-2
    assert summary["task_error_final"] < 5e-3
    assert summary["internal_force_error_final"] < 1.0
    assert not any(process_alive(p) for p in pids.values())


def _stderr_path(pid: int) -> str:
    """The file a child writes its stderr to (the launcher's log of the server)."""
    return os.readlink(f"/proc/{pid}/fd/2")


def test_a_stopped_agents_token_vanishing_after_its_rejoiner_was_admitted_holds_nothing():
    """Per-process liveliness tokens: agent 3 is stopped (SIGSTOP: it keeps its token) and held
    on the step deadline; a rejoiner takes robot 3 back; then the stopped process is SIGKILLed,
    its token vanishes: the server counts the rejoiner's token, so nothing is held again and
    the run ends normally with one hold (before, the same key: the rejoiner was held and told
    to leave)."""
    opts = _options(5.0, backend="numpy")
    port = free_port_block(5, start=7900)
    run = f"stopped{os.getpid()}"
    pids: dict[str, int] = {}
    state: dict[str, object] = {}
    rejoiner: dict[int, subprocess.Popen] = {}

    def stop_rejoin_kill(k: int, _n: int) -> None:
        if k >= 500 and not rejoiner:
            os.kill(pids["agent 3"], signal.SIGSTOP)
            # the stopped process still listens on agent 3's port (port + 3): the rejoiner
            # listens on another and connects to the server and both its neighbours itself
            links = [a for j in (0, 2, 4) for a in ("--connect", f"tcp/127.0.0.1:{port + j}")]
            listen = f"tcp/127.0.0.1:{free_port_block(1, start=port + 5)}"
            rejoiner[3] = _rejoiner(opts, 3, run, port, "--listen", listen, *links)
            state["log"] = _stderr_path(pids["server"])
        elif rejoiner and "killed" not in state:
            with open(str(state["log"])) as log:
                if "agent 3 rejoined at step" in log.read():
                    os.kill(pids["agent 3"], signal.SIGKILL)
                    state["killed"] = k

    summary = _run_holding(
        opts,
        rejoiner,
        port=port,
        run=run,
        deadline=1.0,
        on_children=pids.update,
        progress=stop_rejoin_kill,
    )
    assert "killed" in state, "the rejoiner was not admitted before the run ended"
    assert rejoiner[3].returncode == 0
    (hold,) = summary["agent_holds"]
    assert hold["agent"] == 3 and hold["to_step"] is not None
    assert hold["to_step"] <= state["killed"]  # type: ignore[operator]
    assert summary["steps"] == 5000 and "error" not in summary
    assert not any(process_alive(p) for p in pids.values())


def test_realtime_mode_paces_the_steps_and_reports_latency_per_link():
    """--realtime 0.25: 0.5 s simulated in no less than 2 s of wall time (the server's own
    clock, from the first step's end); every server <-> agent link has its measured latency;
    late commands (if any) kept the previous torque and were counted."""
    summary = run_distributed(_options(0.5), server_args=["--realtime", "0.25"])
    assert summary["steps"] == 500 and summary["realtime"] == 0.25
    assert summary["wall_s"] >= 0.5 / 0.25 * 0.98  # paced: no faster than its slots
    assert set(summary["command_latency"]) == {f"server<->{i}" for i in (1, 2, 3, 4)}
    for link in summary["command_latency"].values():
        assert 0 < link["p50_ms"] <= link["p99_ms"]
    assert summary["commands_late"] == sum(summary["commands_late_by_agent"].values())
    assert summary["torque_reused"] == summary["commands_late"]


def test_realtime_mode_counts_the_commands_of_a_stopped_agent_late_and_finishes():
    """--realtime 0.05 (20 ms slots: the team keeps up, measured 0 late commands). Agent 3 is
    stopped (SIGSTOP) once the server reports step 100 and continued (SIGCONT) once it reports
    100 steps more: the paced server does not wait, it advances with the previous torques and
    counts each missing command late (the whole team's: its neighbours wait for agent 3's
    estimates); then the team catches up and the run ends normally. Measured: ~130 late
    commands per agent. The stop (~2 s) is shorter than the 5 s deadline: late is not lost."""
    pids: dict[int, int] = {}
    stop: dict[str, int] = {}

    def stop_then_continue_agent_3(k: int, _n: int) -> None:
        if "at" not in stop and k >= 100:
            os.kill(pids[3], signal.SIGSTOP)
            stop["at"] = k
        elif "at" in stop and "until" not in stop and k >= stop["at"] + 100:
            os.kill(pids[3], signal.SIGCONT)
            stop["until"] = k

    summary = run_distributed(
        _options(0.4),
        on_started=pids.update,
        progress=stop_then_continue_agent_3,
        server_args=["--realtime", "0.05"],
    )
    assert stop["until"] >= stop["at"] + 100  # it was stopped, and continued, mid-run
    assert summary["steps"] == 400 and summary["state_hash"] is not None
    late = summary["commands_late_by_agent"]
    assert late["3"] > 0 and all(n > 0 for n in late.values()), late
    assert summary["commands_late"] == sum(late.values())
    assert summary["torque_reused"] == summary["commands_late"]


def test_a_hung_agent_is_lost_in_wall_clock_mode_too():
    """Late is not lost: in wall-clock mode a command that misses its slot keeps the previous
    torque, but an agent silent for the whole deadline (SIGSTOP) ends the run, named."""
    pids = {}

    def hang_agent_3(k: int, _n: int) -> None:
        if k >= 300 and pids.get(3):
            os.kill(pids.pop(3), signal.SIGSTOP)

    with pytest.raises(RunFailed) as info:
        run_distributed(
            _options(5.0),
            on_started=pids.update,
            progress=hang_agent_3,
            deadline=1.0,
            server_args=["--realtime", "0.2"],
        )
    assert "agent 3 sent no command for 1 s" in str(info.value), str(info.value)
