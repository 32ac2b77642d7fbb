"""``hil robustness``: the robustness study of issue 20 - the shipped robustness sweeps
(scenario/scenarios/sweeps/robustness-*.yaml) run with ``hil sweep``'s code, their rows
committed, and docs/ROBUSTNESS.md written from those rows (nothing in it is typed by hand:
every figure comes from a row).

Each sweep runs into ``OUT/robustness-<study>`` (default OUT: logs/sweeps), resumable like
``hil sweep`` (a rerun skips the points already done) but only at the commit it started at
(``OUT/robustness-<study>/commit``: rows of another commit are refused). Its rows are then
exported to ``docs/robustness/robustness-<study>.csv`` (ROW_FIELDS, compact) under a header
that names the commit they were made at and the SHA-256 of the sweep file and of its
scenario file (:func:`export`), and the document is written from the committed rows alone
(:func:`write_report`): ``--report-only`` rewrites it without running anything, and
tests/test_robustness_report.py regenerates it byte for byte.

How a point is judged (per value of the swept keys and compensation, over the seeds):
- per axis and seed: the Z(jw) verdict of hil.frequency (coherence at every judged line and
  the share of the variance at the excitation's lines), the least-squares K and D against
  the desired (``hil inspect``), and the signed stiffer-than-asked slope ratio (1 = as asked);
- **holds**: every seed finished without a fault and without a resync of NRIC's nominal
  plant (RESYNC: its last resort when the arm runs away from it), no axis stuck, and on
  every axis of every seed the Z(jw) verdict "impedance", K and D within HOLD_TOL of the
  desired and the slope ratio within HOLD_TOL of 1; each failure is named in the row.
  When the only failures are Z(jw) verdicts "undetermined" (too few whole periods of the
  excitation's lines in the run), the point is **not judged**: it neither holds nor breaks.
  A figure a row does not have (a D error with D = 0 asked) is not judged, but a K asked to be 0
  is: the identified K itself within ZERO_K_TOL_N_M (committed as the k_<axis> column of the
  sweeps that ask it, ZERO_K_COLUMN). Such an axis is asked to be a damper (and a mass),
  whose displacement is the integral of the force: there a seed's verdict "not an impedance"
  fails only when its coherence at the lines is below hil.frequency's COHERENCE_MIN (or not
  known), not for the share of the variance at the lines (a damper drifts with any force
  offset the tare leaves), and the slope ratio is not judged (e is in quadrature with f at
  every line: no e-f slope to compare); K, D and the coherence are. The gains study's
  stability edge: stable = no fault and no resync.
- a contact study (a ``wall`` in its scenario, e.g. lwa3-contact): the wall's axis is judged
  by its contact, not by Z(jw), K and D (the wall adds its stiffness there): the contact
  force f_c (the wall's, from /sim/truth, hil.analysis.contact_figures) against what the
  desired impedance predicts at rest, f_pred = k_w (F - K d) / (K + k_w) (a push F toward a
  wall d from p_D, K in series with the wall's k_w). The point **holds** on that axis when on
  every seed the arm made contact, never lost it after the first contact (no bounce), the
  mean contact force over the settled window is within HOLD_TOL of f_pred and its RMS about
  that mean (chatter) within HOLD_TOL of f_pred; the other axes are judged as above.
"""
from __future__ import annotations

import csv
import hashlib
import inspect
import io
import json
import math
import subprocess
import sys
from pathlib import Path

from hil.sweep import SWEEP_DIR, load_sweep, sweep

STUDIES = ("model", "friction", "delay", "gains", "rate", "dob", "lwa3-model", "lwa3-friction", "lwa3-delay",
           "lwa3-jitter", "lwa3-gains", "lwa3-dob", "lwa3-noise", "lwa3-bus", "lwa3-contact", "lwa3-hand",
           "lwa3-hand-zero", "lwa3-drift", "lwa3-encoder")
"""The study's sweeps, in the order of the document (robustness-<name>.yaml)."""
HOLD_TOL = 0.10
"""|K error|, |D error| and |slope ratio - 1| within which a point holds on an axis
(tests/test_paper_claims.py's NRIC tolerances for K and for the slope ratio)"""
ZERO_K_TOL_N_M = 5.0
"""|K| [N/m] within which an axis asked for K = 0 holds (a zero has no relative error):
HOLD_TOL of the softest stiffness a shipped scenario asks, lwa3-sinusoid's K_x = 50 N/m,
i.e. the stiffness error that K_x = 50 may have, allowed where K_x = 0 replaces it"""
COMP_NAMES = {"none": "impedance control alone", "nric": "NRIC", "dob": "disturbance observer",
              "friction_ff": "friction feed-forward"}
ROWS_DIR = "docs/robustness"
"""Where the committed rows are (relative to the checkout)."""
ROW_FIELDS = ("k_error", "d_error", "stiffer_slope", "rms_vs_ideal_m", "z_verdict", "z_coherence")
"""The per-axis columns of a committed row (hil.sweep's row columns, suffixed _<axis>)."""
CONTACT_ROW_FIELDS = ("contact_force_mean_n", "contact_force_predicted_n", "contact_force_error",
                      "contact_force_rms_n", "contact_losses")
"""The columns of a committed row per wall axis of a contact study (hil.sweep.CONTACT_FIELDS)."""
PROVENANCE = ("commit", "sweep", "sweep_sha256", "scenario", "scenario_sha256")
"""The header of a committed rows file, one ``# key: value`` line each."""


def resync_rad() -> float:
    """NRIC's resync threshold on |q_R - q_N| [rad] (controller.nric.ImpedanceController)."""
    from controller.nric import ImpedanceController
    return inspect.signature(ImpedanceController.__init__).parameters["resync_rad"].default


def resync_rule() -> str:
    """The rule the controller applies, in words, with its threshold from the code."""
    return (f"NRIC resets its nominal plant to the measured state (a resync) when |q_R - q_N| exceeds "
            f"{resync_rad():g} rad on any joint whose sample is fresh (controller/nric.py, `resync_rad`)")


COMPARED = """
Four compensations with the same impedance law (DESIGN 3.5, `--compensation`), on the scenario
each study names (planar-friction: 3-DOF, 100:1 gears, LuGre stick-slip friction, 1 kHz;
lwa3-sinusoid and lwa3-contact: the 7-DOF LWA3, 300:1-600:1 gears, 333 Hz), NRIC's K_P and
the DOB's bandwidth at the values `hil tune` chose for the arm (scenario/tuned.yaml) where a
study's sweep says `tuned` (its "Set for every point" line gives them):

| compensation | what acts beside the impedance law | its parameters |
|---|---|---|
| `none` | nothing (impedance control alone) | - |
| `nric` | NRIC's auxiliary input (24) around the nominal plant (18) | `controller.nric.gamma`, `k_aux`, `k_p` |
| `dob` | joint-space disturbance observer, nominal inertia, first-order Q-filter (`controller/baselines.py`) | `controller.dob.bandwidth_hz` |
| `friction_ff` | Coulomb + viscous feed-forward from the controller's own friction model (80% of the unscaled truth) | `controller.friction_ff.coulomb`, `viscous` |
"""


def _mean(xs):
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def _value_text(v) -> str:
    if isinstance(v, dict):  # a section swept whole (e.g. bus.loss: {tpdo, rpdo})
        return ", ".join(f"{k} {_value_text(x)}" for k, x in v.items())
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:g}" if isinstance(x, (int, float)) else str(x) for x in v) + "]" \
            if len(set(map(str, v))) > 1 else f"{v[0]:g} (each joint)"
    return f"{v:g}" if isinstance(v, (int, float)) else str(v)


def _worst(xs, target: float):
    xs = [x for x in xs if x is not None]
    return max(xs, key=lambda x: abs(x - target)) if xs else None


def _pct(x: float) -> str:
    return f"{100 * x:+.0f}%"


def _ratio_text(x: float) -> str:
    return "> 100" if x > 100 else "< -100" if x < -100 else f"{x:.2f}"


def group(rows: list[dict], keys: tuple[str, ...], axes: tuple[str, ...],
          contact_axes: tuple[str, ...] = ()) -> list[dict]:
    """One entry per (values of the swept keys, compensation), the seeds summarised and
    judged (the module's rule): ``holds``, ``judged`` (False: not judged) and ``why``;
    ``axes`` judged by their impedance, ``contact_axes`` (a wall's) by their contact."""
    from hil.frequency import COHERENCE_MIN
    out: dict[tuple, dict] = {}
    for r in sorted(rows, key=lambda r: r["index"]):
        k = (tuple(json.dumps(r.get(key)) for key in keys), r["compensation"])
        g = out.setdefault(k, {"values": [r.get(key) for key in keys], "compensation": r["compensation"], "rows": []})
        g["rows"].append(r)
    for g in out.values():
        rs = g["rows"]
        g["seeds"] = len(rs)
        g["faults"] = [f"seed {r['seed']}: {r['reason']}" for r in rs if r["status"] != "ok"]
        ok = [r for r in rs if r["status"] == "ok"]
        g["stuck"] = sorted({a for r in ok for a in (r.get("stuck") or "").split(";") if a in axes})
        g["resyncs"] = sum(int(r.get("nric_resyncs") or 0) for r in ok)
        g["axes"] = {}
        for a in axes:
            # a stuck axis has no stiffness: its K, D, slope (of the bristles' deflection) and
            # Z(jw) are not figures; its RMS against the ideal is
            moved = [r for r in ok if a not in (r.get("stuck") or "").split(";")]
            g["axes"][a] = {"k_err": [r.get(f"k_error_{a}") for r in moved if r.get(f"k_error_{a}") is not None],
                            # K = 0 asked: no relative error, the identified K itself [N/m] (ZERO_K_COLUMN)
                            "k_abs": [r[f"k_{a}"] for r in moved
                                      if r.get(f"k_error_{a}") is None and r.get(f"k_{a}") is not None],
                            "d_err": [r.get(f"d_error_{a}") for r in moved if r.get(f"d_error_{a}") is not None],
                            "slope": [r.get(f"stiffer_slope_{a}") for r in moved],
                            "rms": [r.get(f"rms_vs_ideal_m_{a}") for r in ok], "stuck": len(ok) - len(moved),
                            "z": [r.get(f"z_verdict_{a}") for r in moved if r.get(f"z_verdict_{a}") is not None],
                            "coh": [r.get(f"z_coherence_{a}") for r in moved
                                    if r.get(f"z_coherence_{a}") is not None],
                            "moved": len(moved)}
            v = g["axes"][a]
            v["zero_k"] = bool(v["k_abs"])
            # K = 0 asked (a damper): the seeds whose verdict is "not an impedance" with a
            # coherence below COHERENCE_MIN at the lines, or none known (module doc)
            v["incoherent"] = sum(1 for r in moved if r.get(f"z_verdict_{a}") == "not an impedance"
                                  and not (r.get(f"z_coherence_{a}") is not None
                                           and r[f"z_coherence_{a}"] >= COHERENCE_MIN))
        why, undetermined = [], []
        if g["faults"]:
            why.append(f"{len(g['faults'])} of {len(rs)} seeds faulted")
        if g["stuck"]:
            why.append("stuck on " + ", ".join(g["stuck"]))
        if g["resyncs"]:
            why.append(f"NRIC's nominal plant resynced {g['resyncs']} times")
        for a in axes:
            v = g["axes"][a]
            if v["stuck"] or not v["moved"]:
                continue  # said above (or no finished seed: the faults are)
            zero_k = v["zero_k"]  # K = 0 asked: a damper, judged on its coherence, K and D
            bad_z = sum(z == "not an impedance" for z in v["z"]) if not zero_k else v["incoherent"]
            if bad_z:
                # the verdict's other cause: too little of the variance at the excitation's lines
                coh = (f"; lowest coherence {min(v['coh']):.2f}" if v["coh"] and min(v["coh"]) < COHERENCE_MIN
                       else "; too little of the variance at the excitation's lines")
                why.append(f"Z(jw) {a} not an impedance on {bad_z} of {v['moved']} seeds{coh}")
            und = sum(z == "undetermined" for z in v["z"])
            if und:
                undetermined.append(f"Z(jw) {a} undetermined on {und} of {v['moved']} seeds")
            errs = v["k_err"]
            if len(errs) + len(v["k_abs"]) < v["moved"] or any(not abs(e) <= HOLD_TOL for e in errs):
                worst = _worst(errs, 0.0)
                why.append(f"K_{a} off by {_pct(worst)}" if worst is not None else f"K_{a} not identified")
            if any(not abs(k) <= ZERO_K_TOL_N_M for k in v["k_abs"]):
                why.append(f"K_{a} {_worst(v['k_abs'], 0.0):+.1f} N/m with 0 asked")
            if any(not abs(e) <= HOLD_TOL for e in v["d_err"]):
                why.append(f"D_{a} off by {_pct(_worst(v['d_err'], 0.0))}")
            slopes = [x for x in v["slope"] if x is not None] if not zero_k else []  # a damper has no e-f slope
            if any(not abs(x - 1) <= HOLD_TOL for x in slopes):
                why.append(f"slope ratio {a} {_ratio_text(_worst(slopes, 1.0))}")
        g["contact"] = {}
        for a in contact_axes:
            c = {f: [r.get(f"{f}_{a}") for r in ok] for f in CONTACT_ROW_FIELDS}
            g["contact"][a] = c
            pred = [x for x in c["contact_force_predicted_n"] if x is not None]
            if not ok:
                continue
            if len(pred) < len(ok):
                why.append(f"contact {a} not measured")
                continue
            if not any(pred):
                continue  # no contact predicted: nothing to judge
            if any(m is None for m in c["contact_force_mean_n"]):
                why.append(f"no settled contact on {a} on {sum(m is None for m in c['contact_force_mean_n'])} "
                           f"of {len(ok)} seeds")
                continue
            lost = [int(x) for x in c["contact_losses"] if x]
            if lost:
                why.append(f"contact {a} lost {max(lost)} times after the first contact")
            errs = [e for e in c["contact_force_error"] if e is not None]
            if any(not abs(e) <= HOLD_TOL for e in errs):
                why.append(f"contact force {a} off by {_pct(_worst(errs, 0.0))}")
            chatter = [rms / p for rms, p in zip(c["contact_force_rms_n"], c["contact_force_predicted_n"])
                       if rms is not None and p]
            if any(not x <= HOLD_TOL for x in chatter):
                why.append(f"contact force {a} oscillates (RMS {100 * max(chatter):.0f}% of the predicted)")
        g["holds"] = not why and not undetermined
        g["judged"] = bool(why) or not undetermined
        g["why"] = "; ".join(why + undetermined)
    return list(out.values())


def _pct_cell(errs) -> str:
    if not errs:
        return "n/a"
    m = _mean(errs)
    return f"{100 * m:+.1f} [{100 * min(errs):+.1f}, {100 * max(errs):+.1f}]" if len(errs) > 1 else f"{100 * m:+.1f}"


def _num_cell(xs, scale=1.0, p=2) -> str:
    xs = [x * scale for x in xs if x is not None and math.isfinite(x)]
    return "n/a" if not xs else f"{_mean(xs):.{p}f}"


def _slope_cell(v: dict) -> str:
    """The mean slope ratio; beyond +-100 (an axis that barely moved: the ratio of two
    slopes of which one is ~0) as a bound, not as digits that mean nothing."""
    if v["stuck"] and not v["slope"]:
        return "stuck"
    xs = [x for x in v["slope"] if x is not None and math.isfinite(x)]
    if not xs:
        return "n/a"
    return _ratio_text(_mean(xs))


def _k_cell(v: dict) -> str:
    if v["stuck"] and not v["k_err"]:
        return "stuck"
    ks = v.get("k_abs")
    if ks and not v["k_err"]:  # K = 0 asked: the identified K itself
        return (f"K {_mean(ks):+.1f} [{min(ks):+.1f}, {max(ks):+.1f}] N/m, 0 asked" if len(ks) > 1
                else f"K {ks[0]:+.1f} N/m, 0 asked")
    return _pct_cell(v["k_err"]) + (f" (stuck in {v['stuck']})" if v["stuck"] else "")


def _d_cell(v: dict) -> str:
    return "stuck" if v["stuck"] and not v["d_err"] else _pct_cell(v["d_err"])


def _z_cell(v: dict) -> str:
    """Z(jw) over the seeds: the lowest coherence when every seed is an impedance, else how
    many seeds are not one or undetermined."""
    if v["stuck"] and not v["z"]:
        return "stuck"
    if not v["z"]:
        return "n/a"
    bad, und = v["z"].count("not an impedance"), v["z"].count("undetermined")
    if v.get("zero_k") and bad and not v["incoherent"] and not und:  # a damper, judged on its coherence
        return f"damper, coherence >= {min(v['coh']):.3f}"
    if not bad and not und:
        return f"impedance, coherence >= {min(v['coh']):.3f}" if v["coh"] else "impedance"
    return ", ".join(t for t in (f"not an impedance {bad}/{len(v['z'])}" if bad else "",
                                 f"undetermined {und}/{len(v['z'])}" if und else "") if t)


def _verdict(g: dict) -> str:
    return "yes" if g["holds"] else f"**no**: {g['why']}" if g["judged"] else f"not judged: {g['why']}"


def shown_keys(keys: tuple[str, ...], groups: list[dict]) -> list[int]:
    """The indices of the swept keys with more than one value (a key with one value is a
    setting of the study, said in its text, not a column)."""
    return [i for i, _ in enumerate(keys) if len({json.dumps(g["values"][i]) for g in groups}) > 1]


def table(groups: list[dict], keys: tuple[str, ...], axes: tuple[str, ...],
          contact_axes: tuple[str, ...] = ()) -> list[str]:
    shown = shown_keys(keys, groups)
    head = [keys[i] for i in shown] + ["compensation"] + [f"K_{a} error [%] mean [range]" for a in axes] + \
        [f"D_{a} error [%]" for a in axes] + [f"slope ratio {a}" for a in axes] + \
        [f"Z(jw) {a}" for a in axes] + [f"RMS {a} [mm]" for a in axes] + \
        [h for a in contact_axes for h in (f"contact F_{a} [N] mean (predicted)", f"contact F_{a} error [%]",
                                           f"contact F_{a} RMS [N]", f"contact losses {a}")] + ["resyncs", "holds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in groups:
        cells = [_value_text(g["values"][i]) for i in shown] + [COMP_NAMES.get(g["compensation"], g["compensation"])]
        cells += [_k_cell(g["axes"][a]) for a in axes]
        cells += [_d_cell(g["axes"][a]) for a in axes]
        cells += [_slope_cell(g["axes"][a]) for a in axes]
        cells += [_z_cell(g["axes"][a]) for a in axes]
        cells += [_num_cell(g["axes"][a]["rms"], 1000.0, 2) for a in axes]
        for a in contact_axes:
            c = g["contact"][a]
            pred = _num_cell(c["contact_force_predicted_n"])
            cells += [f"{_num_cell(c['contact_force_mean_n'])} ({pred})",
                      _pct_cell([e for e in c["contact_force_error"] if e is not None]),
                      _num_cell(c["contact_force_rms_n"]),
                      str(int(sum(x for x in c["contact_losses"] if x))) if any(x is not None for x in
                                                                              c["contact_losses"]) else "n/a"]
        cells += [str(g["resyncs"]), _verdict(g)]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def holds_summary(groups: list[dict], keys: tuple[str, ...]) -> list[str]:
    """Per compensation: where it holds, where it breaks and where it is not judged."""
    shown = shown_keys(keys, groups)
    lines = []
    for comp in dict.fromkeys(g["compensation"] for g in groups):
        gs = [g for g in groups if g["compensation"] == comp]
        fmt = lambda g: ", ".join(f"{keys[i].split('.')[-1]} {_value_text(g['values'][i])}" for i in shown) or "-"  # noqa: E731
        good = [g for g in gs if g["holds"]]
        bad = [g for g in gs if g["judged"] and not g["holds"]]
        unjudged = [g for g in gs if not g["judged"]]
        name = COMP_NAMES.get(comp, comp)
        tail = (f"; not judged at {len(unjudged)} ({unjudged[0]['why']})" if unjudged else "")
        if len(good) == len(gs):
            lines.append(f"- {name}: holds at every point ({len(gs)}).")
        elif not good and not unjudged:
            lines.append(f"- {name}: holds at no point ({len(gs)}; e.g. {fmt(bad[0])}: {bad[0]['why']}).")
        else:
            lines.append(f"- {name}: holds at {len(good)} of {len(gs)} points"
                         + ("; breaks at " + "; ".join(f"{fmt(g)} ({g['why']})" for g in bad) if bad else "")
                         + tail + ".")
    return lines


def gains_edge(groups: list[dict], rate_hz: float) -> list[str]:
    """The gains sweep as a K_P T x G grid: where NRIC stays stable (no fault, no resync)."""
    kps = sorted({g["values"][0][0] for g in groups})
    gammas = sorted({g["values"][1] for g in groups})
    by = {(g["values"][0][0], g["values"][1]): g for g in groups}
    T = 1.0 / rate_hz
    lines = ["| K_P [1/s] (K_P T) | " + " | ".join(f"gamma {gm:g}" for gm in gammas) + " |",
             "|---|" + "---|" * len(gammas)]
    for kp in kps:
        cells = []
        for gm in gammas:
            g = by.get((kp, gm))
            if g is None:
                cells.append("n/a")
            elif g["faults"]:
                cells.append(f"fault ({len(g['faults'])}/{g['seeds']})")
            elif g["resyncs"]:
                cells.append(f"resyncs {g['resyncs']}")
            else:
                errs = [abs(e) for a in g["axes"].values() for e in a["k_err"]]  # stuck axes have none
                cells.append(f"stable, K err <= {100 * max(errs):.1f}%" if errs else "stable")
        lines.append(f"| {kp:g} ({kp * T:.2f}) | " + " | ".join(cells) + " |")
    lines.append("")
    if not by:
        return lines + ["Measured edge: no rows."]
    edges = []
    for gm in gammas:  # per gamma: the largest K_P T below the first unstable one
        pts = sorted((kp * T, not (by[(kp, gm)]["faults"] or by[(kp, gm)]["resyncs"])) for kp in kps if (kp, gm) in by)
        first_bad = next((x for x, ok in pts if not ok), None)
        good = [x for x, ok in pts if ok and (first_bad is None or x < first_bad)]
        if first_bad is None:
            edges.append(f"gamma {gm:g}: stable at every K_P T run (up to {pts[-1][0]:.2f})")
        elif good:
            edges.append(f"gamma {gm:g}: stable up to K_P T = {good[-1]:.2f}, not at {first_bad:.2f}")
        else:
            edges.append(f"gamma {gm:g}: not stable even at K_P T = {first_bad:.2f}")
    return lines + ["Measured edge (stable = no fault and no resync on any seed): " + "; ".join(edges) + "."]


def _point_key(values: dict, seed, compensation: str, keys) -> tuple:
    return (*(json.dumps(values.get(k)) for k in keys), seed, compensation)


# --------------------------------------------------------------------------- committed rows

def _root() -> Path:
    from hil.run import ROOT
    return ROOT


def _rel(path: Path) -> str:
    """A path as the repository names it (relative to the checkout), else as given."""
    try:
        return str(Path(path).resolve().relative_to(_root()))
    except ValueError:
        return str(path)


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def head_commit(outputs: tuple[str, ...] = (ROWS_DIR, "docs/ROBUSTNESS.md"), who: str = "hil robustness") -> str:
    """The checkout's commit, with `` with uncommitted changes`` when a tracked file outside
    the command's own ``outputs`` (the study's: ROWS_DIR, docs/ROBUSTNESS.md) differs from it."""
    root = _root()
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", ".",
                                *(f":!{o}" for o in outputs)],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError) as exc:
        raise RuntimeError(f"{who}: cannot read the commit of {root} with git ({exc}); the rows must "
                           "name the commit they were made at") from None
    return sha + (" with uncommitted changes" if dirty else "")


def scenario_file(sw) -> Path:
    from scenario import SCENARIO_DIR, scenario_names
    return SCENARIO_DIR / f"{sw.scenario}.yaml" if sw.scenario in scenario_names() else Path(sw.scenario)


def row_columns(sw) -> list[str]:
    """The columns of a committed rows file of sweep ``sw``."""
    return (["index", "seed", "compensation", *sw.keys, "status", "reason", "stuck", "nric_resyncs"]
            + [f"{c}_{a}" for a in sw.axes for c in ROW_FIELDS]
            + [f"{c}_{a}" for a in sw.contact_axes for c in CONTACT_ROW_FIELDS]
            + [f"{ZERO_K_COLUMN}_{a}" for a in zero_k_axes(sw)])


ZERO_K_COLUMN = "k"
"""The identified K [N/m] (hil.sweep's row column k_<axis>), committed for the axes on which
some point of the sweep asks K = 0 (:func:`zero_k_axes`): judged against ZERO_K_TOL_N_M."""


def zero_k_axes(sw) -> list[str]:
    """The task axes on which some point of sweep ``sw`` asks for zero stiffness (the
    scenario's, or a point's override of controller.impedance.stiffness)."""
    from scenario import load_scenario
    base = load_scenario(sw.scenario).controller.impedance.stiffness
    zero = {a for a, x in zip(sw.axes, base) if x == 0}
    for p in sw.points:
        if any(o.key.startswith("controller.impedance.stiffness") for o in p.overrides):
            k = load_scenario(p.scenario, p.overrides).controller.impedance.stiffness
            zero |= {a for a, x in zip(sw.axes, k) if x == 0}
    return [a for a in sw.axes if a in zero]


def _csv_cell(col: str, v, keys) -> str:
    if v is None:
        return ""
    if col in keys:
        return json.dumps(v)
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def rows_text(sw, rows: list[dict], provenance: dict) -> str:
    """A committed rows file: the PROVENANCE header, then CSV (figures to 6 significant
    digits, the swept values as JSON, an empty cell for a missing figure)."""
    buf = io.StringIO()
    for k in PROVENANCE:
        buf.write(f"# {k}: {provenance[k]}\n")
    cols = row_columns(sw)
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in sorted(rows, key=lambda r: r["index"]):
        w.writerow([_csv_cell(c, r.get(c), sw.keys) for c in cols])
    return buf.getvalue()


def read_rows(path: Path, sw) -> tuple[list[dict], dict]:
    """(rows, provenance) of a committed rows file; ValueError naming the file, line and
    what was expected when it is not one of sweep ``sw``."""
    lines = Path(path).read_text().splitlines()
    prov = {}
    for i, line in enumerate(lines[:len(PROVENANCE)]):
        key, sep, val = line[2:].partition(": ")
        if not line.startswith("# ") or not sep or key != PROVENANCE[i]:
            raise ValueError(f"{path}:{i + 1}: expected the header line '# {PROVENANCE[i]}: ...', got {line!r}")
        prov[key] = val
    reader = csv.reader(lines[len(PROVENANCE):])
    cols = next(reader, None)
    if cols != row_columns(sw):
        raise ValueError(f"{path}:{len(PROVENANCE) + 1}: expected the columns {','.join(row_columns(sw))} "
                         f"(of {sw.file.name}), got {','.join(cols or [])}")
    rows = []
    for n, cells in enumerate(reader, start=len(PROVENANCE) + 2):
        if len(cells) != len(cols):
            raise ValueError(f"{path}:{n}: expected {len(cols)} cells, got {len(cells)}")
        r = {}
        for c, x in zip(cols, cells):
            try:
                if x == "":
                    r[c] = None if c not in ("stuck", "reason") else ""
                elif c in sw.keys:
                    r[c] = json.loads(x)
                elif c in ("index", "seed", "nric_resyncs"):
                    r[c] = int(x)
                elif c in ("compensation", "status", "reason", "stuck") or c.startswith("z_verdict_"):
                    r[c] = x
                else:
                    r[c] = float(x)
            except ValueError:
                raise ValueError(f"{path}:{n}: column {c}: expected a "
                                 f"{'JSON value' if c in sw.keys else 'number'}, got {x!r}") from None
        rows.append(r)
    return rows, prov


def export(out_dir: Path, rows_dir: Path, commit: str | None = None, studies: tuple[str, ...] = STUDIES) -> list[str]:
    """Each of ``studies``' rows under ``out_dir`` (robustness-<study>/results.json) into
    ``rows_dir``/robustness-<study>.csv with their provenance (``commit``: the one the
    sweep ran at, default the checkout's); a study without results is left as it is.
    Returns the studies exported."""
    done = []
    commit = commit or head_commit()
    for study in studies:
        res = Path(out_dir) / f"robustness-{study}" / "results.json"
        if not res.exists():
            continue
        sw = load_sweep(SWEEP_DIR / f"robustness-{study}.yaml")
        want = {_point_key(p.values, p.seed, p.compensation, sw.keys) for p in sw.points}
        rows = [r for r in json.loads(res.read_text())
                if _point_key(r, r["seed"], r["compensation"], sw.keys) in want and r["status"] in ("ok", "fault")]
        scen = scenario_file(sw)
        prov = {"commit": commit, "sweep": _rel(sw.file), "sweep_sha256": sha256(sw.file),
                "scenario": _rel(scen), "scenario_sha256": sha256(scen)}
        rows_dir.mkdir(parents=True, exist_ok=True)
        (rows_dir / f"robustness-{study}.csv").write_text(rows_text(sw, rows, prov))
        done.append(study)
    return done


def write_report(rows_dir: Path, doc: Path) -> list[str]:
    """docs/ROBUSTNESS.md from the committed rows in ``rows_dir`` alone; returns the
    studies without all their rows."""
    text, missing = report_text(rows_dir)
    doc.write_text(text)
    return missing


def report_text(rows_dir: Path) -> tuple[str, list[str]]:
    """(the document, the studies without all their rows) from the rows in ``rows_dir``."""
    from hil.analysis import CONTACT_SETTLE_S
    from hil.frequency import COHERENCE_MIN, LINE_FRACTION_MIN, MIN_SEGMENTS
    from scenario import load_scenario
    missing = []
    md = ["# Robustness: where NRIC and the baselines hold and where they break", "", COMPARED.strip(), "",
          f"Generated by `hil robustness` (hil/robustness.py) from the committed rows in `{ROWS_DIR}/` (one "
          "CSV per study, headed by the commit it was made at and the SHA-256 of its sweep and scenario files); "
          "`hil robustness --report-only` regenerates this file from them, and tests/test_robustness_report.py "
          "checks that it does so byte for byte.", "",
          f"A point **holds** when every seed finished without a fault and without a resync ({resync_rule()}), "
          f"no axis stuck, and on every axis of every seed: the Z(jw) verdict of hil/frequency.py is "
          f"\"impedance\" (coherence >= {COHERENCE_MIN:g} at every line with at least {MIN_SEGMENTS} whole "
          f"periods in the run, and at least {LINE_FRACTION_MIN:g} of the force's and the displacement's "
          f"variance at the excitation's lines), the least-squares K and D within {100 * HOLD_TOL:.0f}% of the "
          f"desired (the NRIC tolerance of tests/test_paper_claims.py) and the slope ratio within "
          f"{100 * HOLD_TOL:.0f}% of 1. An axis asked for K = 0 (a zero has no relative error) holds on the "
          f"identified |K| <= {ZERO_K_TOL_N_M:g} N/m instead (`ZERO_K_TOL_N_M`, hil/robustness.py), its cell "
          "the identified K; there the desired impedance is a damper (and a mass), whose displacement is the "
          "integral of the force: in quadrature with it at every line, so that a line e = c f + b has no slope to "
          "compare (the slope ratio is a ratio of two near-zeros, not judged), and carrying any force offset left "
          "after the tare as a drift off the lines (the variance-fraction part of the Z(jw) verdict is not judged; "
          f"the coherence >= {COHERENCE_MIN:g} at the lines is, with K and D). Every failure is named in the row. A point is **not judged** when its "
          "only failures are Z(jw) verdicts \"undetermined\" (fewer whole periods of the excitation's lines "
          "than that in the run). K and D error: against the desired, mean over the seeds and [range]; slope "
          "ratio: the signed stiffer-than-asked ratio of the force-displacement slope (1 = as asked, > 1 "
          "stiffer, the paper's Fig. 3(b) reading); Z(jw): the lowest coherence over the seeds, or on how many "
          "seeds it is not an impedance or undetermined; RMS: against the ideal impedance (5); resyncs: summed "
          "over the seeds.", "",
          "In a contact study (a wall in its scenario) the wall's axis is judged by its contact instead of Z(jw), K "
          "and D: the contact force f_c is the wall's (from /sim/truth, averaged over each control period), "
          "f_pred = k_w (F - K d) / (K + k_w) what the desired impedance predicts at rest (a push F toward a wall d "
          "from p_D, the desired K in series with the wall's stiffness k_w). The point holds there when on every "
          "seed the arm made contact and never lost it after the first contact (contact losses: periods in contact "
          "followed by one without), and over the settled window (from "
          f"{CONTACT_SETTLE_S:g} s after the first contact or the push's ramp, whichever is later, to the end) the "
          f"mean contact force is within {100 * HOLD_TOL:.0f}% of f_pred and its RMS about that mean (chatter) "
          f"within {100 * HOLD_TOL:.0f}% of f_pred. Contact columns: the mean over the seeds (the mean of "
          "f_pred), the error mean / f_pred - 1 [%] mean [range], the RMS, the losses summed over the seeds.", ""]
    tally: dict = {}
    for study in STUDIES:
        path = SWEEP_DIR / f"robustness-{study}.yaml"
        sw = load_sweep(path)
        res = Path(rows_dir) / f"robustness-{study}.csv"
        header = [l[2:] for l in path.read_text().splitlines() if l.startswith("# ")]
        md += [f"## {study}: {path.name}", "", " ".join(header), ""]
        if not res.exists():
            missing.append(study)
            md += [f"Not run: no rows (no {_rel(res)}; `hil robustness` writes it from its sweep's "
                   f"robustness-{study}/results.json).", ""]
            continue
        rows, prov = read_rows(res, sw)
        scen = scenario_file(sw)
        md += [f"Rows: `{_rel(res)}`, made at commit {prov['commit']} from {prov['sweep']} (SHA-256 "
               f"{prov['sweep_sha256'][:12]}) and {prov['scenario']} (SHA-256 {prov['scenario_sha256'][:12]})."]
        changed = [f"{name} (SHA-256 now {now[:12]})" for name, now, then in
                   ((_rel(sw.file), sha256(sw.file), prov["sweep_sha256"]),
                    (_rel(scen), sha256(scen), prov["scenario_sha256"])) if now != then]
        if changed:
            md += ["**Stale: " + " and ".join(changed) + " changed since; rerun the study.**"]
        fixed = [k for i, k in enumerate(sw.keys) if len({json.dumps(p.values[k]) for p in sw.points}) == 1]
        if fixed:
            md += ["Set for every point: " + ", ".join(f"`{k}` = {_value_text(sw.points[0].values[k])}"
                                                      for k in fixed) + "."]
        md += [""]
        want = {_point_key(p.values, p.seed, p.compensation, sw.keys) for p in sw.points}
        # matched to the sweep's points by what the study varies (the swept values, seed and
        # compensation), not by the points' hashes: those are of the whole resolved scenario,
        # which a new schema key with its default changes without changing the run
        rows = [r for r in rows if _point_key(r, r["seed"], r["compensation"], sw.keys) in want]
        judged_axes = tuple(a for a in sw.axes if a not in sw.contact_axes)
        groups = group(rows, sw.keys, judged_axes, sw.contact_axes)
        for g in groups:
            t = tally.setdefault(g["compensation"], {}).setdefault(study, [0, 0, 0])
            t[0] += g["holds"]
            t[1] += 1
            t[2] += not g["judged"]
        if len(rows) < len(sw.points):
            missing.append(study)
            md += [f"**Incomplete: {len(rows)} of {len(sw.points)} points have rows.**", ""]
        md += table(groups, sw.keys, judged_axes, sw.contact_axes) + [""] + holds_summary(groups, sw.keys) + [""]
        if study in ("gains", "lwa3-gains"):
            rate = load_scenario(sw.scenario).run.rate_hz
            md += ["Stability edge against docs/TUNING.md's rule K_P T <= 0.2 (rows: K_P; columns: gamma, "
                   "G = K_a + 1/gamma^2):", ""] + gains_edge(groups, rate) + [""]
    # the summary first: per compensation, at how many of each study's points it holds
    head = md.index(next(l for l in md if l.startswith("## ")))
    comps = [c for c in COMP_NAMES if c in tally]
    studies = [st for st in STUDIES if any(st in tally[c] for c in comps)]
    summary = ["## Summary: points where each compensation holds", ""]
    if studies:
        summary += ["| compensation | " + " | ".join(studies) + " |", "|---|" + "---|" * len(studies)]
        for c in comps:
            summary.append(f"| {COMP_NAMES[c]} | " + " | ".join(
                (f"{tally[c][st][0]} of {tally[c][st][1]}" + (f" ({tally[c][st][2]} not judged)"
                                                              if tally[c][st][2] else ""))
                if st in tally[c] else "-" for st in studies) + " |")
    else:
        summary += ["No study has committed rows."]
    not_run = [st for st in STUDIES if st not in studies]
    if not_run:
        summary += ["", "Not run at a committed commit (no rows): " + ", ".join(not_run) + "."]
    md[head:head] = summary + [""]
    return "\n".join(md) + "\n", missing


def report(out_dir: Path, doc: Path, rows_dir: Path, commit: str | None = None) -> list[str]:
    """The studies' rows under ``out_dir`` exported into ``rows_dir`` (:func:`export`),
    then ``doc`` from ``rows_dir`` (:func:`write_report`); returns the studies without all
    their rows."""
    export(out_dir, rows_dir, commit)
    return write_report(rows_dir, doc)


def _start_commit(study_dir: Path) -> str:
    """The commit the study's sweep runs at: the checkout's, recorded in ``study_dir``/commit;
    a directory whose rows were made at another commit is refused (rows of two commits would
    be committed under one)."""
    now = head_commit()
    if now.endswith(" with uncommitted changes"):
        raise RuntimeError(f"hil robustness: the checkout has uncommitted changes ({now}); commit them first, "
                           "so that the rows name the code they were made with")
    rec = study_dir / "commit"
    if rec.exists() and rec.read_text().strip() != now:
        raise RuntimeError(f"hil robustness: the rows in {study_dir} were made at commit "
                           f"{rec.read_text().strip()}, this checkout is {now}; remove the directory or "
                           "choose another --out")
    study_dir.mkdir(parents=True, exist_ok=True)
    rec.write_text(now + "\n")
    return now


def robustness(out: str | None = None, *, engine: str = "local", jobs: int | None = None,
               address: str | None = None, report_only: bool = False, docs: str | None = None,
               studies: tuple[str, ...] | None = None) -> int:
    """Run the studies (``studies``, default all; none with ``report_only``), commit-ready
    rows into docs/robustness/, and write ROBUSTNESS.md from the committed rows; 0 when
    every study has all its rows, 1 otherwise (a rerun resumes), 2 on a refused directory."""
    out_dir = Path(out) if out else _root() / "logs" / "sweeps"
    docs_dir = Path(docs) if docs else _root() / "docs"
    rows_dir = docs_dir / Path(ROWS_DIR).name
    for st in studies or ():
        if st not in STUDIES:
            raise ValueError(f"hil robustness: unknown study {st!r}: expected one of {', '.join(STUDIES)}")
    rc = 0
    if not report_only:
        for study in studies or STUDIES:
            study_dir = out_dir / f"robustness-{study}"
            try:
                commit = _start_commit(study_dir)
            except RuntimeError as exc:
                print(exc, file=sys.stderr)
                return 2
            r = sweep(str(SWEEP_DIR / f"robustness-{study}.yaml"), engine=engine, jobs=jobs, address=address,
                      out=str(study_dir), logs=False)
            if r == 130:
                return 130
            rc = rc or r
            export(out_dir, rows_dir, commit, (study,))  # this study's only: the others' may be of other commits
    missing = write_report(rows_dir, docs_dir / "ROBUSTNESS.md")
    print(f"hil: wrote {docs_dir / 'ROBUSTNESS.md'} from {rows_dir}"
          + (f"; studies without all their rows: {', '.join(missing)}" if missing else ""))
    return 1 if (rc or missing) else 0
