"""The robustness study's sweep files (scenario/scenarios/sweeps/robustness-*.yaml,
docs/ROBUSTNESS.md) name keys the scenario has, with values of the right shape, and only
compensations that exist: checked here so that they do not rot before ``hil sweep`` runs
them (which validates every point like ``--set``)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from controller.baselines import COMPENSATIONS
from scenario import load_scenario

SWEEPS = sorted((Path(__file__).resolve().parents[1] / "scenario/scenarios/sweeps").glob("robustness-*.yaml"))


def test_the_study_has_its_files():
    assert {p.stem for p in SWEEPS} >= {"robustness-model", "robustness-gains", "robustness-dob", "robustness-rate",
                                       "robustness-friction", "robustness-delay"}


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: p.stem)
def test_sweep_keys_exist_in_the_scenario(path):
    doc = yaml.safe_load(path.read_text())
    assert set(doc) <= {"scenario", "duration_s", "tuned", "grid", "random", "seeds", "compensation"}, set(doc)
    if "tuned" in doc:  # the tuned arm is the scenario's own or the one its gains come from
        assert doc["tuned"] in ("planar-friction", "lwa3-sinusoid") and doc["tuned"].split("-")[0] == \
            doc["scenario"].split("-")[0], f"{path.name}: tuned {doc['tuned']} for scenario {doc['scenario']}"
    scen = load_scenario(doc["scenario"])
    for key, values in doc["grid"].items():
        obj = scen
        for part in key.split("."):
            if isinstance(obj, tuple) and part.isdigit():  # a list's entry (world.forces.3.stiffness)
                assert int(part) < len(obj), f"{path.name}: grid key {key}: {part} is past the list's {len(obj)} entries"
                obj = obj[int(part)]
                continue
            assert hasattr(obj, part), f"{path.name}: grid key {key}: {type(obj).__name__} has no {part!r}"
            obj = getattr(obj, part)
        for v in values:
            if isinstance(obj, tuple):
                assert isinstance(v, list) and len(v) == len(obj), f"{path.name}: {key}={v}: expected {len(obj)} values"
            elif dataclasses.is_dataclass(obj):  # a section swept whole (bus.loss): a mapping of its own numbers
                assert isinstance(v, dict) and v and all(
                    hasattr(obj, k) and isinstance(x, (int, float)) and not isinstance(x, bool) for k, x in v.items()), \
                    f"{path.name}: {key}={v!r}: expected a mapping of {type(obj).__name__}'s keys to numbers"
            else:
                assert isinstance(v, (int, float)) and not isinstance(v, bool), f"{path.name}: {key}={v!r}"
    assert len(doc["seeds"]) >= 3
    assert set(doc["compensation"]) <= set(COMPENSATIONS)


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: p.stem)
def test_the_header_says_how_many_runs_the_sweep_has(path):
    """Each sweep's header comment (what it varies and why, the document's text) gives its
    run count as "= N runs": N must be the points the sweep expands to."""
    import re

    from hil.sweep import load_sweep
    header = " ".join(line.lstrip("# ") for line in path.read_text().splitlines() if line.startswith("#"))
    said = re.findall(r"= (\d+) runs", header)
    assert len(said) == 1, f"{path.name}: expected one '= N runs' in the header comment, got {said}"
    assert int(said[0]) == len(load_sweep(path).points), f"{path.name}: the header says {said[0]} runs"


# --------------------------------------------------------------------------- hil robustness's judgement

def _rows(study: str, fill) -> list[dict]:
    """Rows with the real columns of the study's sweep, one per point, ``fill(point, row)``
    setting the figures (what a finished run's row holds)."""
    from hil.robustness import SWEEP_DIR
    from hil.sweep import columns, load_sweep
    sw = load_sweep(SWEEP_DIR / f"robustness-{study}.yaml")
    rows = []
    for p in sw.points:
        r = {c: None for c in columns(sw)}
        r.update(index=p.index, point=p.id, seed=p.seed, compensation=p.compensation, status="ok", reason="done",
                 stuck="", nric_resyncs=0, **p.values)
        for a in sw.axes:
            r.update({f"k_error_{a}": 0.01, f"stiffer_slope_{a}": 1.0, f"rms_vs_ideal_m_{a}": 1e-3})
        fill(p, r)
        rows.append(r)
    return rows


def test_a_point_holds_only_when_every_seed_is_within_tolerance():
    from hil.robustness import HOLD_TOL, group

    def fill(p, r):
        scale = p.values["plant.friction_scale"]
        if p.compensation == "none":
            r["k_error_y"] = -0.7  # impedance control alone: far too stiff a slope, K off
        if p.compensation == "dob" and scale == 3.0 and p.seed == 1:
            r.update(status="fault", reason="fault: joint 2 velocity limit")
        if p.compensation == "friction_ff" and scale == 2.0:
            r["k_error_x"] = (HOLD_TOL + 0.01) if p.seed == 2 else 0.0  # one seed just outside
        if p.compensation == "nric" and scale == 0.5:
            r["stuck"] = "x"
    rows = _rows("friction", fill)
    g = {(x["values"][0], x["compensation"]): x for x in group(rows, ("plant.friction_scale",), ("x", "y"))}
    assert g[(1.0, "nric")]["holds"] and g[(3.0, "friction_ff")]["holds"]
    assert not g[(1.0, "none")]["holds"] and "K_y off by -70%" in g[(1.0, "none")]["why"]
    assert not g[(3.0, "dob")]["holds"] and g[(3.0, "dob")]["why"] == "1 of 3 seeds faulted"
    assert not g[(2.0, "friction_ff")]["holds"] and "K_x off by +11%" in g[(2.0, "friction_ff")]["why"]
    assert not g[(0.5, "nric")]["holds"] and "stuck on x" in g[(0.5, "nric")]["why"]
    from hil.robustness import _k_cell, _slope_cell
    stuck_x = g[(0.5, "nric")]["axes"]["x"]
    assert stuck_x["stuck"] == 3 and _k_cell(stuck_x) == "stuck" and _slope_cell(stuck_x) == "stuck"
    assert _slope_cell({"stuck": 0, "slope": [250.0, 300.0]}) == "> 100"  # a ratio of ~0 slopes: a bound


def test_a_zero_stiffness_axis_is_judged_as_a_damper():
    """K = 0 asked on x (lwa3-hand-zero): |K_x| within ZERO_K_TOL_N_M, D_x within tolerance
    and the coherence at the lines hold it, whatever the slope ratio (a damper's e is in
    quadrature with f) and a verdict "not an impedance" from the variance fraction alone
    (a damper drifts with any force offset); a low coherence, a K or a D off still fail it,
    and on y (K = 1000 asked) the slope ratio and the verdict are judged as everywhere."""
    from hil.frequency import COHERENCE_MIN
    from hil.robustness import ZERO_K_TOL_N_M, group

    def fill(p, r):
        k_h = p.values["world.forces.0.stiffness"]
        r.update(k_error_x=None, k_x=-2.0, d_error_x=0.03, stiffer_slope_x=0.8, z_verdict_x="not an impedance",
                 z_coherence_x=0.99, z_verdict_y="impedance", z_coherence_y=0.99)
        if p.compensation == "dob" and k_h == 150.0:
            r["d_error_x"] = -0.2  # D off
        if p.compensation == "dob" and k_h == 400.0:
            r["z_coherence_x"] = COHERENCE_MIN - 0.1  # not coherent at the lines
        if p.compensation == "dob" and k_h == 1000.0:
            r["k_x"] = ZERO_K_TOL_N_M + 1.0  # a stiffness left where none was asked
        if p.compensation == "nric" and k_h == 1000.0:
            r.update(stiffer_slope_y=0.8, z_verdict_y="not an impedance")  # judged on y
        if k_h == 3000.0 and p.seed == 1:  # seed by seed: one incoherent seed, one whose coherence is unknown
            r["z_coherence_x"] = COHERENCE_MIN - 0.1 if p.compensation == "nric" else None
    rows = _rows("lwa3-hand-zero", fill)
    keys = ("controller.impedance.stiffness", "world.forces.0.stiffness")
    g = {(x["values"][1], x["compensation"]): x for x in group(rows, keys, ("x", "y", "z"))}
    assert g[(150.0, "nric")]["holds"] and g[(400.0, "nric")]["holds"], g[(150.0, "nric")]["why"]
    assert not g[(150.0, "dob")]["holds"] and g[(150.0, "dob")]["why"] == "D_x off by -20%"
    assert not g[(400.0, "dob")]["holds"] and "Z(jw) x not an impedance on 3 of 3 seeds; lowest coherence" \
        in g[(400.0, "dob")]["why"]
    assert not g[(1000.0, "dob")]["holds"] and g[(1000.0, "dob")]["why"] == f"K_x {ZERO_K_TOL_N_M + 1:+.1f} N/m with 0 asked"
    why = g[(1000.0, "nric")]["why"]
    assert not g[(1000.0, "nric")]["holds"] and "Z(jw) y not an impedance" in why and "slope ratio y 0.80" in why
    assert "slope ratio x" not in why and "Z(jw) x" not in why
    for comp in ("nric", "dob"):
        assert not g[(3000.0, comp)]["holds"] and "Z(jw) x not an impedance on 1 of 3 seeds" in g[(3000.0, comp)]["why"]
    from hil.robustness import _z_cell
    assert _z_cell(g[(150.0, "nric")]["axes"]["x"]) == "damper, coherence >= 0.990"
    assert _z_cell(g[(400.0, "dob")]["axes"]["x"]) == "not an impedance 3/3"


def test_gains_edge_names_the_unstable_points(tmp_path):
    from hil.robustness import gains_edge, group

    def fill(p, r):
        kp, gam = p.values["controller.nric.k_p"][0], p.values["controller.nric.gamma"]
        if kp >= 300:
            r["nric_resyncs"] = 2
        if kp == 500 and gam == 0.1:
            r.update(status="fault", reason="fault: torque rate limit")
    rows = _rows("gains", fill)
    lines = gains_edge(group(rows, ("controller.nric.k_p", "controller.nric.gamma"), ("x", "y")), 1000.0)
    text = "\n".join(lines)
    cols = [c.strip() for c in next(l for l in lines if l.startswith("| K_P")).split("|")[1:-1]]
    row500 = [c.strip() for c in next(l for l in lines if l.startswith("| 500 (0.50)")).split("|")[1:-1]]
    assert row500[cols.index("gamma 0.1")] == "fault (3/3)", text
    assert "| 300 (0.30) | resyncs 6 |" in text, text
    assert "| 100 (0.10) | stable, K err <= 1.0% |" in text, text
    assert "gamma 0.1: stable up to K_P T = 0.20, not at 0.30" in text, text
    assert "gamma 0.3: stable up to K_P T = 0.20, not at 0.30" in text, text
    g = {(x["values"][0][0], x["values"][1]): x for x in
         group(rows, ("controller.nric.k_p", "controller.nric.gamma"), ("x", "y"))}
    assert not g[(300.0, 0.15)]["holds"] and "resynced 6 times" in g[(300.0, 0.15)]["why"]  # the same rule
    assert gains_edge([], 1000.0)[-1] == "Measured edge: no rows."


def test_report_says_which_studies_have_no_rows(tmp_path):
    import json
    from hil.robustness import STUDIES, report
    d = tmp_path / "sweeps" / "robustness-friction"
    d.mkdir(parents=True)
    (d / "results.json").write_text(json.dumps(_rows("friction", lambda p, r: None)[:5]))
    missing = report(tmp_path / "sweeps", tmp_path / "ROBUSTNESS.md", tmp_path / "results")
    assert set(missing) == set(STUDIES)  # friction incomplete, the rest not run
    doc = (tmp_path / "ROBUSTNESS.md").read_text()
    assert "**Incomplete: 5 of 48 points have rows.**" in doc
    assert "Not run: no" in doc and "robustness-model/results.json" in doc
