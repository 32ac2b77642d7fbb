"""``hil run --set/--compensation`` on a real vcan0 (marker ``vcan``): the sim target and
the daemon are separate processes, so the overrides reach them as the resolved scenario
file; both ends must run with it (the sim's truth and the controller's metadata)."""
from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

from logformat.reader import read_log

pytestmark = pytest.mark.vcan
ROOT = Path(__file__).resolve().parent.parent


def test_set_reaches_both_processes_on_vcan(tmp_path, python_exe):
    out = tmp_path / "run.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([python_exe, "-m", "hil", "run", "planar-ideal", "--bus", "socketcan:vcan0", "--lockstep",
                        "--duration", "1", "--out", str(out), "--compensation", "none",
                        "--set", "controller.impedance.stiffness=[60, 900]", "--set", "world.sensor.noise_n=0.0"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    log = read_log(out)
    ctl_cfg = log.metadata["config"]
    assert ctl_cfg["controller.impedance.stiffness"] == "[60.0, 900.0]"
    assert ctl_cfg["run.nric"] == "False" and ctl_cfg["controller.nric.enabled"] == "False"
    sim = log.metadata["sim_config"]  # what the sim target process ran with
    assert sim["world.sensor.noise_n"] == "0.0" and sim["controller.impedance.stiffness"] == "[60.0, 900.0]"
