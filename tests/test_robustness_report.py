"""docs/ROBUSTNESS.md is generated from the committed rows (docs/robustness/*.csv) alone and
byte for byte; the rows files read back as they were written; the holds rule on synthetic
rows; the excitation's phase draws (world.phase_spread). Nothing here runs the study."""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from hil.robustness import (HOLD_TOL, ROWS_DIR, STUDIES, SWEEP_DIR, _start_commit, group, read_rows, report_text,
                            rows_text)
from hil.sweep import load_sweep

ROOT = Path(__file__).resolve().parents[1]
COMMITTED = sorted((ROOT / ROWS_DIR).glob("robustness-*.csv"))


def test_the_document_is_the_committed_rows_regenerated_byte_for_byte():
    text, _ = report_text(ROOT / ROWS_DIR)
    assert (ROOT / "docs/ROBUSTNESS.md").read_text() == text, \
        "docs/ROBUSTNESS.md is not what the committed rows give: run `hil robustness --report-only`"


def test_an_edited_figure_is_not_what_the_rows_give(tmp_path):
    """The check above fails on a figure typed into the document or edited in a rows file."""
    assert COMMITTED, f"no committed rows in {ROWS_DIR}"
    rows_dir = tmp_path / "robustness"
    shutil.copytree(ROOT / ROWS_DIR, rows_dir)
    text, _ = report_text(rows_dir)
    line = next(ln for ln in text.splitlines() if ln.startswith("| ") and any(c.isdigit() for c in ln[2:]))
    i = next(i for i, c in enumerate(line) if c.isdigit() and i > 2)
    typed = text.replace(line, line[:i] + str((int(line[i]) + 1) % 10) + line[i + 1:], 1)
    assert typed != text
    f = rows_dir / COMMITTED[0].name
    lines = f.read_text().splitlines(keepends=True)
    row = lines[-1].split(",")
    j = next(j for j, c in enumerate(row) if c.replace(".", "").replace("-", "").isdigit() and "." in c)
    row[j] = str(float(row[j]) + 1.0)
    f.write_text("".join(lines[:-1]) + ",".join(row))
    assert report_text(rows_dir)[0] != text


@pytest.mark.parametrize("path", COMMITTED, ids=lambda p: p.stem)
def test_committed_rows_read_back_as_written_and_name_their_commit(path):
    sw = load_sweep(SWEEP_DIR / f"{path.stem}.yaml")
    rows, prov = read_rows(path, sw)
    assert len(prov["commit"].split()[0]) == 40 and " with uncommitted changes" not in prov["commit"], prov
    assert rows_text(sw, rows, prov) == path.read_text()


def test_a_rows_file_of_another_shape_is_refused_with_where(tmp_path):
    sw = load_sweep(SWEEP_DIR / "robustness-dob.yaml")
    f = tmp_path / "robustness-dob.csv"
    f.write_text("# commit: abc\nindex,seed\n")
    with pytest.raises(ValueError, match=r"robustness-dob.csv:2: expected the header line '# sweep: \.\.\.'"):
        read_rows(f, sw)
    prov = {"commit": "a" * 40, "sweep": "s", "sweep_sha256": "0", "scenario": "c", "scenario_sha256": "0"}
    good = rows_text(sw, [], prov)
    f.write_text(good.replace("z_coherence_y", "coherence_y"))
    with pytest.raises(ValueError, match=r"robustness-dob.csv:6: expected the columns index,seed"):
        read_rows(f, sw)
    f.write_text(good + "0,0,dob,5.0,1.0,ok,done,,zero" + "," * 12 + "\n")  # keys: bandwidth_hz, phase_spread
    with pytest.raises(ValueError, match=r"robustness-dob.csv:7: column nric_resyncs: expected a number, got 'zero'"):
        read_rows(f, sw)


def test_every_study_has_its_sweep_file():
    assert {p.stem for p in SWEEP_DIR.glob("robustness-*.yaml")} == {f"robustness-{s}" for s in STUDIES}


# --------------------------------------------------------------------------- the holds rule

def _row(index, seed, comp="nric", **over):
    r = {"index": index, "seed": seed, "compensation": comp, "plant.delay_cycles": 1, "status": "ok",
         "reason": "done", "stuck": "", "nric_resyncs": 0}
    for a in "xy":
        r.update({f"k_error_{a}": 0.02, f"d_error_{a}": -0.03, f"stiffer_slope_{a}": 1.01,
                  f"rms_vs_ideal_m_{a}": 1e-3, f"z_verdict_{a}": "impedance", f"z_coherence_{a}": 0.99})
    r.update(over)
    return r


def _judge(*rows):
    (g,) = group(list(rows), ("plant.delay_cycles",), ("x", "y"))
    return g


def test_holds_needs_the_impedance_verdict_k_d_and_the_slope():
    assert _judge(_row(0, 0), _row(1, 1))["holds"]
    g = _judge(_row(0, 0), _row(1, 1, z_verdict_x="not an impedance", z_coherence_x=0.62))
    assert not g["holds"] and g["judged"] and g["why"] == "Z(jw) x not an impedance on 1 of 2 seeds; lowest coherence 0.62"
    g = _judge(_row(0, 0, d_error_y=-(HOLD_TOL + 0.05)), _row(1, 1))
    assert not g["holds"] and g["why"] == "D_y off by -15%"
    g = _judge(_row(0, 0, stiffer_slope_x=3.08), _row(1, 1, stiffer_slope_x=1.5))
    assert not g["holds"] and g["why"] == "slope ratio x 3.08"
    g = _judge(_row(0, 0, stiffer_slope_y=250.0), _row(1, 1))
    assert g["why"] == "slope ratio y > 100"
    # a K within tolerance does not save a stick-slipping axis (the review's +7.8% case)
    g = _judge(_row(0, 0, k_error_x=0.078, stiffer_slope_x=3.08, z_verdict_x="not an impedance", z_coherence_x=0.5))
    assert not g["holds"] and "Z(jw) x not an impedance" in g["why"] and "slope ratio x 3.08" in g["why"]
    assert "K_x" not in g["why"]


def test_an_undetermined_verdict_alone_is_not_judged_and_a_break_is_still_a_break():
    g = _judge(_row(0, 0, z_verdict_x="undetermined", z_coherence_x=None), _row(1, 1, z_verdict_x="undetermined"))
    assert not g["holds"] and not g["judged"] and g["why"] == "Z(jw) x undetermined on 2 of 2 seeds"
    g = _judge(_row(0, 0, z_verdict_x="undetermined", k_error_y=-0.7), _row(1, 1))
    assert not g["holds"] and g["judged"] and g["why"] == "K_y off by -70%; Z(jw) x undetermined on 1 of 2 seeds"


def test_a_figure_the_row_lacks_is_not_judged_but_a_missing_k_is_said():
    assert _judge(_row(0, 0, d_error_x=None, d_error_y=None))["holds"]  # D = 0 asked: no relative error
    g = _judge(_row(0, 0, k_error_x=None))
    assert not g["holds"] and g["why"] == "K_x not identified"


def test_the_document_says_the_rule_with_the_code_s_figures(tmp_path):
    from controller.nric import ImpedanceController
    import inspect

    from hil.frequency import COHERENCE_MIN
    text, missing = report_text(tmp_path)  # no rows at all
    rad = inspect.signature(ImpedanceController.__init__).parameters["resync_rad"].default
    assert f"exceeds {rad:g} rad on any joint" in text and f"coherence >= {COHERENCE_MIN:g}" in text
    assert set(missing) == set(STUDIES) and "No study has committed rows." in text


def test_a_study_directory_of_another_commit_is_refused(tmp_path, monkeypatch):
    import hil.robustness as rb
    monkeypatch.setattr(rb, "head_commit", lambda: "b" * 40)
    d = tmp_path / "robustness-dob"
    assert _start_commit(d) == "b" * 40 and (d / "commit").read_text() == "b" * 40 + "\n"
    assert _start_commit(d) == "b" * 40  # the same commit resumes
    monkeypatch.setattr(rb, "head_commit", lambda: "c" * 40)
    with pytest.raises(RuntimeError, match="were made at commit b+, this checkout is c+"):
        _start_commit(d)
    monkeypatch.setattr(rb, "head_commit", lambda: "c" * 40 + " with uncommitted changes")
    with pytest.raises(RuntimeError, match="uncommitted changes"):
        _start_commit(tmp_path / "other")


# --------------------------------------------------------------------------- the excitation's phases

def test_phase_spread_draws_phases_per_seed_deterministically():
    from scenario import load_scenario
    from sim_target.world import World, phases
    s = load_scenario("lwa3-sinusoid")
    given = phases(s.world, 0)
    assert given == [(0.0, 0.0)] * 3  # spread 0: the phases as given, whatever the seed
    assert phases(s.world, 5) == given
    w = dataclasses.replace(s.world, phase_spread=1.0)
    a, b = phases(w, 0), phases(w, 1)
    assert a == phases(w, 0) and a != b
    assert all(0.0 <= ph < 2 * np.pi for p in a for ph in p)
    half = phases(dataclasses.replace(s.world, phase_spread=0.5), 0)
    assert np.allclose(np.array(half), 0.5 * np.array(a))
    # the force follows the drawn phases: at the profiles' start the sines read sin(phase)
    world = World(w, np.zeros(3), 0.5, seed=1)
    t = 0.5 + 1.0  # past the 0.5 s ramp
    f = world.force(t, np.zeros(3), np.zeros(3))
    y = s.world.forces[1]
    expect = sum(A * np.sin(2 * np.pi * fr * 1.0 + ph) for A, fr, ph in zip(y.amplitude, y.frequency, b[1]))
    assert f[1] == pytest.approx(expect)


def test_phase_spread_out_of_range_is_refused():
    from scenario import ConfigError, load_scenario
    with pytest.raises(ConfigError, match="phase_spread"):
        load_scenario("lwa3-sinusoid", ["world.phase_spread=1.5"])


# --------------------------------------------------------------------------- K = 0 asked (lwa3-hand-zero)

def test_a_zero_stiffness_axis_is_judged_on_the_identified_k_itself():
    from hil.robustness import ZERO_K_TOL_N_M, _k_cell
    zero = dict(k_error_x=None, k_x=0.4 * ZERO_K_TOL_N_M)  # K_x = 0 asked: no relative error, K itself
    g = _judge(_row(0, 0, **zero), _row(1, 1, **zero))
    assert g["holds"], g["why"]
    assert _k_cell(g["axes"]["x"]) == f"K {0.4 * ZERO_K_TOL_N_M:+.1f} [{0.4 * ZERO_K_TOL_N_M:+.1f}, " \
                                      f"{0.4 * ZERO_K_TOL_N_M:+.1f}] N/m, 0 asked"
    g = _judge(_row(0, 0, **zero), _row(1, 1, k_error_x=None, k_x=-(ZERO_K_TOL_N_M + 1.5)))
    assert not g["holds"] and g["why"] == f"K_x {-(ZERO_K_TOL_N_M + 1.5):+.1f} N/m with 0 asked"
    g = _judge(_row(0, 0, **zero), _row(1, 1, k_error_x=None))  # neither an error nor a K: not identified
    assert not g["holds"] and g["why"] == "K_x not identified"


def test_the_zero_stiffness_sweep_commits_k_and_the_others_do_not(tmp_path):
    from hil.robustness import row_columns, zero_k_axes
    sw = load_sweep(SWEEP_DIR / "robustness-lwa3-hand-zero.yaml")
    assert zero_k_axes(sw) == ["x"] and row_columns(sw)[-1] == "k_x"
    hand = load_sweep(SWEEP_DIR / "robustness-lwa3-hand.yaml")
    assert zero_k_axes(hand) == [] and not any(c.startswith("k_x") and c != "k_error_x" for c in row_columns(hand))
    rows = []
    for p in sw.points[:4]:
        r = {c: None for c in row_columns(sw)}
        r.update(index=p.index, seed=p.seed, compensation=p.compensation, status="ok", reason="done", stuck="",
                 nric_resyncs=0, **p.values, k_x=1.25 + p.index, k_error_y=0.01, z_verdict_x="impedance")
        rows.append(r)
    prov = {"commit": "a" * 40, "sweep": "s", "sweep_sha256": "0", "scenario": "c", "scenario_sha256": "0"}
    f = tmp_path / "robustness-lwa3-hand-zero.csv"
    f.write_text(rows_text(sw, rows, prov))
    back, _ = read_rows(f, sw)
    assert [r["k_x"] for r in back] == [1.25, 2.25, 3.25, 4.25] and back[0]["k_error_x"] is None
