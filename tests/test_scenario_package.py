"""The scenario package: a light leaf every process imports, the one construction of a
robot's Pinocchio model from its URDF, and the one YAML loader with line numbers that the
scenario files and the sweep files share."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from hil.sweep import load_sweep
from scenario import ConfigError, Override, default_urdf, load_scenario, load_yaml
from scenario.robot_model import build_model

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("drivers", "controller", "sim_target", "hil", "realtime", "logformat", "scenario", "benchmarks",
            "scripts")
"""every directory of the project's Python code (the tests build reference models of their own)"""


def test_importing_the_scenario_loads_neither_numpy_nor_pinocchio():
    """The controller's and the sim target's command lines import it before anything heavy."""
    code = ("import sys, scenario; scenario.load_scenario('lwa3-sinusoid'); "
            "print(sorted(m for m in ('numpy', 'pinocchio') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


def _model_builders(tree: ast.AST):
    """(line, name, enclosing class) of every call of a Pinocchio model builder."""
    def visit(node, cls):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.Call):
                f = child.func
                name = f.attr if isinstance(f, ast.Attribute) else f.id if isinstance(f, ast.Name) else ""
                if name.startswith("buildModel") or name == "RobotWrapper":
                    yield child.lineno, name, cls
            yield from visit(child, child.name if isinstance(child, ast.ClassDef) else cls)
    yield from visit(tree, None)


def test_one_function_builds_the_robot_model():
    """Every dynamic model (sim plant, controller's nominal model, bus demo) comes from
    scenario.robot_model.build_model. The one other builder is the log writer's forward
    kinematics (class Kinematics), from the URDF text attached to a log: kinematics only,
    no masses or gravity to get wrong."""
    found = []
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).as_posix()
            for line, name, cls in _model_builders(ast.parse(f.read_text(), rel)):
                if rel != "scenario/robot_model.py" and cls != "Kinematics":
                    found.append(f"{rel}:{line}: {name}")
    assert not found, "build the model with scenario.robot_model.build_model: " + ", ".join(found)


def test_build_model_scales_masses_switches_gravity_and_sets_armature():
    urdf = default_urdf("lwa3")
    bare = pin.buildModelFromUrdf(str(urdf))
    m = build_model(urdf, gravity=False, mass_scale=1.5, armature=[0.1] * bare.nv)
    assert m.nq == bare.nq == 7
    for i in range(1, bare.njoints):
        assert m.inertias[i].mass == pytest.approx(1.5 * bare.inertias[i].mass)
        np.testing.assert_allclose(m.inertias[i].inertia, 1.5 * bare.inertias[i].inertia)
        np.testing.assert_allclose(m.inertias[i].lever, bare.inertias[i].lever)
    assert not m.gravity.linear.any() and bare.gravity.linear.any()
    np.testing.assert_allclose(m.armature, 0.1)
    same = build_model(urdf)
    np.testing.assert_allclose(same.gravity.linear, bare.gravity.linear)
    assert all(same.inertias[i].mass == bare.inertias[i].mass for i in range(1, bare.njoints))


# --------------------------------------------------------------------------- the one YAML loader

def test_load_yaml_maps_every_node_to_its_line(tmp_path):
    p = tmp_path / "f.yaml"
    p.write_text("a: 1\nb:\n  c: [1, 2]\n  d: x\n")
    doc = load_yaml(p, empty="expected something")
    pairs = list(doc.mapping(doc.root, ""))
    assert [(k, doc.line(kn), doc.line(v)) for k, kn, v in pairs] == [("a", 1, 1), ("b", 2, 3)]
    inner = {k: v for k, _, v in doc.mapping(pairs[1][2], "b")}
    assert doc.line(inner["d"]) == 4 and doc.value(inner["c"], "b.c") == [1, 2]
    assert doc.where(inner["d"]) == f"{p}:4"
    assert str(doc.err(inner["d"], "b.d", "expected y, got 'x'")) == f"{p}:4: b.d: expected y, got 'x'"


@pytest.mark.parametrize("text, line, expected", [
    ("a: 1\nb: [\n", 3, "not valid YAML"),
    ("", None, "file is empty: expected something"),
    ("# only a comment\n", None, "file is empty: expected something"),
])
def test_load_yaml_refuses_with_file_line_and_expectation(tmp_path, text, line, expected):
    p = tmp_path / "f.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_yaml(p, empty="expected something")
    assert (e.value.file, e.value.line) == (str(p), line) and expected in str(e.value)
    assert str(e.value).startswith(f"{p}:{line}:" if line else f"{p}:"), str(e.value)


def test_load_yaml_refuses_missing_and_binary_files(tmp_path):
    with pytest.raises(ConfigError, match="f.yaml: not here"):
        load_yaml(tmp_path / "f.yaml", empty="x", not_found="not here")
    (tmp_path / "b.yaml").write_bytes(b"a: \xff\xfe\n")
    with pytest.raises(ConfigError, match=r"b.yaml: not UTF-8 text \(byte 3\): expected a YAML file"):
        load_yaml(tmp_path / "b.yaml", empty="x")


def test_duplicate_and_non_string_keys_name_their_line(tmp_path):
    p = tmp_path / "f.yaml"
    p.write_text("a:\n  x: 1\n  x: 2\n")
    doc = load_yaml(p, empty="x")
    (_, _, a), = doc.mapping(doc.root, "")
    with pytest.raises(ConfigError, match=r"f.yaml:3: a.x: key given twice"):
        list(doc.mapping(a, "a"))
    p.write_text("a: 1\n7: 2\n")
    doc = load_yaml(p, empty="x")
    with pytest.raises(ConfigError, match=r"f.yaml:2: <top>: expected a string key, got 7"):
        list(doc.mapping(doc.root, ""))


def test_an_unsupported_tag_is_refused_where_it_stands(tmp_path):
    p = tmp_path / "f.yaml"
    p.write_text("a: 1\nb: !!python/name:os.system x\n")
    doc = load_yaml(p, empty="x")
    (_, _, _), (_, _, b) = doc.mapping(doc.root, "")
    with pytest.raises(ConfigError, match=r"f.yaml:2: b: unsupported YAML tag"):
        doc.value(b, "b")


def test_scenario_and_sweep_files_share_the_loader(tmp_path):
    """The same faults, the same messages, whether in a scenario file or a sweep file."""
    for name, load in (("scenario.yaml", load_scenario), ("sweep.yaml", load_sweep)):
        p = tmp_path / name
        p.write_text("a: 1\n  b: [\n")
        with pytest.raises(ConfigError, match=rf"{name}:2: not valid YAML: mapping values are not allowed here"):
            load(p)
        p.write_bytes(b"\xff\n")
        with pytest.raises(ConfigError, match=rf"{name}: not UTF-8 text \(byte 0\)"):
            load(p)
    p = tmp_path / "sweep.yaml"
    p.write_text("scenario: planar-friction\ngrid:\n  plant.mass_scale: [1.0]\n  plant.mass_scale: [1.1]\n")
    with pytest.raises(ConfigError, match=r"sweep.yaml:4: grid.plant.mass_scale: key given twice"):
        load_sweep(p)
    p.write_text("scenario: planar-friction\nseeds: !!python/name:os.system x\n")
    with pytest.raises(ConfigError, match=r"sweep.yaml:2: seeds: unsupported YAML tag"):
        load_sweep(p)


def test_a_sweep_points_values_carry_their_lines_into_the_scenario_errors(tmp_path):
    p = tmp_path / "sweep.yaml"
    p.write_text("scenario: planar-friction\ngrid:\n  controller.nric.gamma:\n    - 0.2\n    - -1\n")
    with pytest.raises(ConfigError) as e:
        load_sweep(p)
    assert str(e.value).startswith(f"{p}:5: grid controller.nric.gamma=-1: controller.nric.gamma: "), str(e.value)


def test_an_overrides_node_names_the_override_not_a_line():
    with pytest.raises(ConfigError) as e:
        load_scenario("planar-friction", [Override("robot.urdf", "missing.urdf", "--set robot.urdf=missing.urdf")])
    assert str(e.value).startswith("--set robot.urdf=missing.urdf: robot.urdf: URDF file not found"), str(e.value)
