"""Friction identification (hil/friction_fit.py) and the friction_ff baseline's identified
model (controller.baselines.FrictionFeedforward with breakaway, Stribeck velocity, scale;
FrictionExcitation, the identification run)."""
from __future__ import annotations

import numpy as np
import pytest

from controller.api import Measured
from controller.baselines import FrictionExcitation, controller_factory
from hil.friction_fit import fit_joint, fit_log, stribeck_curve, truth_of
from scenario import load_scenario
from test_baselines import _model

TRUE = dict(coulomb=1.5, stiction=2.0, stribeck_velocity=0.1, viscous=0.7)


def _synthetic(seed=0, noise=0.02, n=6000, dm=0.03, offset=0.05):
    """A synthetic identification run of one joint: constant-velocity sweeps both ways at
    speeds 0.01..0.5 rad/s with reversals between them, the torque friction took with a
    known model, an inertia error and an offset beside it, and sensor noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 1e-3
    speeds = np.geomspace(0.01, 0.5, 6)
    level = speeds[(t // 1.0).astype(int) % len(speeds)]
    v = level * np.sign(np.sin(2 * np.pi * t / 0.5 + 0.3))
    v = np.convolve(v, np.ones(30) / 30, mode="same")  # finite accelerations at the reversals
    ddq = np.gradient(v, 1e-3)
    tau = stribeck_curve(v, **TRUE) + dm * ddq + offset + noise * rng.standard_normal(n)
    return v, tau, ddq


def test_the_fit_recovers_a_known_friction_within_its_stated_error():
    """Coulomb, breakaway, Stribeck velocity and viscous friction of a synthetic run within
    3% of the truth, and within 4 of its own standard errors; the offset found beside them
    (the inertia error has no say: the quasi-steady samples do not accelerate)."""
    v, tau, ddq = _synthetic()
    f = fit_joint(v, tau, ddq)
    for k, truth in TRUE.items():
        got, se = getattr(f, k), f.stderr[k]
        assert abs(got - truth) <= 0.03 * truth, (k, got, truth)
        assert se > 0 and abs(got - truth) <= 4 * se + 1e-3 * truth, (k, got, truth, se)
    assert abs(f.nuisance["offset"] - 0.05) < 0.01, f.nuisance
    assert 0.015 < f.residual_rms < 0.03


def test_the_fits_error_grows_with_the_noise():
    quiet = fit_joint(*_synthetic(noise=0.005)[:2], _synthetic(noise=0.005)[2])
    loud = fit_joint(*_synthetic(noise=0.1)[:2], _synthetic(noise=0.1)[2])
    for k in TRUE:
        assert loud.stderr[k] > 3 * quiet.stderr[k], (k, quiet.stderr, loud.stderr)


def test_the_fit_refuses_a_motion_one_way_only():
    v, tau, ddq = _synthetic()
    with pytest.raises(ValueError, match="expected at least 20, with 5 each way"):
        fit_joint(np.abs(v), tau, ddq)
    with pytest.raises(ValueError, match="1-D of one length"):
        fit_joint(v[:10], tau)


def test_friction_feedforward_of_an_identified_model():
    """With breakaway and Stribeck velocity the feed-forward follows the Stribeck curve
    (times scale); without them it is the Coulomb + viscous of before."""
    s = load_scenario("planar-friction")
    sets = [f"controller.friction_ff.{k}={[v] * 3}" for k, v in TRUE.items()] + ["controller.friction_ff.scale=0.8"]
    ctl = controller_factory(load_scenario("planar-friction", sets).controller, "friction_ff")(_model(s))
    dq = np.array([0.05, -0.3, 0.0])
    cmd, _ = ctl.compute(Measured(np.array(s.robot.home), dq, np.zeros(3)), 1e-3)
    eps = s.controller.friction_ff.velocity_eps
    level = TRUE["coulomb"] + (TRUE["stiction"] - TRUE["coulomb"]) * np.exp(-(dq / TRUE["stribeck_velocity"]) ** 2)
    want = 0.8 * (level * np.tanh(dq / eps) + TRUE["viscous"] * dq)
    np.testing.assert_allclose(cmd.tau_a, want, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="stribeck_velocity: expected 3 values > 0"):
        type(ctl)(_model(s), s.controller.law, ctl.gains, coulomb=[1] * 3, viscous=[1] * 3, velocity_eps=0.01,
                  stribeck_velocity=[0.1, 0.0, 0.1])


def test_the_excitation_sweeps_each_speed_both_ways_and_finishes():
    """Per speed a trapezoid 0 -> +v -> -v -> 0 with ramps; the reference pose comes back
    to the start after each; the run finishes at the end of the last."""
    s = load_scenario("planar-friction")
    ex = FrictionExcitation.from_config(s.controller, _model(s), speeds=(0.1, 0.4), half_s=0.5, hold_s=0.25,
                                        ramp_s=0.1)
    assert ex.duration_s == pytest.approx(2.25)
    assert [ex.velocity(t) for t in (0.1, 0.3, 0.5, 0.75, 1.0, 1.5, 1.75, 2.3)] == pytest.approx(
        [0.0, 0.05, 0.1, 0.0, -0.1, 0.4, 0.0, 0.0])
    meas = Measured(np.array(s.robot.home), np.zeros(3), np.zeros(3))
    cmd, _ = ex.compute(meas, 1e-3)
    refs = []
    while not cmd.finished:
        cmd, _ = ex.compute(meas, 1e-3)
        refs.append(ex.q_ref[0] - ex.q0[0])
    assert len(refs) == pytest.approx(2250, abs=1)
    assert max(refs) == pytest.approx(0.4 * 0.4, rel=0.01)  # the fast one's way out, ramps included
    assert abs(refs[1250]) < 1e-5 and abs(refs[-1]) < 1e-9  # back at the start after each speed (within a step)
    with pytest.raises(ValueError, match="expected speeds > 0"):
        FrictionExcitation.from_config(s.controller, _model(s), speeds=(0.1, -0.2))
    with pytest.raises(ValueError, match="0 < ramp_s <= half_s / 2"):
        FrictionExcitation.from_config(s.controller, _model(s), ramp_s=0.5)


def test_the_fit_on_the_sims_identification_run(tmp_path):
    """planar-friction's identification run (short), fitted from its log: breakaway and
    Coulomb within 15% of the sim's truth (the current-derived torque reads the gears'
    efficiency 0.9 as friction: about +11%), the Stribeck velocity within 15%."""
    from hil.run import run
    from logformat.reader import read_log
    s = load_scenario("planar-friction")
    ex = lambda m: FrictionExcitation.from_config(s.controller, m, half_s=0.5, hold_s=0.5)  # noqa: E731
    out = tmp_path / "fid.mcap"
    assert run("planar-friction", bus="virtual:test-fid", controller=ex, mode="lockstep", out=str(out),
               duration=10.0, quiet=True, overrides=["world.forces=[]"]) == 0
    truth = truth_of(s)
    for j, f in enumerate(fit_log(read_log(out))):
        assert not isinstance(f, str), f
        for k in ("coulomb", "stiction", "stribeck_velocity"):
            assert abs(getattr(f, k) / truth[k][j] - 1) <= 0.15, (j, k, getattr(f, k), truth[k][j])
