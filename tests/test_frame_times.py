"""/can/frames times set by the daemon's frame tap (controller.daemon.ControlLoop), in both
modes, without running the loop: lock-step frames at cycle x period, real-time frames at
their time since the first deadline, and frames before cycle 0 held until that clock
starts, then sent with their real (negative) times, before any cycle's frame."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from controller.daemon import ControlLoop

PERIOD = 3_000_000


class FakeRecorder:
    def __init__(self):
        self.frames = []

    def frame(self, cycle, t_ns, cob, data, tx):
        self.frames.append((cycle, t_ns, cob, bytes(data), tx))


@pytest.mark.parametrize("lockstep", [True, False])
def test_frame_times(lockstep):
    view = SimpleNamespace(run=SimpleNamespace(period_ns=PERIOD), bus=SimpleNamespace(record_frames=True))
    drv = SimpleNamespace(frame_tap=None)
    rec = FakeRecorder()
    loop = ControlLoop(view, drv, rec, lockstep=lockstep, log=lambda *a: None)
    assert drv.frame_tap == loop._tap
    t_boot = 1_000_000_000
    drv.frame_tap(t_boot, 0x000, b"\x82\x00", True)  # NMT reset communication at bring-up
    drv.frame_tap(t_boot + 200_000_000, 0x000, b"\x01\x00", True)  # NMT start, 0.2 s later
    assert rec.frames == []  # held: the log's clock has not started
    loop.t_start = t_boot + 260_000_000  # the first deadline (set when the cycles start)
    loop._flush_early_frames()
    assert rec.frames == [(-1, -260_000_000, 0x000, b"\x82\x00", True), (-1, -60_000_000, 0x000, b"\x01\x00", True)]
    loop.k = 1999
    drv.frame_tap(loop.t_start + 2_860_000_000, 0x080, b"\x0a", True)  # the wall clock ran slower
    expect = 1999 * PERIOD if lockstep else 2_860_000_000
    assert rec.frames[-1] == (1999, expect, 0x080, b"\x0a", True)
    loop._flush_early_frames()  # nothing held any more: nothing sent twice
    assert len(rec.frames) == 3
