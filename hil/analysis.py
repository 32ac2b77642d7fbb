"""The analysis of a run's MCAP behind ``hil inspect``, ``hil plot``, ``hil run``'s summary
and ``hil reproduce``: what a user checks first.

Topics with counts and rates, duration, loop timing, bus load, and impedance fidelity:
per task axis, stiffness k, damping d and mass m identified by least squares from the
measured arm (``/ee/wrench`` force against ``/ee/pose``: f = m a + d v + k e + c, a by
central differences of v), against the desired K and D; a second estimate takes the
inertial term from the nominal model along the motion (f - Lambda(q) a = d v + k e + c),
because a constant m is biased when Lambda varies with q and couples the axes; cross-checked with the true
external force of ``/sim/truth`` when present; and the RMS error between the actual
displacement and the ideal impedance (5) driven by the measured force with a constant
Lambda (the paper's footnote 4), Lambda taken at the first measured pose.

Beside the time-domain figures, per axis ``frequency``: the impedance Z(jw) = F/X [N/m] at
the excitation's lines (the scenario's ``world`` section, as the sim logged it in the
``sim_config`` metadata) with the coherence and 95% intervals, and its verdict
(:mod:`hil.frequency`): an axis that is "not an impedance" there has no stiffness, whatever
least squares reads (``hil inspect`` then shows no k for it).

``contact`` (a scenario with a ``wall``: :func:`contact_figures`): per wall axis, the
contact force against what the desired impedance predicts at rest, and its stability.
"""
from __future__ import annotations

import numpy as np

import logformat as lf
from hil.frequency import axis_impedance, excitation_lines
from logformat.reader import Log
from logformat.runinfo import RunInfo

AXES = "xyz"


def run_info(log: Log) -> RunInfo:
    """The run's configuration as the log's metadata gives it (``logformat.runinfo``)."""
    return RunInfo.from_metadata(log.metadata)


def compensation_label(nric: bool | None) -> str:
    """How a run's compensation is named in text and legends."""
    return {True: "with NRIC", False: "impedance control alone", None: "compensation unknown"}[nric]


def _series(log: Log, topic: lf.Topic, field: str) -> np.ndarray:
    return np.array([m[field] for _, m in log.messages.get(topic.name, [])], dtype=float)


def pose_series(log: Log) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t [s] since the first pose, e = p - p_D [m], v [m/s], f [N]) per cycle from ``/ee/pose``,
    ``/ee/task`` and ``/ee/wrench`` (as many cycles as all have; rows x 3 columns). Older
    files had p_D and v on ``/ee/pose`` itself (``logformat.task_values``)."""
    P, Pd, V = lf.task_values([m for _, m in log.messages.get(lf.EE_POSE.name, [])],
                              [m for _, m in log.messages.get(lf.EE_TASK.name, [])])
    wrench = log.messages.get(lf.EE_WRENCH.name, [])
    pose = log.messages.get(lf.EE_POSE.name, [])
    n = min(len(P), len(wrench))
    P = np.array(P[:n], dtype=float).reshape(n, 3)
    Pd = np.array(Pd[:n], dtype=float).reshape(n, 3)
    V = np.array(V[:n], dtype=float).reshape(n, 3)
    F = np.array([m["force"] for _, m in wrench[:n]], dtype=float).reshape(n, 3)
    t = np.array([ts for ts, _ in pose[:n]], dtype=np.int64)
    t = (t - t[0]) * 1e-9 if n else t.astype(float)  # log times are wall-clock (epoch) ns
    return t, P - Pd, V, F


SMOOTH_S = 0.1
"""Default width [s] of the zero-phase smoothing applied to every signal of the
identification: the boxcar's first zero is at 10 Hz, and the fastest excitation of the
shipped scenarios (0.95 Hz) keeps 97% of its amplitude. `hil inspect --smooth` changes it
for faster excitation."""


STUCK_M = 1e-4
"""An axis whose RMS displacement stays below this [m] did not move: friction held it, and
least squares on it would only fit the sensor noise (it is reported as stuck, no k)."""


def smooth(x: np.ndarray, dt: float, width_s: float = SMOOTH_S) -> np.ndarray:
    """Zero-phase triangular moving average (a boxcar of width_s, forwards then backwards
    through the same centred window), along axis 0, ends padded with the edge value.

    The identification filters f, e and v with this same linear filter before it
    differentiates v: a linear time-invariant filter commutes with f = m a + d v + k e + c,
    so the relation between the filtered signals is the same, while the noise that
    np.gradient amplifies in a (the encoder and velocity quantization of the TPDOs: a few
    m/s^2 at 1 kHz) is removed. The slower the excitation, the smaller the true a against
    that noise, hence 0.1 s rather than a few ms. Without it a is an errors-in-variables
    regressor: least squares shrinks m towards 0 and k then absorbs -m w^2 (measured on one
    planar-ideal log: K_x -3.6% unfiltered, +0.1% filtered; m 1.66 -> 2.05 kg against the
    model's Lambda_xx 2.1)."""
    w = max(1, int(round(width_s / dt)))
    if w <= 1:
        return np.asarray(x, dtype=float)
    kern = np.ones(w) / w
    y = np.asarray(x, dtype=float)
    squeeze = y.ndim == 1
    y = y.reshape(len(y), -1)
    for _ in range(2):
        y = np.column_stack([np.convolve(np.pad(c, (w // 2, w - 1 - w // 2), mode="edge"), kern, "valid")
                             for c in y.T])
    return y[:, 0] if squeeze else y


def identify(f: np.ndarray, e: np.ndarray, v: np.ndarray, dt: float, smooth_s: float) -> tuple[float, float, float]:
    """(k, d, m) of f = m a + d v + k e + c for one axis, by least squares on f, e, v
    already smoothed alike by smooth(..., smooth_s); a is the derivative of the smoothed v.
    The first and last smoothing widths are left out (edge padding)."""
    k, d, m, _ = identify_r2(f, e, v, dt, smooth_s)
    return k, d, m


def identify_r2(f: np.ndarray, e: np.ndarray, v: np.ndarray, dt: float,
                smooth_s: float) -> tuple[float, float, float, float]:
    """identify() and the fit's R^2 (1 - residual / total variance of f): how well a
    spring-damper-mass explains the force at all. Stick-slip is not one: without NRIC R^2
    drops (0.4-0.7 on the friction scenarios, against 0.97-0.9997 with NRIC), and then k, d
    and m are the least-squares answer to a question the arm does not pose."""
    a = np.gradient(v, dt)
    cut = max(1, int(round(smooth_s / dt)))
    sl = slice(cut, len(f) - cut) if len(f) > 4 * cut else slice(None)
    X = np.column_stack([e, v, a, np.ones_like(e)])[sl]
    coef, *_ = np.linalg.lstsq(X, f[sl], rcond=None)
    res = f[sl] - X @ coef
    tot = float(np.sum((f[sl] - f[sl].mean()) ** 2))
    r2 = 1.0 - float(res @ res) / tot if tot > 0 else float("nan")
    return float(coef[0]), float(coef[1]), float(coef[2]), r2


def compliance_slope(e: np.ndarray, f: np.ndarray) -> tuple[float | None, float]:
    """(c [m/N], R^2) of the straight line e = c f + b fitted by least squares: the slope of
    the force-displacement figure (the paper's Fig. 3), signed. The applied force is the
    regressor (it is the excitation, known up to sensor noise); e is what the arm made of
    it. A stuck arm gives c ~ 0 (infinitely stiff), an arm moving against the force c < 0.
    None when f does not vary."""
    fc, ec = f - f.mean(), e - e.mean()
    vf = float(fc @ fc)
    if vf <= 0:
        return None, float("nan")
    c = float(fc @ ec) / vf
    ve = float(ec @ ec)
    r2 = (float(fc @ ec) ** 2 / (vf * ve)) if ve > 0 else float("nan")
    return c, r2


def slope_ratio(ideal: np.ndarray, actual: np.ndarray, f: np.ndarray) -> float | None:
    """How much stiffer than asked, signed: the ideal impedance's force-displacement slope
    over the actual one under the same measured force, c_ideal / c_actual with c from
    compliance_slope. 1 = as asked, > 1 stiffer, between 0 and 1 softer, < 0 the arm moved
    against the force. The ideal's own slope carries the inertial and damping terms at the
    excitation's frequencies, so they cancel in the ratio (a fit of e on f alone would read
    K - Lambda w^2, not K). None when the arm did not move at all (c = 0: infinitely stiff,
    reported as stuck) or f did not vary."""
    ci, _ = compliance_slope(ideal, f)
    ca, _ = compliance_slope(actual, f)
    if ci is None or ca is None or ca == 0:
        return None
    return ci / ca


WINDOW_ENDS = (0.6, 0.8, 1.0)
"""The identification is repeated over windows from the same start to these fractions of
the run (the full window last): a figure that moves between them is a property of the
window, not of the arm (without NRIC planar y read 118 N/m over 20 s and 299 N/m over 25 s).
Every identified figure is reported with its [min, max] over them."""


def _range_ratio(ideal: np.ndarray, actual: np.ndarray) -> float | None:
    """How much stiffer the arm looks than the ideal impedance under the same force: the
    ideal's displacement range over the actual one (1st-99th percentile), the slope one
    reads off a force-displacement figure like the paper's. Unlike the least-squares k it
    does not fold stick-slip into a damping term. None when the arm did not move."""
    span = lambda x: float(np.percentile(x, 99) - np.percentile(x, 1))  # noqa: E731
    a = span(actual)
    return round(span(ideal) / a, 3) if a > 0 else None


def ideal_response(f: np.ndarray, m: float, d: float, k: float, dt: float, x0: float, v0: float) -> np.ndarray:
    """x of m x'' + d x' + k x = f, semi-implicit Euler at the log's dt."""
    x, v = x0, v0
    out = np.empty_like(f)
    for i, fi in enumerate(f):
        out[i] = x
        v += dt * (fi - d * v - k * x) / m
        x += dt * v
    return out


def nominal_model(info: RunInfo):
    """The controller's nominal model as configured in the log's metadata (or None)."""
    try:
        from controller.nominal_model import NominalModel
        from scenario import default_urdf
        model = info.need("robot_model")
        urdf = info.robot_urdf if info.robot_urdf is not None else str(default_urdf(model))
        return NominalModel(urdf, 2 if model == "planar3" else 3, gravity=info.robot_gravity,
                            mass_scale=info.nominal_mass_scale, armature=info.nominal_armature)
    except Exception:  # noqa: BLE001 - optional
        return None


def lambda_diag(info: RunInfo, q0: np.ndarray, nm=None) -> np.ndarray | None:
    """Diagonal of the nominal task-space inertia at q0 (the controller's model; ``nm`` if
    already built)."""
    nm = nm if nm is not None else nominal_model(info)
    if nm is None:
        return None
    try:
        return np.diag(nm.compute(q0, np.zeros_like(q0)).Lambda)
    except Exception:  # noqa: BLE001 - the fidelity check is optional
        return None


def analyze(log: Log, smooth_s: float = SMOOTH_S) -> dict:
    info = run_info(log)
    out: dict = {"file": str(log.path), "complete": log.complete}
    if log.note:
        out["note"] = log.note
    topics = {}
    for t, msgs in sorted(log.messages.items()):
        times = np.array([x[0] for x in msgs], dtype=float)
        span = (times[-1] - times[0]) * 1e-9 if len(times) > 1 else 0.0
        topics[t] = {"count": len(msgs), "rate_hz": round((len(msgs) - 1) / span, 2) if span > 0 else None}
    out["topics"] = topics
    meas = log.messages.get(lf.ARM_MEASURED.name, [])
    rate = info.rate_hz
    dt = 1.0 / rate if rate else None
    out["duration_s"] = round((meas[-1][0] - meas[0][0]) * 1e-9, 3) if len(meas) > 1 else 0.0
    out["cycles"] = len(meas)
    timing = log.messages.get(lf.LOOP_TIMING.name)
    if timing:
        from controller.daemon import warm_percentiles  # the daemon's rule: warm-up skipped alike
        t = {name: warm_percentiles(_series(log, lf.LOOP_TIMING, f"{name}_ns") / 1000) or {}
             for name in ("wake_late", "compute", "rx")}
        t["deadline_missed_cycles"] = int(_series(log, lf.LOOP_TIMING, "deadline_missed").sum())
        if "stale_nodes" in timing[0][1]:  # logs written before these fields existed lack them
            t["stale_node_uses"] = int(_series(log, lf.LOOP_TIMING, "stale_nodes").sum())
            t["late_frames"] = int(_series(log, lf.LOOP_TIMING, "late_frames").sum())
        out["timing_us"] = t
    nominal = log.messages.get(lf.ARM_NOMINAL.name)
    if nominal and "resyncs" in nominal[-1][1]:  # logs written before the field existed lack it
        out["nric_resyncs"] = int(nominal[-1][1]["resyncs"])
    if info.robot_model and rate:
        from drivers.budget import arm_cycle_budget
        from scenario import period_ns_of
        dof = 3 if info.robot_model == "planar3" else 7
        fd_kw = ({"fd": True, "data_bitrate_bps": info.bus_data_bitrate, "fd_arm_tpdo": info.bus_fd_arm_tpdo}
                 if info.bus_fd else {})
        b = arm_cycle_budget(dof, period_ns_of(rate), packed=info.bus_packed_rpdo, bitrate_bps=info.bus_bitrate,
                             **fd_kw)
        out["bus_load"] = {"worst_case": round(b.load_worst, 4), "nominal": round(b.load_nominal, 4),
                           "busiest_cycle": round(b.load_worst_cycle, 4), "text": "model: " + b.describe()}
    measured = bus_load_from_log(log)
    if measured:
        out.setdefault("bus_load", {})["measured"] = measured
    anomalies = tpdo_anomalies_from_log(log)
    if anomalies:
        out["tpdo_anomalies"] = anomalies
    out["impedance"] = _fidelity(log, info, dt, smooth_s)
    contact = contact_figures(log, info, dt)
    if contact is not None:
        out["contact"] = contact
    return out


CONTACT_EPS_N = 1e-6
"""A wall force above this [N] is contact (below: rounding of the push subtracted)."""
CONTACT_SETTLE_S = 1.0
"""The contact force's mean and RMS are taken from this long after the first contact (or
after the push is fully ramped in, whichever is later) to the end [s]."""


def _profiles(flat: dict[str, str]) -> list[dict]:
    """The ``world.forces`` of a log's ``sim_config`` metadata: kind, axis and the numbers."""
    import ast
    out, i = [], 0
    while f"world.forces[{i}].kind" in flat:
        g = lambda k: flat.get(f"world.forces[{i}].{k}")  # noqa: E731
        out.append({"kind": g("kind"), "axis": g("axis"), "amplitude": [float(x) for x in ast.literal_eval(g("amplitude"))],
                    **{k: float(g(k)) for k in ("start_s", "ramp_s", "stiffness", "damping", "position")}})
        i += 1
    return out


def predicted_contact_force(k_wall: float, push_n: float, k_desired: float, distance_m: float) -> float:
    """The wall's force at rest [N] that the desired impedance predicts: a push ``push_n``
    [N] toward a wall ``distance_m`` [m] from p_D, the desired stiffness K in series with
    the wall's k_w: x = (F + k_w d) / (K + k_w), f = k_w (x - d) = k_w (F - K d) / (K + k_w);
    0 when the push does not reach it (F <= K d)."""
    return k_wall * (push_n - k_desired * distance_m) / (k_desired + k_wall) if push_n > k_desired * distance_m else 0.0


def contact_figures(log: Log, info: RunInfo, dt: float | None) -> dict | None:
    """Per wall axis of the scenario (the log's ``sim_config``): the contact force f_c [N]
    = the wall's force, positive pushing back, per control period (/sim/truth's f_ext on
    the axis, the period's mean, minus the axis' ``constant`` pushes, their ramps at c T),
    and the figures ``hil robustness`` judges: ``predicted_n`` (:func:`predicted_contact_force`
    with the pushes toward the wall, the desired K of the axis and the wall's distance from
    p_D), ``mean_n`` and ``rms_n`` (about the mean) over the settled window
    (CONTACT_SETTLE_S), ``error`` = mean / predicted - 1, ``peak_n`` (after the first
    contact), ``losses`` (contact lost after the first contact: periods of f_c > CONTACT_EPS_N
    followed by one without). None without a wall; a ``note`` when not measurable."""
    flat = log.metadata.get("sim_config")
    if not flat or not dt:
        return None
    try:
        prof = _profiles(flat)
    except (ValueError, SyntaxError, TypeError) as exc:
        return {"note": f"the log's sim_config world.forces cannot be read: {exc}"}
    walls = [p for p in prof if p["kind"] == "wall"]
    if not walls:
        return None
    truth = log.messages.get(lf.SIM_TRUTH.name)
    if not truth:
        return {"note": "no /sim/truth in the log: the contact force is the truth's"}
    pose = log.messages.get(lf.EE_POSE.name, [])
    if not pose:
        return {"note": "no /ee/pose in the log"}
    P, Pd = lf.task_values([m for _, m in pose[:1]], [m for _, m in log.messages.get(lf.EE_TASK.name, [])[:1]])[:2]
    x0, pd = np.asarray(P[0], float), np.asarray(Pd[0], float)
    K = info.need("stiffness")
    cyc = np.array([m["cycle"] for _, m in truth])
    F = np.array([m["f_ext"] for _, m in truth], dtype=float)
    t = cyc * dt
    tare = info.tare_s or 0.0
    out = {}
    for a in dict.fromkeys(w["axis"] for w in walls):
        ia = AXES.index(a)
        mine = [p for p in prof if p["axis"] == a]
        wall = [p for p in mine if p["kind"] == "wall"]
        if len(wall) > 1 or any(p["kind"] in ("sines", "operator") for p in mine):
            out[a] = {"note": f"{a}: the wall's force cannot be told from the other forces on the axis (one wall "
                              "and constant pushes only)"}
            continue
        w = wall[0]
        direction = 1.0 if w["position"] >= 0 else -1.0
        push = np.zeros(len(t))
        done_s = tare
        for p in mine:
            if p["kind"] != "constant":
                continue
            start = max(p["start_s"], tare)
            ramp = np.clip((t - start) / p["ramp_s"], 0.0, 1.0) if p["ramp_s"] > 0 else (t >= start).astype(float)
            push += np.where(t < start, 0.0, 0.5 * (1 - np.cos(np.pi * ramp))) * p["amplitude"][0]
            done_s = max(done_s, start + p["ramp_s"])
        fc = -direction * (F[:, ia] - push)  # the wall's force, positive pushing back
        push_in = direction * sum(p["amplitude"][0] for p in mine if p["kind"] == "constant")
        dist = direction * (x0[ia] + w["position"] - pd[ia])
        pred = predicted_contact_force(w["stiffness"], push_in, K[ia], dist)
        on = fc > CONTACT_EPS_N
        ax = {"k_wall": w["stiffness"], "predicted_n": round(pred, 4), "push_n": push_in, "distance_m": round(dist, 6)}
        if not on.any():
            ax.update(first_contact_s=None, mean_n=None, rms_n=None, peak_n=None, error=None, losses=None)
            out[a] = ax
            continue
        first = int(np.argmax(on))
        start = max(t[first] + CONTACT_SETTLE_S, done_s + CONTACT_SETTLE_S)
        win = fc[t >= start]
        ax["first_contact_s"] = round(float(t[first]), 4)
        ax["losses"] = int(np.sum(on[first:-1] & ~on[first + 1:]))
        ax["peak_n"] = round(float(fc[first:].max()), 4)
        if len(win) < 2:
            ax.update(mean_n=None, rms_n=None, error=None, note="too short: no settled window after the first contact")
        else:
            m = float(win.mean())
            ax.update(mean_n=round(m, 4), rms_n=round(float(win.std()), 4),
                      error=round(m / pred - 1, 4) if pred > 0 else None,
                      window_s=[round(float(start), 3), round(float(t[-1]), 3)])
        out[a] = ax
    return {"axes": out}


def bus_load_from_log(log: Log) -> dict | None:
    """The bus load of the frames actually exchanged: from /can/frames when recorded
    (every frame, both directions), else from the daemon's end-of-run counts (metadata)."""
    frames = log.messages.get(lf.CAN_FRAMES.name)
    if frames:  # the cyclic run only: bring-up frames (cycle -1) are logged before the run's start
        frames = [f for f in frames if f[1].get("cycle", 0) >= 0]
    if frames and len(frames) > 1:
        from drivers.budget import bits_for_counts, load_fraction
        n_by_len = np.bincount([len(m["data"]) // 2 for _, m in frames], minlength=9)
        span_ns = frames[-1][0] - frames[0][0]
        info = run_info(log)
        rate = float(info.bus_bitrate)
        kw = ({"bitrate_bps": rate, "data_bitrate_bps": float(info.bus_data_bitrate)}
              if info.bus_fd else {})  # CAN FD: in bit times of the nominal rate
        if span_ns > 0:
            w = load_fraction(bits_for_counts(n_by_len, True, **kw), span_ns, rate)
            nom = load_fraction(bits_for_counts(n_by_len, False, **kw), span_ns, rate)
            return {"source": lf.CAN_FRAMES.name, "frames": len(frames), "duration_s": round(span_ns * 1e-9, 3),
                    "load_worst": round(w, 4), "load_nominal": round(nom, 4),
                    "text": f"bus load measured from {len(frames)} logged frames: {100 * w:.1f}% worst-case stuffing, "
                            f"{100 * nom:.1f}% nominal"}
    meta = log.metadata.get("bus_load")
    if meta:
        d = {k: float(v) for k, v in meta.items()}
        return {"source": "daemon frame counts", "frames": int(d["frames"]), "duration_s": d["duration_s"],
                "load_worst": d["load_worst"], "load_nominal": d["load_nominal"],
                "late_frames": int(d.get("late_frames", 0)), "send_failures": int(d.get("send_failures", 0)),
                "error_frames": int(d.get("error_frames", 0)),
                "text": f"bus load measured from the daemon's {int(d['frames'])} frames in {d['duration_s']:g} s: "
                        f"{100 * d['load_worst']:.1f}% worst-case stuffing, {100 * d['load_nominal']:.1f}% nominal"}
    return None


def tpdo_anomalies_from_log(log: Log) -> dict | None:
    """The duplicate and implausible TPDOs the daemon counted (its ``bus_load`` metadata;
    logs written before these counts existed lack them): None when absent."""
    meta = log.metadata.get("bus_load") or {}
    if "duplicate_tpdo" not in meta:
        return None
    dup, jump = int(meta["duplicate_tpdo"]), int(meta.get("implausible_jump", 0))
    return {"duplicate_tpdo": dup, "implausible_jump": jump,
            "text": f"TPDOs on our COB-IDs: {dup} duplicates in a cycle, {jump} implausible jumps"
                    + (" (a second station sending on a node's COB-ID?)" if dup or jump else "")}


def _window_spread(F: np.ndarray, E: np.ndarray, V: np.ndarray, dt: float, smooth_s: float,
                   lam: float | None, D: float, K: float) -> dict:
    """[min, max] of k, d, m, R^2 and the signed stiffer-than-asked slope ratio over the
    windows of WINDOW_ENDS (all from the same start); ``windows_s`` their lengths."""
    vals: dict[str, list] = {"k": [], "d": [], "m": [], "r2": [], "stiffer_slope": []}
    lens = []
    for frac in WINDOW_ENDS:
        n = int(round(frac * len(F)))
        if n * dt < 1.0:
            continue
        Fs, Es, Vs = (smooth(x[:n], dt, smooth_s) for x in (F, E, V))
        k, d, m, r2 = identify_r2(Fs, Es, Vs, dt, smooth_s)
        vals["k"].append(k), vals["d"].append(d), vals["m"].append(m), vals["r2"].append(r2)
        if lam is not None:
            x_id = ideal_response(F[:n], float(lam), D, K, dt, E[0], V[0])
            sr = slope_ratio(x_id, E[:n], F[:n])
            if sr is not None:
                vals["stiffer_slope"].append(sr)
        lens.append(round(n * dt, 3))
    out = {key: [round(min(v), 4), round(max(v), 4)] if v else None for key, v in vals.items()}
    out["windows_s"] = lens
    return out


def _fidelity(log: Log, info: RunInfo, dt: float | None, smooth_s: float = SMOOTH_S) -> dict | None:
    pose, wrench = log.messages.get(lf.EE_POSE.name, []), log.messages.get(lf.EE_WRENCH.name, [])
    if not pose or not wrench or not dt:
        return None
    n = min(len(pose), len(wrench))
    K, D = info.need("stiffness"), info.need("damping")
    start = int((info.tare_s + 1.0) / dt)  # past the tare window and the first transient
    if n - start < int(1.0 / dt):
        return {"note": "too short to identify the impedance (needs > 1 s after the tare window + 1 s)"}
    _, E, V, F = pose_series(log)
    # a killed run's file: its topics end at different cycles (the pose, the task velocities
    # and the wrench are messages of their own), so use what all of them have
    n = min(n, len(E), len(V), len(F))
    E, V, F = E[:n], V[:n], F[:n]
    if n - start < int(1.0 / dt):
        return {"note": "too short to identify the impedance (needs > 1 s after the tare window + 1 s)"}
    truth = log.messages.get(lf.SIM_TRUTH.name)
    Ft = None
    if truth:
        tmap = {m["cycle"]: m["f_ext"] for _, m in truth}
        cyc = [m["cycle"] for _, m in pose[:n]]
        if all(c in tmap for c in cyc[start:]):
            Ft = np.array([tmap.get(c, [0, 0, 0]) for c in cyc])
    meas = log.messages.get(lf.ARM_MEASURED.name, [])
    q0 = np.array(meas[0][1]["q"]) if meas else None
    nm = nominal_model(info)
    lam = lambda_diag(info, q0, nm) if q0 is not None else None
    # second estimate: the inertial term from the model along the motion, f - Lambda(q) a = d v + k e + c
    # (the constant-m fit is biased when Lambda varies and couples the axes)
    LA = None
    if nm is not None and len(meas) >= n:
        A = np.gradient(smooth(V[:, :len(K)], dt, smooth_s), dt, axis=0)
        LA = np.zeros((n, len(K)))
        for j in range(start, n):
            q = np.array(meas[j][1]["q"])
            LA[j] = nm.compute(q, np.zeros_like(q)).Lambda @ A[j]
    try:
        lines = excitation_lines(log.metadata["sim_config"]) if "sim_config" in log.metadata else None
    except ValueError as exc:  # a malformed excitation in the metadata: the rest of the analysis stands
        lines = {"error": str(exc)}
    axes = {}
    for i in range(len(K or [])):
        rms_disp = float(np.sqrt(np.mean((E[start:, i] - E[start:, i].mean()) ** 2)))
        if rms_disp < STUCK_M:
            ax = {"k": None, "d": None, "m": None, "k_desired": K[i], "d_desired": D[i], "k_error": None,
                  "d_error": None, "stuck": True, "rms_displacement_m": rms_disp,
                  "note": f"did not move (RMS displacement {1000 * rms_disp:.3f} mm < {1000 * STUCK_M:g} mm): "
                          "held by friction, stiffness not identifiable"}
            if lam is not None:
                x_id = ideal_response(F[start:, i], float(lam[i]), D[i], K[i], dt, E[start, i], V[start, i])
                ax["rms_error_vs_ideal_m"] = float(np.sqrt(np.mean((E[start:, i] - x_id) ** 2)))
                sr = slope_ratio(x_id, E[start:, i], F[start:, i])  # of the sensor noise: shown, never judged
                ax["stiffer_slope"] = None if sr is None else round(sr, 3)
            ax["frequency"] = _frequency(F[start:, i], E[start:, i], dt, lines, AXES[i],
                                         lam[i] if lam is not None else None)
            axes[AXES[i]] = ax
            continue
        Fs, Es, Vs = (smooth(x[start:, i], dt, smooth_s) for x in (F, E, V))
        k, d, m, r2 = identify_r2(Fs, Es, Vs, dt, smooth_s)
        ax = {"k": round(k, 3), "d": round(d, 3), "m": round(m, 4), "r2": round(r2, 4),
              "k_desired": K[i], "d_desired": D[i],
              "k_error": round((k - K[i]) / K[i], 4) if K[i] else None,
              "d_error": round((d - D[i]) / D[i], 4) if D[i] else None}
        if LA is not None:
            X = np.column_stack([Es, Vs, np.ones(n - start)])
            c, *_ = np.linalg.lstsq(X, Fs - LA[start:, i], rcond=None)
            ax["k_lambda"], ax["d_lambda"] = round(float(c[0]), 3), round(float(c[1]), 3)
        if Ft is not None:
            kt, dtt, _ = identify(smooth(Ft[start:, i], dt, smooth_s), Es, Vs, dt, smooth_s)
            ax["k_from_truth"], ax["d_from_truth"] = round(kt, 3), round(dtt, 3)
        if lam is not None:
            x_id = ideal_response(F[start:, i], float(lam[i]), D[i], K[i], dt, E[start, i], V[start, i])
            err = E[start:, i] - x_id
            ax["rms_error_vs_ideal_m"] = float(np.sqrt(np.mean(err ** 2)))
            ax["lambda_kg"] = round(float(lam[i]), 4)
            ax["stiffer_than_ideal"] = _range_ratio(x_id, E[start:, i])
            sr = slope_ratio(x_id, E[start:, i], F[start:, i])
            ax["stiffer_slope"] = None if sr is None else round(sr, 3)
            c, cr2 = compliance_slope(E[start:, i], F[start:, i])
            ax["k_slope"] = None if not c else round(1.0 / c, 3)  # 1 / (slope of e on f) [N/m], signed
            ax["slope_r2"] = round(cr2, 4)
        ax["spread"] = _window_spread(F[start:, i], E[start:, i], V[start:, i], dt, smooth_s,
                                      lam[i] if lam is not None else None, D[i], K[i])
        ax["rms_displacement_m"] = rms_disp
        ax["frequency"] = _frequency(F[start:, i], E[start:, i], dt, lines, AXES[i],
                                     lam[i] if lam is not None else None)
        axes[AXES[i]] = ax
    return {"axes": axes, "window_s": [round(start * dt, 3), round(n * dt, 3)], "nric": info.nric,
            "smooth_s": smooth_s}


def _frequency(f: np.ndarray, e: np.ndarray, dt: float, lines: dict | None, axis: str, mass) -> dict:
    """hil.frequency.axis_impedance of one axis at its excitation lines (the other axes'
    lines as nuisance terms, the nominal Lambda_ii as the mass when one line is judged), or
    why there is none."""
    if lines is None:
        return {"verdict": "undetermined", "why": "the excitation's lines are unknown: the log has no sim_config "
                                                  "(the scenario's world section)"}
    if "error" in lines:
        return {"verdict": "undetermined", "why": f"the excitation in the log's sim_config cannot be read: "
                                                  f"{lines['error']}"}
    if axis not in lines:
        return {"verdict": "undetermined", "why": f"the excitation has no line on {axis}"}
    nuisance = [fr for a, frs in lines.items() if a != axis for fr in frs]
    return axis_impedance(f, e, dt, lines[axis], nuisance, None if mass is None else float(mass))
