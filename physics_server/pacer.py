"""The wall-clock pacer of the server (`--realtime RATE`): step k's slot is
[t0 + k dt / RATE, t0 + (k + 1) dt / RATE).

A command that has not arrived when its step's slot ends is late: the server keeps that robot's
previous torque for the step (physics_server.node.ServerNode.advance_late). A step the server
itself starts more than a tenth of a slot late (it could not keep the pace) is an overrun.
Step 0 (the controllers' first, slowest step) has no slot: the clock starts when it is done.
Agents still run in lockstep with each other. No IO but the clock and sleep it is given.
"""

from __future__ import annotations

import time
from collections.abc import Callable

OVERRUN_FRACTION = 0.1  # a step started this fraction of a slot late counts as an overrun


class Pacer:
    """Paces the lockstep steps to wall-clock time at `realtime` x real time (0: no pacing)."""

    def __init__(
        self,
        dt: float,
        realtime: float,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ):
        self.slot = dt / realtime if realtime else 0.0  # [s] wall time of one step
        self.overruns = 0  # steps the server itself started late
        self._clock = clock
        self._sleep = sleep
        self._clock0: float | None = None  # slot k starts at clock0 + k slot

    @property
    def active(self) -> bool:
        return self.slot > 0.0

    def slot_end(self, k: int) -> float | None:
        """When step k's slot ends (the clock's time), or None (not pacing; step 0)."""
        if self._clock0 is None:
            return None
        return self._clock0 + (k + 1) * self.slot

    def next_step(self, k: int, ended_late: bool) -> None:
        """Step k - 1 is done: count an overrun if step k starts late (unless the step ended
        at its slot's end with late commands), else sleep until step k's slot starts."""
        if not self.active:
            return
        if self._clock0 is None:
            self._clock0 = self._clock() - self.slot
        ahead = self._clock0 + k * self.slot - self._clock()
        if ahead < -OVERRUN_FRACTION * self.slot and not ended_late:
            self.overruns += 1
        while ahead > 0:
            self._sleep(ahead)  # the next step's slot starts on time, not early
            ahead = self._clock0 + k * self.slot - self._clock()
