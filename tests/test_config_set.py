"""``--set KEY=VALUE``: a scenario key overridden by its dotted path, validated exactly like
the file (the same value written into the file gives the same scenario or the same
error), errors naming the override, the key and what was expected; ``--compensation``."""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from scenario import ConfigError, Override, load_scenario, scenario_names, scenario_yaml, split_key
from scenario import SCENARIO_DIR
from logformat.reader import read_log
from helpers import set_refusal

ROOT = Path(__file__).resolve().parent.parent


def _same(a, b) -> bool:
    return dataclasses.replace(a, source="") == dataclasses.replace(b, source="")


def _edited_file(tmp_path: Path, edit) -> Path:
    """planar-friction.yaml with one key changed by hand (the reference for --set)."""
    # through JSON: the file's anchors load as one shared dict, which an edit must not change thrice
    data = json.loads(json.dumps(yaml.safe_load((SCENARIO_DIR / "planar-friction.yaml").read_text())))
    edit(data)
    p = tmp_path / "edited.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def test_split_key_forms():
    assert split_key("plant.friction.0.coulomb") == ["plant", "friction", 0, "coulomb"]
    assert split_key("plant.friction[0].coulomb") == ["plant", "friction", 0, "coulomb"]
    for bad in ("", "a..b", "0.plant", "plant.fric-tion", "plant."):
        with pytest.raises(ValueError):
            split_key(bad)


@pytest.mark.parametrize("text, edit", [
    ("controller.nric.gamma=0.2", lambda d: d["controller"]["nric"].__setitem__("gamma", 0.2)),
    ("plant.mass_scale=1.2", lambda d: d["plant"].__setitem__("mass_scale", 1.2)),
    ("plant.friction.1.coulomb=0.01", lambda d: d["plant"]["friction"][1].__setitem__("coulomb", 0.01)),
    ("plant.friction[2].stiction=0.05", lambda d: d["plant"]["friction"][2].__setitem__("stiction", 0.05)),
    ("controller.impedance.stiffness=[60, 900]", lambda d: d["controller"]["impedance"].__setitem__("stiffness", [60, 900])),
    ("controller.impedance.stiffness.1=800", lambda d: d["controller"]["impedance"]["stiffness"].__setitem__(1, 800)),
    ("controller.safety.max_stale_ms=30", lambda d: d["controller"].__setitem__("safety", {"max_stale_ms": 30})),
    ("run.mode=realtime", lambda d: d["run"].__setitem__("mode", "realtime")),
    ("controller.nric.enabled=false", lambda d: d["controller"]["nric"].__setitem__("enabled", False)),
])
def test_set_equals_editing_the_file(tmp_path, text, edit):
    by_set = load_scenario("planar-friction", [text])
    by_file = load_scenario(_edited_file(tmp_path, edit))
    assert _same(by_set, by_file)
    assert not _same(by_set, load_scenario("planar-friction"))


def test_set_one_aliased_entry_leaves_its_siblings():
    # the file's three friction entries are one YAML anchor (*planar_friction): one node shared
    s = load_scenario("planar-friction", ["plant.friction.0.coulomb=0.01"])
    base = load_scenario("planar-friction")
    assert s.plant.friction[0].coulomb == 0.01
    assert s.plant.friction[1:] == base.plant.friction[1:]
    assert s.plant.drives == base.plant.drives


def test_overrides_apply_in_order():
    s = load_scenario("planar-friction", ["controller.nric.gamma=0.2", "controller.nric.gamma=0.4"])
    assert s.controller.nric.gamma == 0.4


@pytest.mark.parametrize("text, path, expected", [
    ("controller.nric.gama=0.2", "controller.nric.gama", "unknown key; expected one of delay_matched, enabled, gamma"),
    ("controler.nric.gamma=0.2", "controler", "unknown key; expected one of"),
    ("controller.nric.gamma=-1", "controller.nric.gamma", "expected a value > 0.0, got -1.0"),
    ("controller.nric.gamma=abc", "controller.nric.gamma", "expected a number, got 'abc'"),
    ("controller.nric.gamma=", "controller.nric.gamma", "expected a number, got None"),
    ("run.mode=fast", "run.mode", "expected one of 'lockstep', 'realtime'"),
    ("controller.impedance.stiffness=[1, 2, 3]", "controller.impedance.stiffness", "expected 2 values"),
    ("plant.friction.5.coulomb=1", "plant.friction[5]", "index 5 out of range: plant.friction has 3 entries"),
    ("run.rate_hz.x=1", "run.rate_hz.x", "run.rate_hz is a value, not a section"),
    ("controller.nominal.armature.x=1", "controller.nominal.armature.x", "not a section"),
    ("controller.nric.gamma=[1,", "controller.nric.gamma", "not valid YAML"),
    ("plant.delay_cycles=0", "plant.delay_cycles", "expected a value >= 1, got 0"),
    ("plant.delay_cycles=1.5", "plant.delay_cycles", "expected an integer"),
    ("plant.friction_scale=-1", "plant.friction_scale", "expected a value >= 0.0, got -1.0"),
])
def test_bad_set_names_the_override_key_and_expectation(text, path, expected):
    msg = set_refusal("planar-friction", text, path)
    assert expected in msg, msg


def test_bad_set_same_error_as_in_the_file(tmp_path):
    """The schema's own message, whether the bad value is in the file or given by --set."""
    with pytest.raises(ConfigError) as by_set:
        load_scenario("planar-friction", ["controller.nric.k_p=[150, 0, 150]"])
    with pytest.raises(ConfigError) as by_file:
        load_scenario(_edited_file(tmp_path, lambda d: d["controller"]["nric"].__setitem__("k_p", [150, 0, 150])))
    assert by_set.value.detail == by_file.value.detail and by_set.value.path == by_file.value.path


def test_set_that_breaks_a_file_key_names_both():
    with pytest.raises(ConfigError) as e:
        load_scenario("planar-friction", ["run.duration_s=0.3"])
    msg = str(e.value)
    assert "planar-friction.yaml:" in msg and "run.tare_s: expected less than run.duration_s (0.3 s)" in msg
    assert msg.endswith("(with --set run.duration_s=0.3)")


@pytest.mark.parametrize("text", ["foo", "=3", "a..b=1"])
def test_malformed_set(text):
    with pytest.raises(ConfigError) as e:
        Override.parse(text)
    assert str(e.value).startswith(f"--set {text}")


@pytest.mark.parametrize("name", scenario_names())
def test_scenario_yaml_round_trips(tmp_path, name):
    s = load_scenario(name, ["controller.nric.gamma=0.25"])
    p = tmp_path / "resolved.yaml"
    p.write_text(scenario_yaml(s))
    assert _same(load_scenario(p), s)


def hil(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("args, expected", [
    (["--set", "controller.nric.gama=0.2"], "--set controller.nric.gama=0.2: controller.nric.gama: unknown key"),
    (["--set", "plant.mass_scale=0"], "plant.mass_scale: expected a value > 0.0, got 0.0"),
    (["--set", "gamma"], "--set gamma: expected KEY=VALUE"),
    (["--compensation", "friction_ff"], "compensation friction_ff needs the controller's nominal friction model"),
    (["--compensation", "pid"], "invalid choice: 'pid'"),
    (["--no-nric", "--compensation", "nric"], "--no-nric contradicts --compensation nric"),
])
def test_run_refuses_bad_set_and_compensation(tmp_path, args, expected):
    out = tmp_path / "x.mcap"
    r = hil("run", "planar-ideal", "--duration", "1", "--out", str(out), *args)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert expected in r.stderr
    assert not out.exists()


def test_run_set_and_compensation_reach_the_log(tmp_path):
    from hil.run import run_outcome
    out = tmp_path / "run.mcap"
    o = run_outcome("planar-ideal", bus="virtual:t-set", mode="lockstep", duration=1.0, out=str(out), quiet=True,
                    compensation="none", overrides=["controller.impedance.stiffness=[60, 900]", "run.seed=3"])
    assert o.exit_code == 0 and o.log == out
    cfg = read_log(out).metadata["config"]
    assert cfg["controller.impedance.stiffness"] == "[60.0, 900.0]"
    assert cfg["run.seed"] == "3"
    assert cfg["run.compensation"] == "none" and cfg["run.nric"] == "False"
    assert cfg["controller.nric.enabled"] == "False"
    # without --compensation, the scenario's own controller.nric.enabled decides
    o = run_outcome("planar-ideal", bus="virtual:t-set2", mode="lockstep", duration=1.0, out=str(out), quiet=True,
                    overrides=["controller.nric.enabled=false"])
    assert o.exit_code == 0 and read_log(out).metadata["config"]["run.compensation"] == "none"


def test_the_compensations_are_named_in_one_place():
    import controller.__main__ as daemon_cli
    import hil.run as hr
    from controller.baselines import COMPENSATIONS as built
    from scenario import COMPENSATIONS
    assert COMPENSATIONS == ("nric", "none", "dob", "friction_ff") == built  # DESIGN 3.5
    assert daemon_cli.COMPENSATIONS is COMPENSATIONS and hr.COMPENSATIONS is COMPENSATIONS
    with pytest.raises(ValueError, match=r"unknown compensation 'pid': expected one of nric, none, dob, friction_ff"):
        hr.check_compensation("pid")


def test_run_with_the_baselines_reaches_the_log(tmp_path):
    from hil.run import run_outcome
    for comp in ("dob", "friction_ff"):
        out = tmp_path / f"{comp}.mcap"
        o = run_outcome("planar-friction", bus=f"virtual:t-{comp}", mode="lockstep", duration=1.0, out=str(out),
                        quiet=True, compensation=comp)
        assert o.exit_code == 0 and o.log == out, o.reason
        cfg = read_log(out).metadata["config"]
        assert cfg["run.compensation"] == comp and cfg["run.nric"] == "False"