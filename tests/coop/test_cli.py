"""The command line: one-line errors with exit codes, and the topology report."""

import json

import pytest
from typer.testing import CliRunner

from cli import app
from coop.scenario.scenarios import TOPOLOGY_DIR

runner = CliRunner()


def _err(result) -> str:
    return result.stderr if result.stderr else result.output


@pytest.mark.parametrize(
    "args,message",
    [
        (["simulate", "case3"], "unknown scenario 'case3' (valid: case1, case2)"),
        (["simulate", "case2", "--topology", "nowhere.yaml"], "topology file not found"),
        (["simulate", "case2", "--control", "psychic"], "field 'control'"),
        (["simulate", "case2", "--seconds", "-1"], "field 'seconds'"),
        (
            ["agent", "--id", "9", "case2"],
            "agent id 9 is not in topology 'ring4' (ids: 1, 2, 3, 4)",
        ),
    ],
)
def test_bad_input_is_one_line_and_exit_code_2(args, message):
    result = runner.invoke(app, args)
    assert result.exit_code == 2, result.output
    text = _err(result).strip()
    assert message in text
    assert len(text.splitlines()) == 1 and "Traceback" not in text


def test_bad_topology_file_names_the_problem(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "version: 1\nname: bad\nagents:\n  - {id: 1, robot: ur5_base, leader: true}\n"
        "  - {id: 2, robot: ur5_base}\nedges: [[1, 3]]\n"
    )
    result = runner.invoke(app, ["topology", "check", str(bad)])
    assert result.exit_code == 2
    assert "unknown" in _err(result) and "3" in _err(result)


def test_topology_check_prints_spectrum_lambda_and_the_gain_report():
    result = runner.invoke(app, ["topology", "check", str(TOPOLOGY_DIR / "ring4.yaml")])
    assert result.exit_code == 0, result.output
    out = result.output
    assert "Laplacian spectrum: 0.0000 2.0000 2.0000 4.0000" in out
    assert "lambda_L = 0.1864" in out
    assert "condition (31) not met" in out  # the paper's gains do not meet it: warn, not refuse


def test_simulate_json_has_the_documented_keys():
    result = runner.invoke(app, ["simulate", "case2", "--seconds", "0.05", "--json"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output)
    for key in (
        "scenario",
        "control",
        "n_agents",
        "steps",
        "dt",
        "seed",
        "wall_s",
        "steps_per_s",
        "observer_error_final",
        "task_error_final",
        "task_rate_error_final",
        "internal_force_error_final",
        "internal_force_estimation_error_final",
        "internal_force_peak",
        "internal_force_final",
        "kappa_peak",
        "kappa_final",
        "observer_settle_s",
        "task_settle_s",
        "force_settle_s",
        "state_hash",
    ):
        assert key in summary, key
    assert len(summary["internal_force_final"]) == 4
    assert all(len(row) == 6 for row in summary["internal_force_final"])
    assert summary["steps"] == 50


def test_bench_lists_its_load_and_soak_commands_and_keeps_its_own_options():
    result = runner.invoke(app, ["bench", "--help"])
    assert result.exit_code == 0, result.output
    for word in ("load", "soak", "--agents", "--seconds"):
        assert word in result.output, word


@pytest.mark.slow
def test_bench_soak_json_reports_steps_memory_per_process_and_step_windows():
    from coop.run.launcher import free_port_block

    port = free_port_block(5, start=7800)  # away from the other distributed tests' 7650
    result = runner.invoke(
        app, ["bench", "soak", "--seconds", "0.5", "--window", "1", "--port", str(port), "--json"]
    )
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert out["steps"] == out["steps_expected"] == 500 and out["lost_steps"] == 0
    assert out["error"] is None and out["torque_reused"] == 0  # no impairments: nothing held
    assert out["step_us_window_medians"] and out["step_drift"] > 0
    assert set(out["memory"]) >= {"server", "agent 1", "agent 4"}  # sampled once a second
    for fig in out["memory"].values():
        assert fig["peak_rss_mb"] >= fig["rss_end_mb"] > 0
