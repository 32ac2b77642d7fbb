"""Fixed-period scheduling with absolute deadlines (ros2_control style), clock injected.

Deadline k is t0 + k T (integer ns). ``wait()`` sleeps until shortly before the next
deadline, then spins the last ``spin_ns`` (a sleep alone wakes ~100 us late here: timer
slack). A cycle that overran does not run the lost cycles in a burst: every deadline more
than one period in the past is counted as missed and skipped; the most recent deadline
(less than a period old) runs at once, reported with its lateness, and the one after it
is back on schedule.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable


@dataclass(frozen=True)
class Tick:
    index: int
    """deadline index k (t0 + k T); skipped deadlines make it jump"""
    deadline_ns: int
    wake_late_ns: int
    """how late the loop woke after the deadline [ns] (>= 0)"""
    missed: int
    """deadlines skipped just before this one"""


class PeriodicScheduler:
    def __init__(self, period_ns: int, *, clock: Callable[[], int] = time.monotonic_ns,
                 sleep: Callable[[float], None] = time.sleep, spin_ns: int = 200_000,
                 start_ns: int | None = None):
        if period_ns <= 0:
            raise ValueError(f"period must be > 0 ns, got {period_ns}")
        self.period_ns = int(period_ns)
        self.clock, self.sleep = clock, sleep
        self.spin_ns = int(spin_ns)
        self.t0 = clock() if start_ns is None else int(start_ns)
        self.k = -1
        self.missed_total = 0

    def wait(self) -> Tick:
        """Block until the next deadline; returns what happened."""
        nxt = self.k + 1
        deadline = self.t0 + nxt * self.period_ns
        now = self.clock()
        missed = 0
        if now > deadline + self.period_ns:  # overran past later deadlines: skip, never bunch
            late_periods = (now - deadline) // self.period_ns
            missed = int(late_periods)
            nxt += missed
            deadline = self.t0 + nxt * self.period_ns
        self.missed_total += missed
        if now < deadline:
            coarse = deadline - self.spin_ns - now
            if coarse > 0:
                self.sleep(coarse * 1e-9)
            while self.clock() < deadline:  # spin tail
                pass
            now = self.clock()
        self.k = nxt
        return Tick(nxt, deadline, max(0, now - deadline), missed)


class LockstepClock:
    """The lock-step counterpart of :class:`PeriodicScheduler` (DESIGN 3.4): never sleeps;
    deadline k is simply the k-th call, nothing is ever late or missed."""

    def __init__(self, period_ns: int, *, clock: Callable[[], int] = time.monotonic_ns):
        self.period_ns = int(period_ns)
        self.t0 = clock()
        self.k = -1

    def wait(self) -> Tick:
        self.k += 1
        return Tick(self.k, self.t0 + self.k * self.period_ns, 0, 0)
