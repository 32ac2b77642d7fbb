"""The robustness study's sweep files (hil/config/scenarios/sweeps/robustness-*.yaml,
docs/ROBUSTNESS.md) name keys the scenario has, with values of the right shape, and only
compensations that exist: checked here so that they do not rot before ``hil sweep`` runs
them (which validates every point like ``--set``)."""
from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from controller.baselines import COMPENSATIONS
from hil.config import load_scenario

SWEEPS = sorted((Path(__file__).resolve().parents[1] / "hil/config/scenarios/sweeps").glob("robustness-*.yaml"))


def test_the_study_has_its_files():
    assert {p.stem for p in SWEEPS} >= {"robustness-model", "robustness-gains", "robustness-dob", "robustness-rate",
                                       "robustness-friction", "robustness-delay"}


@pytest.mark.parametrize("path", SWEEPS, ids=lambda p: p.stem)
def test_sweep_keys_exist_in_the_scenario(path):
    doc = yaml.safe_load(path.read_text())
    assert set(doc) <= {"scenario", "duration_s", "grid", "random", "seeds", "compensation"}, set(doc)
    scen = load_scenario(doc["scenario"])
    for key, values in doc["grid"].items():
        obj = scen
        for part in key.split("."):
            assert hasattr(obj, part), f"{path.name}: grid key {key}: {type(obj).__name__} has no {part!r}"
            obj = getattr(obj, part)
        for v in values:
            if isinstance(obj, tuple):
                assert isinstance(v, list) and len(v) == len(obj), f"{path.name}: {key}={v}: expected {len(obj)} values"
            else:
                assert isinstance(v, (int, float)) and not isinstance(v, bool), f"{path.name}: {key}={v!r}"
    assert len(doc["seeds"]) >= 3
    assert set(doc["compensation"]) <= set(COMPENSATIONS)
