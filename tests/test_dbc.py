"""DBC files vs the object dictionaries vs the codec: the shipped ``drivers/dbc/*.dbc`` are
what ``python -m sim_target.dbc`` generates, cantools loads them into the same messages,
an edit is caught and named, and cantools decodes the codec's frames to the codec's
values within quantization."""
from __future__ import annotations

import math
import re
from dataclasses import replace

import cantools
import numpy as np
import pytest

from drivers.protocol import codec as c
from drivers.protocol.dbc import DBC_DIR, build_database, differences, load, scale_and_unit, signal_name
from drivers.protocol.od import joint_dictionary
from sim_target.dbc import DBC_NAMES, bus_nodes, generate


@pytest.fixture(scope="module", params=sorted(DBC_NAMES))
def robot(request):
    """(file stem, nodes, expected database): each robot on classic CAN and on CAN FD (``_fd``)."""
    nodes = bus_nodes(request.param)
    return request.param, nodes, build_database(nodes, fd=request.param.endswith("_fd"))


def test_shipped_dbc_is_generated_from_the_dictionaries(robot):
    name, nodes, _ = robot
    shipped = (DBC_DIR / f"{name}.dbc").read_text(encoding="ascii")
    assert shipped == generate(name), f"drivers/dbc/{name}.dbc is stale: run 'python -m sim_target.dbc'"


def test_cantools_loads_the_shipped_file_into_the_same_messages(robot):
    name, nodes, expected = robot
    db = load(DBC_DIR / f"{name}.dbc")
    assert differences(db, expected) == []
    # every valid PDO of every node is there, one signal per mapped object
    joints = [n for n in nodes if n.od.device == "joint"]
    fd = name.endswith("_fd")
    for n in joints:
        if fd:  # TPDO1 switched off: the arm hub's one TPDO carries it
            assert 0x180 + n.node_id not in {m.frame_id for m in db.messages}
        else:
            assert [s.name for s in db.get_message_by_frame_id(0x180 + n.node_id).signals] == [
                "PositionActualValue", "VelocityActualValue", "TorqueActualValue"]
            assert db.get_message_by_frame_id(0x180 + n.node_id).get_signal_by_name("TorqueActualValue").scale \
                == n.od.entry(0x2000, 0).default / 1e6
        assert {s.name for s in db.get_message_by_frame_id(0x280 + n.node_id).signals} == {
            "Statusword", "ErrorRegister", "ModesOfOperationDisplay"}
        if name.endswith("_fd"):  # RPDO1 remapped into the FD arm RPDO
            assert 0x200 + n.node_id not in {m.frame_id for m in db.messages}
        else:
            assert {s.name for s in db.get_message_by_frame_id(0x200 + n.node_id).signals} == {
                "Controlword", "TargetTorque"}
    if fd:  # NMT, SYNC, master heartbeat; EMCY + heartbeat per node (the hub too); TPDO2 per joint; F/T; arm R/TPDO
        assert [n.node_id for n in nodes if n.od.device == "fd_arm_hub"] == [32]
        assert len(db.messages) == 3 + 2 * len(nodes) + len(joints) + 2 + 2
        assert all(m.is_fd for m in db.messages) and db.dbc.attributes["BusType"].value == "CAN FD"
        arm = db.get_message_by_frame_id(0x1F0)
        assert arm.length == c.fd_arm_rpdo_length(len(joints)) and len(arm.signals) == 2 * len(joints)
        hub = db.get_message_by_frame_id(0x1A0)  # the hub's TPDO1, 0x180 + 32
        assert hub.name == "Hub32_ArmTpdoFD" and hub.senders == ["Hub32"]
        assert hub.length == c.fd_arm_tpdo_length(len(joints)) == {3: 32, 7: 64}[len(joints)]
        assert [s.name for s in hub.signals] == [f"{w}{n.name}" for n in joints for w in ("Position", "Velocity",
                                                                                            "Torque")] + [
            "SampleStatusHub32", "SampleCounterHub32"]
        assert [s.start for s in hub.signals] == [64 * k + o for k in range(len(joints)) for o in (0, 32, 48)] + [
            64 * len(joints), 64 * len(joints) + 8]
        assert [hub.get_signal_by_name(f"Torque{n.name}").scale for n in joints] == [
            n.od.entry(0x2000, 0).default / 1e6 for n in joints]
    else:
        assert len(db.messages) == 3 + 2 * len(nodes) + 3 * len(joints) + 2 + math.ceil(len(joints) / 4)
        assert not any(m.is_fd for m in db.messages)


@pytest.mark.parametrize("edit, names", [  # the first match: a joint TPDO1, on FD a signal of the arm hub's TPDO
    (("(0.001,0)", "(0.002,0)"), [r"VelocityActualValue: scale 0.002, expected 0.001",
                                  r"Hub32_ArmTpdoFD signal VelocityJoint\d: scale 0.002, expected 0.001"]),
    ((' "rad/s"', ' "deg/s"'), [r"VelocityActualValue: unit 'deg/s', expected 'rad/s'",
                                r"Hub32_ArmTpdoFD signal VelocityJoint\d: unit 'deg/s', expected 'rad/s'"]),
    (("0|32@1-", "0|32@1+"), [r"PositionActualValue: is_signed False, expected True",
                              r"Hub32_ArmTpdoFD signal PositionJoint\d: is_signed False, expected True"]),
])
def test_an_edited_dbc_is_caught_and_named(tmp_path, robot, edit, names):
    name, _, expected = robot
    text = (DBC_DIR / f"{name}.dbc").read_text(encoding="ascii")
    old, new = edit
    assert old in text
    bad = tmp_path / "edited.dbc"
    bad.write_text(text.replace(old, new, 1), encoding="ascii")
    diffs = differences(load(bad), expected)
    assert len(diffs) == 1 and any(re.search(n, diffs[0]) for n in names), diffs


def test_a_syntax_error_is_caught(tmp_path, robot):
    name, _, _ = robot
    text = (DBC_DIR / f"{name}.dbc").read_text(encoding="ascii")
    bad = tmp_path / "broken.dbc"
    assert " : 0|32@1-" in text
    bad.write_text(text.replace(" : 0|32@1-", " : 0|32@1", 1))
    with pytest.raises(cantools.database.UnsupportedDatabaseFormatError, match=r"line \d+, column \d+"):
        load(bad)


def test_a_classic_frame_in_an_fd_dbc_is_caught_and_named(tmp_path):
    text = (DBC_DIR / "lwa3_fd.dbc").read_text(encoding="ascii")
    assert 'BA_ "VFrameFormat" BO_ 416 14;' in text  # 0x1A0, the arm hub's TPDO
    bad = tmp_path / "classic.dbc"
    bad.write_text(text.replace('BA_ "VFrameFormat" BO_ 416 14;\n', ""), encoding="ascii")
    assert differences(load(bad), build_database(bus_nodes("lwa3_fd"), fd=True)) == [
        "message 0x1A0 Hub32_ArmTpdoFD: a classic CAN frame, expected a CAN FD frame"]


def test_cantools_decodes_the_codecs_frames_within_quantization(robot):
    name, nodes, db = robot
    fd = name.endswith("_fd")
    rng = np.random.default_rng(7)
    joints = [n for n in nodes if n.od.device == "joint"]
    scales = []
    for n in joints:
        scale = n.od.entry(0x2000, 0).default / 1e6
        scales.append(scale)
        for _ in range(50):
            q, dq, tau = rng.uniform(-3, 3), rng.uniform(-2, 2), rng.uniform(-300 * scale, 300 * scale)
            if not fd:  # on FD the joints' TPDO1 are off (the arm hub's TPDO below)
                got = db.decode_message(0x180 + n.node_id, c.encode_joint_tpdo1(q, dq, tau, scale))
                assert abs(got["PositionActualValue"] - q) <= c.POSITION_SCALE / 2 + 1e-12
                assert abs(got["VelocityActualValue"] - dq) <= c.VELOCITY_SCALE / 2 + 1e-12
                assert abs(got["TorqueActualValue"] - tau) <= scale / 2 + 1e-12
            cw = int(rng.integers(0, 0x10000))
            if not fd:
                got = db.decode_message(0x200 + n.node_id, c.encode_joint_rpdo1(cw, tau, scale))
                assert got["Controlword"] == cw and abs(got["TargetTorque"] - tau) <= scale / 2 + 1e-12
        got = db.decode_message(0x280 + n.node_id, c.encode_joint_tpdo2(0x0237, 0x11, 10), decode_choices=False)
        assert (got["Statusword"], got["ErrorRegister"], got["ModesOfOperationDisplay"]) == (0x0237, 0x11, 10)
        assert str(db.decode_message(0x280 + n.node_id, c.encode_joint_tpdo2(0x0237, 0, 10))[
            "ModesOfOperationDisplay"]) == "CyclicSynchronousTorque"
    if fd:
        cws = [int(x) for x in rng.integers(0, 0x10000, len(joints))]
        tau = rng.uniform(-50, 50, len(joints)) * np.array(scales)
        got = db.decode_message(0x1F0, c.encode_fd_arm_rpdo(cws, tau, scales))
        for k, n in enumerate(joints):
            assert got[f"Controlword{n.name}"] == cws[k]
            assert abs(got[f"TargetTorque{n.name}"] - tau[k]) <= scales[k] / 2 + 1e-12
        for _ in range(50):
            q, dq = rng.uniform(-3, 3, len(joints)), rng.uniform(-2, 2, len(joints))
            tau = rng.uniform(-300, 300, len(joints)) * np.array(scales)
            status, counter = int(rng.integers(0, 1 << len(joints))), int(rng.integers(0, 256))
            got = db.decode_message(0x1A0, c.encode_fd_arm_tpdo(q, dq, tau, scales, status=status, counter=counter))
            assert got["SampleStatusHub32"] == status and got["SampleCounterHub32"] == counter
            for k, n in enumerate(joints):
                assert abs(got[f"Position{n.name}"] - q[k]) <= c.POSITION_SCALE / 2 + 1e-12
                assert abs(got[f"Velocity{n.name}"] - dq[k]) <= c.VELOCITY_SCALE / 2 + 1e-12
                assert abs(got[f"Torque{n.name}"] - tau[k]) <= scales[k] / 2 + 1e-12
    for f in range(0 if fd else math.ceil(len(joints) / 4)):
        group = joints[4 * f:4 * f + 4]
        tau = rng.uniform(-50, 50, len(group)) * np.array(scales[4 * f:4 * f + 4])
        got = db.decode_message(0x1F0 + f, c.encode_packed_torques(tau, scales[4 * f:4 * f + 4]))
        for k, n in enumerate(group):
            assert abs(got[f"TargetTorque{n.name}"] - tau[k]) <= scales[4 * f + k] / 2 + 1e-12
    ft = next(n for n in nodes if n.od.device == "ft_sensor")
    force, torque = rng.uniform(-100, 100, 3), rng.uniform(-10, 10, 3)
    got = db.decode_message(0x180 + ft.node_id, c.encode_ft_tpdo1(force, 5))
    assert got["SensorStatus"] == 5
    assert all(abs(got[a] - v) <= c.FORCE_SCALE / 2 + 1e-12 for a, v in zip(("Fx", "Fy", "Fz"), force))
    got = db.decode_message(0x280 + ft.node_id, c.encode_ft_tpdo2(torque, 77))
    assert got["SampleCounter"] == 77
    assert all(abs(got[a] - v) <= c.FT_TORQUE_SCALE / 2 + 1e-12 for a, v in zip(("Tx", "Ty", "Tz"), torque))
    hb = db.decode_message(0x700 + ft.node_id, bytes([0x05]))
    assert str(hb["State"]) == "Operational"


def test_an_object_without_an_si_scale_is_refused_by_name():
    od = joint_dictionary()
    e = od.entry(0x2001, 0)
    assert signal_name(e) == "VelocityActualValue"
    with pytest.raises(ValueError, match=r"0x2001:00 'Velocity actual value \(PDO\)': unit 'furlong'"):
        scale_and_unit(replace(e, unit="furlong"), od)
