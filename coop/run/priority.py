"""Real-time scheduling for the lockstep's processes (`--rt-priority N`): SCHED_FIFO at priority
N, so that on a busy machine the server and the agents run as soon as their next message is in
instead of waiting for the scheduler's turn (the machine's other processes, in the ordinary
policy, wait for them). What control loops on Linux use; it needs the right to (root,
CAP_SYS_NICE, or an rtprio limit of at least N: `ulimit -r`). Linux keeps 5 % of every second
for the ordinary policy (kernel.sched_rt_runtime_us), so a process that never blocks cannot
lock the machine up.

`coop run --rt-priority N` checks the right before anything starts and hands N to the server
and the agents in $COOP_RT_PRIORITY (which `coop server` and `coop agent` read as their
`--rt-priority`); each sets its own policy first thing, before Zenoh starts its threads, which
inherit it.
"""

from __future__ import annotations

import os
import resource
from pathlib import Path

from coop.core.errors import ConfigError

ENV = "COOP_RT_PRIORITY"
_CAP_SYS_NICE = 23  # capability bit (linux/capability.h)


def _capable() -> bool:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("CapEff:"):
                return bool(int(line.split()[1], 16) >> _CAP_SYS_NICE & 1)
    except OSError:
        pass
    return os.geteuid() == 0


def check(priority: int) -> None:
    """ConfigError (one line) unless this process may run under SCHED_FIFO at `priority`."""
    if not hasattr(os, "SCHED_FIFO"):
        raise ConfigError("--rt-priority: this system has no SCHED_FIFO (Linux only)")
    low, high = os.sched_get_priority_min(os.SCHED_FIFO), os.sched_get_priority_max(os.SCHED_FIFO)
    if not low <= priority <= high:
        raise ConfigError(f"--rt-priority {priority}: a SCHED_FIFO priority is {low}..{high}")
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if not _capable() and (soft != resource.RLIM_INFINITY and soft < priority):
        raise ConfigError(
            f"--rt-priority {priority}: this user may not use real-time scheduling (it needs "
            f"root, CAP_SYS_NICE or an rtprio limit of at least {priority}: `ulimit -r`, "
            "/etc/security/limits.conf)"
        )


def apply(priority: int | None) -> None:
    """Run this process under SCHED_FIFO at `priority` (None: leave it alone); ConfigError
    (one line) if it may not."""
    if priority is None:
        return
    check(priority)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:  # a container without the capability, despite the checks
        raise ConfigError(f"--rt-priority {priority}: {exc.strerror}") from None
