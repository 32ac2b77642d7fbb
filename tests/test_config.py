"""Scenario schema: shipped scenarios load with the paper's values; every kind of bad input
is an error naming the file, line, key path and what was expected."""
from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest
import yaml

from scenario import (
    ConfigError, ControllerView, controller_view, flatten, load_scenario, scenario_names, scenario_yaml,
)
from scenario import SCENARIO_DIR

PAPER = {"planar-ideal", "planar-friction", "lwa3-sinusoid", "lwa3-zero-stiffness"}


def test_shipped_scenarios():
    assert PAPER <= set(scenario_names())
    p = load_scenario("planar-friction")
    assert p.controller.impedance.stiffness == (50.0, 1000.0)
    assert p.controller.impedance.damping == (30.0, 300.0)
    assert p.run.rate_hz == 1000 and p.run.period_ns == 1_000_000
    assert p.plant.drives[0].gear_ratio == 100 and not p.plant.ideal
    assert load_scenario("planar-ideal").plant.ideal
    s = load_scenario("lwa3-sinusoid")
    assert s.controller.impedance.stiffness == (50.0, 1000.0, 1000.0)
    assert s.controller.impedance.damping == (30.0, 300.0, 300.0)
    assert s.run.period_ns == 3_003_003 and s.controller.law == "projection"
    assert 300 <= min(d.gear_ratio for d in s.plant.drives) and max(d.gear_ratio for d in s.plant.drives) <= 600
    assert [d.rated_torque for d in s.plant.drives] == [370, 370, 176, 176, 41.6, 20.1, 9.6]
    z = load_scenario("lwa3-zero-stiffness")
    assert z.controller.impedance.stiffness[0] == 0.0
    assert p.controller.law == "parameterization"


def test_scenario_by_path_equals_by_name():
    a = load_scenario("planar-ideal")
    b = load_scenario(str(SCENARIO_DIR / "planar-ideal.yaml"))
    assert a == b


def _write(tmp_path: Path, mutate) -> Path:
    data = yaml.safe_load((SCENARIO_DIR / "planar-friction.yaml").read_text())
    mutate(data)
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def _err(path: Path) -> ConfigError:
    with pytest.raises(ConfigError) as e:
        load_scenario(path)
    msg = str(e.value)
    assert msg.startswith(str(path)), msg  # names the file
    return e.value


def _line_of(path: Path, text: str) -> int:
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if text in line:
            return i
    raise AssertionError(text)


def test_unknown_key(tmp_path):
    p = _write(tmp_path, lambda d: d["controller"]["nric"].__setitem__("gama", 0.2))
    e = _err(p)
    assert e.path == "controller.nric.gama" and "unknown key" in str(e) and "gamma" in str(e)
    assert e.line == _line_of(p, "gama:")


def test_wrong_type(tmp_path):
    p = _write(tmp_path, lambda d: d["run"].__setitem__("rate_hz", "fast"))
    e = _err(p)
    assert e.path == "run.rate_hz" and "expected a number, got 'fast'" in str(e)
    assert e.line == _line_of(p, "rate_hz:")


def test_wrong_type_in_list(tmp_path):
    p = _write(tmp_path, lambda d: d["controller"]["impedance"].__setitem__("stiffness", [50, "x"]))
    e = _err(p)
    assert e.path == "controller.impedance.stiffness[1]"


def test_out_of_range(tmp_path):
    p = _write(tmp_path, lambda d: d["controller"]["nric"].__setitem__("gamma", 0.0))
    e = _err(p)
    assert e.path == "controller.nric.gamma" and "expected a value > 0.0" in str(e)
    p = _write(tmp_path, lambda d: d["plant"].__setitem__("substep_s", 0.001))
    assert "expected a value <= 0.0002" in str(_err(p))


def test_wrong_length(tmp_path):
    p = _write(tmp_path, lambda d: d["controller"]["nric"].__setitem__("k_aux", [1.0, 2.0]))
    e = _err(p)
    assert e.path == "controller.nric.k_aux" and "expected 3 values" in str(e)


def test_unknown_robot(tmp_path):
    p = _write(tmp_path, lambda d: d["robot"].__setitem__("model", "ur5"))
    e = _err(p)
    assert e.path == "robot.model" and "'planar3'" in str(e) and "'lwa3'" in str(e)


def test_unknown_bus(tmp_path):
    # the schema keeps the spec as text; the bus module rejects an unknown interface
    from drivers.bus import parse_bus_spec
    from drivers.errors import BusSpecError
    p = _write(tmp_path, lambda d: d["bus"].__setitem__("spec", "nosuchbus:x"))
    s = load_scenario(p)
    with pytest.raises(BusSpecError, match="unknown python-can interface"):
        parse_bus_spec(s.bus.spec)


def test_missing_required(tmp_path):
    p = _write(tmp_path, lambda d: d["run"].pop("rate_hz"))
    e = _err(p)
    assert e.path == "run.rate_hz" and "missing required key" in str(e)


def test_missing_file(tmp_path):
    e = _err(tmp_path / "nope.yaml")
    assert "file not found" in str(e)
    with pytest.raises(ConfigError, match="unknown scenario 'nope'.*planar-ideal"):
        load_scenario("nope")


def test_missing_urdf(tmp_path):
    p = _write(tmp_path, lambda d: d["robot"].__setitem__("urdf", "missing.urdf"))
    e = _err(p)
    assert e.path == "robot.urdf" and "URDF file not found" in str(e)


def test_bad_yaml(tmp_path):
    p = tmp_path / "broken.yaml"
    p.write_text("robot:\n  model: planar3\n run: [\n")
    e = _err(p)
    assert "not valid YAML" in str(e) and e.line is not None


def test_empty_and_non_mapping(tmp_path):
    p = tmp_path / "empty.yaml"
    p.write_text("")
    assert "file is empty" in str(_err(p))
    p.write_text("- 1\n- 2\n")
    assert "expected a mapping" in str(_err(p))


def test_cross_field_checks(tmp_path):
    p = _write(tmp_path, lambda d: d["run"].__setitem__("tare_s", d["run"]["duration_s"] + 1.0))
    assert "expected less than run.duration_s" in str(_err(p))
    p = _write(tmp_path, lambda d: d["plant"]["friction"][0].__setitem__("stiction", 0.001))
    assert _err(p).path == "plant.friction[0].stiction"
    p = _write(tmp_path, lambda d: d["robot"].__setitem__("node_ids", [1, 2, 16]))
    assert "unique" in str(_err(p))
    p = _write(tmp_path, lambda d: d["controller"]["impedance"].__setitem__("nullspace_stiffness", 5.0))
    e = _err(p)  # planar-friction uses law (10): the posture stiffness belongs to (7) only
    assert e.path == "controller.impedance.nullspace_stiffness" and "only law projection" in str(e)


def test_controller_view_excludes_plant_and_world():
    s = load_scenario("planar-friction")
    v = controller_view(s)
    assert isinstance(v, ControllerView)
    names = {f.name for f in dataclasses.fields(v)}
    assert "plant" not in names and "world" not in names
    assert {"robot", "bus", "run", "controller"} <= names
    assert not any(k.startswith(("plant", "world")) for k in flatten(v))


def test_config_is_a_leaf_module():
    """scenario/ imports nothing of the project (DESIGN 3.6)."""
    project = {"drivers", "controller", "sim_target", "hil", "logformat", "realtime"}
    for f in (SCENARIO_DIR.parent).glob("*.py"):
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module:
                top = node.module.split(".")[0]
                assert top not in project, (f, node.module)
            elif isinstance(node, ast.Import):
                for a in node.names:
                    assert a.name.split(".")[0] not in project, (f, a.name)


def test_frozen():
    s = load_scenario("planar-ideal")
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.run.rate_hz = 5  # type: ignore[misc]


def test_flatten_metadata_strings():
    flat = flatten(load_scenario("lwa3-sinusoid"))
    assert flat["controller.impedance.stiffness"] == "[50.0, 1000.0, 1000.0]"
    assert flat["plant.drives[0].gear_ratio"] == "600.0"
    assert all(isinstance(v, str) for v in flat.values())


def test_can_fd_keys(tmp_path):
    """bus.fd (default false: classic CAN) and bus.data_bitrate (5 Mbit/s, CAN FD only)."""
    s = load_scenario("lwa3-sinusoid")
    assert s.bus.fd is False and s.bus.data_bitrate == 5_000_000
    assert "data_bitrate" not in yaml.safe_load(scenario_yaml(s))["bus"]  # a classic file stays classic
    fd = load_scenario("lwa3-sinusoid", ["bus.fd=true", "bus.data_bitrate=2000000"])
    assert fd.bus.fd is True and fd.bus.data_bitrate == 2_000_000
    back = tmp_path / "fd.yaml"
    back.write_text(scenario_yaml(fd))
    assert load_scenario(back).bus == fd.bus
    assert flatten(fd)["bus.fd"] == "True" and flatten(fd)["bus.data_bitrate"] == "2000000"


def test_the_can_fd_arm_hub_keys():
    """bus.fd_arm_tpdo (default true, CAN FD only) and bus.fd_hub_node_id (32, only with the
    hub): absent from a classic scenario's file and metadata, present on FD."""
    from drivers.protocol.constants import FD_HUB_NODE_ID
    classic = load_scenario("lwa3-sinusoid")
    plain = yaml.safe_load(scenario_yaml(classic))["bus"]
    assert "fd_arm_tpdo" not in plain and "fd_hub_node_id" not in plain
    assert not any(k.startswith("bus.fd_") for k in flatten(classic))
    fd = load_scenario("lwa3-sinusoid", ["bus.fd=true"])
    assert fd.bus.fd_arm_tpdo is True and fd.bus.fd_hub_node_id == FD_HUB_NODE_ID == 32
    assert (flatten(fd)["bus.fd_arm_tpdo"], flatten(fd)["bus.fd_hub_node_id"]) == ("True", "32")
    off = load_scenario("lwa3-sinusoid", ["bus.fd=true", "bus.fd_arm_tpdo=false"])
    assert "bus.fd_hub_node_id" not in flatten(off) and flatten(off)["bus.fd_arm_tpdo"] == "False"
    assert "fd_hub_node_id" not in yaml.safe_load(scenario_yaml(off))["bus"]
    moved = load_scenario("lwa3-sinusoid", ["bus.fd=true", "bus.fd_hub_node_id=40"])
    assert moved.bus.fd_hub_node_id == 40
    # the hub there is: its id with bus.fd and bus.fd_arm_tpdo, else none
    assert (classic.bus.hub_node_id, fd.bus.hub_node_id, off.bus.hub_node_id, moved.bus.hub_node_id) == (
        None, 32, None, 40)


@pytest.mark.parametrize("bus,path,expected", [
    ({"fd": True, "packed_rpdo": True}, "bus.packed_rpdo", "packed RPDOs are the classic-CAN packing"),
    ({"data_bitrate": 2_000_000}, "bus.data_bitrate", "a data-phase bit rate exists only on CAN FD: expected "
                                                      "bus.fd: true with it"),
    ({"fd": True, "bitrate": 1_000_000, "data_bitrate": 800_000}, "bus.data_bitrate", "expected a value >= 1000000"),
    ({"fd": True, "bitrate": 500_000, "data_bitrate": 9_000_000}, "bus.data_bitrate", "expected a value <= 8000000"),
    ({"fd": "yes"}, "bus.fd", "expected true or false, got 'yes'"),
    ({"fd_arm_tpdo": True}, "bus.fd_arm_tpdo", "the arm hub's one TPDO for the whole arm is a CAN FD frame (up to "
                                               "64 bytes): expected bus.fd: true with it"),
    ({"fd_hub_node_id": 40}, "bus.fd_hub_node_id", "the CAN FD arm hub exists only with bus.fd: true and "
                                                   "bus.fd_arm_tpdo: true"),
    ({"fd": True, "fd_arm_tpdo": False, "fd_hub_node_id": 40}, "bus.fd_hub_node_id",
     "the CAN FD arm hub exists only with bus.fd: true and bus.fd_arm_tpdo: true"),
    ({"fd": True, "fd_hub_node_id": 16}, "bus.fd_hub_node_id", "the CAN FD arm hub needs a node id of its own: 16 "
                                                               "is taken by the F/T sensor (joints 1, 2, 3, F/T 16)"),
    ({"fd": True, "fd_hub_node_id": 2}, "bus.fd_hub_node_id", "2 is taken by a joint"),
    ({"fd": True, "fd_hub_node_id": 128}, "bus.fd_hub_node_id", "expected a value <= 127"),
])
def test_can_fd_keys_refused_with_what_where_and_expected(tmp_path, bus, path, expected):
    p = _write(tmp_path, lambda d: d.setdefault("bus", {}).update(bus))
    e = _err(p)
    assert e.path == path and expected in str(e), str(e)
    assert e.line == _line_of(p, path.split(".")[1] + ":")
