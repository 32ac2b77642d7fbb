"""``hil inspect LOG.mcap [...] [--json]``: the analysis of :mod:`hil.analysis` as text or JSON
(``--json``: a list with one object per run, also for one; booleans and numbers as JSON
booleans and numbers). The split parts of one run (``--split-size``/``--split-duration``)
are analysed as one run."""
from __future__ import annotations

import json
from pathlib import Path

from hil.analysis import SMOOTH_S, analyze, compensation_label
from logformat.reader import read_logs


def format_text(r: dict) -> str:
    lines = [f"{r['file']}" + (f" .. {Path(r['files'][-1]).name} ({len(r['files'])} split files, one run)"
                               if "files" in r else "")
             + f": {r['cycles']} cycles, {r['duration_s']} s" + ("" if r["complete"] else "  [incomplete]")]
    if r.get("note"):
        lines.append(f"  note: {r['note']}")
    lines.append("  topics:")
    for t, v in r["topics"].items():
        lines.append(f"    {t:18s} {v['count']:7d} msgs  {v['rate_hz'] or 0:9.2f} Hz")
    if "timing_us" in r:
        t = r["timing_us"]
        w = t.get("wake_late", {})
        lines.append(f"  loop: wake late p50 {w.get('p50', 0):.1f} us p99 {w.get('p99', 0):.1f} us max {w.get('max', 0):.1f} us; "
                     f"{t['deadline_missed_cycles']} cycles after missed deadlines; "
                     f"rx p99 {t.get('rx', {}).get('p99', 0):.0f} us; compute p99 {t.get('compute', {}).get('p99', 0):.0f} us"
                     + (f"; {t['stale_node_uses']} stale node uses, {t['late_frames']} late frames"
                        if "stale_node_uses" in t else ""))
    if "nric_resyncs" in r:
        lines.append(f"  NRIC resyncs (nominal state reset to the measured one): {r['nric_resyncs']}")
    if "bus_load" in r:
        if "text" in r["bus_load"]:
            lines.append(f"  {r['bus_load']['text']}")
        if "measured" in r["bus_load"]:
            lines.append(f"  {r['bus_load']['measured']['text']}")
    if "tpdo_anomalies" in r:
        lines.append(f"  {r['tpdo_anomalies']['text']}")
    imp = r.get("impedance")
    if imp and "axes" in imp:
        lines.append(f"  impedance ({compensation_label(imp['nric'])}), identified over {imp['window_s'][0]}-{imp['window_s'][1]} s"
                     f" (signals smoothed over {imp.get('smooth_s', 0):g} s):")
        for a, v in imp["axes"].items():
            fq = v.get("frequency") or {}
            if v.get("stuck"):
                s = f"    {a}: {v['note']} (desired k {v['k_desired']:g}, d {v['d_desired']:g})"
                if "rms_error_vs_ideal_m" in v:
                    s += f"  RMS vs ideal {1000 * v['rms_error_vs_ideal_m']:.2f} mm"
                lines.append(s)
                continue
            if fq.get("verdict") == "not an impedance":  # no number: it is no stiffness
                s = (f"    {a}: not an impedance: {fq['why']} (desired k {v['k_desired']:g}, d {v['d_desired']:g}; "
                     f"the time-domain least squares, R^2 {v.get('r2', float('nan')):.3f}, is not a stiffness here)")
                if "rms_error_vs_ideal_m" in v:
                    s += f"  RMS vs ideal {1000 * v['rms_error_vs_ideal_m']:.2f} mm"
                lines.append(s)
                continue
            s = (f"    {a}: k {v['k']:9.2f} N/m (desired {v['k_desired']:g}"
                 + (f", {100 * v['k_error']:+.1f}%" if v["k_error"] is not None else "") + ")"
                 + f"  d {v['d']:8.2f} N s/m (desired {v['d_desired']:g})  m {v['m']:.3f} kg")
            if "rms_error_vs_ideal_m" in v:
                s += f"  RMS vs ideal {1000 * v['rms_error_vs_ideal_m']:.2f} mm"
            if "k_lambda" in v:
                s += f"  [with Lambda(q): k {v['k_lambda']:.1f}, d {v['d_lambda']:.1f}]"
            if "k_from_truth" in v:
                s += f"  [truth force: k {v['k_from_truth']:.1f}]"
            if "r2" in v:
                s += f"  R^2 {v['r2']:.3f}"
            if v.get("stiffer_slope") is not None:
                s += f"  stiffer than asked (slope) {v['stiffer_slope']:.2f}x"
            sp = v.get("spread") or {}
            if sp.get("k"):
                s += f"  [over {', '.join(f'{w:g}' for w in sp['windows_s'])} s windows: k {sp['k'][0]:.1f}..{sp['k'][1]:.1f}"
                s += (f", slope {sp['stiffer_slope'][0]:.2f}..{sp['stiffer_slope'][1]:.2f}x]" if sp.get("stiffer_slope")
                      else "]")
            lines.append(s)
            if fq:
                lines.append(f"       {frequency_text(fq)}")
    elif imp:
        lines.append(f"  impedance: {imp.get('note')}")
    contact = r.get("contact")
    if contact:
        lines.append(contact_text(contact))
    return "\n".join(lines)


def contact_text(contact: dict) -> str:
    """hil.analysis.contact_figures in lines: per wall axis the contact force against the
    prediction, its chatter and losses."""
    if "note" in contact:
        return f"  contact: {contact['note']}"
    lines = ["  contact (the wall's force from /sim/truth, per control period):"]
    for a, v in contact["axes"].items():
        if "note" in v and v.get("mean_n") is None and "predicted_n" not in v:
            lines.append(f"    {a}: {v['note']}")
            continue
        head = (f"    {a}: wall {v['k_wall']:g} N/m, {v['push_n']:g} N pushed toward it {1000 * v['distance_m']:.1f} mm "
                f"from p_D: predicted at rest {v['predicted_n']:.2f} N")
        if v.get("first_contact_s") is None:
            lines.append(head + "; no contact")
        elif v.get("mean_n") is None:
            lines.append(head + f"; first contact at {v['first_contact_s']:g} s, {v.get('note', '')}")
        else:
            err = f" ({100 * v['error']:+.1f}%)" if v.get("error") is not None else ""
            lines.append(head + f"; over {v['window_s'][0]:g}-{v['window_s'][1]:g} s mean {v['mean_n']:.2f} N{err}, "
                         f"RMS {v['rms_n']:.2f} N, peak {v['peak_n']:.2f} N, {v['losses']} contact losses after the "
                         f"first at {v['first_contact_s']:g} s")
    return "\n".join(lines)


def frequency_text(fq: dict) -> str:
    """One axis' Z(jw) (hil.frequency.axis_impedance) in a line: the fit with its 95%
    intervals and the coherence at each line, or the verdict and why."""
    if fq.get("verdict") != "impedance":
        return f"Z(jw): {fq['verdict']}: {fq['why']}"
    ci = lambda lo_hi: f"[{lo_hi[0]:.1f}, {lo_hi[1]:.1f}]"  # noqa: E731
    coh = ", ".join(f"{r['f_hz']:g} Hz {r['coherence']:.3f}" if r["coherence"] is not None
                    else f"{r['f_hz']:g} Hz -" for r in fq["lines"])
    judged = sum(r["judged"] for r in fq["lines"])
    m = ("m not separable from one line" if fq["m"] is None else
         f"m {fq['m']:.2f} kg (given: the model's Lambda, one line judged)" if fq["m_given"]
         else f"m {fq['m']:.2f} {ci(fq['m_ci'])} kg")
    k = "k not separable from one line" if fq["k"] is None else f"k {fq['k']:.1f} {ci(fq['k_ci'])} N/m"
    return (f"Z(jw) = F/X [N/m] at the excitation's lines: {k}, d {fq['d']:.1f} {ci(fq['d_ci'])} N s/m, {m} "
            f"(95% intervals; coherence {coh}; {judged} of {len(fq['lines'])} lines with >= {fq['min_segments']} "
            f"periods; line fractions {fq['line_fraction']['displacement']:.3f} / {fq['line_fraction']['force']:.3f})")


def inspect_files(paths: list[str], as_json: bool, smooth_s: float = SMOOTH_S) -> tuple[str, int]:
    return inspect_logs(read_logs(paths), as_json, smooth_s)


def inspect_logs(logs: list, as_json: bool, smooth_s: float = SMOOTH_S) -> tuple[str, int]:
    """:func:`inspect_files` on logs already read (``hil inspect --plot`` reads them once)."""
    results = []
    for log in logs:
        r = analyze(log, smooth_s)
        if len(log.files) > 1:
            r["files"] = [str(f) for f in log.files]
        results.append(r)
    if as_json:
        return json.dumps(results, indent=None), 0  # one shape: a list, also for one file
    return "\n".join(format_text(r) for r in results), 0
