"""Two processes on a real SocketCAN vcan0 (marker ``vcan``): the sim target as its own
process, ArmDriver in the test; candump captures the exchange and the frame sequence of
every cycle is checked from the capture."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from helpers import captured_cycles

pytestmark = pytest.mark.vcan
LINE = re.compile(r"^\((\d+\.\d+)\)\s+vcan0\s+([0-9A-F]{3})#([0-9A-F]*)$")


def parse_candump(path: Path) -> list[tuple[float, int, bytes]]:
    out = []
    for line in path.read_text().splitlines():
        m = LINE.match(line.strip())
        if m:
            out.append((float(m.group(1)), int(m.group(2), 16), bytes.fromhex(m.group(3))))
    return out


def test_bring_up_and_100_cycles_captured_by_candump(tmp_path, python_exe):
    cap = tmp_path / "capture.log"
    run = captured_cycles(python_exe, cap, ["--robot", "lwa3", "--bus", "socketcan:vcan0", "--lockstep"], 100,
                          np.zeros(7), period_ns=3_003_003)
    assert run.sim_returncode == 0, run.sim_stderr
    frames = parse_candump(cap)
    assert frames, "candump captured nothing"
    # boot-up of every node before anything else of theirs
    boots = {cob - 0x700 for _, cob, d in frames if 0x701 <= cob <= 0x77E and d == b"\x00"}
    assert boots >= set(range(1, 8)) | {16}
    # split the capture at each SYNC
    sync_idx = [i for i, (_, cob, _) in enumerate(frames) if cob == 0x080]
    assert len(sync_idx) >= 100
    counters = [frames[i][2][0] for i in sync_idx[:100]]
    assert counters == list(range(1, 101))  # 1..240, consecutive
    tpdo = set(range(0x181, 0x188)) | {0x190}
    rpdo = set(range(0x201, 0x208))
    for n, i in enumerate(sync_idx[:100]):
        end = sync_idx[n + 1] if n + 1 < len(sync_idx) else len(frames)
        cycle = [cob for _, cob, _ in frames[i + 1:end]]
        got_t = [c for c in cycle if c in tpdo]
        got_r = [c for c in cycle if c in rpdo]
        assert sorted(got_t) == sorted(tpdo), (n, [hex(c) for c in cycle])
        assert sorted(got_r) == sorted(rpdo), (n, [hex(c) for c in cycle])
        # every RPDO of the cycle comes after all its TPDOs (the master computes on the whole state)
        last_t = max(k for k, c in enumerate(cycle) if c in tpdo)
        first_r = min(k for k, c in enumerate(cycle) if c in rpdo)
        assert first_r > last_t
        if (n + 1) % 4 == 0:
            assert 0x290 in cycle  # F/T TPDO2 every 4th SYNC
    # the clean stop: NMT stop broadcast at the end
    assert any(cob == 0x000 and d == b"\x02\x00" for _, cob, d in frames[sync_idx[99]:])
