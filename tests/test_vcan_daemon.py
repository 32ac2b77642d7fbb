"""The daemon and the sim target as separate processes on a real vcan0 (marker ``vcan``):
start, run, SIGTERM, exit 0, and the MCAP read back by the mcap package's reader with
every DESIGN 3.7 topic of the controller present."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

pytestmark = pytest.mark.vcan
ROOT = Path(__file__).resolve().parent.parent
TOPICS = {"/arm/measured", "/arm/command", "/arm/nominal", "/ee/wrench", "/ee/pose", "/ee/pose_nominal",
          "/loop/timing", "/loop/events"}


def test_daemon_on_vcan_sigterm_clean_stop(tmp_path, python_exe):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = tmp_path / "run.mcap"
    sim = subprocess.Popen([python_exe, "-m", "sim_target", "--robot", "planar3", "--bus", "socketcan:vcan0",
                            "--scenario", "planar-friction", "--lockstep"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctl = subprocess.Popen([python_exe, "-m", "controller", "--scenario", "planar-friction", "--bus",
                            "socketcan:vcan0", "--out", str(out), "--duration", "600", "--lockstep"],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        for line in ctl.stdout:
            if "operation enabled" in line:
                break
        time.sleep(3.0)  # some hundred cycles in the slow guest
        ctl.send_signal(signal.SIGTERM)
        out_s, err_s = ctl.communicate(timeout=120)
    finally:
        if ctl.poll() is None:
            ctl.kill()
        sim.send_signal(signal.SIGTERM)
        try:
            sim.wait(60)
        except subprocess.TimeoutExpired:
            sim.kill()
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
    assert events[-1]["text"] == "clean stop: stopped by SIGTERM"


def test_cangen_foreign_traffic_on_vcan0_is_ignored_and_counted(tmp_path, python_exe):
    """Fault: cangen on vcan0 for the run: random data on a foreign ID (0x6A5, an SDO
    request to node 0x25, not ours) and random-length frames on our joint 1's TPDO1 COB-ID.
    Expected: the lock-step run completes, exit 0, both kinds counted in the log."""
    import shutil
    if not shutil.which("cangen"):
        pytest.fail("cangen (can-utils) not installed: .ci/run installs it")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = tmp_path / "foreign.mcap"
    sim = subprocess.Popen([python_exe, "-m", "sim_target", "--robot", "planar3", "--bus", "socketcan:vcan0",
                            "--scenario", "planar-ideal", "--lockstep"], cwd=ROOT, env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    ctl = subprocess.Popen([python_exe, "-m", "controller", "--scenario", "planar-ideal", "--bus",
                            "socketcan:vcan0", "--out", str(out), "--duration", "600", "--lockstep"],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    gens = []
    try:
        for line in ctl.stdout:
            if "operation enabled" in line:
                break
        gens = [subprocess.Popen(["cangen", "vcan0", "-g", "2", "-I", "6A5", "-L", "r", "-D", "r"]),
                subprocess.Popen(["cangen", "vcan0", "-g", "5", "-I", "181", "-L", "3", "-D", "r"])]
        time.sleep(10.0)
        for g in gens:
            g.terminate()
        ctl.send_signal(signal.SIGTERM)
        out_s, err_s = ctl.communicate(timeout=120)
    finally:
        for g in gens:
            if g.poll() is None:
                g.kill()
        if ctl.poll() is None:
            ctl.kill()
        sim.send_signal(signal.SIGTERM)
        try:
            sim.wait(60)
        except subprocess.TimeoutExpired:
            sim.kill()
    assert ctl.returncode == 0, err_s
    with out.open("rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert int(meta["bus_load"]["foreign_ignored"]) > 100
    assert int(meta["bus_load"]["malformed"]) > 10
