"""The sim's F/T bias drift after the tare (world.sensor.drift_n_s) and the joint encoders'
quantisation (plant.encoder_counts): each acts on what the nodes sample, at the rate and
quantum asked, and bad values are refused naming the key and what was expected."""
from __future__ import annotations

import math

import numpy as np
import pytest
import yaml

from drivers.protocol.constants import COB_SYNC
from scenario import SCENARIO_DIR, ConfigError, load_scenario
from sim_target.arm import SimArm
from helpers import set_refusal

HOME = load_scenario("planar-ideal").robot.home
"""the planar arm's start [rad]"""


def _advance(arm: SimArm, periods: int, tau: np.ndarray | None = None) -> None:
    for _ in range(periods):
        arm.advance(arm.period_ns, (np.zeros(arm.plant.nq) if tau is None else tau,
                                    np.zeros(arm.plant.nq, dtype=bool)))


def _sync(arm: SimArm) -> None:
    arm.handle(COB_SYNC, b"", arm.sim_time_ns)  # what the arm's nodes answer is not looked at here


@pytest.mark.parametrize("compiled, lockstep, bring_up", [(True, True, 0), (False, True, 0), (True, False, 300),
                                                          (False, False, 300)])
def test_the_force_bias_grows_at_the_drift_rate_from_the_end_of_the_tare(compiled, lockstep, bring_up):
    """Two arms of one seed, with and without drift, a SYNC each period as the master sends
    them: their F/T samples differ by exactly drift x (t - t_1 - tare_s) after the controller's
    tare window (its first SYNC at t_1) and not at all before or within it. In real time the
    plant runs through the bring-up (``bring_up`` periods without a SYNC): the window, and the
    drift after it, start at the first SYNC, not at sim time 0."""
    over = ["world.sensor.noise_n=0.3", "run.seed=4"]
    drift = (0.2, -0.05, 1.0)  # [N/s], sensor frame
    plain = SimArm(load_scenario("planar-ideal", over), compiled=compiled, lockstep=lockstep)
    drifting = SimArm(load_scenario("planar-ideal", over + [f"world.sensor.drift_n_s={list(drift)}"]),
                      compiled=compiled, lockstep=lockstep)
    tare = plain.scenario.run.tare_s
    period = plain.period_ns * 1e-9
    assert bring_up * period < tare  # with a bring-up, a drift from sim time tare_s on would show in the window
    for _ in range(bring_up):
        _advance(plain, 1)
        _advance(drifting, 1)
        assert drifting.wrench_io.force == plain.wrench_io.force
    t1 = drifting.sim_time_ns * 1e-9
    window = []  # the samples the controller's tare averages: the first tare_s / T cycles'
    seen = []
    for k in range(int(2 * tare / period)):
        for arm in (plain, drifting):
            _sync(arm)
        if k < round(tare / period):
            window.append(np.array(drifting.wrench_io.force) - np.array(plain.wrench_io.force))
        _advance(plain, 1)
        _advance(drifting, 1)
        t = drifting.sim_time_ns * 1e-9
        diff = np.array(drifting.wrench_io.force) - np.array(plain.wrench_io.force)
        expect = np.array(drift) * max(0.0, t - t1 - tare)
        assert diff == pytest.approx(expect, abs=1e-9), (t, diff, expect)
        seen.append(float(np.abs(diff).max()))
    assert len(window) == round(tare / period) and not np.any(window)  # the tare cannot see the drift
    assert max(seen) > 0.9 * tare  # the drift did act (1 N/s on Fz for a tare window's time)
    assert np.array(plain.wrench_io.force) != pytest.approx(np.array(drifting.wrench_io.force))


@pytest.mark.parametrize("compiled, lockstep", [(True, True), (False, True), (True, False), (False, False)])
def test_the_drives_sample_quantised_positions_and_their_difference_as_velocity(compiled, lockstep):
    """Every sampled q is the multiple of 2 pi / counts nearest the plant's, and dq the
    difference quotient of two such samples over the sim time between them: one period in
    lock-step, the real interval in real time (a late SYNC's or a pause's gap, 1.3 and 2.5
    periods here)."""
    counts = 4096
    quantum = 2 * math.pi / counts
    arm = SimArm(load_scenario("planar-ideal", [f"plant.encoder_counts={counts}"]), compiled=compiled,
                 lockstep=lockstep)
    assert arm.encoder_quantum == pytest.approx(quantum)
    tau = np.array([2.0, -1.0, 0.5])  # [N m]: the planar arm moves (ideal torque sources)
    gaps = [arm.period_ns] if lockstep else [arm.period_ns, 13 * arm.period_ns // 10, 5 * arm.period_ns // 2]
    q_prev = np.array([io.q for io in arm.joint_io])
    moved = 0
    for k in range(200):
        gap = gaps[k % len(gaps)]
        arm.advance(gap, (tau, np.zeros(arm.plant.nq, dtype=bool)))
        q = np.array([io.q for io in arm.joint_io])
        dq = np.array([io.dq for io in arm.joint_io])
        steps = q / quantum
        assert steps == pytest.approx(np.round(steps), abs=1e-6)  # every sample a multiple of the quantum
        assert np.abs(q - arm.plant.q).max() <= quantum / 2 + 1e-12  # ... the nearest one to the true q
        assert dq == pytest.approx((q - q_prev) / (gap * 1e-9), rel=1e-9, abs=1e-9)  # as a drive derives it
        moved += int(np.any(q != q_prev))
        q_prev = q
    assert moved > 10 and np.abs(arm.plant.q - np.array(HOME)).max() > 10 * quantum


def test_without_an_encoder_the_drives_sample_the_plant():
    arm = SimArm(load_scenario("planar-ideal"), compiled=True)
    _advance(arm, 50, np.array([2.0, -1.0, 0.5]))
    assert np.array([io.q for io in arm.joint_io]) == pytest.approx(arm.plant.q, abs=0.0)
    assert np.array([io.dq for io in arm.joint_io]) == pytest.approx(arm.plant.dq, abs=0.0)


@pytest.mark.parametrize("text, path, expected", [
    ("plant.encoder_counts=8", "plant.encoder_counts", "expected 0 (no encoder quantisation) or at least 16"),
    ("plant.encoder_counts=-1", "plant.encoder_counts", "expected a value >= 0, got -1"),
    ("plant.encoder_counts=4096.5", "plant.encoder_counts", "expected an integer"),
    ("plant.encoder_counts=100000000", "plant.encoder_counts", "expected a value <= 16777216"),
    ("world.sensor.drift_n_s=[0.1, 0.1]", "world.sensor.drift_n_s", "expected 3 values (Fx, Fy, Fz [N/s]), got 2"),
    ("world.sensor.drift_n_s=[0, 0, 500]", "world.sensor.drift_n_s[2]", "expected a value <= 100.0, got 500.0"),
    ("world.sensor.drift_n_s=0.1", "world.sensor.drift_n_s", "expected a list"),
])
def test_bad_drift_and_encoder_values_are_refused_with_what_was_expected(text, path, expected):
    msg = set_refusal("lwa3-sinusoid", text, path)
    assert expected in msg, msg


@pytest.mark.parametrize("section, key, value, path, expected", [
    ("plant", "encoder_counts", 15, "plant.encoder_counts", "expected 0 (no encoder quantisation) or at least 16"),
    ("plant", "encoder_counts", "fine", "plant.encoder_counts", "expected an integer"),
    ("sensor", "drift_n_s", [0.1, 0.1, 0.1, 0.1], "world.sensor.drift_n_s", "expected 3 values (Fx, Fy, Fz [N/s]), got 4"),
    ("sensor", "drift_n_s", [0.0, -101.0, 0.0], "world.sensor.drift_n_s[1]", "expected a value >= -100.0, got -101.0"),
])
def test_bad_drift_and_encoder_values_in_a_file_name_the_file_line_and_key(tmp_path, section, key, value, path,
                                                                          expected):
    data = yaml.safe_load((SCENARIO_DIR / "lwa3-sinusoid.yaml").read_text())
    (data["plant"] if section == "plant" else data["world"]["sensor"])[key] = value
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False, default_flow_style=None))  # a list on its key's line
    with pytest.raises(ConfigError) as e:
        load_scenario(f)
    line = next(i for i, text in enumerate(f.read_text().splitlines(), 1) if f"{key}:" in text)
    assert e.value.path == path and e.value.line == line, str(e.value)
    assert str(e.value).startswith(f"{f}:{line}"), str(e.value)
    assert expected in str(e.value), str(e.value)
