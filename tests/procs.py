"""Shared helpers for the tests that start real processes (imported as `procs`: tests/ is on
sys.path, as for conftest)."""

from __future__ import annotations

import os
import signal
import subprocess


def kill_group(proc: subprocess.Popen, grace: float = 5.0) -> None:
    """Stop `proc`'s process group (a child started with process_group=0, and whatever joined
    its group) and reap `proc`: SIGTERM, then SIGKILL if `proc` has not exited within `grace`
    seconds. Nothing is signalled if `proc` has already exited; if it leads no group (it was
    not started with process_group=0), it alone is killed. Never raises for a process or a
    group that is already gone."""
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(grace)
        return
    except ProcessLookupError:  # not a group leader (an unreaped leader is still found)
        proc.kill()
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()
