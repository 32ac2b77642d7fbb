"""The baselines against NRIC (controller/baselines.py): a joint-space disturbance observer
and model-based friction feedforward with the same impedance law, and their selection by
``--compensation`` (controller.baselines.controller_factory, controller.launch.run)."""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from controller.api import Measured
from controller.baselines import (
    COMPENSATIONS, DisturbanceObserver, FrictionFeedforward, controller_factory,
)
from controller.nominal_model import NominalModel
from controller.nric import ImpedanceController
from scenario import ConfigError, load_scenario


def _model(s):
    return NominalModel(s.robot.urdf_path, 2 if s.robot.model == "planar3" else 3, gravity=s.robot.gravity,
                        mass_scale=s.controller.nominal.mass_scale, armature=s.controller.nominal.armature)


def _loop(ctl, model, s, tau_d, T=2.0, f_amp=0.0):
    """The controller around the nominal model itself plus a joint torque disturbance
    tau_d(q, dq), one period of bus delay, 10 substeps per period. Returns the last
    command and the joint positions over time."""
    n, dt, sub = model.nq, 1.0 / s.run.rate_hz, 10
    q, dq, applied = np.array(s.robot.home, float), np.zeros(n), np.zeros(n)
    qs = []
    for i in range(int(T / dt)):
        f = np.array([f_amp * np.sin(2 * np.pi * 0.5 * i * dt), 0.0, 0.0])
        cmd, _ = ctl.compute(Measured(q.copy(), dq.copy(), f), dt)
        ctl.commit(cmd.tau)
        J = model.jacobian(q)
        for _ in range(sub):
            dq = dq + dt / sub * model.forward_dynamics(q, dq, applied + J.T @ f[:model.task_dim] + tau_d(q, dq))
            q = q + dt / sub * dq
        applied = cmd.tau
        qs.append(q.copy())
    return cmd, np.array(qs)


def test_the_factory_selects_each_compensation():
    s = load_scenario("planar-friction")
    m = _model(s)
    ctl = {c: controller_factory(s.controller, c)(m) for c in COMPENSATIONS}
    assert type(ctl["nric"]) is ImpedanceController and ctl["nric"].nric is not None
    assert type(ctl["none"]) is ImpedanceController and ctl["none"].nric is None
    assert isinstance(ctl["dob"], DisturbanceObserver)
    assert ctl["dob"].bandwidth_hz == s.controller.dob.bandwidth_hz
    assert isinstance(ctl["friction_ff"], FrictionFeedforward)
    np.testing.assert_array_equal(ctl["friction_ff"].coulomb, s.controller.friction_ff.coulomb)
    with pytest.raises(ValueError, match="unknown compensation 'pid'.*nric, none, dob, friction_ff"):
        controller_factory(s.controller, "pid")
    bare = dataclasses.replace(s.controller, friction_ff=dataclasses.replace(s.controller.friction_ff, coulomb=None))
    with pytest.raises(ValueError, match="controller.friction_ff.coulomb"):
        controller_factory(bare, "friction_ff")


def test_the_same_impedance_law_without_compensation():
    """tau_c of both baselines is impedance control alone's, on the measured state."""
    s = load_scenario("planar-friction")
    m = _model(s)
    q = np.array(s.robot.home) + np.array([0.02, -0.01, 0.03])
    meas = Measured(q, np.array([0.1, -0.2, 0.05]), np.array([1.0, -2.0, 0.0]))
    ref, _ = controller_factory(s.controller, "none")(m).compute(meas, 1e-3)
    for comp in ("dob", "friction_ff"):
        cmd, _ = controller_factory(s.controller, comp)(m).compute(meas, 1e-3)
        np.testing.assert_array_equal(cmd.tau_c, ref.tau_c)
        np.testing.assert_allclose(cmd.tau, cmd.tau_c + cmd.tau_a)


def test_friction_feedforward_is_coulomb_plus_viscous_of_its_own_model():
    s = load_scenario("planar-friction")
    ctl = controller_factory(s.controller, "friction_ff")(_model(s))
    dq = np.array([0.2, -0.001, 0.0])
    cmd, _ = ctl.compute(Measured(np.array(s.robot.home), dq, np.zeros(3)), 1e-3)
    ff = s.controller.friction_ff
    np.testing.assert_allclose(cmd.tau_a, np.array(ff.coulomb) * np.tanh(dq / ff.velocity_eps)
                               + np.array(ff.viscous) * dq)


def test_dob_estimates_and_cancels_a_constant_disturbance():
    """A constant 1 N m on joint 2 (the arm otherwise the nominal model, no force): the
    observer's estimate converges to it, tau_a = -tau_d_hat cancels it, and the arm holds
    its start pose; without the observer the same disturbance moves it."""
    s = load_scenario("planar-friction")
    m = _model(s)
    d = np.array([0.0, 1.0, 0.0])
    cmd, qs = _loop(controller_factory(s.controller, "dob")(m), m, s, lambda q, dq: d)
    np.testing.assert_allclose(cmd.tau_a, -d, atol=0.02)
    drift_dob = np.abs(qs[-1] - qs[0]).max()
    _, qs0 = _loop(controller_factory(s.controller, "none")(m), m, s, lambda q, dq: d)
    assert drift_dob < 0.2 * np.abs(qs0[-1] - qs0[0]).max(), (drift_dob, np.abs(qs0[-1] - qs0[0]).max())


def test_dob_rejects_a_bad_bandwidth():
    s = load_scenario("planar-friction")
    with pytest.raises(ValueError, match="bandwidth must be > 0 Hz"):
        DisturbanceObserver(_model(s), s.controller.law, controller_factory(s.controller, "dob")(_model(s)).gains,
                            bandwidth_hz=0.0)


def test_config_checks_the_friction_model_per_joint(tmp_path):
    from scenario import scenario_path
    text = scenario_path("planar-friction").read_text().replace("coulomb: [1.2, 1.2, 1.2]", "coulomb: [1.2, 1.2]")
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"controller\.friction_ff\.coulomb.*expected 3 values"):
        load_scenario(p)


def test_controller_cli_refuses_no_nric_with_another_compensation():
    r = subprocess.run([sys.executable, "-m", "controller", "--scenario", "planar-friction", "--bus", "virtual:x",
                        "--no-log", "--no-nric", "--compensation", "dob"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--no-nric is --compensation none" in r.stderr, r.stderr
