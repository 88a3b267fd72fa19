"""A run directory that fills up or cannot be written: the run ends with one line naming the file,
the reason and the step (exit 1), the record reads back up to that step and the summary is
written where there is room; a run directory that cannot be made is refused before the run
(exit 2). The disks are small tmpfs mounts (root only: skipped otherwise).

A chunk of the record holds BLOCK_STEPS (100) steps or the steps of FLUSH_INTERVAL (0.1 s) of
wall time, whichever come first: its size depends on how fast the run steps (the machine, its
load), up to a full chunk. A full chunk of case 2 is 276 404 bytes (2764 B a step: every field
raw float64, no compression; the same on every platform, as the fields are the scenario's), more
than a 256 KiB disk holds: where `coop simulate` makes 100 steps in 0.1 s (an AMD EPYC here) the
first chunk did not fit ("no step recorded"), where it makes ~37 (2.7 ms a step) it fit twice.
`coop run` here made chunks of 12-62 steps (<= 172 kB); a faster lockstep would fail alike. So the
command-line runs get a disk sized from a measured full chunk (`chunk_bytes`)."""

from __future__ import annotations

import json
import math
import os
import re
import struct
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from typer.testing import CliRunner

from cli import app
from coop.core.errors import RecordWriteError
from coop.results.record import BLOCK_STEPS, MAGIC, RECORD_FILE, StepRecorder, read_record
from coop.results.rundir import SUMMARY_FILE, load_run, write_summary
from coop.run.inprocess import run_inprocess
from coop.scenario.scenarios import ScenarioOptions, build_scenario

ROOT = Path(__file__).resolve().parents[2]
runner = CliRunner()
# "cannot write <path>: <reason> at step <k>; the record holds steps 0-<k - 1>; summary ..."
WRITE_ERROR = re.compile(
    r"^error: cannot write (?P<path>\S+): No space left on device at step (?P<step>\d+); "
    r"the record holds steps 0-(?P<last>\d+); "
    r"(summary written to (?P<summary>\S+)|summary not written \((?P<not_written>.+)\))$"
)
# [B] the run directory's other files: config.yaml, topology.yaml, versions.json (<= 1 kB each)
# and summary.json (4.6 kB; 2 tmpfs pages, whole or not at all), measured: 5 pages, 20 KiB;
# three times that
RUN_DIR_ROOM = 64 * 1024
CHUNKS = 3.5  # full chunks a command-line run's disk holds: the 4th does not fit
# [B] free space that would have held the summary (its 2 pages and one more): if it was not
# written, the disk had less left once the record was cut back to its last complete chunk
SUMMARY_ROOM = 3 * 4096


def _mount(path: Path, options: str) -> None:
    proc = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")


def _tmpfs(tmp_path: Path, size: int) -> Iterator[Path]:
    """A tmpfs of `size` bytes (rounded up to pages) at tmp_path/disk, unmounted after."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    disk = tmp_path / "disk"
    disk.mkdir()
    _mount(disk, f"size={size}")
    try:
        yield disk
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 256 KiB tmpfs: room for a run directory and ~90 steps of case 2's record."""
    yield from _tmpfs(tmp_path, 256 * 1024)


@pytest.fixture(scope="module")
def chunk_bytes(tmp_path_factory: pytest.TempPathFactory) -> int:
    """[B] One full chunk (BLOCK_STEPS steps) of case 2's record, as `coop simulate case2` and
    `coop run case2` write it: BLOCK_STEPS steps recorded in process in one chunk (no wall-time
    flush), the file less its header (276 404 B here)."""
    path = tmp_path_factory.mktemp("chunk") / RECORD_FILE
    scenario = build_scenario(ScenarioOptions(scenario="case2", seconds=BLOCK_STEPS * 1e-3))
    assert scenario.options.steps == BLOCK_STEPS
    with StepRecorder(path, flush_interval=math.inf) as recorder:
        run_inprocess(scenario, recorder=recorder)
    data = path.read_bytes()
    (header_length,) = struct.unpack_from("<I", data, len(MAGIC))  # the first frame's
    assert read_record(path).n == BLOCK_STEPS
    return len(data) - (len(MAGIC) + 8 + header_length)


@pytest.fixture
def run_disk(tmp_path: Path, chunk_bytes: int) -> Iterator[Path]:
    """A tmpfs for a command-line run: its run directory's files and CHUNKS full chunks (~1 MB;
    a run of faster or slower steps fills it at its 4th chunk or later, never before a step is
    recorded, and always well before 5 s of case 2)."""
    yield from _tmpfs(tmp_path, RUN_DIR_ROOM + math.ceil(CHUNKS * chunk_bytes))


def test_the_recorder_stops_at_the_step_that_does_not_fit(small_disk):
    """In process: the write that fails raises RecordWriteError naming the file, the reason and
    the step; the file is cut back to its last complete chunk (no torn tail), which holds every
    step before it; the summary of the steps up to the fault says so."""
    scenario = build_scenario(ScenarioOptions(scenario="case2", seconds=0.5))
    path = small_disk / RECORD_FILE
    with (
        pytest.raises(RecordWriteError) as caught,
        StepRecorder(path, block_steps=10, flush_interval=1e9) as recorder,
    ):
        run_inprocess(scenario, recorder=recorder)
    message = str(caught.value)
    step = int(re.search(r"at step (\d+)", message).group(1))
    assert message == (
        f"cannot write {path}: No space left on device at step {step}; "
        f"the record holds steps 0-{step - 1}"
    )
    assert caught.value.exit_code == 1
    assert 0 < step < scenario.options.steps and step % 10 == 0  # a chunk boundary
    record = read_record(path)
    assert record.n == step and not record.torn_tail
    assert caught.value.summary["record_error"] == message
    assert caught.value.summary["steps"] >= step
    assert recorder.failure is caught.value  # later writes and close do nothing


@pytest.mark.slow
@pytest.mark.parametrize("command", ["simulate", "run"])
def test_a_full_disk_ends_the_run_in_one_line_with_the_record_readable(run_disk, command):
    """`coop simulate` (in process) and `coop run` (the server's recorder, distributed) on a
    disk of 3.5 full chunks (run_disk): exit 1, one error line naming record.bin, the reason
    and the step, no traceback; the record reads back up to that step; the summary (with the
    error) is there, or, if the chunks left less room than it takes (SUMMARY_ROOM: possible
    when the chunks are short, as under load), the line says it was not written and none is."""
    out = run_disk / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "cli", command, "case2", "--seconds", "5", "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout, proc.stderr
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and proc.stderr.splitlines()[-1] == errors[0], proc.stderr
    match = WRITE_ERROR.match(errors[0])
    assert match, errors[0]
    step = int(match["step"])
    # >= 2.5 full chunks' bytes fit before the chunk that does not: >= 220 steps even in
    # chunks of 1 step (3130 B a step, measured), 300 in full ones
    assert step >= 2 * BLOCK_STEPS, step
    assert Path(match["path"]) == out / RECORD_FILE and int(match["last"]) == step - 1
    run = load_run(out)
    assert run.n == step and run.complete
    if match["summary"] is None:  # no room left for it: said, and none (nor a torn one) left
        free = os.statvfs(out)
        assert free.f_bavail * free.f_frsize < SUMMARY_ROOM, match["not_written"]
        assert "No space left on device" in match["not_written"]
        assert run.summary is None and not (out / (SUMMARY_FILE + ".part")).exists()
        return
    assert Path(match["summary"]) == out / SUMMARY_FILE
    assert run.summary is not None and run.summary["record_error"] in errors[0]
    assert run.summary["error"].startswith(run.summary["record_error"])


def test_a_summary_that_does_not_fit_is_not_left_torn(small_disk):
    """write_summary on a full disk: RecordWriteError naming the file, and no summary.json
    (nor its temporary) for load_run to choke on."""
    filler = small_disk / "filler"
    with pytest.raises(OSError), filler.open("wb") as f:
        while True:
            f.write(b"\0" * 4096)
            f.flush()
    with pytest.raises(RecordWriteError, match=r"summary\.json: No space left on device"):
        write_summary(small_disk, {"steps": 1, "padding": "x" * 100_000})
    assert sorted(p.name for p in small_disk.iterdir()) == ["filler"]
    filler.unlink()
    assert json.loads(write_summary(small_disk, {"steps": 1}).read_text()) == {"steps": 1}


@pytest.mark.parametrize("where", ["read-only", "under a file"])
def test_an_unwritable_run_directory_is_refused_before_the_run(small_disk, where):
    """A read-only file system (the tmpfs remounted ro: chmod does not stop root) or a path
    under a file: one line naming the directory and the reason, exit 2, nothing run."""
    if where == "read-only":
        _mount(small_disk, "remount,ro")
        out, reason = small_disk / "run", "Read-only file system"
    else:
        (small_disk / "file").write_text("")
        out, reason = small_disk / "file" / "run", "Not a directory"
    result = runner.invoke(app, ["simulate", "case2", "--seconds", "5", "--out", str(out)])
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"error: cannot write the run directory {out}: {reason}"), lines
    assert not (out / RECORD_FILE).exists()
