"""The impedance in frequency: Z(jw) = F(jw) / X(jw) per task axis at the excitation's lines,
with the magnitude-squared coherence and a confidence interval, behind ``hil inspect``.

Z is force over displacement, the dynamic stiffness [N/m]: for the impedance (5) on one
axis, f = m a + d v + k e gives Z(jw) = k - m w^2 + j d w, so Re Z at two or more lines gives
k and m, Im Z / w gives d.

The estimator, per axis and per line f_j (the frequencies of the scenario's ``world``
profiles on that axis, ``sines`` and ``operator``; :func:`excitation_lines`):

- the window is cut into non-overlapping segments of whole periods of f_j, as many as it
  takes to span a period of the axis' slowest line (one for the slowest: e.g. 3 periods
  of 0.8 Hz beside 0.3 Hz), so that every line of the axis completes a cycle in a segment
  and none leaks into another's estimate (with one period of the fast line only, a strong
  slow line leaked into it: coherence 0.92 at lwa3-sinusoid's y 0.8 Hz with NRIC, 0.99
  with the longer segments);
- in every segment f(t) and e(t) are fitted by least squares with an offset and a cosine
  and a sine at every line of this axis and at the other axes' lines that the segment resolves
  from this axis' (at least a cycle apart over it: nuisance terms that the inertia's
  coupling leaks into this axis), which gives the phasors F_s, X_s at f_j (x(t) =
  Re(X e^{jwt}));
- Z_j = the mean over segments of Z_s = F_s / X_s, with a 95% confidence interval from their
  spread (Student's t with n - 1 degrees of freedom, on the real and the imaginary part);
- the coherence gamma^2_j = |sum F_s X_s*|^2 / (sum |F_s|^2 sum |X_s|^2): 1 when every
  segment shows the same ratio (a linear time-invariant relation), towards 1/n for a force
  unrelated to the displacement.

Besides, the share of the displacement's and the force's variance at the excitation's lines
(:func:`line_fraction`, over the whole window) must be at least LINE_FRACTION_MIN: a linear
arm responds at the lines only. A line is judged only with at least MIN_SEGMENTS segments
(with n segments of unrelated signals the coherence exceeds c with probability
(1 - c)^(n - 1): 1e-3 for c = 0.9 at n = 4). An axis is an impedance when every judged line
has gamma^2 >= COHERENCE_MIN and both line fractions are at least LINE_FRACTION_MIN;
otherwise it is "not an impedance" (no number: the force is not a linear function of the
displacement there, e.g. stick-slip against an operator's spring, or noise); with no line
judged and the fractions met it is "undetermined". k, d, m are fitted from the judged lines of an impedance by
weighted least squares (Re Z_j = k - m w_j^2, Im Z_j = d w_j, weights from the intervals);
with one line m is taken as given (the nominal model's Lambda) and said so.
"""
from __future__ import annotations

import ast
import math

import numpy as np

COHERENCE_MIN = 0.9
"""An axis whose coherence at a judged line is below this is not an impedance."""

LINE_FRACTION_MIN = 0.965
"""An axis whose displacement or force has less than this fraction of its variance at the
excitation's lines is not an impedance: a linear time-invariant arm driven at the lines
responds at the lines only (with NRIC on the shipped friction scenarios at least 0.982 is
left there: the sensor noise and the pose-dependence of Lambda), while the jumps of
stick-slip spread the response over other frequencies (the slips' harmonics: 0.71-0.95
left at the lines on the friction scenarios with impedance control alone or friction_ff,
where the coherence at a single line can still read 0.9 or more: a deterministic response
repeats from segment to segment even when it is not linear). 0.965 halves that gap. On an
operator axis the force is the stricter of the two: the hand's spring turns the
displacement off the lines into force off the lines, k_h / |Z| times larger (about 8 on
lwa3-sinusoid's x, where the DOB at its 20 Hz default leaves 0.76 of the force there)."""

MIN_SEGMENTS = 4
"""Segments (whole periods of a line) needed to judge the coherence at it."""

_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145,
         2.131, 2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048,
         2.045, 2.042)


def t975(dof: int) -> float:
    """Student's t quantile 0.975 (the 95% two-sided interval) for ``dof`` >= 1 degrees of
    freedom: the table to 30, the Cornish-Fisher expansion beyond (error < 1e-3)."""
    if dof < 1:
        raise ValueError(f"t975: expected at least 1 degree of freedom, got {dof}")
    if dof <= len(_T975):
        return _T975[dof - 1]
    z = 1.959964
    return z + (z ** 3 + z) / (4 * dof) + (5 * z ** 5 + 16 * z ** 3 + 3 * z) / (96 * dof ** 2)


def excitation_lines(flat: dict[str, str]) -> dict[str, list[float]]:
    """{axis: [f_j, ...] [Hz]} of the scenario's ``world.forces`` as flattened in a log's
    metadata (``world.forces[i].kind``, ``.axis``, ``.frequency``): the ``sines`` and the
    ``operator`` profiles (the hand's motion); ``constant`` and ``wall`` have no line. An
    axis appears only if it has a line; a frequency listed twice on one axis counts once."""
    out: dict[str, list[float]] = {}
    i = 0
    while f"world.forces[{i}].kind" in flat:
        kind, axis = flat[f"world.forces[{i}].kind"], flat[f"world.forces[{i}].axis"]
        if kind in ("sines", "operator"):
            key = f"world.forces[{i}].frequency"
            try:
                freqs = [float(x) for x in ast.literal_eval(flat[key])]
            except (KeyError, ValueError, SyntaxError) as exc:
                raise ValueError(f"log metadata {key}: expected a list of frequencies [Hz], got "
                                 f"{flat.get(key)!r}") from exc
            for fr in freqs:
                if fr > 0 and fr not in out.setdefault(axis, []):
                    out[axis].append(fr)
        i += 1
    return {a: sorted(v) for a, v in out.items() if v}


def _phasors(y: np.ndarray, t: np.ndarray, freqs: np.ndarray) -> np.ndarray:
    """Least-squares phasors Y_j of y(t) = c + sum_j Re(Y_j e^{j 2 pi f_j t}) (one per f_j)."""
    w = 2 * np.pi * np.asarray(freqs)[None, :] * t[:, None]
    X = np.column_stack([np.ones_like(t), np.cos(w), np.sin(w)])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    n = len(freqs)
    return coef[1:1 + n] - 1j * coef[1 + n:]


def line_estimates(f: np.ndarray, e: np.ndarray, dt: float, lines: list[float],
                   nuisance: list[float] = ()) -> list[dict]:
    """Z, its interval and the coherence at each of ``lines`` (this axis' frequencies [Hz])
    from the force f [N] and displacement e [m] sampled every dt [s]; ``nuisance``: the
    other axes' lines, fitted alongside and dropped. One dict per line: ``f_hz``,
    ``segments``, ``z`` [re, im] [N/m], ``z_ci`` [[re lo, re hi], [im lo, im hi]] (None
    below two segments), ``coherence`` (None below two segments), ``judged`` (at least
    MIN_SEGMENTS)."""
    f, e = np.asarray(f, float), np.asarray(e, float)
    if f.shape != e.shape or f.ndim != 1:
        raise ValueError(f"line_estimates: f and e must be 1-D of one length, got {f.shape} and {e.shape}")
    t = np.arange(len(f)) * dt
    out = []
    for fj in lines:
        seg = int(round(math.ceil(fj / min(lines) - 1e-9) / (fj * dt)))  # whole periods of f_j >= one of the slowest
        # a nuisance line is fitted only where the segment resolves it from every line of
        # this axis (a cycle apart over it); closer, it would be collinear with them
        allf = np.array(sorted(set(lines) | {fk for fk in nuisance
                                             if all(abs(fk - fl) * seg * dt >= 1.0 for fl in lines)}))
        j = int(np.flatnonzero(allf == fj)[0])
        n = len(f) // seg if seg > 0 else 0
        Fs, Xs = [], []
        for s in range(n):
            sl = slice(s * seg, (s + 1) * seg)
            Fs.append(_phasors(f[sl], t[sl], allf)[j])
            Xs.append(_phasors(e[sl], t[sl], allf)[j])
        Fs, Xs = np.array(Fs), np.array(Xs)
        row = {"f_hz": fj, "segments": n, "z": None, "z_ci": None, "coherence": None,
               "judged": n >= MIN_SEGMENTS}
        if n >= 2:  # one segment's "coherence" is 1 whatever the signals
            den = float(np.sum(np.abs(Fs) ** 2) * np.sum(np.abs(Xs) ** 2))
            row["coherence"] = float(abs(np.sum(Fs * np.conj(Xs))) ** 2 / den) if den > 0 else 0.0
        if n >= 1 and np.all(np.abs(Xs) > 0):  # a segment without motion at f_j has no ratio
            Zs = Fs / Xs
            z = Zs.mean()
            row["z"] = [float(z.real), float(z.imag)]
            if n >= 2:
                h = t975(n - 1) / math.sqrt(n)
                sr, si = float(np.std(Zs.real, ddof=1)), float(np.std(Zs.imag, ddof=1))
                row["z_ci"] = [[float(z.real - h * sr), float(z.real + h * sr)],
                               [float(z.imag - h * si), float(z.imag + h * si)]]
        out.append(row)
    return out


def line_fraction(y: np.ndarray, dt: float, freqs: list[float], nuisance: list[float] = ()) -> float:
    """The fraction of the variance of y (sampled every dt [s]) that an offset and sinusoids
    at ``freqs`` [Hz] (this axis' lines) and at the ``nuisance`` lines the record resolves
    from them (at least one cycle apart over it; closer ones would be collinear) explain
    by least squares over the whole record."""
    y = np.asarray(y, float)
    T = len(y) * dt
    keep = sorted(set(freqs))
    for fr in sorted(nuisance):
        if all(abs(fr - k) * T >= 1.0 for k in keep):
            keep.append(fr)
    t = np.arange(len(y)) * dt
    w = 2 * np.pi * np.array(keep)[None, :] * t[:, None]
    X = np.column_stack([np.ones_like(t), np.cos(w), np.sin(w)])
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    var = float(np.var(y))
    return 1.0 - float(np.var(y - X @ coef)) / var if var > 0 else 0.0


def fit_kdm(rows: list[dict], mass: float | None = None) -> dict:
    """k [N/m], d [N s/m], m [kg] with 95% intervals from the line estimates ``rows`` (each
    with z and z_ci): Re Z_j = k - m w_j^2 and Im Z_j = d w_j by least squares weighted with
    1/sigma^2 (sigma the interval's half width over its t quantile); the intervals from the
    fit's covariance with the smallest segment count's t. With one line, m = ``mass`` (given,
    not fitted: ``m_given`` true) and k = Re Z + m w^2; without a mass, k is not separable."""
    rows = [r for r in rows if r["z"] is not None and r["z_ci"] is not None]
    if not rows:
        raise ValueError("fit_kdm: no line with an interval (at least two segments)")
    w = np.array([2 * np.pi * r["f_hz"] for r in rows])
    tq = t975(min(r["segments"] for r in rows) - 1)
    re = np.array([r["z"][0] for r in rows])
    im = np.array([r["z"][1] for r in rows])
    # the interval's half width is t(n_j - 1) sigma_j: back to sigma_j with each line's own t
    def sig(k: int) -> np.ndarray:
        return np.array([max((r["z_ci"][k][1] - r["z_ci"][k][0]) / (2 * t975(r["segments"] - 1)), 1e-12)
                         for r in rows])
    s_re, s_im = sig(0), sig(1)
    wi = 1 / s_im ** 2
    d = float(np.sum(wi * im * w) / np.sum(wi * w * w))
    d_sd = float(1 / math.sqrt(np.sum(wi * w * w)))
    out = {"d": d, "d_ci": [d - tq * d_sd, d + tq * d_sd], "lines_fitted": len(rows)}
    if len(rows) >= 2:
        A = np.column_stack([np.ones_like(w), -w ** 2]) / s_re[:, None]
        coef, *_ = np.linalg.lstsq(A, re / s_re, rcond=None)
        cov = np.linalg.inv(A.T @ A)
        k, m = float(coef[0]), float(coef[1])
        k_sd, m_sd = float(math.sqrt(cov[0, 0])), float(math.sqrt(cov[1, 1]))
        out.update(k=k, k_ci=[k - tq * k_sd, k + tq * k_sd], m=m, m_ci=[m - tq * m_sd, m + tq * m_sd],
                   m_given=False)
    elif mass is not None:
        k = float(re[0] + mass * w[0] ** 2)
        out.update(k=k, k_ci=[k - tq * s_re[0], k + tq * s_re[0]], m=float(mass), m_ci=None, m_given=True)
    else:
        out.update(k=None, k_ci=None, m=None, m_ci=None, m_given=False)
    return out


def axis_impedance(f: np.ndarray, e: np.ndarray, dt: float, lines: list[float], nuisance: list[float] = (),
                   mass: float | None = None) -> dict:
    """The verdict of one axis: ``verdict`` "impedance", "not an impedance" or
    "undetermined", ``why`` (for the last two), the line estimates ``lines``, and for an
    impedance the fit of :func:`fit_kdm` (k, d, m with their ``*_ci``). Z is force over
    displacement [N/m] (``z_units``)."""
    rows = line_estimates(f, e, dt, lines, nuisance)
    fr = {"displacement": round(line_fraction(e, dt, lines, nuisance), 4),
          "force": round(line_fraction(f, dt, lines, nuisance), 4)}
    out: dict = {"z_units": "N/m (force over displacement)", "coherence_min": COHERENCE_MIN,
                 "min_segments": MIN_SEGMENTS, "line_fraction": fr, "line_fraction_min": LINE_FRACTION_MIN,
                 "lines": rows}
    judged = [r for r in rows if r["judged"]]
    low = [r for r in judged if r["coherence"] < COHERENCE_MIN or r["z_ci"] is None]
    off = [k for k, v in fr.items() if v < LINE_FRACTION_MIN]
    if low or off:
        why = []
        if low:
            why.append("coherence " + ", ".join(f"{r['coherence']:.2f} at {r['f_hz']:g} Hz"
                                                + ("" if r["z_ci"] else " (a segment without motion there)")
                                                for r in low) + f" < {COHERENCE_MIN:g}")
        if off:
            why.append(" and ".join(f"{fr[k]:.3f} of the {k}'s variance" for k in off)
                       + f" at the excitation's lines < {LINE_FRACTION_MIN:g}")
        out["verdict"] = "not an impedance"
        out["why"] = ("; ".join(why) + ": the force is not a linear function of the displacement at the "
                      "excitation's lines (stick-slip, noise, or a force that does not come through the arm)")
    elif not judged:
        out["verdict"] = "undetermined"
        out["why"] = (f"fewer than {MIN_SEGMENTS} whole periods of every line in the window ("
                      + ", ".join(f"{r['segments']} of {r['f_hz']:g} Hz" for r in rows) + ")")
    else:
        out["verdict"] = "impedance"
        out.update(fit_kdm(judged, mass))
    return out
