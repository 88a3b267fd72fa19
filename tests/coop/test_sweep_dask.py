"""`coop sweep --dask` (coop.run.cluster): the points as tasks on a Dask cluster give the local
pool's results point by point; a worker SIGKILLed mid-sweep loses no point; a client SIGKILLed
and started again runs only the points its journal lacks; SIGTERM cancels and keeps the
journal; bad input is one line and exit code 2 before anything runs.

The slow tests sweep a tiny map (6 points of 0.3 s, in process) on LocalClusters of 2 workers.
They wait on the sweep's own progress (its lines on stderr, its callback), never on time; the
pool's run of the same points, made once, is what every cluster run is compared with (the same
machine: the same bits).
"""

from __future__ import annotations

import csv
import json
import logging
import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

import cli
from coop.core.errors import ConfigError
from coop.run import cluster
from coop.run.sweep import run_sweep, write_csv
from coop.scenario.experiment import load_experiment

ROOT = Path(__file__).resolve().parents[2]
EXPERIMENT = ROOT / "experiments" / "robustness_case2.yaml"
SETS = ["seconds=0.3", "seeds=[0]", "sweep.delay_ms=[0, 10, 20]", "sweep.loss=[0, 0.3]"]
POINTS = 6
SET_ARGS = [arg for s in SETS for arg in ("--set", s)]


def _coop(*args: str, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "cli", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        stdin=subprocess.DEVNULL,
        **kwargs,
    )


def _sweep_args(out: Path, *extra: str) -> list[str]:
    return ["sweep", str(EXPERIMENT), *SET_ARGS, "--out", str(out), *extra]


def _rows(out: Path) -> list[dict[str, str]]:
    """results.csv's rows, every column but the wall time."""
    rows = csv.DictReader((out / "results.csv").read_text().splitlines())
    return [{k: v for k, v in row.items() if k != "wall_s"} for row in rows]


def _journal_points(out: Path) -> list[int]:
    """The point of each whole line of OUT/journal.jsonl, in order (a torn last line left out)."""
    points = []
    for line in (out / "journal.jsonl").read_text().splitlines():
        try:
            points.append(json.loads(line)["point"])
        except ValueError:
            continue
    return points


@pytest.fixture(scope="module")
def pool_rows(tmp_path_factory) -> list[dict[str, str]]:
    """The tiny map on the local pool (`--jobs 2`): what the cluster's runs must equal."""
    out = tmp_path_factory.mktemp("pool")
    done = _coop(*_sweep_args(out, "--jobs", "2"))
    assert done.returncode == 0, done.stderr
    rows = _rows(out)
    assert len(rows) == POINTS and not any(r["error"] for r in rows), rows
    assert len({r["state_hash"] for r in rows}) == POINTS
    return rows


# ---- the address and the one-line refusals ------------------------------------------------------
def test_an_address_is_a_scheduler_or_a_local_cluster():
    assert cluster.parse_address("local:3") == cluster.Address(None, 3)
    assert str(cluster.parse_address("local:3")) == "local:3"
    assert cluster.parse_address("tcp://10.0.0.5:8786").scheduler == "tcp://10.0.0.5:8786"
    assert cluster.parse_address("sched-1.lab:8786").scheduler == "tcp://sched-1.lab:8786"
    assert cluster.parse_address("tls://[::1]:8786").scheduler == "tls://[::1]:8786"
    for bad, says in [
        ("local:0", "N >= 1"),
        ("local:", "N >= 1"),
        ("local:two", "N >= 1"),
        ("tcp://host", "not a scheduler address"),
        ("udp://host:8786", "not a scheduler address"),
        ("tcp://host:70000", "not a scheduler address"),
        ("tcp://:8786", "not a scheduler address"),
    ]:
        with pytest.raises(ConfigError, match=says):
            cluster.parse_address(bad)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (
            ["--dask", "tcp://127.0.0.1:{port}"],
            "no Dask scheduler answers at tcp://127.0.0.1:{port}",
        ),
        (["--dask", "tcp://127.0.0.1"], "is not a scheduler address (valid: tcp://HOST:PORT"),
        (["--dask", "local:0"], "local:N needs a number of workers N >= 1"),
        (["--dask", "local:2", "--jobs", "2"], "--jobs and --dask exclude each other"),
    ],
    ids=["unreachable", "malformed", "local-0", "with-jobs"],
)
def test_a_bad_cluster_is_one_line_and_exit_code_2_before_anything_runs(tmp_path, args, says):
    port = str(_free_port())
    out = tmp_path / "out"
    done = _coop(*_sweep_args(out, *(a.replace("{port}", port) for a in args)))
    assert done.returncode == 2, done.stderr
    assert done.stderr.count("\n") == 1, done.stderr
    assert done.stderr.startswith("error: ") and says.replace("{port}", port) in done.stderr
    assert not out.exists()  # nothing ran, nothing was written


def test_without_the_extra_the_hint_says_what_to_install(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # `import distributed` fails
    result = CliRunner().invoke(cli.app, _sweep_args(tmp_path / "out", "--dask", "local:2"))
    assert result.exit_code == 2
    assert "pip install -e '.[cluster]'" in result.output
    assert not (tmp_path / "out").exists()


# ---- the sweep on a cluster ----------------------------------------------------------------------
@pytest.mark.slow
def test_a_local_cluster_gives_the_pool_s_results_point_by_point(tmp_path, pool_rows):
    out = tmp_path / "dask"
    done = _coop(*_sweep_args(out, "--dask", "local:2"))
    assert done.returncode == 0, done.stderr
    assert f"{POINTS} runs (3 delay_ms x 2 loss x 1 seed), on Dask local:2" in done.stderr
    assert f"step {POINTS}/{POINTS}" in done.stderr  # progress from the cluster's futures
    assert "distributed" not in done.stderr  # none of Dask's own log lines
    assert _rows(out) == pool_rows
    assert sorted(_journal_points(out)) == list(range(POINTS))


@pytest.mark.slow
def test_distributed_points_on_a_local_cluster_give_the_in_process_bits(tmp_path, pool_rows):
    """--mode distributed on the cluster: each point's server and agents are processes its
    worker starts (over Zenoh, on the point's own port block), with the in-process bits."""
    out = tmp_path / "dask"
    done = _coop(
        *_sweep_args(out, "--dask", "local:2", "--mode", "distributed", "--keep-records"),
        "--set",
        "sweep.delay_ms=[0]",  # the pool's points 0 and 1, under the same indices
    )
    assert done.returncode == 0, done.stderr
    rows = _rows(out)
    assert [r["error"] for r in rows] == ["", ""], rows
    assert [r["state_hash"] for r in rows] == [r["state_hash"] for r in pool_rows[:2]]
    for row in rows:  # written by the workers, here a path they share with the client
        summary = json.loads((out / "points" / row["point"] / "summary.json").read_text())
        assert summary["state_hash"] == row["state_hash"]


def _executing(dask_worker) -> tuple[int, list[str]]:
    """On a worker (client.run): its process id and the keys of the tasks it is running."""
    return os.getpid(), [ts.key for ts in dask_worker.state.executing]


@pytest.mark.slow
def test_a_worker_killed_mid_sweep_loses_no_point(tmp_path, pool_rows):
    """SIGKILL a worker while it runs a point, once another point has finished (the progress
    callback, in the sweep's own thread, does it): Dask runs the point again elsewhere, every
    point is in the table and the journal once, with the pool's bits."""
    from distributed import Client, LocalCluster

    exp = load_experiment(EXPERIMENT, SETS)
    out = tmp_path / "sweep"
    out.mkdir()
    killed: list[tuple[int, str]] = []
    with (
        LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.CRITICAL,
        ) as local,
        Client(local, set_as_default=False) as client,
    ):

        def progress(done: int, total: int) -> None:
            if done < 1 or killed or done == total:
                return
            for pid, keys in client.run(_executing).values():
                if keys:  # a worker in the middle of a point
                    os.kill(pid, signal.SIGKILL)
                    killed.append((pid, keys[0]))
                    return

        result = run_sweep(
            exp, progress=progress, journal=out / "journal.jsonl", dask=local.scheduler_address
        )
    assert killed, "no worker was running a point whenever a point finished"
    write_csv(result.rows, out / "results.csv")
    assert _rows(out) == pool_rows  # every point once, in order, with the pool's bits
    assert sorted(_journal_points(out)) == list(range(POINTS))


def _until_progress(proc: subprocess.Popen, at_least: int) -> list[str]:
    """The sweep's stderr lines read as they come until its progress says `at_least` points
    are done (each done point is journaled before it is counted)."""
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if " sweep: step " in line and int(line.split(" step ")[1].split("/")[0]) >= at_least:
            return lines
    pytest.fail("the sweep ended before its progress said so:\n" + "".join(lines))


def _signalled(args: list[str], signum: int) -> tuple[int, str]:
    """`coop ARGS` (a --dask sweep) sent `signum` once its progress says a point is done; its
    exit code and the rest of its stderr. Its session (the LocalCluster's workers) is killed
    after, whatever is left of it."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", *args],
        cwd=ROOT,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        _until_progress(proc, 1)
        proc.send_signal(signum)
        rest = proc.stderr.read()
        return proc.wait(timeout=120), rest
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=60)


@pytest.mark.slow
def test_a_client_killed_and_started_again_runs_only_the_missing_points(tmp_path, pool_rows):
    out = tmp_path / "sweep"
    args = _sweep_args(out, "--dask", "local:2")
    code, _ = _signalled(args, signal.SIGKILL)  # the client alone, as a crash would
    assert code == -signal.SIGKILL
    before = _journal_points(out)
    assert 1 <= len(before) < POINTS, before
    again = _coop(*args)
    assert again.returncode == 0, again.stderr
    assert f"step {len(before)}/{POINTS}" in again.stderr.splitlines()[1]  # resumed from there
    after = _journal_points(out)
    assert after[: len(before)] == before
    assert sorted(after[len(before) :]) == sorted(set(range(POINTS)) - set(before))
    assert _rows(out) == pool_rows


@pytest.mark.slow
def test_sigterm_cancels_the_cluster_s_points_and_keeps_the_journal(tmp_path, pool_rows):
    out = tmp_path / "sweep"
    args = _sweep_args(out, "--dask", "local:2")
    code, rest = _signalled(args, signal.SIGTERM)
    assert code == 143, rest
    assert rest.strip().splitlines()[-1] == "error: interrupted (SIGTERM)", rest
    kept = _journal_points(out)
    assert 1 <= len(kept) <= POINTS and len(set(kept)) == len(kept)
    again = _coop(*args)
    assert again.returncode == 0, again.stderr
    assert _rows(out) == pool_rows


def _cluster_processes(port: int, logs: Path) -> list[subprocess.Popen]:
    """`dask scheduler` on 127.0.0.1:`port` and `dask worker` (2 processes of 1 thread) on it,
    each in its session, their output in `logs`; returned once both workers are registered."""
    from distributed import Client

    address = f"tcp://127.0.0.1:{port}"
    argvs = [
        ["scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
        ["worker", address, "--nworkers", "2", "--nthreads", "1", "--no-dashboard"],
    ]
    procs = []
    for argv in argvs:
        with (logs / f"{argv[0]}.log").open("a") as log:
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-m", "dask", *argv],
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=log,
                    start_new_session=True,
                )
            )
    with Client(address, timeout=120, set_as_default=False) as client:
        client.wait_for_workers(2, timeout=300)
    return procs


@pytest.mark.slow
def test_a_scheduler_lost_mid_sweep_is_one_line_and_the_sweep_resumes(tmp_path, pool_rows):
    """SIGKILL the scheduler once a point is journaled: the client ends with one line, exit 1;
    its workers end by themselves (Dask's workers end with their scheduler); the scheduler and
    the workers started again, the same sweep runs only the missing points, with the pool's
    results."""
    port = _free_port()
    out = tmp_path / "sweep"
    args = _sweep_args(out, "--dask", f"tcp://127.0.0.1:{port}")
    procs = _cluster_processes(port, tmp_path)
    try:
        client = subprocess.Popen(
            [sys.executable, "-m", "cli", *args],
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        _until_progress(client, 1)
        procs[0].kill()
        rest = client.stderr.read()
        assert client.wait(timeout=120) == 1, rest
        assert (
            rest.strip()
            .splitlines()[-1]
            .startswith(f"error: the Dask scheduler at tcp://127.0.0.1:{port} went away")
        ), rest
        assert procs[1].wait(timeout=120) is not None  # the workers' `dask worker` ended
        before = _journal_points(out)
        assert 1 <= len(before) < POINTS, before
        procs += _cluster_processes(port, tmp_path)
        again = _coop(*args)
        assert again.returncode == 0, again.stderr
    finally:
        for proc in procs:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout=60)
    after = _journal_points(out)
    assert after[: len(before)] == before
    assert sorted(after[len(before) :]) == sorted(set(range(POINTS)) - set(before))
    assert _rows(out) == pool_rows
