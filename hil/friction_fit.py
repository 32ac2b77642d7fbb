"""``hil friction-fit LOG``: a joint friction model identified from a run's log, with its error.

The model, per joint on the joint side (what the friction_ff baseline feeds forward,
``controller.baselines.FrictionFeedforward``)::

    tau_f(v) = sign(v) [F_c + (F_s - F_c) exp(-(v / v_s)^2)] + F_v v

Coulomb F_c, breakaway F_s, Stribeck velocity v_s, viscous F_v: the steady-state curve of
the sim's LuGre model (``sim_target.drivetrain``), as one would fit it on a real arm.

The data is what the controller measures (``/arm/measured`` q, dq and the current-derived
torque, ``/ee/wrench``): per cycle the torque that friction took,
``tau_f = tau + J(q)^T f - M_N(q) ddq - C_N(q, dq) dq - g_N(q)`` with the controller's own
nominal model (``hil.analysis.nominal_model``), ddq the derivative of dq smoothed as the
impedance identification smooths (``hil.analysis.smooth``), every signal smoothed alike.
What the nominal model lacks is fitted beside the friction, per joint: an inertia error
dM ddq (the rotor inertia the controller does not know), a gravity error s g_N(q) (the
links' true masses) and a constant c. Samples slower than ``v_min`` are left out: at rest friction
is any torque within the breakaway, not a function of v; so are samples that accelerate
(:data:`STEADY_S`): the model is the steady-state curve.

The fit: for v_s on a grid, the rest is linear least squares (F_c, F_s - F_c, F_v, dM, c);
the v_s of the smallest residual is taken. Its error: the residual RMS, and standard
errors from the Jacobian of all five parameters and v_s at the optimum, with the residual
variance and the effective sample count of the smoothed signals (one independent sample
per smoothing width), so that correlated neighbours are not counted as evidence.
"""
from __future__ import annotations

import dataclasses
import json
import math
import sys
from pathlib import Path

import numpy as np

PARAMS = ("coulomb", "stiction", "stribeck_velocity", "viscous")
"""The friction model's parameters, as ``controller.friction_ff`` names them"""
V_MIN = 2e-3
"""Default slowest joint speed a sample may have [rad/s] (slower: at rest)"""
OUTLIER_MADS = 5.0
"""A sample whose residual exceeds this many robust standard deviations (1.4826 MAD) is
left out of the fit (and the fit repeated)"""
OUTLIER_FLOOR = 0.02
"""... but the robust deviation taken is at least this fraction of the median |tau_f|"""
STEADY_S, STEADY_FRACTION = 0.1, 0.2
"""Only quasi-steady sliding is fitted: a sample whose velocity would change by 20% of
itself within 0.1 s is left out (a reversal, a start: there the bristles, not the
steady-state curve, carry the torque, and the inertia terms are largest)"""


@dataclasses.dataclass(frozen=True)
class JointFit:
    coulomb: float
    """F_c [N m]"""
    stiction: float
    """F_s, the breakaway [N m]"""
    stribeck_velocity: float
    """v_s [rad/s]"""
    viscous: float
    """F_v [N m s/rad]"""
    nuisance: dict
    """the terms fitted beside the friction, by name: ``inertia`` dM [kg m^2], ``gravity``
    the fraction of g_N the nominal model misses, ``offset`` c [N m]"""
    stderr: dict
    """standard error of each of PARAMS"""
    residual_rms: float
    """RMS of the residual [N m]"""
    samples: int
    """samples used (moving, quasi-steady)"""

    def curve(self, v: np.ndarray) -> np.ndarray:
        return stribeck_curve(v, self.coulomb, self.stiction, self.stribeck_velocity, self.viscous)


def stribeck_curve(v, coulomb, stiction, stribeck_velocity, viscous):
    """tau_f(v) of the model (module doc) [N m]."""
    v = np.asarray(v, float)
    return np.sign(v) * (coulomb + (stiction - coulomb) * np.exp(-(v / stribeck_velocity) ** 2)) + viscous * v


def fit_joint(v: np.ndarray, tau_f: np.ndarray, ddq: np.ndarray | None = None, *, gravity: np.ndarray | None = None,
              v_min: float = V_MIN, steady_s: float | None = STEADY_S, dof_per_sample: float = 1.0,
              vs_grid: np.ndarray | None = None) -> JointFit:
    """Least squares of one joint's friction model (module doc) on samples (v [rad/s],
    tau_f [N m]; ddq [rad/s^2] for an inertia term, ``gravity`` g_N [N m] for a gravity
    term, each None for none; a constant is always fitted). ``steady_s``: only samples whose
    velocity changes by less than STEADY_FRACTION of itself over this time (|ddq| steady_s
    < STEADY_FRACTION |v|; needs ddq; None: all). ``dof_per_sample``: independent samples
    per sample (below 1 for smoothed signals). ValueError when the samples cannot determine
    the model (too few moving samples, or motion one way only)."""
    v, tau_f = np.asarray(v, float), np.asarray(tau_f, float)
    if v.shape != tau_f.shape or v.ndim != 1:
        raise ValueError(f"friction fit: v and tau_f must be 1-D of one length, got {v.shape} and {tau_f.shape}")
    extra = {}
    for name, col in (("inertia", ddq), ("gravity", gravity)):
        if col is not None:
            col = np.asarray(col, float)
            if col.shape != v.shape:
                raise ValueError(f"friction fit: {name} must have v's shape {v.shape}, got {col.shape}")
            extra[name] = col
    use = np.isfinite(v) & np.isfinite(tau_f) & (np.abs(v) >= v_min)
    for col in extra.values():
        use &= np.isfinite(col)
    if ddq is not None and steady_s is not None:
        use &= np.abs(extra["inertia"]) * steady_s < STEADY_FRACTION * np.abs(v)
    n = int(use.sum())
    if n < 20 or (v[use] > 0).sum() < 5 or (v[use] < 0).sum() < 5:
        raise ValueError(f"friction fit: {n} samples moving at |v| >= {v_min:g} rad/s (quasi-steady), "
                         f"{(v[use] > 0).sum()} of them positive and {(v[use] < 0).sum()} negative; expected at "
                         "least 20, with 5 each way (a motion in both directions)")
    # least squares, then again without the outliers (beyond OUTLIER_MADS robust deviations
    # of the residual: a sample at a velocity the arm only passes through, with the largest
    # inertia terms), until none is left out
    keep = np.ones(n, bool)
    for rounds in range(6):
        sse, vs, p, r = _lstsq(v[use][keep], tau_f[use][keep], {k: c[use][keep] for k, c in extra.items()},
                               v_min, vs_grid)
        # (a floor of OUTLIER_FLOOR of the typical friction torque: with near-noiseless
        # data the robust deviation is tiny, and it would drop whole velocities the model
        # misses by a little, not the stray samples)
        mad = max(1.4826 * float(np.median(np.abs(r - np.median(r)))),
                  OUTLIER_FLOOR * float(np.median(np.abs(tau_f[use][keep]))))
        out = np.abs(r) > OUTLIER_MADS * mad if mad > 0 else np.zeros(r.size, bool)
        if not out.any() or rounds == 5:  # at most 5 rounds of outliers: the last fit stands
            break
        idx = np.flatnonzero(keep)
        keep[idx[out]] = False
    x = v[use][keep]
    n = x.size
    cols_extra = _extra_columns({k: c[use][keep] for k, c in extra.items()}, n)
    cols = [x, *cols_extra.values()]
    sg = np.sign(x)
    fc, dfs, fv = p[0], p[1], p[2]
    # the Jacobian of all parameters, v_s included, at the optimum: its covariance
    ex = np.exp(-(x / vs) ** 2)
    J = np.column_stack([sg, sg * ex, *cols, sg * dfs * ex * 2 * x ** 2 / vs ** 3])
    k = J.shape[1]
    n_eff = max(n * dof_per_sample, k + 1.0)
    s2 = sse / max(n - k, 1)
    cov = np.linalg.pinv(J.T @ J) * s2 * (n / n_eff)
    var = np.diag(cov)
    se = {"coulomb": math.sqrt(max(var[0], 0.0)),
          "stiction": math.sqrt(max(var[0] + var[1] + 2 * cov[0, 1], 0.0)),
          "stribeck_velocity": math.sqrt(max(var[-1], 0.0)),
          "viscous": math.sqrt(max(var[2], 0.0))}
    return JointFit(float(fc), float(fc + dfs), vs, float(fv), {k: float(c) for k, c in zip(cols_extra, p[3:])},
                    se, math.sqrt(sse / n), n)


def _extra_columns(extra: dict, n: int) -> dict:
    """The nuisance columns: one that is (nearly) constant over the samples (no gravity;
    quasi-steady samples without acceleration) is the offset's and left out; the offset
    always."""
    out = {k: c for k, c in extra.items() if np.ptp(c) > 1e-9}
    out["offset"] = np.ones(n)
    return out


def _lstsq(x, y, extra: dict, v_min: float, vs_grid) -> tuple[float, float, np.ndarray, np.ndarray]:
    """(sse, v_s, parameters, residual) of the model on samples x, y: for v_s on a grid,
    linear least squares of the rest; the v_s of the smallest residual."""
    sg = np.sign(x)
    cols = [x, *_extra_columns(extra, x.size).values()]
    vmax = float(np.abs(x).max())
    # v_s only where the data sees the curve settle to its Coulomb + viscous line: above a
    # third of the top speed, exp(-(v / v_s)^2) ~ 1 - (v / v_s)^2 trades against F_v
    grid = vs_grid if vs_grid is not None else np.geomspace(max(v_min, 1e-6) / 4, vmax / 3, 80)
    best = None
    for rounds in range(4):  # the grid, then finer grids between the best one's neighbours
        for vs in grid:
            A = np.column_stack([sg, sg * np.exp(-(x / vs) ** 2), *cols])
            p, *_ = np.linalg.lstsq(A, y, rcond=None)
            r = y - A @ p
            sse = float(r @ r)
            if best is None or sse < best[0]:
                best = (sse, float(vs), p, r)
        i = int(np.argmin(np.abs(grid - best[1])))
        grid = np.geomspace(grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)], 11)
    return best


def friction_samples(log, smooth_s: float | None = None) -> dict:
    """Per cycle and joint, from a run's log with the controller's nominal model (module
    doc): {"v", "tau_f", "ddq", "gravity" (g_N), "dt"}; rows are cycles after the tare window."""
    import logformat as lf
    from hil.analysis import SMOOTH_S, nominal_model, run_info, smooth
    info = run_info(log)
    model = nominal_model(info)
    if model is None:
        raise ValueError("friction fit: the log's metadata does not give the controller's nominal model "
                         "(robot_model, gravity, nominal mass scale and armature); expected a log of hil run")
    meas = log.messages.get(lf.ARM_MEASURED.name, [])
    wrench = log.messages.get(lf.EE_WRENCH.name, [])
    n = min(len(meas), len(wrench))
    start = int(math.ceil((info.tare_s + 0.5) / info.period_s))
    if n - start < 50:
        raise ValueError(f"friction fit: {n} cycles with {lf.ARM_MEASURED.name} and {lf.EE_WRENCH.name} in the log, "
                         f"{max(n - start, 0)} after the tare window; expected at least 50")
    dt = info.period_s
    sm = SMOOTH_S if smooth_s is None else smooth_s
    q = np.array([m["q"] for _, m in meas[:n]], float)
    dq = np.array([m["dq"] for _, m in meas[:n]], float)
    tau = np.array([m["tau"] for _, m in meas[:n]], float)
    f = np.array([m["force"] for _, m in wrench[:n]], float)
    td = model.task_dim
    dq_s = np.column_stack([smooth(dq[:, j], dt, sm) for j in range(dq.shape[1])])
    ddq = np.gradient(dq_s, dt, axis=0)
    tau_s = np.column_stack([smooth(tau[:, j], dt, sm) for j in range(tau.shape[1])])
    f_s = np.column_stack([smooth(f[:, j], dt, sm) for j in range(td)])
    tau_f, grav = np.empty_like(dq), np.empty_like(dq)
    for i in range(n):
        dyn = model.compute(q[i], dq_s[i])
        grav[i] = dyn.g
        tau_f[i] = tau_s[i] + dyn.J.T @ f_s[i, :td] - dyn.M @ ddq[i] - dyn.Cdq - dyn.g
    return {"v": dq_s[start:], "tau_f": tau_f[start:], "ddq": ddq[start:], "gravity": grav[start:], "dt": dt}


def fit_log(log, *, v_min: float = V_MIN, smooth_s: float | None = None) -> list[JointFit | str]:
    """Per joint the fit of :func:`fit_joint` on :func:`friction_samples`, or the reason
    it has none (a joint that did not move both ways)."""
    from hil.analysis import SMOOTH_S
    d = friction_samples(log, smooth_s)
    per = min(1.0, d["dt"] / (SMOOTH_S if smooth_s is None else smooth_s))
    out: list[JointFit | str] = []
    for j in range(d["v"].shape[1]):
        try:
            out.append(fit_joint(d["v"][:, j], d["tau_f"][:, j], d["ddq"][:, j], gravity=d["gravity"][:, j],
                                 v_min=v_min, dof_per_sample=per))
        except ValueError as exc:
            out.append(str(exc))
    return out


def truth_of(scenario) -> dict[str, list[float]]:
    """The true joint-side friction of a scenario's plant, as the model's parameters: F_c =
    N F_c,m, F_s = N F_s,m, v_s = w_s / N, F_v = N^2 sigma2 + b_j (the LuGre steady state;
    ``plant.friction_scale`` applied)."""
    pl = scenario.plant
    if pl.ideal or not pl.friction or not pl.drives:
        raise ValueError(f"scenario {scenario.name}: no plant friction (ideal, or no plant.friction/drives)")
    s = pl.friction_scale
    out = {k: [] for k in PARAMS}
    for d, fr in zip(pl.drives, pl.friction):
        N = d.gear_ratio
        out["coulomb"].append(s * N * fr.coulomb)
        out["stiction"].append(s * N * fr.stiction)
        out["stribeck_velocity"].append(fr.stribeck_velocity / N)
        out["viscous"].append(s * N ** 2 * fr.viscous + fr.joint_damping)
    return out


def as_config(fits: list[JointFit | str]) -> dict[str, list[float]]:
    """The fits as ``controller.friction_ff`` values (coulomb, stiction, stribeck_velocity,
    viscous; one per joint). A joint without a fit gets no feed-forward (zeros; v_s 1)."""
    out = {k: [] for k in PARAMS}
    for jf in fits:
        ok = isinstance(jf, JointFit)
        out["coulomb"].append(_r(max(jf.coulomb, 0.0)) if ok else 0.0)
        out["stiction"].append(_r(max(jf.stiction, jf.coulomb, 0.0)) if ok else 0.0)
        out["stribeck_velocity"].append(_r(jf.stribeck_velocity) if ok else 1.0)
        out["viscous"].append(_r(max(jf.viscous, 0.0)) if ok else 0.0)
    return out


def _r(x: float) -> float:
    """4 significant digits: the fit's standard errors are larger than what is cut off"""
    return float(f"{x:.4g}")


def fit_table(fits: list[JointFit | str], truth: dict | None = None) -> list[str]:
    """Markdown rows, one per joint: each parameter +- its standard error (and the truth's
    error, when given), the residual RMS and the samples."""
    head = ["joint", "F_c [N m]", "F_s [N m]", "v_s [rad/s]", "F_v [N m s/rad]", "residual RMS [N m]", "samples"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    fmt = {"coulomb": ".3g", "stiction": ".3g", "stribeck_velocity": ".2g", "viscous": ".3g"}
    for j, jf in enumerate(fits):
        if not isinstance(jf, JointFit):
            rows.append(f"| {j + 1} | no fit: {jf} |" + " |" * (len(head) - 2))
            continue
        cells = []
        for k in PARAMS:
            val, se = getattr(jf, k), jf.stderr[k]
            c = f"{format(val, fmt[k])} +- {format(se, '.2g')}"
            if truth is not None:
                t = truth[k][j]
                c += f" (truth {format(t, fmt[k])}, {100 * (val - t) / t:+.0f}%)" if t else f" (truth {t:g})"
            cells.append(c)
        rows.append(f"| {j + 1} | " + " | ".join(cells) + f" | {jf.residual_rms:.3g} | {jf.samples} |")
    return rows


def friction_fit_cli(log_path: str, out: str | None = None, v_min: float = V_MIN, as_json: bool = False) -> int:
    """``hil friction-fit``: print the per-joint fit; ``out``: write it as a YAML
    ``controller.friction_ff`` section (the fitted values, for a scenario or ``--set``)."""
    from logformat.reader import read_log
    try:
        fits = fit_log(read_log(log_path), v_min=v_min)
    except (ValueError, OSError) as exc:
        print(f"hil friction-fit: {log_path}: {exc}", file=sys.stderr)
        return 2
    if as_json:
        print(json.dumps([dataclasses.asdict(f) if isinstance(f, JointFit) else {"error": f} for f in fits], indent=1))
    else:
        print("\n".join(fit_table(fits)))
    if out:
        import yaml
        cfg = as_config(fits)
        Path(out).write_text(f"# hil friction-fit {log_path}: the identified joint friction (joint side)\n"
                             + yaml.safe_dump({"controller": {"friction_ff": cfg}}, sort_keys=False))
        print(f"hil friction-fit: wrote {out}", file=sys.stderr)
    return 0 if all(isinstance(f, JointFit) for f in fits) else 1
