"""Results from a run directory: the paper's figures show the recorded data, the CSV export
reads back exactly, the video has duration x fps frames, replay confirms or refutes a run."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from cli import app
from coop.results.export import export_csv
from coop.results.plots import REPORT_FILE, figure_specs, has_impairments, plot_run
from coop.results.render import frame_steps, snapshot_instants
from coop.results.rundir import SUMMARY_FILE, load_run
from coop.scenario.scenarios import ScenarioOptions, build_scenario

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()
PAPER_FIGURES = (
    "errors",
    "torques",
    "internal_forces",
    "internal_force_estimation_error",
    "internal_force_tracking_error",
    "kappa",
    "adaptation",  # not in the paper: the gravity mismatch the adaptation works off
)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A short recorded case-2 run (0.3 s, with noise)."""
    out = tmp_path_factory.mktemp("results") / "case2"
    result = runner.invoke(
        app, ["simulate", "case2", "--seconds", "0.3", "--json", "--out", str(out)]
    )
    assert result.exit_code == 0, result.output
    return out


def _expected_series(run) -> dict[str, list[list[tuple[str, np.ndarray]]]]:
    """What each figure must show, per panel: (label, y) computed here from load_run's arrays."""
    ids = run.ids
    h = run["h_int_true"]
    d = run.header.h_int_d
    est = np.linalg.norm(run["h_int_hat"] - h, axis=2)
    track = np.linalg.norm(h - d[None], axis=2)
    forces = []
    for a in range(len(ids)):
        panel = [(f"f_{ax}", h[:, a, c]) for c, ax in enumerate("xyz")]
        panel += [(f"f_{ax} desired", np.full(run.n, d[a, c])) for c, ax in enumerate("xyz")]
        window = int(round(1.0 / run.dt))
        for c, ax in enumerate("xyz"):  # the 1 s moving RMS of the error about the desired
            e2 = (h[:, a, c] - d[a, c]) ** 2
            rms = np.array(
                [np.sqrt(e2[max(0, k - window + 1) : k + 1].mean()) for k in range(run.n)]
            )
            panel += [
                (f"f_{ax} desired + RMS", d[a, c] + rms),
                (f"f_{ax} desired - RMS", d[a, c] - rms),
            ]
        forces.append(panel)
    return {
        "errors": [
            [("observer", run["observer_error"])],
            [("task", run["task_error"])],
            [("task rate", run["task_rate_error"])],
        ],
        "torques": [[(None, run.tau[i][:, j]) for j in range(run.tau[i].shape[1])] for i in ids],
        "internal_forces": forces,
        "internal_force_estimation_error": [[(f"robot {i}", est[:, a]) for a, i in enumerate(ids)]],
        "internal_force_tracking_error": [[(f"robot {i}", track[:, a]) for a, i in enumerate(ids)]],
        "kappa": [[(f"robot {i}", run["kappa"][:, a]) for a, i in enumerate(ids)]],
        "adaptation": [
            [(f"robot {i}", run["gravity_mismatch"][:, a]) for a, i in enumerate(ids)],
            [(f"robot {i}", run["pi_error_identifiable"][:, a]) for a, i in enumerate(ids)],
        ],
    }


def test_the_summary_rms_is_the_rms_of_the_recorded_errors_over_the_last_second(run_dir):
    run = load_run(run_dir)
    last = slice(max(0, run.n - int(round(1.0 / run.dt))), run.n)
    h, d = run["h_int_true"], run.header.h_int_d
    track = np.linalg.norm(h - d[None], axis=2).max(axis=1)
    for key, series in (
        ("internal_force_error", track),
        ("observer_error", run["observer_error"]),
        ("task_error", run["task_error"]),
    ):
        rms = np.sqrt(np.mean(series[last] ** 2))
        assert run.summary[f"{key}_rms"] == pytest.approx(rms, rel=1e-12), key
        assert run.summary[f"{key}_final"] == pytest.approx(series[last].max(), rel=1e-12), key
    g = run["gravity_mismatch"].max(axis=1)
    assert run.summary["gravity_mismatch_initial"] == pytest.approx(g[0], rel=1e-12)
    assert run.summary["gravity_mismatch_final"] == pytest.approx(g[last].max(), rel=1e-12)


@pytest.mark.slow
def test_plot_draws_every_paper_figure_from_the_recorded_data(run_dir, tmp_path):
    run = load_run(run_dir)
    result = plot_run(run, tmp_path)
    assert set(result.figures) == set(PAPER_FIGURES)  # no impairments: no ages figure
    assert result.skipped and "communication ages" in result.skipped[0]
    expected = _expected_series(run)
    for name, path in result.figures.items():
        with Image.open(path) as im:
            assert im.format == "PNG" and im.size[0] > 300
            im.verify()
        drawn = result.drawn[name]
        assert len(drawn) == len(expected[name]), name
        for panel_drawn, panel_expected in zip(drawn, expected[name], strict=True):
            assert len(panel_drawn) == len(panel_expected), name
            for (label, x, y), (want_label, want_y) in zip(
                panel_drawn, panel_expected, strict=True
            ):
                assert want_label is None or label == want_label, (name, label)
                assert np.array_equal(x, run.t), (name, label)
                if label is not None and "RMS" in label:  # computed here by a loop, not a cumsum
                    np.testing.assert_allclose(y, want_y, rtol=1e-9, atol=1e-9)
                else:
                    assert np.array_equal(y, want_y), (name, label)
    report = (tmp_path / REPORT_FILE).read_text()
    for name in PAPER_FIGURES:
        assert f"](figures/{name}.png)" in report
    assert run.summary["state_hash"] in report


def test_figures_label_their_axes_with_units(run_dir):
    for spec in figure_specs(load_run(run_dir)):
        assert "[s]" in spec.xlabel
        for panel in spec.panels:
            assert "[" in panel.ylabel and "]" in panel.ylabel, (spec.name, panel.ylabel)


def test_communication_ages_are_drawn_when_the_record_has_delays_or_losses(run_dir):
    run = load_run(run_dir)
    assert not has_impairments(run)
    arrays = dict(run.arrays)
    sent = arrays["link_sent"].copy()
    sent[100:, 0] -= 3  # link 0 delivers 4-step-old estimates from step 100 on
    dropped = arrays["link_dropped"].copy()
    dropped[150, 1] = 1
    arrays.update(link_sent=sent, link_dropped=dropped)
    late = dataclasses.replace(run, arrays=arrays)
    assert has_impairments(late)
    (ages,) = [s for s in figure_specs(late) if s.name == "communication_ages"]
    age_ms = ages.panels[0].series[0].y
    assert np.array_equal(age_ms[:100], np.full(100, run.dt * 1e3))
    assert np.allclose(age_ms[100:], 4 * run.dt * 1e3)
    drops = ages.panels[1].series[1].y
    assert drops[149] == 0 and drops[150] == 1 and drops[-1] == 1


def test_csv_export_reads_back_exactly(run_dir, tmp_path):
    run = load_run(run_dir)
    paths = export_csv(run, tmp_path)
    assert len(paths) == len(run.arrays) - 2  # k and t are columns of every file
    x_hat = np.loadtxt(tmp_path / "x_hat.csv", delimiter=",", skiprows=1)
    assert np.array_equal(x_hat[:, 0], run["k"]) and np.array_equal(x_hat[:, 1], run.t)
    assert np.array_equal(x_hat[:, 2:], run["x_hat"].reshape(run.n, -1))
    header = (tmp_path / "x_hat.csv").read_text().splitlines()[0].split(",")
    assert header[2] == "x_hat[agent1][0]" and header[-1] == "x_hat[agent4][23]"
    q = np.loadtxt(tmp_path / "q_2.csv", delimiter=",", skiprows=1)
    assert np.array_equal(q[:, 2:], run.q[2])
    links = (tmp_path / "link_sent.csv").read_text().splitlines()[0]
    assert "link_sent[2->1]" in links


def test_export_cli_wants_a_format(run_dir, tmp_path):
    result = runner.invoke(app, ["export", str(run_dir)])
    assert result.exit_code == 2 and "valid: --csv" in result.output
    result = runner.invoke(app, ["export", str(run_dir), "--csv", "--out", str(tmp_path)])
    assert result.exit_code == 0 and (tmp_path / "kappa.csv").is_file()


def test_frames_are_duration_times_fps():
    for n, dt, fps in ((500, 1e-3, 20), (20000, 1e-3, 30), (1234, 1e-3, 24.0), (7, 0.01, 100)):
        steps = frame_steps(n, dt, fps)
        assert steps.size == int(np.floor(n * dt * fps + 1e-9))
        assert steps[0] == 0 and (np.diff(steps) > 0).all() and steps[-1] < n
        assert np.allclose(steps * dt, np.arange(steps.size) / fps, atol=dt / 2)


def test_snapshots_follow_the_task_phases():
    case1 = build_scenario(ScenarioOptions(scenario="case1"))
    picks = snapshot_instants(case1, 25.0)
    assert [label for label, _ in picks] == ["approach", "grasp", "carry", "released"]
    t = [t for _, t in picks]
    grasp, release = case1.events[0].t, case1.events[-1].t
    assert t[0] < grasp == t[1] < case1.carry_window[0] < t[2] < case1.carry_window[1]
    assert release < t[3] <= 25.0
    case2 = build_scenario(ScenarioOptions(scenario="case2"))
    assert [t for _, t in snapshot_instants(case2, 0.3)] == pytest.approx([0.0, 0.1, 0.2, 0.3])


@pytest.mark.slow
def test_render_writes_a_gif_of_duration_times_fps_frames_and_four_snapshots(tmp_path):
    run_dir = tmp_path / "short"
    result = runner.invoke(
        app, ["simulate", "case2", "--seconds", "0.5", "--json", "--out", str(run_dir)]
    )
    assert result.exit_code == 0, result.output
    env = dict(os.environ)
    env.pop("MUJOCO_GL", None)  # the command picks a headless backend itself
    proc = subprocess.run(
        [sys.executable, "-m", "cli", "render", str(run_dir), "--fps", "20", "--format", "gif"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    with Image.open(run_dir / "video.gif") as gif:
        assert gif.n_frames == 10  # 0.5 s x 20 fps
        assert gif.size == (480, 360)
    snaps = sorted((run_dir / "snapshots").glob("[1-4]-*.png"))
    assert len(snaps) == 4
    for path in snaps:
        with Image.open(path) as im:
            im.verify()
    with Image.open(run_dir / "snapshots" / "fig4.png") as sheet:
        assert sheet.size == (2 * 480, 2 * 360)
    assert "four evenly spaced instants" in proc.stdout
    mp4 = pytest.importorskip("imageio_ffmpeg")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "cli",
            "render",
            str(run_dir),
            "--fps",
            "20",
            "--format",
            "mp4",
            "--out",
            str(tmp_path / "mp4"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    frames, _ = mp4.count_frames_and_secs(str(tmp_path / "mp4" / "video.mp4"))
    assert frames == 10


@pytest.mark.slow
def test_replay_confirms_a_run_and_refutes_a_tampered_one(run_dir, tmp_path):
    result = runner.invoke(app, ["replay", str(run_dir), "--json"])
    assert result.exit_code == 0, result.output
    verdict = json.loads(result.output)
    assert verdict["match"] and verdict["basis"] == "state hash"
    assert verdict["first_difference"] is None and verdict["compared_steps"] == 300
    tampered = tmp_path / "tampered"
    tampered.mkdir()
    for f in run_dir.iterdir():
        if f.is_file():
            (tampered / f.name).write_bytes(f.read_bytes())
    summary = json.loads((tampered / SUMMARY_FILE).read_text())
    summary["state_hash"] = summary["state_hash"][::-1]
    (tampered / SUMMARY_FILE).write_text(json.dumps(summary))
    result = runner.invoke(app, ["replay", str(tampered)])
    assert result.exit_code == 1
    assert "MISMATCH" in result.output and "identical" in result.output


@pytest.mark.slow
def test_a_distributed_run_records_the_same_steps_as_the_in_process_one(run_dir, tmp_path):
    out = tmp_path / "dist"
    result = runner.invoke(app, ["run", "case2", "--seconds", "0.3", "--json", "--out", str(out)])
    assert result.exit_code == 0, result.output
    dist, local = load_run(out), load_run(run_dir)
    assert dist.summary["state_hash"] == local.summary["state_hash"]
    assert dist.n == local.n == 300
    for name, a in local.arrays.items():
        assert np.array_equal(dist[name], a), name


@pytest.mark.slow
def test_an_impaired_run_records_ages_and_losses_and_draws_them(tmp_path):
    """With delays and losses on the estimate links, the record holds what each agent used
    (the sent step of each neighbour's estimate, the losses per step) and the ages figure
    shows it; the config written down rebuilds the same impairments."""
    from coop.results.record import RECORD_FILE, StepRecorder
    from coop.results.rundir import create_run_dir, resolved_options, write_summary
    from coop.run.inprocess import run_inprocess

    opts = ScenarioOptions(
        scenario="case2",
        seconds=0.3,
        impairments={
            "default": {"delay_steps": {"dist": "uniform", "low": 0, "high": 3}, "loss": 0.2}
        },
    )
    scenario = build_scenario(opts)
    out = create_run_dir(tmp_path / "impaired", resolved_options(scenario), "simulate")
    with StepRecorder(out / RECORD_FILE) as recorder:
        summary = run_inprocess(scenario, recorder=recorder).summary
    write_summary(out, summary)
    run = load_run(out)
    assert build_scenario(run.options).impairments == scenario.impairments
    age = run["link_used"] - run["link_sent"]
    assert (age >= 1).all() and age.max() > 1
    for c, (j, i) in enumerate(run.header.links):  # the record agrees with the run's summary
        link = summary["links"][f"{j}->{i}"]
        assert run["link_dropped"][:, c].sum() == link["dropped"]
        assert age[:, c].max() == link["age_max"]
        assert age[:, c].mean() == pytest.approx(link["age_mean"])
    assert run["link_dropped"].sum() > 0
    assert has_impairments(run)
    result = plot_run(run, tmp_path / "plots")
    assert "communication_ages" in result.figures and not result.skipped
    (age_panel, drop_panel) = result.drawn["communication_ages"]
    for c, (label, _, y) in enumerate(age_panel):
        j, i = run.header.links[c]
        assert label == f"{j}->{i}"
        assert np.array_equal(y, age[:, c] * run.dt * 1e3)
    for c, (_, _, y) in enumerate(drop_panel):
        assert np.array_equal(y, np.cumsum(run["link_dropped"][:, c]))
