"""The command line: one-line errors with exit codes, --debug, the recording flags, help that
fits the terminal, an agent's path that never loads the physics, and the topology report."""

import json
import os
import subprocess
import sys

import pytest
import typer
from typer.testing import CliRunner

from cli import app
from coop.bench.floor import DESIGNS
from coop.bench.timeline import SEGMENTS
from coop.core.errors import ConfigError
from coop.scenario.scenarios import TOPOLOGY_DIR

runner = CliRunner()


def _err(result) -> str:
    return result.stderr if result.stderr else result.output


@pytest.mark.parametrize(
    "args,message",
    [
        (["simulate", "case3"], "unknown scenario 'case3' (valid: case1, case2)"),
        (["simulate", "case2", "--topology", "nowhere.yaml"], "topology file not found"),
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
    assert "Laplacian spectrum (L = D - A): 0.0000 2.0000 2.0000 4.0000" in out
    assert "lambda_L = 0.1864: the smallest eigenvalue of L (x) I_Np + Pi*" in out
    assert "alpha = 2.192" in out
    assert "needs k_sigma < 0.0582, has 4: not met" in out  # the paper's gains: warn, not refuse


def test_topology_check_reports_the_layer_0_delay_margin_of_each_law():
    """agents.delay_margin's predictions for the default gains (k_p = 1000, k_d = 100): ring4
    is stable at every delay, ring8 up to 87 steps; the printed law has none to report."""
    ring4 = runner.invoke(app, ["topology", "check", str(TOPOLOGY_DIR / "ring4.yaml")]).output
    ring8 = runner.invoke(app, ["topology", "check", str(TOPOLOGY_DIR / "ring8.yaml")]).output
    assert "layer 0 delay margin (linearised; dt = 1 ms;" in ring4
    assert "  linear (k_p e_p + k_d e_v, k_p = 1000, k_d = 100): stable at every delay\n" in ring4
    assert "  linear (k_p e_p + k_d e_v, k_p = 1000, k_d = 100): 87 steps (87 ms)" in ring8
    assert "  paper: no linear margin: eq. (15) has no linearisation" in ring8
    assert "  in use: " in ring8


def test_simulate_json_has_the_documented_keys(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # its run directory goes to tmp_path/runs/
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
    (run_dir,) = (tmp_path / "runs").glob("*-case2-simulate")
    assert json.loads((run_dir / "summary.json").read_text())["state_hash"] == summary["state_hash"]


def test_bench_lists_its_load_and_soak_commands_and_keeps_its_own_options():
    result = runner.invoke(app, ["bench", "--help"])
    assert result.exit_code == 0, result.output
    for word in ("load", "soak", "--agents", "--seconds"):
        assert word in result.output, word


@pytest.mark.slow
def test_bench_soak_json_reports_steps_memory_per_process_and_step_windows(tmp_path, monkeypatch):
    from coop.wire.ports import free_port_block

    monkeypatch.chdir(tmp_path)  # where a server making its own run directory would put it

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
    assert not (tmp_path / "runs").exists()  # the launcher's server records only when told to


@pytest.mark.slow
def test_bench_json_reports_each_backend_the_server_and_the_zenoh_floor(tmp_path, monkeypatch):
    """Figures, not timings: every figure present and positive, and per backend the distributed
    run has the in-process run's state hash."""
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(
        app, ["bench", "--agents", "2", "--seconds", "0.5", "--floor-seconds", "0.5", "--json"]
    )
    assert result.exit_code == 0, result.output
    out = json.loads(result.output)
    assert set(out["backends"]) == {"numpy", "numba"}
    for figures in out["backends"].values():
        assert figures["same_state_hash"] is True
        for key in ("inprocess_steps_per_s", "distributed_steps_per_s", "agent_step_us_median"):
            assert figures[key] > 0, key
        assert figures["ratio"] == pytest.approx(
            figures["distributed_steps_per_s"] / figures["inprocess_steps_per_s"]
        )
        assert figures["realtime_factor"] == pytest.approx(
            figures["distributed_steps_per_s"] * 1e-3
        )
        cpu = figures["distributed_cpu_us_per_step"]  # 100-step reports: 300 steps timed
        assert cpu["server"] > 0 and cpu["agent_median"] > 0
        assert cpu["total"] >= cpu["server"] + cpu["agent_median"]
    assert out["server_step_us"]["median"] > 0
    native = out["native_floor"]
    assert native["native_us"] == pytest.approx(native["mujoco_us"] + native["pinocchio_us"])
    assert native["compiled_us"] == pytest.approx(native["native_us"] + native["kernels_us"])
    # the robustness sweep's wall time at the floor: for a team of its size (4) only
    assert "sweep_steps" not in native and "sweep_bound_min" not in native
    assert set(out["zenoh_floor_steps_per_s"]) == {"default", "tuned"}
    assert all(v > 0 for v in out["zenoh_floor_steps_per_s"].values())
    assert {f["design"] for f in out["zenoh_floor"] if f["profile"] == "tuned"} == set(DESIGNS)
    for figures in out["backends"].values():
        ratio = figures["distributed_steps_per_s"] / out["zenoh_floor_steps_per_s"]["tuned"]
        assert figures["floor_ratio"] == pytest.approx(ratio)
        path = figures["critical_path"]
        assert set(path["segments"]) == set(SEGMENTS) and path["steps"] > 0
        assert path["projected_step_us"] == pytest.approx(
            path["path_cpu_median_us"] + path["two_hops_us"]
        )
    assert out["machine_before"]["cores"] == os.cpu_count()


@pytest.mark.parametrize(
    "args,message",
    [
        (
            ["simulate", "case2", "--control", "psychic"],
            "Invalid value for '--control': 'psychic' is not one of 'kinematic', "
            "'interaction'. (see `coop simulate --help`)",
        ),
        (
            ["bench", "--backend", "fortran"],
            "Invalid value for '--backend': 'fortran' is not one of 'numpy', 'numba'. "
            "(see `coop bench --help`)",
        ),
        (
            ["simulate", "case2", "--nope"],
            "No such option: --nope (Possible options: --no-noise, --noise) "
            "(see `coop simulate --help`)",
        ),
        (["topology", "check"], "Missing argument 'path'. (see `coop topology check --help`)"),
    ],
)
def test_a_usage_error_is_one_line_naming_the_option_and_the_choices(args, message):
    """Choices are typed (coop.cli.options): typer refuses one not in the list before anything
    runs; click's usage errors are one line (cli.py), exit code 2."""
    result = runner.invoke(app, args, prog_name="coop")
    assert result.exit_code == 2
    assert _err(result).strip().splitlines() == [f"error: {message}"]


def test_coop_alone_shows_the_help():
    result = runner.invoke(app, [], prog_name="coop")
    assert "Usage: coop [OPTIONS] COMMAND" in result.output and "simulate" in result.output


def test_debug_shows_the_error_itself_instead_of_the_line():
    result = runner.invoke(app, ["--debug", "simulate", "case3"])
    assert result.exit_code != 0
    assert isinstance(result.exception, ConfigError)


@pytest.mark.parametrize("command", ["simulate", "run", "server"])
def test_recording_is_one_flag_pair_on_by_default(command):
    params = {p.name: p for p in typer.main.get_command(app).commands[command].params}
    record = params["record"]
    assert (record.opts, record.secondary_opts, record.default) == (
        ["--record"],
        ["--no-record"],
        True,
    )
    assert "out" in params


@pytest.mark.parametrize(
    "args,message",
    [
        (["--no-record", "--out", "x"], "--out and --no-record exclude each other"),
        (["--record-dir", "x", "--out", "y"], "--record-dir excludes --out and --no-record"),
        (["--record-dir", "x", "--no-record"], "--record-dir excludes --out and --no-record"),
    ],
)
def test_server_recording_options_that_exclude_each_other(tmp_path, monkeypatch, args, message):
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["server", "case2", "--seconds", "0.01", *args])
    assert result.exit_code == 2, result.output
    assert _err(result).strip() == f"error: {message}"
    assert list(tmp_path.iterdir()) == []  # no run directory made


@pytest.mark.parametrize(
    "args", [[], ["run"], ["server"], ["bench"], ["bench", "load"], ["topology", "check"]]
)
def test_help_fits_the_terminal_and_keeps_the_units(args):
    result = runner.invoke(app, [*args, "--help"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert max(len(line) for line in lines) <= 80
    if "Commands:" in lines:  # one line per command: its help is not broken across lines
        listed = lines[lines.index("Commands:") + 1 :]
        assert listed and all(line.startswith("  ") and line[2] != " " for line in listed)
    if args in (["run"], ["server"]):
        assert "simulated time [s]" in result.output  # not taken for markup


def test_the_agent_command_never_loads_the_physics():
    """`coop agent` (cli, its body and everything it builds, up to the Zenoh session) leaves
    mujoco and physics_server unimported: an agent process never loads the physics."""
    probe = """
import sys
import agents.process
from agents.process import AgentOutcome
agents.process.run_agent = lambda config, *a, **k: AgentOutcome(0, "finished")
from typer.testing import CliRunner
from cli import app
result = CliRunner().invoke(app, ["agent", "--id", "2", "case2"])
assert result.exit_code == 0, result.output
print(sorted(m for m in sys.modules if m.split(".")[0] in ("mujoco", "physics_server")))
"""
    proc = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "[]"
