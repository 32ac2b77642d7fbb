"""The impedance in frequency (hil.frequency, behind ``hil inspect``): exact recovery of a
known Z within its interval, noise and stick-slip reported as "not an impedance", the
excitation's lines read from a log's metadata, and the text that shows no stiffness for an
axis that is not an impedance."""
from __future__ import annotations

import functools
import json

import numpy as np
import pytest

from hil.analysis import identify_r2, smooth
from hil.frequency import COHERENCE_MIN, axis_impedance, excitation_lines, t975
from hil.inspect import format_text

DT = 1e-3


def _known(k: float, d: float, m: float, lines, amps, T: float = 40.0, noise_f: float = 0.05,
           noise_e: float = 1e-5, seed: int = 1):
    """(f, e) of the impedance f = m a + d v + k e driven by the force sum A_j sin(2 pi f_j t +
    phi_j), in its steady state (e = sum Re(F_j / Z(j w_j) e^{j w_j t}), exact), with
    Gaussian noise on both (the sensor's and the encoder's)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(T / DT)) * DT
    f, e = np.zeros_like(t), np.zeros_like(t)
    for fr, A in zip(lines, amps):
        w, ph = 2 * np.pi * fr, rng.uniform(0, 2 * np.pi)
        F = A * np.exp(1j * (ph - np.pi / 2))  # A sin(wt + ph) = Re(A e^{j(ph - pi/2)} e^{jwt})
        X = F / (k - m * w ** 2 + 1j * d * w)
        f += np.real(F * np.exp(1j * w * t))
        e += np.real(X * np.exp(1j * w * t))
    return f + noise_f * rng.standard_normal(len(t)), e + noise_e * rng.standard_normal(len(t))


K_TRUE, D_TRUE, M_TRUE = 50.0, 30.0, 2.1
"""The planar arm's x: k 50 N/m, d 30 N s/m, Lambda_xx ~ 2.1 kg."""
LINES, AMPS = [0.1, 0.3, 0.7], [3.0, 1.5, 1.5]


def test_a_known_impedance_is_recovered_exactly():
    """Without noise the estimator is exact (least squares at the lines over whole periods
    of a linear response): k, d, m to 1e-9, coherence 1 at every line, an impedance."""
    f, e = _known(K_TRUE, D_TRUE, M_TRUE, LINES, AMPS, noise_f=0.0, noise_e=0.0)
    r = axis_impedance(f, e, DT, LINES)
    assert r["verdict"] == "impedance", r
    assert all(row["judged"] and row["coherence"] > 1 - 1e-9 for row in r["lines"]), r["lines"]
    for key, true in (("k", K_TRUE), ("d", D_TRUE), ("m", M_TRUE)):
        assert r[key] == pytest.approx(true, rel=1e-9), (key, r[key])
    json.dumps(r)  # plain numbers: hil inspect --json takes it as it is


SEEDS = 40


def test_the_intervals_cover_the_known_impedance():
    """With the sensors' noise (0.05 N, 10 um) the 95% intervals of k, d and m contain the
    true values in at least 34 of 40 seeds (a calibrated 95% interval misses 2 of 40 on
    average; 7 or more misses has a chance of 0.5%), they are informative (median half
    width under 5% of the value) and they exclude a value 10% off in at least 36 of 40 (an
    interval that held everything would fail here)."""
    hits = {"k": 0, "d": 0, "m": 0}
    off = {"k": 0, "d": 0}
    half = {"k": [], "d": []}
    for seed in range(SEEDS):
        f, e = _known(K_TRUE, D_TRUE, M_TRUE, LINES, AMPS, seed=seed)
        r = axis_impedance(f, e, DT, LINES)
        assert r["verdict"] == "impedance", (seed, r)
        for key, true in (("k", K_TRUE), ("d", D_TRUE), ("m", M_TRUE)):
            lo, hi = r[f"{key}_ci"]
            hits[key] += lo <= true <= hi
            if key in off:
                off[key] += not lo <= 1.1 * true <= hi
                half[key].append((hi - lo) / 2 / true)
    assert all(v >= 34 for v in hits.values()), hits
    assert all(v >= 36 for v in off.values()), off
    assert all(np.median(v) < 0.05 for v in half.values()), {k: np.median(v) for k, v in half.items()}


def test_one_line_takes_the_mass_as_given():
    """With one line judged m is not separable from k: the given mass is used and said so."""
    f, e = _known(K_TRUE, D_TRUE, M_TRUE, [0.3], [2.0], T=20.0, noise_f=0.0, noise_e=0.0)
    r = axis_impedance(f, e, DT, [0.3], mass=M_TRUE)
    assert r["verdict"] == "impedance" and r["m_given"] and r["m_ci"] is None, r
    assert r["k"] == pytest.approx(K_TRUE, rel=1e-9) and r["d"] == pytest.approx(D_TRUE, rel=1e-9), r


def test_noise_is_not_an_impedance():
    """A force and a displacement that are unrelated noise: not an impedance, with the low
    coherence at every judged line given as the reason, and no k, d or m."""
    rng = np.random.default_rng(3)
    n = int(40.0 / DT)
    r = axis_impedance(rng.standard_normal(n), 1e-3 * rng.standard_normal(n), DT, [0.1, 0.3, 0.7])
    assert r["verdict"] == "not an impedance", r
    assert all(row["coherence"] < COHERENCE_MIN for row in r["lines"] if row["judged"]), r["lines"]
    assert "coherence" in r["why"] and "k" not in r and "d" not in r, r


@functools.lru_cache(maxsize=None)
def _one_dof_against_an_operator(k_h: float, stiction: float, coulomb: float, T: float = 70.0):
    """(f, e, v) per millisecond of one axis under impedance control alone (K 50 N/m, D 30 N
    s/m on a 6.2 kg arm: the LWA3's x) with stick-slip friction at the end effector
    (Karnopp: stuck while |applied| <= the breakaway, else Coulomb against the motion) and
    an operator's hand as lwa3-sinusoid's x: a spring k_h with damping 20 N s/m whose rest
    point moves by 0.05 sin(2 pi 0.08 t) + 0.02 sin(2 pi 0.25 t) m; the force sensor's
    noise 0.1 N. Integrated at 0.1 ms, for 70 s: 4 segments of 4 periods of 0.25 Hz (each
    spans a period of 0.08 Hz) to judge the coherence at both lines."""
    m, K, D, d_h, sub = 6.2, 50.0, 30.0, 20.0, 10
    rng = np.random.default_rng(0)
    x = v = 0.0
    h = DT / sub
    F, X, V = [], [], []
    for i in range(int(T / DT)):
        t = i * DT
        xh = 0.05 * np.sin(2 * np.pi * 0.08 * t) + 0.02 * np.sin(2 * np.pi * 0.25 * t)
        vh = 0.05 * 2 * np.pi * 0.08 * np.cos(2 * np.pi * 0.08 * t) + 0.02 * 2 * np.pi * 0.25 * np.cos(2 * np.pi * 0.25 * t)
        F.append(k_h * (xh - x) + d_h * (vh - v) + 0.1 * rng.standard_normal())
        X.append(x), V.append(v)
        u = -(K * x + D * v)
        for _ in range(sub):
            net = k_h * (xh - x) + d_h * (vh - v) + u
            if abs(v) < 1e-6 and abs(net) <= stiction:
                v = 0.0
            else:
                direction = np.sign(v) if abs(v) >= 1e-6 else np.sign(net)
                v_new = v + h * (net - coulomb * direction) / m
                v = 0.0 if v != 0.0 and np.sign(v_new) != np.sign(v) else v_new
            x += h * v
    return np.array(F), np.array(X), np.array(V)


def test_stick_slip_against_an_operator_spring_is_not_an_impedance():
    """The case of the issue: an arm in stick-slip against the operator's spring (k_h 150
    N/m; breakaway 8 N, Coulomb 6 N) gives a negative least-squares K (in each slip the arm
    moves towards the hand while f falls: f - e has the slope -k_h) with a low R^2; in
    frequency it is "not an impedance", no number. The same arm without friction is an
    impedance with k and d within 2% of 50 N/m and 30 N s/m (the check can pass; not
    within the intervals, which are 0.1% wide there: the impedance force held over each
    millisecond moves the discrete loop's d by O(K dt), 0.3% measured)."""
    start = int(1.5 / DT)
    f, e, v = _one_dof_against_an_operator(150.0, 8.0, 6.0)
    fs, es, vs = (smooth(x[start:], DT, 0.1) for x in (f, e, v))
    k_ls, _, _, r2 = identify_r2(fs, es, vs, DT, 0.1)
    assert k_ls < 0 and r2 < 0.5, (k_ls, r2)
    r = axis_impedance(f[start:], e[start:], DT, [0.08, 0.25], mass=6.2)
    assert r["verdict"] == "not an impedance" and "k" not in r, r
    f0, e0, _ = _one_dof_against_an_operator(150.0, 0.0, 0.0)
    r0 = axis_impedance(f0[start:], e0[start:], DT, [0.08, 0.25], mass=6.2)
    assert r0["verdict"] == "impedance", r0
    assert r0["k"] == pytest.approx(50.0, rel=0.02) and r0["d"] == pytest.approx(30.0, rel=0.02), r0


def test_the_text_shows_no_stiffness_for_what_is_not_an_impedance():
    """hil inspect's text: a "not an impedance" axis carries the reason and no k; an
    impedance axis its Z(jw) fit with the intervals beside the time-domain line."""
    start = int(1.5 / DT)
    f, e, _ = _one_dof_against_an_operator(150.0, 8.0, 6.0)
    bad = axis_impedance(f[start:], e[start:], DT, [0.08, 0.25], mass=6.2)
    f, e = _known(K_TRUE, D_TRUE, M_TRUE, LINES, AMPS)
    good = axis_impedance(f, e, DT, LINES)
    ax = {"k": -80.1, "d": 95.3, "m": 43.0, "r2": 0.638, "k_desired": 50.0, "d_desired": 30.0, "k_error": -2.6,
          "d_error": 2.2, "rms_error_vs_ideal_m": 0.17}
    r = {"file": "run.mcap", "cycles": 1, "duration_s": 1.0, "complete": True, "topics": {},
         "impedance": {"axes": {"x": dict(ax, frequency=bad), "y": dict(ax, k=50.2, frequency=good)},
                       "window_s": [1.5, 30.0], "nric": False, "smooth_s": 0.1}}
    x_line, y_line = (ln for ln in format_text(r).splitlines() if ln.startswith(("    x:", "    y:")))
    assert "not an impedance" in x_line and "-80.1" not in x_line and "k " not in x_line.split("(desired")[0], x_line
    text = format_text(r)
    assert "Z(jw) = F/X [N/m]" in text and "95% intervals" in text, text
    assert "k     50.20 N/m" in y_line, y_line


def test_excitation_lines_from_the_logged_world_section():
    """The lines per axis from the flattened world.forces of a log's sim_config: sines and the
    operator's hand motion; a constant push and a wall have none; a bad list says where."""
    flat = {"world.forces[0].kind": "operator", "world.forces[0].axis": "x", "world.forces[0].frequency": "[0.08, 0.25]",
            "world.forces[1].kind": "sines", "world.forces[1].axis": "y", "world.forces[1].frequency": "[0.3, 0.8]",
            "world.forces[2].kind": "constant", "world.forces[2].axis": "z", "world.forces[2].frequency": "[]",
            "world.forces[3].kind": "sines", "world.forces[3].axis": "y", "world.forces[3].frequency": "[0.8, 0.1]"}
    assert excitation_lines(flat) == {"x": [0.08, 0.25], "y": [0.1, 0.3, 0.8]}
    with pytest.raises(ValueError, match=r"world.forces\[1\].frequency: expected a list"):
        excitation_lines(dict(flat, **{"world.forces[1].frequency": "0.3 Hz"}))


def test_t_quantiles():
    """Student's t 0.975 from the table and the expansion beyond it (known values)."""
    assert t975(1) == 12.706 and t975(30) == 2.042
    assert t975(60) == pytest.approx(2.000, abs=2e-3) and t975(120) == pytest.approx(1.980, abs=2e-3)
    with pytest.raises(ValueError, match="at least 1 degree"):
        t975(0)


def test_a_bad_excitation_in_the_log_leaves_the_rest_of_the_analysis_standing():
    """``hil inspect`` on a log whose sim_config has a malformed frequency list: each axis'
    Z(jw) is "undetermined" with the reason, not an exception that ends the analysis."""
    from hil.analysis import _frequency
    rng = np.random.default_rng(1)
    f, e = rng.standard_normal(2000), rng.standard_normal(2000)
    out = _frequency(f, e, 1e-3, {"error": "log metadata world.forces[1].frequency: expected a list"}, "x", None)
    assert out["verdict"] == "undetermined" and "world.forces[1].frequency" in out["why"]
