"""``hil run --record-frames`` and ``hil export``: /can/frames on the log's clock (lock-step:
cycle x period like every other topic; bring-up frames before cycle 0 with their real,
earlier times), and every export format read back by python-can's own reader with the
same frames in the same order."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.export import READERS, read_back, read_frames
from logformat.reader import read_log

ROOT = Path(__file__).resolve().parent.parent


def hil(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "run.mcap"
    r = hil("run", "planar-ideal", "--duration", "0.3", "--lockstep", "--record-frames", "--out", str(out),
            "--bus", "virtual:export")
    assert r.returncode == 0, r.stderr
    return out


def test_lockstep_frames_are_on_the_cycle_clock_and_bring_up_comes_first(run_log):
    log = read_log(run_log)
    period = int(log.metadata["config"]["run.period_ns"]) if "run.period_ns" in log.metadata["config"] else None
    measured = {m["cycle"]: t for t, m in log.messages["/arm/measured"]}
    if period is None:
        period = measured[1] - measured[0]
    frames = log.messages["/can/frames"]
    cyclic = [(t, m) for t, m in frames if m["cycle"] >= 0]
    t0 = int(log.metadata["clock"]["t0_epoch_ns"])  # log times are wall-clock: t0 + the time since the start
    # every frame of cycle k is at k x period, the log time of that cycle's /arm/measured
    last = max(measured)
    assert last >= 250
    for t, m in cyclic:
        assert t - t0 == m["timestamp_ns"] == m["cycle"] * period
        if m["cycle"] in measured:
            assert t == measured[m["cycle"]]
    # bring-up: before cycle 0 in the log's order, with real negative times in order
    first_cyclic = next(i for i, (_, m) in enumerate(frames) if m["cycle"] >= 0)
    early = [m for _, m in frames[:first_cyclic]]
    assert early and all(m["cycle"] == -1 for m in early)
    assert all(m["cycle"] >= 0 for _, m in frames[first_cyclic:])
    ts = [m["timestamp_ns"] for m in early]
    assert ts == sorted(ts) and ts[-1] < 0 and all(t == t0 + m["timestamp_ns"] for t, m in frames[:first_cyclic])
    nmt = [m["data"] for m in early if m["id"] == 0x000]
    assert nmt[0] in ("8100", "8200") and "0100" in nmt  # reset first, start later, all before cycle 0
    assert any(m["id"] == 0x601 for m in early) and any(m["id"] == 0x581 for m in early)  # SDO bring-up


@pytest.mark.parametrize("fmt", sorted(READERS))
def test_export_reads_back_with_python_can(run_log, tmp_path, fmt):
    out = tmp_path / f"frames.{fmt}"
    r = hil("export", str(run_log), "--format", fmt, "--out", str(out))
    assert r.returncode == 0, r.stderr
    ours, _, complete = read_frames(run_log)
    assert complete and len(ours) > 300 * 6
    assert f"wrote {len(ours)} frames to {out}" in r.stdout
    back = list(read_back(out, fmt))
    assert len(back) == len(ours)
    assert [(m.arbitration_id, bytes(m.data)) for m in back] == [(m.arbitration_id, bytes(m.data)) for m in ours]
    assert [m.is_rx for m in back] == [m.is_rx for m in ours]
    assert not any(m.is_extended_id or m.is_remote_frame or m.is_error_frame for m in back)
    # times kept relative to the first frame (each format's resolution: 1 us or better)
    t0b, t0o = back[0].timestamp, ours[0].timestamp
    assert max(abs((b.timestamp - t0b) - (o.timestamp - t0o)) for b, o in zip(back, ours)) < 2e-6


def test_default_out_path_and_bad_inputs(run_log, tmp_path):
    import shutil
    log = tmp_path / "copy.mcap"
    shutil.copy(run_log, log)
    r = hil("export", str(log), "--format", "asc")
    assert r.returncode == 0 and (tmp_path / "copy.asc").is_file(), r.stderr
    notmcap = tmp_path / "x.mcap"
    notmcap.write_text("hello")
    r = hil("export", str(notmcap), "--format", "blf")
    assert r.returncode == 2 and "not an MCAP file" in r.stderr and r.stderr.count("\n") == 1
    r = hil("export", str(tmp_path / "missing.mcap"), "--format", "blf")
    assert r.returncode == 2 and "no such log file" in r.stderr


def test_a_log_without_frames_says_how_to_record_them(tmp_path):
    out = tmp_path / "plain.mcap"
    r = hil("run", "planar-ideal", "--duration", "0.05", "--lockstep", "--out", str(out), "--bus", "virtual:plain")
    assert r.returncode == 0, r.stderr
    r = hil("export", str(out), "--format", "candump")
    assert r.returncode == 2 and "--record-frames" in r.stderr
