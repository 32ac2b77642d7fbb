"""``hil robustness``: the robustness study of issue 20 - the shipped robustness sweeps
(scenario/scenarios/sweeps/robustness-*.yaml) run with ``hil sweep``'s code, and
docs/ROBUSTNESS.md written from their rows (nothing in it is typed by hand: every figure
comes from a ``results.json``).

Each sweep runs into ``OUT/robustness-<study>`` (default OUT: logs/sweeps), resumable like
``hil sweep`` (a rerun skips the points already done), so ``--report-only`` rewrites the
document from the rows there without running anything.

How a point is judged (per value of the swept key and compensation, over the seeds):
- K error per axis: the least-squares k against the desired K (``hil inspect``), mean and
  range over the seeds;
- the signed stiffer-than-asked slope ratio per axis (1 = as asked, > 1 stiffer);
- RMS against the ideal impedance (5) [mm];
- **holds**: every seed finished without a fault and without a resync of NRIC's nominal plant
  (its last resort when the arm runs away from it), and identified K within HOLD_TOL on
  every axis (the tolerance of the paper-claims regression tests for NRIC); otherwise the
  row says why it breaks (a fault, a resync, a stuck axis, or the K error). The gains
  study's stability edge uses the same rule: stable = no fault and no resync.
"""
from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

from hil.sweep import SWEEP_DIR, load_sweep, sweep

STUDIES = ("model", "friction", "delay", "gains", "rate", "dob")
"""The study's sweeps, in the order of the document (robustness-<name>.yaml)."""
HOLD_TOL = 0.10
"""|K error| within which a point holds on an axis (tests/test_paper_claims.py's NRIC tolerance)"""
COMP_NAMES = {"none": "impedance control alone", "nric": "NRIC", "dob": "disturbance observer",
              "friction_ff": "friction feed-forward"}


COMPARED = """
Four compensations with the same impedance law (DESIGN 3.5, `--compensation`), on planar-friction
(100:1 gears, LuGre stick-slip friction, 1 kHz):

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
    if isinstance(v, list):
        return "[" + ", ".join(f"{x:g}" if isinstance(x, (int, float)) else str(x) for x in v) + "]" \
            if len(set(map(str, v))) > 1 else f"{v[0]:g} (each joint)"
    return f"{v:g}" if isinstance(v, (int, float)) else str(v)


def group(rows: list[dict], keys: tuple[str, ...], axes: tuple[str, ...]) -> list[dict]:
    """One entry per (values of the swept keys, compensation), the seeds summarised."""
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
        g["stuck"] = sorted({a for r in ok for a in (r.get("stuck") or "").split(";") if a})
        g["resyncs"] = sum(int(r.get("nric_resyncs") or 0) for r in ok)
        g["axes"] = {}
        for a in axes:
            # a stuck axis has no stiffness: its K and slope (of the bristles' deflection) are
            # not figures; its RMS against the ideal is
            moved = [r for r in ok if a not in (r.get("stuck") or "").split(";")]
            errs = [r.get(f"k_error_{a}") for r in moved if r.get(f"k_error_{a}") is not None]
            g["axes"][a] = {"k_err": errs, "slope": [r.get(f"stiffer_slope_{a}") for r in moved],
                            "rms": [r.get(f"rms_vs_ideal_m_{a}") for r in ok], "stuck": len(ok) - len(moved)}
        why = []
        if g["faults"]:
            why.append(f"{len(g['faults'])} of {len(rs)} seeds faulted")
        if g["stuck"]:
            why.append("stuck on " + ", ".join(g["stuck"]))
        if g["resyncs"]:
            why.append(f"NRIC's nominal plant resynced {g['resyncs']} times")
        for a in axes:
            errs = g["axes"][a]["k_err"]
            if g["axes"][a]["stuck"]:
                continue  # said above
            if ok and (len(errs) < len(ok) or any(not abs(e) <= HOLD_TOL for e in errs)):
                worst = max(errs, key=abs) if errs else None
                why.append(f"K_{a} off by {100 * worst:+.0f}%" if worst is not None else f"K_{a} not identified")
        g["holds"] = not why
        g["why"] = "; ".join(why)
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
    m = _mean(xs)
    return "> 100" if m > 100 else "< -100" if m < -100 else f"{m:.2f}"


def _k_cell(v: dict) -> str:
    if v["stuck"] and not v["k_err"]:
        return "stuck"
    return _pct_cell(v["k_err"]) + (f" (stuck in {v['stuck']})" if v["stuck"] else "")


def table(groups: list[dict], keys: tuple[str, ...], axes: tuple[str, ...]) -> list[str]:
    head = [*keys, "compensation"] + [f"K_{a} error [%] mean [range]" for a in axes] + \
        [f"slope ratio {a}" for a in axes] + [f"RMS {a} [mm]" for a in axes] + ["resyncs", "holds"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for g in groups:
        cells = [_value_text(v) for v in g["values"]] + [COMP_NAMES.get(g["compensation"], g["compensation"])]
        cells += [_k_cell(g["axes"][a]) for a in axes]
        cells += [_slope_cell(g["axes"][a]) for a in axes]
        cells += [_num_cell(g["axes"][a]["rms"], 1000.0, 2) for a in axes]
        cells += [str(g["resyncs"]), "yes" if g["holds"] else f"**no**: {g['why']}"]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def holds_summary(groups: list[dict], keys: tuple[str, ...]) -> list[str]:
    """Per compensation: where it holds and where it breaks (generated from the rows)."""
    lines = []
    for comp in dict.fromkeys(g["compensation"] for g in groups):
        gs = [g for g in groups if g["compensation"] == comp]
        fmt = lambda g: ", ".join(f"{k.split('.')[-1]} {_value_text(v)}" for k, v in zip(keys, g["values"])) or "-"  # noqa: E731
        good, bad = [g for g in gs if g["holds"]], [g for g in gs if not g["holds"]]
        name = COMP_NAMES.get(comp, comp)
        if not bad:
            lines.append(f"- {name}: holds at every point ({len(gs)}).")
        elif not good:
            lines.append(f"- {name}: holds at no point ({len(gs)}; e.g. {fmt(bad[0])}: {bad[0]['why']}).")
        else:
            lines.append(f"- {name}: holds at {len(good)} of {len(gs)} points; breaks at "
                         + "; ".join(f"{fmt(g)} ({g['why']})" for g in bad) + ".")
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


def report(out_dir: Path, doc: Path, figs: Path) -> list[str]:
    """docs/ROBUSTNESS.md from the sweeps' rows under ``out_dir``; returns the studies missing."""
    from scenario import load_scenario
    missing = []
    md = ["# Robustness: where NRIC and the baselines hold and where they break", "", COMPARED.strip(), "",
          "Generated by `hil robustness` (hil/robustness.py) from the rows of the sweeps below; "
          "rerun it to regenerate (`--report-only` rewrites this file from the rows already there). "
          f"A point **holds** when every seed finished without a fault and the identified K is within "
          f"{100 * HOLD_TOL:.0f}% of the desired on every axis (the NRIC tolerance of tests/test_paper_claims.py). "
          "K error: least-squares k against the desired K, mean over the seeds and [range]; slope ratio: the "
          "signed stiffer-than-asked ratio of the force-displacement slope (1 = as asked, > 1 stiffer, the "
          "paper's Fig. 3(b) reading); RMS: against the ideal impedance (5); resyncs: NRIC's nominal plant "
          "reset to the measured state (summed over the seeds).", ""]
    tally: dict = {}
    for study in STUDIES:
        path = SWEEP_DIR / f"robustness-{study}.yaml"
        sw = load_sweep(path)
        res = out_dir / f"robustness-{study}" / "results.json"
        header = [l[2:] for l in path.read_text().splitlines() if l.startswith("# ")]
        md += [f"## {study}: {path.name}", "", " ".join(header), ""]
        if not res.exists():
            missing.append(study)
            md += [f"Not run: no {res}.", ""]
            continue
        # matched to the sweep's points by what the study varies (the swept values, seed and
        # compensation), not by the points' hashes: those are of the whole resolved scenario,
        # which a new schema key with its default changes without changing the run
        want = {_point_key(p.values, p.seed, p.compensation, sw.keys) for p in sw.points}
        rows = [r for r in json.loads(res.read_text())
                if _point_key(r, r["seed"], r["compensation"], sw.keys) in want and r["status"] in ("ok", "fault")]
        groups = group(rows, sw.keys, sw.axes)
        for g in groups:
            t = tally.setdefault(g["compensation"], {}).setdefault(study, [0, 0])
            t[0] += g["holds"]
            t[1] += 1
        if len(rows) < len(sw.points):
            missing.append(study)
            md += [f"**Incomplete: {len(rows)} of {len(sw.points)} points have rows.**", ""]
        md += table(groups, sw.keys, sw.axes) + [""] + holds_summary(groups, sw.keys) + [""]
        if study == "gains":
            rate = load_scenario(sw.scenario).run.rate_hz
            md += ["Stability edge against docs/TUNING.md's rule K_P T <= 0.2 (rows: K_P; columns: gamma, "
                   "G = K_a + 1/gamma^2):", ""] + gains_edge(groups, rate) + [""]
        png = out_dir / f"robustness-{study}" / "summary.png"
        if png.exists():
            figs.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(png, figs / f"robustness-{study}.png")
            md += [f"![{study}](results/robustness-{study}.png)", ""]
    # the summary first: per compensation, at how many of each study's points it holds
    head = md.index(next(l for l in md if l.startswith("## ")))
    comps = [c for c in COMP_NAMES if c in tally]
    studies = [st for st in STUDIES if any(st in tally[c] for c in comps)]
    summary = ["## Summary: points where each compensation holds", "",
               "| compensation | " + " | ".join(studies) + " |", "|---|" + "---|" * len(studies)]
    for c in comps:
        summary.append(f"| {COMP_NAMES[c]} | " + " | ".join(
            f"{tally[c][st][0]} of {tally[c][st][1]}" if st in tally[c] else "-" for st in studies) + " |")
    md[head:head] = summary + [""]
    doc.write_text("\n".join(md) + "\n")
    return missing


def robustness(out: str | None = None, *, engine: str = "local", jobs: int | None = None,
               address: str | None = None, report_only: bool = False, docs: str | None = None) -> int:
    """Run the studies (unless ``report_only``) and write ROBUSTNESS.md; 0 when every study
    has all its rows, 1 otherwise (a rerun resumes)."""
    from hil.run import ROOT
    out_dir = Path(out) if out else ROOT / "logs" / "sweeps"
    docs_dir = Path(docs) if docs else ROOT / "docs"
    rc = 0
    if not report_only:
        for study in STUDIES:
            r = sweep(str(SWEEP_DIR / f"robustness-{study}.yaml"), engine=engine, jobs=jobs, address=address,
                      out=str(out_dir / f"robustness-{study}"), logs=False)
            if r == 130:
                return 130
            rc = rc or r
    missing = report(out_dir, docs_dir / "ROBUSTNESS.md", docs_dir / "results")
    print(f"hil: wrote {docs_dir / 'ROBUSTNESS.md'}" + (f"; studies without all their rows: {', '.join(missing)}"
                                                        if missing else ""))
    return 1 if (rc or missing) else 0
