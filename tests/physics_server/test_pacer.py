"""The wall-clock pacer (physics_server.pacer) on a simulated clock: slots, sleeping until a
slot starts, overruns, and no pacing at rate 0."""

import pytest

from physics_server.pacer import Pacer

DT = 1e-3  # [s]


class Clock:
    def __init__(self):
        self.now = 0.0
        self.slept: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.slept.append(seconds)
        self.now += seconds


def pacer(rate: float) -> tuple[Pacer, Clock]:
    clock = Clock()
    return Pacer(DT, rate, clock=clock, sleep=clock.sleep), clock


def test_rate_zero_never_paces_or_sleeps():
    p, clock = pacer(0.0)
    assert not p.active
    for k in range(1, 5):
        assert p.slot_end(k) is None
        p.next_step(k, ended_late=False)
    assert clock.slept == [] and p.overruns == 0


def test_step_zero_has_no_slot_and_the_clock_starts_when_it_is_done():
    p, clock = pacer(0.5)  # 2 ms slots
    assert p.slot_end(0) is None
    clock.now = 10.0  # the first step took long: no overrun for it
    p.next_step(1, ended_late=False)
    assert p.overruns == 0 and clock.slept == []
    assert p.slot_end(1) == pytest.approx(10.002)
    assert p.slot_end(2) == pytest.approx(10.004)


def test_an_early_step_sleeps_until_its_slot_starts():
    p, clock = pacer(0.5)
    p.next_step(1, ended_late=False)  # slot 1 = [0, 2 ms)
    clock.now += 0.0005  # step 1 took 0.5 ms
    p.next_step(2, ended_late=False)
    assert clock.now == pytest.approx(0.002)
    assert sum(clock.slept) == pytest.approx(0.0015)
    assert p.overruns == 0


def test_a_step_started_over_a_tenth_of_a_slot_late_is_an_overrun_unless_it_ended_late():
    p, clock = pacer(1.0)  # 1 ms slots
    p.next_step(1, ended_late=False)
    clock.now += 0.00105  # 0.05 slot late: within the tolerance
    p.next_step(2, ended_late=False)
    assert p.overruns == 0
    clock.now += 0.0012  # step 3 starts 0.25 slot late
    p.next_step(3, ended_late=False)
    assert p.overruns == 1
    clock.now += 0.005  # the step ended at its slot's end with late commands: not an overrun
    p.next_step(4, ended_late=True)
    assert p.overruns == 1
