"""The bus-load model (DESIGN 3.3) cross-checked against can-utils' canbusload on a real
vcan0 (marker ``vcan``, in the UML guest).

canbusload's default mode is "worst case bitstuffing"; ``-i`` ignores stuffing. Those are
the two figures we compare: our worst-case and nominal bits per frame. (``-e``, exact
stuffing of the actual bits, is data dependent and not compared.) vcan has no bit timing:
canbusload counts the frames it receives and charges each its bits at the given rate."""
from __future__ import annotations

import json
import re
import shutil
import signal
import subprocess
import time

import pytest
from mcap.reader import make_reader

from drivers.budget import frame_bits
from helpers import stop, vcan_run

pytestmark = pytest.mark.vcan
LINE = re.compile(r"^\s*vcan0@(\d+)\s+(\d+)\s+(\d+)\s+(\d+)\s+\d+%")


def _canbusload(*opts: str) -> subprocess.Popen:
    if not shutil.which("canbusload"):
        pytest.fail("canbusload (can-utils) not installed: .ci/run installs it")
    return subprocess.Popen(["canbusload", "vcan0@1000000", *opts], stdout=subprocess.PIPE, text=True)


def _totals(p: subprocess.Popen) -> tuple[int, int]:
    """Stop canbusload; (frames, bits) summed over its one-second lines."""
    time.sleep(1.5)  # let the last interval print
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=10)
    frames = bits = 0
    for line in out.splitlines():
        m = LINE.match(line)
        if m:
            frames += int(m.group(2))
            bits += int(m.group(3))
    return frames, bits


def test_canbusload_counts_the_bits_our_model_charges_for_every_frame_length():
    worst, nominal = _canbusload(), _canbusload("-i")
    time.sleep(1.2)
    n_each = 40
    for n in range(9):
        subprocess.run(["cangen", "vcan0", "-g", "1", "-I", "123", "-L", str(n), "-D", "r", "-n", str(n_each)],
                       check=True, timeout=60)
    fw, bw = _totals(worst)
    fn, bn = _totals(nominal)
    assert fw == fn == 9 * n_each
    assert bw == sum(n_each * frame_bits(n, True) for n in range(9))   # worst-case stuffing
    assert bn == sum(n_each * frame_bits(n, False) for n in range(9))  # no stuffing


def test_canbusload_agrees_with_the_frames_a_daemon_run_logged(tmp_path, python_exe):
    """A lock-step run with /can/frames recorded, canbusload and candump on vcan0 for the
    whole run. The log holds every frame the master sent or received; the bus also carries
    the sim's heartbeats from before the master starts and after it stops (candump tells
    which). Exact: canbusload's frames and bits = the logged frames + those heartbeats."""
    import collections
    load = _canbusload()
    cap = tmp_path / "dump.log"
    dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=cap.open("w"))
    time.sleep(1.2)
    out = tmp_path / "frames.mcap"
    try:
        with vcan_run(python_exe, "planar-ideal", "planar3", out, ("--record-frames",)) as ctl:
            time.sleep(3.0)
            ctl.send_signal(signal.SIGTERM)
            _, err = ctl.communicate(timeout=120)
        frames, bits = _totals(load)
    finally:
        stop(dump, signal.SIGINT, timeout=10)
    assert ctl.returncode == 0, err
    with out.open("rb") as fh:
        logged = [json.loads(m.data) for _, _, m in make_reader(fh).iter_messages(topics=["/can/frames"])]
    on_bus = collections.Counter(int(ln.split()[2].split("#")[0], 16) for ln in cap.read_text().splitlines() if ln)
    in_log = collections.Counter(f["id"] for f in logged)
    extra = on_bus - in_log
    assert len(logged) > 500
    assert not in_log - on_bus  # nothing logged that was not on the wire
    assert all(0x701 <= cob <= 0x77F for cob in extra), extra  # only heartbeats outside the log
    assert frames == sum(on_bus.values()) == len(logged) + sum(extra.values())
    ours = sum(frame_bits(len(f["data"]) // 2, True) for f in logged)
    assert bits == ours + sum(extra.values()) * frame_bits(1, True)
