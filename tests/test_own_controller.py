"""A user's own controller through the documented API (docs/examples/joint_pd.py): run in
lock-step on the in-process bus against the simulated arm, its commands in the log."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np

from controller.nominal_model import NominalModel
from scenario import controller_view, load_scenario
from logformat.reader import read_log

ROOT = Path(__file__).resolve().parent.parent


def _example():
    spec = importlib.util.spec_from_file_location("joint_pd", ROOT / "docs" / "examples" / "joint_pd.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_joint_pd_example_holds_the_arm_and_its_commands_are_logged(tmp_path):
    ex = _example()
    out = tmp_path / "pd.mcap"
    assert ex.main(["lwa3-sinusoid", "--duration", "2", "--out", str(out)]) == 0
    log = read_log(out)
    n = round(2.0 * load_scenario("lwa3-sinusoid").run.rate_hz)
    meas, cmd = log.messages["/arm/measured"], log.messages["/arm/command"]
    assert len(meas) == len(cmd) == len(log.messages["/loop/timing"]) == n
    assert "/ee/pose" not in log.messages and "/arm/nominal" not in log.messages  # no internals given
    q = np.array([m["q"] for _, m in meas])
    dq = np.array([m["dq"] for _, m in meas])
    assert np.abs(q - q[0]).max() < 0.1  # held against the scenario's pushes (0.04 rad measured) [rad]
    # the logged command is the example's law on the logged measured state, cycle by cycle
    r = controller_view(load_scenario("lwa3-sinusoid")).robot
    model = NominalModel(r.urdf_path, r.task_dim, gravity=r.gravity)
    for k in (0, n // 2, n - 1):
        g = model.compute(q[k], np.zeros(7)).g
        want = g + ex.K_P * (q[0] - q[k]) - ex.K_D * dq[k]
        np.testing.assert_allclose(cmd[k][1]["tau_c"], want, rtol=1e-9, atol=1e-9)
