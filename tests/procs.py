"""Shared helpers for the tests that start real processes (imported as `procs`: tests/ is on
sys.path, as for conftest)."""

from __future__ import annotations

import os
import signal
import subprocess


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
