"""The scheduler's logic with a fake clock, deterministically."""
from __future__ import annotations

import pytest

from controller.scheduler import PeriodicScheduler


class FakeClock:
    """Monotonic ns clock; sleep() advances it by the slept time plus a fixed oversleep,
    and every clock read costs ``read_ns`` (so spinning makes progress)."""

    def __init__(self, oversleep_ns=50_000, read_ns=1_000):
        self.t = 0
        self.oversleep_ns, self.read_ns = oversleep_ns, read_ns
        self.sleeps = []

    def __call__(self) -> int:
        self.t += self.read_ns
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += int(s * 1e9) + self.oversleep_ns


def test_absolute_deadlines_do_not_drift():
    c = FakeClock()
    s = PeriodicScheduler(1_000_000, clock=c, sleep=c.sleep, spin_ns=200_000, start_ns=0)
    for k in range(100):
        tick = s.wait()
        assert tick.index == k and tick.deadline_ns == k * 1_000_000
        c.t += 300_000  # the cycle's work
    assert s.missed_total == 0


def test_spin_tail_wakes_within_a_clock_read():
    c = FakeClock(oversleep_ns=150_000, read_ns=1_000)  # sleep oversleeps by 150 us
    s = PeriodicScheduler(1_000_000, clock=c, sleep=c.sleep, spin_ns=200_000, start_ns=0)
    s.wait()
    for _ in range(20):
        c.t += 100_000
        tick = s.wait()
        assert 0 <= tick.wake_late_ns <= 2_000  # the spin absorbed the oversleep
    # it slept until ~200 us before the deadline, never past it
    assert all(abs(x - (1e-3 - 0.2e-3 - 0.1e-3 - 2e-6)) < 5e-6 for x in c.sleeps[1:])


def test_overrun_skips_and_counts_without_a_burst():
    c = FakeClock()
    s = PeriodicScheduler(1_000_000, clock=c, sleep=c.sleep, start_ns=0)
    s.wait()
    c.t += 3_500_000  # a cycle took 3.5 periods: deadlines 1 and 2 are more than a period old
    tick = s.wait()
    # 1 and 2 are skipped and counted; 3 (less than a period old) runs at once, late
    assert tick.index == 3 and tick.missed == 2 and s.missed_total == 2
    assert tick.deadline_ns == 3_000_000 and tick.wake_late_ns == pytest.approx(500_000, abs=10_000)
    nxt = s.wait()  # back on schedule: the next one is 4 at its own time, not a catch-up burst
    assert nxt.index == 4 and nxt.missed == 0 and nxt.wake_late_ns < 10_000


def test_late_but_within_one_period_runs_at_once_and_is_not_a_miss():
    c = FakeClock()
    s = PeriodicScheduler(1_000_000, clock=c, sleep=c.sleep, start_ns=0)
    s.wait()
    c.t += 1_400_000  # 0.4 periods late for deadline 1
    tick = s.wait()
    assert tick.index == 1 and tick.missed == 0 and tick.wake_late_ns == pytest.approx(400_000, abs=5_000)
    assert c.sleeps == [pytest.approx(0, abs=1e-3)] or len(c.sleeps) <= 1


def test_rejects_bad_period():
    with pytest.raises(ValueError):
        PeriodicScheduler(0)
