"""The one tuning procedure of NRIC and the DOB (hil/tuning.py: the same budget, the same
selection rule) and the comparison's verdict (hil.reproduce.separation_sentence)."""
from __future__ import annotations

import math

import pytest

from hil.reproduce import separated, separation_sentence
from hil.tuning import ARMS, BEGIN, END, TUNED, check_budget, run_score, select, tuning_markdown, write_block


def _row(value, seed, rms_x, rms_y, status="ok", key="controller.dob.bandwidth_hz"):
    return {key: value, "seed": seed, "status": status, "reason": "duration reached" if status == "ok" else "fault",
            "rms_vs_ideal_m_x": rms_x, "rms_vs_ideal_m_y": rms_y}


def test_the_rule_picks_the_known_optimum():
    """A U-shaped score over the gain (min at 40): chosen 40, not at the grid's edge."""
    rows = [_row(v, s, 1e-3 * (1 + (math.log2(v / 40)) ** 2) * (1 + 0.01 * s), 1e-4 * (1 + abs(math.log2(v / 40))))
            for v in (10.0, 20.0, 40.0, 80.0, 160.0) for s in (1, 2)]
    sel = select(rows, "controller.dob.bandwidth_hz", "xy")
    assert sel["chosen"] == 40.0 and not sel["edge"]
    assert [x["runs"] for x in sel["values"]] == [2] * 5
    best = next(x for x in sel["values"] if x["value"] == 40.0)
    assert best["score"] == pytest.approx(math.sqrt(1e-3 * 1.015 * 1e-4), rel=1e-3)


def test_of_the_values_nearly_as_good_as_the_best_the_smallest_gain_is_chosen():
    """Scores 1.0, 0.55, 0.52, 0.5 (x 1 mm): 0.55 is within 10% of the best, so its gain
    (the second smallest) is chosen, with more delay margin than the best's."""
    rows = [_row(v, 1, 1e-3 * sc, 1e-3 * sc) for v, sc in ((10.0, 1.0), (20.0, 0.55), (40.0, 0.52), (80.0, 0.5))]
    sel = select(rows, "controller.dob.bandwidth_hz", "xy")
    assert sel["chosen"] == 20.0 and not sel["edge"]
    assert select(rows, "controller.dob.bandwidth_hz", "xy", tolerance=0.0)["chosen"] == 80.0


def test_a_faulted_value_is_out_and_an_edge_optimum_is_said():
    rows = [_row(v, s, 1e-3 / v, 1e-4 / v) for v in (10.0, 20.0, 40.0) for s in (1, 2)]
    rows[-1] = _row(40.0, 2, None, None, status="fault")
    sel = select(rows, "controller.dob.bandwidth_hz", "xy")
    assert sel["chosen"] == 20.0 and sel["edge"] is False
    out = next(x for x in sel["values"] if x["value"] == 40.0)
    assert out["score"] is None and out["out"].startswith("1 of 2 runs fault")
    rows[-1] = _row(40.0, 2, 1e-3 / 40, 1e-4 / 40)
    sel = select(rows, "controller.dob.bandwidth_hz", "xy")
    assert sel["chosen"] == 40.0 and sel["edge"] is True


def test_per_joint_gains_are_one_value_each():
    key = TUNED["nric"]
    rows = [_row([k, k, k], 1, 1e-3 * abs(k - 150) + 1e-4, 1e-4, key=key) for k in (50.0, 100.0, 150.0, 200.0)]
    assert select(rows, key, "xy")["chosen"] == [150.0, 150.0, 150.0]
    assert run_score(_row(1.0, 1, 0.0, 1e-4), "xy") is None  # a zero RMS is no figure to rank by


def test_the_shipped_tuning_sweeps_have_the_same_budget():
    for arm in ARMS:
        nric, dob = check_budget(arm)
        assert len(nric.points) == len(dob.points) >= 8
        assert {p.seed for p in nric.points} == {p.seed for p in dob.points}
        from scenario import load_scenario
        assert 0 not in {p.seed for p in nric.points} or load_scenario(arm).run.seed != 0  # not the evaluation's


def test_unequal_budgets_are_refused(tmp_path, monkeypatch):
    import hil.tuning as tuning
    from hil.sweep import sweep_path
    text = sweep_path("tune-planar-friction-dob").read_text().replace("seeds: [1, 2]", "seeds: [1, 2, 3]")
    (tmp_path / "dob.yaml").write_text(text)
    real = tuning.tuning_sweep
    monkeypatch.setattr(tuning, "tuning_sweep",
                        lambda arm, m: str(tmp_path / "dob.yaml") if m == "dob" else real(arm, m))
    with pytest.raises(ValueError, match="expected the same excitation, seeds, duration and number of runs"):
        check_budget("planar-friction")


def test_the_generated_block_replaces_only_its_own_text(tmp_path):
    from hil.sweep import load_sweep
    sw = load_sweep("tune-planar-friction-dob")
    rows = [_row(p.values[TUNED["dob"]], p.seed, 1e-3 / p.values[TUNED["dob"]], 1e-4) for p in sw.points]
    md = tuning_markdown({"planar-friction": {"dob": (sw, select(rows, TUNED["dob"], sw.axes))}})
    assert md.startswith(BEGIN) and md.endswith(END) and "chosen" in md and "the grid's edge" in md
    doc = tmp_path / "T.md"
    doc.write_text(f"# head\n\n{BEGIN}\nold\n{END}\n\ntail\n")
    write_block(doc, md)
    text = doc.read_text()
    assert text.startswith("# head\n\n") and text.endswith("\n\ntail\n") and "old" not in text
    doc.write_text("no markers\n")
    with pytest.raises(ValueError, match="expected the markers"):
        write_block(doc, md)


def test_separated_needs_disjoint_ranges_with_room():
    assert separated([1.0, 1.02], [1.5, 1.6]) == -1
    assert separated([1.5, 1.6], [1.0, 1.02]) == 1
    assert separated([1.0, 1.05], [1.1, 1.2]) == 0  # apart, but within 10% of each other
    assert separated([1.0, 1.3], [1.2, 1.5]) == 0  # overlapping
    with pytest.raises(ValueError, match="expected values of both"):
        separated([], [1.0])


def test_the_comparison_sentence_is_computed_from_the_rows():
    alike = [("planar-friction", "x", [6.4e-4, 6.5e-4], [6.5e-4, 6.6e-4]),
             ("lwa3-sinusoid", "y", [1.25e-3, 1.26e-3], [1.3e-3, 1.31e-3])]
    s = separation_sentence(alike, (0, 1))
    assert s.startswith("This study does not separate NRIC from the tuned DOB")
    assert "planar-friction x (NRIC 0.64..0.65 mm, DOB 0.65..0.66 mm)" in s and "seeds 0, 1" in s
    differ = alike + [("lwa3-sinusoid", "x", [1.75e-3], [7.62e-3]), ("planar-friction", "y", [2.4e-4], [7e-5])]
    s = separation_sentence(differ, (0,))
    assert s.startswith("This study separates NRIC from the tuned DOB on 2 of 4 axes")
    assert "NRIC has the smaller RMS error on lwa3-sinusoid x (NRIC 1.75 mm, DOB 7.62 mm)" in s
    assert "the tuned DOB has the smaller RMS error on planar-friction y" in s
    assert "on planar-friction x (NRIC" in s and "seed 0" in s
    with pytest.raises(ValueError, match="no rows"):
        separation_sentence([], (0,))


def test_the_chosen_values_reach_the_comparisons_runs(tmp_path):
    """hil tune writes what it chose per arm; hil reproduce's comparison reads it back as
    --set strings that the scenario takes."""
    from hil.sweep import load_sweep
    from hil.tuning import tuned_overrides, write_tuned
    from scenario import load_scenario
    res = {}
    for m in TUNED:
        sw = load_sweep(f"tune-planar-friction-{m}")
        rows = [_row(p.values[TUNED[m]], p.seed, 1e-3, 1e-4, key=TUNED[m]) for p in sw.points]
        res[m] = (sw, select(rows, TUNED[m], sw.axes))
    path = tmp_path / "tuned.yaml"
    write_tuned({"planar-friction": res}, path)
    sets = tuned_overrides("planar-friction", path)
    c = load_scenario("planar-friction", sets).controller
    assert list(c.nric.k_p) == res["nric"][1]["chosen"] and c.dob.bandwidth_hz == res["dob"][1]["chosen"]
    with pytest.raises(ValueError, match="expected lwa3-sinusoid with the keys"):
        tuned_overrides("lwa3-sinusoid", path)
    with pytest.raises(FileNotFoundError, match="run hil tune first"):
        tuned_overrides("planar-friction", tmp_path / "none.yaml")
