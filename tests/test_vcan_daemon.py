"""The daemon and the sim target as separate processes on a real vcan0 (marker ``vcan``):
start, run, SIGTERM, exit 0, and the MCAP read back by the mcap package's reader with
every DESIGN 3.7 topic of the controller present."""
from __future__ import annotations

import json
import signal
import subprocess
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

import logformat as lf
from helpers import stop, vcan_run

pytestmark = pytest.mark.vcan
ROOT = Path(__file__).resolve().parent.parent
TOPICS = {"/arm/measured", "/arm/command", "/arm/nominal", "/ee/wrench", "/ee/pose", "/ee/pose_nominal", "/ee/task",
          "/tf", "/robot_description", "/loop/timing", "/loop/events"}


def test_daemon_on_vcan_sigterm_clean_stop(tmp_path, python_exe):
    out = tmp_path / "run.mcap"
    with vcan_run(python_exe, "planar-friction", "planar3", out) as ctl:
        time.sleep(3.0)  # some hundred cycles in the slow guest
        ctl.send_signal(signal.SIGTERM)
        out_s, err_s = ctl.communicate(timeout=120)
    assert ctl.returncode == 0, err_s
    assert "stopped by SIGTERM" in out_s
    with out.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()  # present only if the file was finished
        counts = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                  for cid, ch in summary.channels.items()}
        events = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/loop/events"])]
    assert set(counts) == TOPICS and counts["/arm/measured"] > 10
    assert counts["/arm/measured"] == counts["/loop/timing"] == counts["/arm/command"]
    assert events[-1]["message"] == "clean stop: stopped by SIGTERM"


def test_cangen_foreign_traffic_on_vcan0_is_ignored_and_counted(tmp_path, python_exe):
    """Fault: cangen on vcan0 for the run: random data on a foreign ID (0x6A5, an SDO
    request to node 0x25, not ours) and random-length frames on our joint 1's TPDO1 COB-ID.
    Expected: the lock-step run completes, exit 0, both kinds counted in the log."""
    import shutil
    if not shutil.which("cangen"):
        pytest.fail("cangen (can-utils) not installed: .ci/run installs it")
    out = tmp_path / "foreign.mcap"
    with vcan_run(python_exe, "planar-ideal", "planar3", out) as ctl:
        gens = [subprocess.Popen(["cangen", "vcan0", "-g", "2", "-I", "6A5", "-L", "r", "-D", "r"]),
                subprocess.Popen(["cangen", "vcan0", "-g", "5", "-I", "181", "-L", "3", "-D", "r"])]
        try:
            time.sleep(10.0)
        finally:
            for g in gens:
                stop(g, timeout=10)
        ctl.send_signal(signal.SIGTERM)
        out_s, err_s = ctl.communicate(timeout=120)
    assert ctl.returncode == 0, err_s
    with out.open("rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert int(meta["bus_load"]["foreign_ignored"]) > 100
    assert int(meta["bus_load"]["malformed"]) > 10


def test_daemon_on_vcan_runs_until_sigterm_with_rotated_complete_logs(tmp_path, python_exe):
    """``--duration inf --split-duration 1`` as a service runs it: SIGTERM, exit 0, every part
    a complete MCAP with the run's metadata, and the parts read back as one run."""
    from logformat.reader import read_logs
    from logformat.split import run_files
    out = tmp_path / "svc.mcap"
    with vcan_run(python_exe, "planar-friction", "planar3", out,
                  ("--duration", "inf", "--split-duration", "1")) as ctl:
        time.sleep(6.0)  # some seconds of log time in the slow guest (lock-step)
        ctl.send_signal(signal.SIGTERM)
        out_s, err_s = ctl.communicate(timeout=120)
    assert ctl.returncode == 0, err_s
    assert "done (stopped by SIGTERM)" in out_s and "files svc_00000.mcap" in out_s.replace(str(tmp_path) + "/", "")
    parts = run_files(out)
    assert len(parts) >= 2, (parts, out_s)
    for p in parts:
        with p.open("rb") as fh:
            reader = make_reader(fh)
            assert reader.get_summary() is not None, p
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
            assert meta["config"]["robot.model"] == "planar3" and "clock" in meta, p
            assert [a.name for a in reader.iter_attachments()] == ["planar3.urdf"]
    log = read_logs(parts)[0]
    ks = [m["cycle"] for _, m in log.messages["/loop/timing"]]
    assert log.complete and ks == list(range(len(ks))) and len(ks) > 10
    assert lf.event_of(log.messages["/loop/events"][-1][1])[1] == "clean stop: stopped by SIGTERM"


def test_hil_run_on_vcan_rotates_both_processes_logs_into_one_readable_run(tmp_path, python_exe):
    """``hil run`` with the sim target and the daemon as processes on vcan0 and
    ``--split-duration``: both write their parts (one run id), read back as one run."""
    import os
    from logformat.reader import read_logs
    from logformat.split import run_files
    out = tmp_path / "h.mcap"
    r = subprocess.run([python_exe, "-m", "hil", "run", "planar-ideal", "--bus", "socketcan:vcan0", "--lockstep",
                        "--duration", "2", "--split-duration", "1", "--out", str(out)], cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    ctl, truth = run_files(out), run_files(tmp_path / "h.truth.mcap")
    assert len(ctl) >= 2 and len(truth) >= 2, (ctl, truth, r.stdout)
    logs = read_logs(ctl + truth)
    assert len(logs) == 1 and logs[0].complete
    assert len(logs[0].messages["/loop/timing"]) == 2000 and len(logs[0].messages["/sim/truth"]) >= 2000
