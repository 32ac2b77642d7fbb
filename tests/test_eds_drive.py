"""A CiA 402 drive from another maker's EDS bound to a plant joint (``--extra-node FILE:joint=K``).

``tests/data/canopen/e35.eds`` (a manufacturer's stepper drive, see tests/test_eds_devices.py)
replaces the arm's joint node 2 of the planar arm in lock-step, on the Python path after the
compiled group: frames in and out (sans I/O) remap its RPDO1 to controlword and target
torque as a third-party master would, bring it to operation enabled in cyclic synchronous
torque, and the plant's joint 2 gets 0x6071 in per mille of the file's 0x6076; its TPDOs
(the file's mappings) report the plant's joint 2 in the file's units (0x608F, 0x6091,
0x6092). canopen's ``BaseNode402`` drives it on the in-process bus. What the binding cannot
drive is refused naming what is missing.
"""
from __future__ import annotations

import math
import threading
import time

import canopen
import pytest
from canopen import objectdictionary as cod

from drivers.protocol.constants import COB_NMT, COB_SYNC
from drivers.protocol.eds_import import DeviceFileError
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.extra_nodes import FileDrive, load_extra_node, parse_extra_node
from test_eds_devices import E35, _io_module, _rig, run_sim_target

JOINT = 2
RATED_NM = 0.310
"""e35.eds's 0x6076: 310 mN m"""


def _drive(spec: str):
    return load_extra_node(parse_extra_node(spec), fd=False)


class Master:
    """Frames to and from a sans-I/O arm: expedited SDO, RPDO, SYNC."""

    def __init__(self, arm: SimArm, node_id: int):
        self.arm, self.node_id, self.t = arm, node_id, 0
        self.frames: list[tuple[int, bytes]] = []

    def send(self, cob_id: int, data: bytes) -> list[tuple[int, bytes]]:
        self.t += 1_000_000
        out = [(f.cob_id, bytes(f.data)) for f in self.arm.handle(cob_id, data, self.t)]
        self.frames += out
        return out

    def _sdo(self, data: bytes) -> bytes:
        (reply,) = [d for c, d in self.send(0x600 + self.node_id, data) if c == 0x580 + self.node_id]
        return reply

    def write(self, index: int, sub: int, value: int, size: int) -> int:
        """0 or the abort code"""
        cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        reply = self._sdo(bytes([cmd, index & 0xFF, index >> 8, sub])
                          + value.to_bytes(size, "little", signed=value < 0) + bytes(4 - size))
        return int.from_bytes(reply[4:], "little") if reply[0] == 0x80 else 0

    def read(self, index: int, sub: int = 0, *, signed: bool = True) -> int:
        reply = self._sdo(bytes([0x40, index & 0xFF, index >> 8, sub, 0, 0, 0, 0]))
        assert reply[0] & 0xF3 == 0x43, reply.hex()
        size = 4 - ((reply[0] >> 2) & 3)
        return int.from_bytes(reply[4:4 + size], "little", signed=signed)

    def sync(self) -> dict[int, bytes]:
        """the last cycle integrated (lock-step), then one SYNC: the drive's TPDOs by number
        (1..4); ``q``, ``dq``: the plant's joint at the SYNC"""
        self.arm.finish_cycle()
        self.q, self.dq = float(self.arm.plant.q[JOINT - 1]), float(self.arm.plant.dq[JOINT - 1])
        out = self.send(COB_SYNC, b"")
        return {(c - 0x80) >> 8: d for c, d in out if c & 0x7F == self.node_id and 0x180 <= c < 0x500}


def _enable(m: Master, torque: int) -> dict[int, bytes]:
    """RPDO1 remapped to 0x6040 + 0x6071 (CiA 301's procedure), feed 0.001 degree, NMT
    start, CST, then shutdown, switch on, enable operation with ``torque`` by RPDO1 at three
    SYNCs: the TPDOs of the last."""
    n = m.node_id
    assert m.write(0x1400, 1, 0x80000200 + n, 4) == 0  # RPDO1 invalid while it is remapped
    assert m.write(0x1600, 0, 0, 1) == 0
    assert m.write(0x1600, 1, 0x60400010, 4) == 0
    assert m.write(0x1600, 2, 0x60710010, 4) == 0
    assert m.write(0x1600, 0, 2, 1) == 0
    assert m.write(0x1400, 1, 0x200 + n, 4) == 0
    assert m.write(0x6092, 1, 360_000, 4) == 0  # 360000 position units (0.001 degree) per revolution
    m.send(COB_NMT, bytes([0x01, n]))
    assert m.write(0x6060, 0, 10, 1) == 0
    tpdos = {}
    for cw in (0x06, 0x07, 0x0F):
        m.send(0x200 + n, cw.to_bytes(2, "little") + torque.to_bytes(2, "little", signed=True))
        tpdos = m.sync()
    return tpdos


@pytest.mark.parametrize("node_id", [JOINT, 0x25])
def test_foreign_drive_drives_the_plant_joint_in_its_units(node_id):
    """Compiled arm and reference arm: the same frames; the drive (on the replaced joint's id
    or its own) takes joint 2's place on the plant."""
    frames = []
    for compiled in (True, False):
        dev = _drive(f"{E35}:{node_id}:joint={JOINT}")
        arm = SimArm(load_scenario("planar-ideal"), lockstep=True, compiled=compiled, extra_devices=[dev])
        (drive,) = arm.extra
        assert isinstance(drive, FileDrive) and [j.node_id for j in arm.joints] == [1, 3]
        if compiled:
            assert [n.node_id for n in arm.group.nodes] == [1, 3, 16]
        m = Master(arm, node_id)
        m.frames += [(f.cob_id, bytes(f.data)) for f in arm.power_on(0)]
        assert m.read(0x6060) == 0  # the file's default, profile position (1), is not offered: no mode
        assert m.write(0x6060, 0, 1, 1) == m.write(0x6060, 0, 8, 1) == 0x06090030  # pp, csp: not offered
        assert m.read(0x6502, signed=False) == 1 << 9  # the drive offers CST only
        assert m.write(0x6092, 2, 0, 4) == 0x06090030  # a factor of 0 is refused
        tpdos = _enable(m, 500)
        assert m.read(0x6061) == 10
        assert int.from_bytes(tpdos[1][4:6], "little") == 0x1237  # operation enabled, target used
        tau, brake = arm.commands()
        assert tau[JOINT - 1] == pytest.approx(500 / 1000 * RATED_NM) and list(brake) == [True, False, True]
        assert tau[0] == tau[2] == 0.0
        for _ in range(3):
            tpdos = m.sync()
            q, dq = m.q, m.dq
            # TPDO1 0x606C + 0x6041, TPDO2 0x6077 + ..., TPDO3 0x6064 + ... (the file's mappings)
            assert int.from_bytes(tpdos[3][0:4], "little", signed=True) == round(q * 360_000 / (2 * math.pi))
            assert int.from_bytes(tpdos[1][0:4], "little", signed=True) == round(dq * 360_000 / (2 * math.pi))
            assert int.from_bytes(tpdos[2][0:2], "little", signed=True) == 500  # the ideal source's torque
        assert dq > 0.0 and m.read(0x6063) == round(q * 2000 / (2 * math.pi))  # 0x608F: 2000 increments
        # max torque 0x6072 of 0x6076 limits the target (statusword bit 11)
        assert m.write(0x6072, 0, 200, 2) == 0
        tpdos = m.sync()
        assert arm.commands()[0][JOINT - 1] == pytest.approx(0.2 * RATED_NM)
        assert int.from_bytes(tpdos[1][4:6], "little") & 0x0800
        # disable voltage: torque off, brake closed
        m.send(0x200 + node_id, (0).to_bytes(2, "little") + (500).to_bytes(2, "little"))
        m.sync()
        assert arm.commands()[0][JOINT - 1] == 0.0 and arm.commands()[1][JOINT - 1]
        frames.append(m.frames)
    assert frames[0] == frames[1]


def test_the_other_joints_frames_unchanged_by_a_replaced_joint():
    """Compiled: joints 1, 3 and the F/T sensor answer SYNCs as in the arm without the
    foreign drive (nothing enabled: the same plant)."""
    out = []
    for devices in ([], [_drive(f"{E35}:{JOINT}:joint={JOINT}")]):
        arm = SimArm(load_scenario("planar-ideal"), lockstep=True, compiled=True, extra_devices=devices)
        m = Master(arm, JOINT)
        arm.power_on(0)
        m.send(COB_NMT, bytes([0x01, 0]))
        for _ in range(5):
            m.sync()
        out.append([(c, d) for c, d in m.frames if c & 0x7F in (1, 3, 16)])
    assert out[0] == out[1] and len(out[0]) >= 5 * 3


def test_canopen_base_node_402_enables_it_in_cst():
    """canopen's ``BaseNode402`` with the same EDS on the in-process bus: NMT, op mode CST
    (0x6502 checked by canopen), the power state machine to operation enabled by SDO, 0x6071
    by SDO: the plant's joint gets it."""
    node_id = 0x25
    net, arm, close = _rig("eds-402", [_drive(f"{E35}:{node_id}:joint={JOINT}")])
    try:
        node = canopen.BaseNode402(node_id, str(E35))
        net.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        node.nmt.state = "OPERATIONAL"
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "OPERATION ENABLED"  # no PDO set up for it: canopen's SDO path
        assert node.state == "OPERATION ENABLED"
        node.sdo[0x6071].raw = -250
        net.sync.transmit()
        for _ in range(200):
            if arm.commands()[0][JOINT - 1] != 0.0:
                break
            threading.Event().wait(0.01)
        assert arm.commands()[0][JOINT - 1] == pytest.approx(-0.25 * RATED_NM)
        node.state = "SWITCH ON DISABLED"
        assert arm.commands()[1][JOINT - 1]  # the brake closed
    finally:
        close()


@pytest.mark.parametrize("old, new, message", [
    ("[6076]\nParameterName=Motor rated torque", "[5076]\nParameterName=Motor rated torque",
     r"it lacks 0x6076 \(motor rated torque\)"),
    ("[6071]\nParameterName=Target torque\nObjectType=0x7\nDataType=0x0003\nAccessType=rww\nDefaultValue=0\n"
     "PDOMapping=0x1", "[6071]\nParameterName=Target torque\nObjectType=0x7\nDataType=0x0003\nAccessType=rww\n"
     "DefaultValue=0\nPDOMapping=0x0", r"it lacks 0x6071 \(target torque\) PDO-mappable"),
    ("[608F", "[508F", r"it lacks 0x608F:1 \(position encoder resolution\), 0x608F:2"),
    ("DefaultValue=0x303EF", "DefaultValue=0x301EF", r"0x6502 \(supported drive modes\) lacks bit 9"),
    ("DefaultValue=0x136", "DefaultValue=0", r"0x6076 \(motor rated torque\) is 0"),
])
def test_drive_files_the_binding_cannot_drive_are_refused(tmp_path, old, new, message):
    text = E35.read_text(encoding="ascii")
    assert old in text, old
    bad = tmp_path / "bad.eds"
    bad.write_text(text.replace(old, new), encoding="ascii")  # an object's every section
    with pytest.raises(DeviceFileError, match=r"bad\.eds: cannot bind this CiA 402 drive to a plant joint: " + message):
        _drive(f"{bad}:5:joint=1")


def test_bindings_the_arm_cannot_take_are_refused():
    planar = load_scenario("planar-ideal")
    with pytest.raises(DeviceFileError, match=r"e35\.eds: node id 1 is that of the arm's JointNode already"):
        SimArm(planar, extra_devices=[_drive(f"{E35}:1:joint={JOINT}")])
    with pytest.raises(DeviceFileError, match=r"e35\.eds: joint=4: the plant has joints 1\.\.3"):
        SimArm(planar, extra_devices=[_drive(f"{E35}:5:joint=4")])
    with pytest.raises(DeviceFileError, match=r"e35\.eds: joint=2 is bound to .*e35\.eds already"):
        SimArm(planar, extra_devices=[_drive(f"{E35}:5:joint=2"), _drive(f"{E35}:6:joint=2")])
    hub = load_scenario("planar-ideal", ("bus.fd=true", "bus.fd_arm_tpdo=true"))
    assert hub.bus.hub_node_id is not None
    with pytest.raises(DeviceFileError, match=r"e35\.eds: joint=2: a joint cannot be replaced on a bus with the "
                                              r"CAN FD arm hub"):
        SimArm(hub, extra_devices=[load_extra_node(parse_extra_node(f"{E35}:5:joint=2"), fd=True)])
    for bad in ("a.eds:joint=2:dictionary", "a.eds:dictionary:joint=2", "a.eds:joint=x", "a.eds:joint=1:joint=2"):
        with pytest.raises(ValueError, match="--extra-node"):
            parse_extra_node(bad)
    assert parse_extra_node("a.eds:0x25:joint=3").joint == 3


def test_joint_binding_of_a_file_that_is_no_drive_refused(tmp_path):
    io = tmp_path / "io401.eds"
    cod.export_od(_io_module(), str(io))
    with pytest.raises(DeviceFileError, match=r"io401\.eds: joint=1 binds a CiA 402 drive, but 0x1000's low 16 "
                                              r"bits are 401"):
        _drive(f"{io}:5:joint=1")


def test_real_time_watchdogs_of_a_file_without_their_objects():
    """Real time (the wall-clock watchdogs on each tick): e35.eds has no 0x2010, 0x605A, 0x6007
    and RPDO communication parameters without sub 5: the drive acts on CiA 402's defaults
    (no SYNC watchdog, no RPDO deadline) and stays enabled without SYNCs; a quick stop
    (option code 2 by default) ends in switch on disabled with the torque off."""
    from drivers.protocol.ds402 import Ds402State
    from sim_target.devices import JointIO
    from sim_target.extra_nodes import extra_node

    io = JointIO()
    drive = extra_node(_drive(f"{E35}:5:joint=1"), realtime=True, fd=False, joint_io=[io])
    drive.power_on(0)
    for index, sub, value, size in ((0x1400, 1, 0x80000205, 4), (0x1600, 1, 0x60400010, 4), (0x1600, 2, 0x60710010, 4),
                                    (0x1600, 0, 2, 1), (0x1400, 1, 0x205, 4), (0x6060, 0, 10, 1)):
        cmd = {1: 0x2F, 2: 0x2B, 4: 0x23}[size]
        (reply,) = drive.handle(0x605, bytes([cmd, index & 0xFF, index >> 8, sub]) + value.to_bytes(4, "little"), 1)
        assert reply.data[0] == 0x60, bytes(reply.data).hex()
    drive.handle(COB_NMT, bytes([0x01, 5]), 1)
    for k, cw in enumerate((6, 7, 15), 2):
        drive.handle(0x205, cw.to_bytes(2, "little") + (100).to_bytes(2, "little"), k * 1000)
        drive.handle(COB_SYNC, b"", k * 1000 + 1)
    assert io.tau_command == pytest.approx(0.1 * RATED_NM) and io.brake_released
    for t in range(1, 6):  # no SYNC, no RPDO for seconds
        drive.tick(t * 1_000_000_000)
    assert drive.state is Ds402State.OPERATION_ENABLED
    drive.handle(0x605, bytes([0x2B, 0x40, 0x60, 0, 0x02, 0, 0, 0]), 7_000_000_000)  # quick stop
    assert drive.state is Ds402State.SWITCH_ON_DISABLED and io.tau_command == 0.0 and not io.brake_released


@pytest.mark.vcan
def test_vcan_a_sim_target_process_with_a_foreign_drive_on_joint_2(python_exe):
    """``python -m sim_target --robot planar3 --bus socketcan:vcan0 --lockstep --extra-node
    e35.eds:0x25:joint=2`` in its own process: the arm serves joints 1 and 3 and the drive;
    canopen's ``BaseNode402`` with the file sets CST, enables it, writes 0x6071, and the
    drive's 0x6077 (the plant's measured torque of joint 2) follows."""
    node_id = 0x25
    node = canopen.BaseNode402(node_id, str(E35))
    # syscalls are slow in the guest: canopen's state and mode switches given time
    node.TIMEOUT_SWITCH_OP_MODE = node.TIMEOUT_SWITCH_STATE_SINGLE = 3.0
    node.TIMEOUT_SWITCH_STATE_FINAL = 10.0

    def talk(net):
        node.sdo.RESPONSE_TIMEOUT = 2.0
        node.nmt.state = "OPERATIONAL"
        node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
        node.state = "OPERATION ENABLED"
        node.sdo[0x6071].raw = 300
        for _ in range(5):
            net.sync.transmit()
            time.sleep(0.1)
        assert node.sdo[0x6077].raw > 0
        node.state = "SWITCH ON DISABLED"
    out = run_sim_target(python_exe, [f"{E35}:{node_id}:joint={JOINT}"], [node], talk)
    assert f"planar3 with nodes 1, 3, {node_id} (joint {JOINT}, e35.eds) and F/T 16" in out, out
