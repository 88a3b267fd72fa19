"""Shared helpers for the tests that start real processes (imported as `procs`: tests/ is on
sys.path, as for conftest)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

INTRUDER = Path(__file__).with_name("coop") / "zenoh_intruder.py"


def kill_group(proc: subprocess.Popen, grace: float = 5.0) -> None:
    """Stop `proc`'s process group (a child started with process_group=0, and whatever joined
    its group: a server's agents) and reap `proc`: SIGTERM, then SIGKILL to the group if `proc`
    has not exited within `grace` seconds. If `proc` has already exited, what is left of its
    group is killed (a process id is not reused while it names a living group); if it leads no
    group (not started with process_group=0), it alone is killed. Never raises for a process
    or a group that is already gone."""
    if proc.poll() is not None:
        _signal_group(proc.pid, signal.SIGKILL)
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(grace)
        return
    except ProcessLookupError:  # not a group leader (an unreaped leader is still found)
        proc.kill()
    except subprocess.TimeoutExpired:
        _signal_group(proc.pid, signal.SIGKILL)
    proc.wait()


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):  # no such group (any more)
        pass


def probe(run: str, endpoint: str, *auth: str, timeout: float) -> dict[str, Any]:
    """What tests/coop/zenoh_intruder.py's `probe` received through the access-controlled
    router at `endpoint` (its clients log in with `auth`: --credentials FILE, or --tls DIR
    [--other-ca DIR]), as its JSON report; the test fails if the probe does not exit 0."""
    proc = subprocess.run(
        [sys.executable, str(INTRUDER), "probe", "--run", run, "--connect", endpoint, *auth],
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    report: dict[str, Any] = json.loads(proc.stdout)
    return report
