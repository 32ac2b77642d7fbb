"""The safety chain: finite check, limits -> stop; saturation and rate limit -> clipped, counted."""
from __future__ import annotations

import numpy as np

from controller.safety import JointLimits, SafetyChain

L = JointLimits((1, 2), np.array([10.0, 5.0]), np.array([-1.0, -2.0]), np.array([1.0, 2.0]), np.array([2.0, 3.0]))


def test_passes_a_sane_command():
    r = SafetyChain(L, 1e6).apply(np.zeros(2), np.zeros(2), np.array([1.0, -2.0]), 1e-3)
    assert r.stop is None and r.saturated == r.rate_limited == 0
    np.testing.assert_array_equal(r.tau, [1.0, -2.0])


def test_non_finite_and_limits_stop_naming_the_joint():
    s = SafetyChain(L, 1e6)
    assert "non-finite torque command on joint 2" in s.apply(np.zeros(2), np.zeros(2), np.array([0, np.nan]), 1e-3).stop
    assert "non-finite measured velocity on joint 1" in s.apply(np.zeros(2), np.array([np.inf, 0]), np.zeros(2), 1e-3).stop
    r = s.apply(np.array([0.0, 2.5]), np.zeros(2), np.zeros(2), 1e-3)
    assert r.stop.startswith("joint 2 position 2.5000 rad outside its limits [-2.0000, 2.0000]")
    assert np.all(r.tau == 0)
    assert "joint 1 velocity -2.500 rad/s beyond its limit 2.000" in s.apply(np.zeros(2), np.array([-2.5, 0]), np.zeros(2), 1e-3).stop
    assert len(s.counters.stops) == 4


def test_saturation_and_rate_limit_clip_and_count():
    s = SafetyChain(L, 1000.0)  # 1 N m per ms
    r = s.apply(np.zeros(2), np.zeros(2), np.array([0.5, 0.0]), 1e-3)
    r = s.apply(np.zeros(2), np.zeros(2), np.array([20.0, -0.2]), 1e-3)  # 20 -> 10 (sat) -> 1.5 (rate)
    assert r.saturated == 1 and r.rate_limited == 1
    np.testing.assert_allclose(r.tau, [1.5, -0.2])
    assert s.counters.saturated == 1 and s.counters.rate_limited == 1
