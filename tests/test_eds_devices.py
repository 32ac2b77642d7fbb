"""Devices from an EDS or DCF written by other tools (``python -m sim_target --extra-node``).

The files: ``tests/data/canopen/`` (from the ``canopen`` 2.4.1 sdist on PyPI, MIT, see its
LICENSE there): ``e35.eds`` (a manufacturer's CiA 402 stepper drive, ``examples/eds/``),
``sample.eds`` and ``datatypes.eds`` (canopen's test files; the latter written by
CANFestival's objdictgen). No package on the registries ships a CiA 401 I/O module's EDS, so
the I/O module here is written by canopen's EDS/DCF exporter (``export_od``) from a CiA 401
object list (:func:`_io_module`). Each is loaded by our importer, served beside the arm on
the in-process bus, and talked to by canopen's ``RemoteNode`` with the same file: SDO reads
and writes, the access-right and limit aborts, a TPDO of the file's mapping on SYNC decoded
by canopen, an RPDO written into the dictionary; what cannot be served is refused with the
file and object named; the DCF our writer makes of an imported dictionary passes lely's
dcfchk.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import canopen
import pytest
from canopen import objectdictionary as cod
from canopen.objectdictionary import datatypes as cdt

from drivers.bus import open_bus
from drivers.protocol.constants import COB_NMT, COB_SYNC
from drivers.protocol.eds import generate_dcf
from drivers.protocol.eds_import import DeviceFileError, load_device_file
from helpers import stop
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.extra_nodes import load_extra_node, parse_extra_node
from sim_target.runner import SimRunner

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data" / "canopen"
E35 = DATA / "e35.eds"
IO_NODE = 0x21
DRIVE_NODE = 0x25


def _var(name, index, sub, dtype, access, default=None, *, mappable=False, low=None, high=None, raw=None):
    v = cod.ODVariable(name, index, sub)
    v.data_type, v.access_type, v.pdo_mappable = dtype, access, mappable
    v.default, v.min, v.max = default, low, high
    if raw is not None:  # written as is: a $NODEID default, or a negative one (canopen writes 0x-4D2)
        v.default_raw, v.relative = raw, "$NODEID" in raw
    return v


def _compound(cls, name, index, subs, sub0_access="const"):
    obj = cls(name, index)
    obj.add_member(_var("Highest sub-index supported", index, 0, cdt.UNSIGNED8, sub0_access, len(subs)))
    for i, (sub_name, dtype, access, default, kw) in enumerate(subs, 1):
        obj.add_member(_var(sub_name, index, i, dtype, access, default, **kw))
    return obj


def _io_module(tpdo1=(0x60000108, 0x64010110)) -> cod.ObjectDictionary:
    """A CiA 401 I/O module (0x1000 = 0x000F0191: digital and analogue inputs and outputs):
    two 8-bit input and output groups (0x6000, 0x6200), two 16-bit analogue inputs and
    outputs (0x6401, 0x6411, the outputs limited to +-1000), RPDO1 the outputs (event-driven),
    TPDO1 the first input group and analogue input (synchronous, every SYNC); RPDO1's
    communication parameter has only its mandatory subs 0..2."""
    od = cod.ObjectDictionary()
    U8, U16, U32, I16 = cdt.UNSIGNED8, cdt.UNSIGNED16, cdt.UNSIGNED32, cdt.INTEGER16
    od.add_object(_var("Device type", 0x1000, 0, U32, "ro", 0x000F0191))
    od.add_object(_var("Error register", 0x1001, 0, U8, "ro", 0, mappable=True))
    od.add_object(_var("COB-ID SYNC", 0x1005, 0, U32, "rw", 0x80))
    od.add_object(_var("Manufacturer device name", 0x1008, 0, cdt.VISIBLE_STRING, "const", "IO-16 module"))
    od.add_object(_var("Producer heartbeat time", 0x1017, 0, U16, "rw", 0))
    od.add_object(_compound(cod.ODRecord, "Identity", 0x1018, [
        ("Vendor-ID", U32, "ro", 0x1234, {}), ("Product code", U32, "ro", 0x401, {}),
        ("Revision number", U32, "ro", 0x10002, {}), ("Serial number", U32, "ro", 77, {})]))
    od.add_object(_compound(cod.ODRecord, "RPDO1 communication parameter", 0x1400, [
        ("COB-ID", U32, "rw", 0x200 + IO_NODE, {"raw": "$NODEID+0x200"}), ("Transmission type", U8, "rw", 0xFF, {})]))
    od.add_object(_compound(cod.ODRecord, "RPDO1 mapping parameter", 0x1600, [
        ("Mapped object 1", U32, "rw", 0x62000108, {}), ("Mapped object 2", U32, "rw", 0x64110110, {})], "rw"))
    od.add_object(_compound(cod.ODRecord, "TPDO1 communication parameter", 0x1800, [
        ("COB-ID", U32, "rw", 0x180 + IO_NODE, {"raw": "$NODEID+0x180"}), ("Transmission type", U8, "rw", 1, {}),
        ("Inhibit time", U16, "rw", 0, {}), ("Reserved", U8, "rw", 0, {}), ("Event timer", U16, "rw", 0, {})]))
    od.add_object(_compound(cod.ODRecord, "TPDO1 mapping parameter", 0x1A00, [
        (f"Mapped object {i}", U32, "rw", m, {}) for i, m in enumerate(tpdo1, 1)], "rw"))
    inputs = {"mappable": True}
    od.add_object(_compound(cod.ODArray, "Read input 8-bit", 0x6000, [
        ("Input group 1", U8, "ro", 0x5A, inputs), ("Input group 2", U8, "ro", 0x01, inputs)]))
    od.add_object(_compound(cod.ODArray, "Write output 8-bit", 0x6200, [
        ("Output group 1", U8, "rw", 0, inputs), ("Output group 2", U8, "rw", 0, inputs)]))
    od.add_object(_compound(cod.ODArray, "Read analogue input 16-bit", 0x6401, [
        ("Analogue input 1", I16, "ro", -1234, {**inputs, "raw": "-1234"}),
        ("Analogue input 2", I16, "ro", 321, inputs)]))
    limited = {"mappable": True, "low": -1000, "high": 1000}
    od.add_object(_compound(cod.ODArray, "Write analogue output 16-bit", 0x6411, [
        ("Analogue output 1", I16, "rw", 0, limited), ("Analogue output 2", I16, "rw", 0, limited)]))
    od.add_object(_var("Analogue input global interrupt enable", 0x6423, 0, cdt.BOOLEAN, "rw", 0))
    od.device_information.product_name = "IO-16 module"
    od.device_information.vendor_name = "canopen-exported"
    return od


@pytest.fixture(scope="module")
def io_eds(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("io") / "io401.eds"
    cod.export_od(_io_module(), str(path))
    return path


@pytest.fixture(scope="module")
def io_dcf(tmp_path_factory) -> Path:
    """The I/O module's DCF (canopen's ``export_od`` to ``.dcf``): node id 0x2A in its
    [DeviceComissioning], a configured output value (ParameterValue) and heartbeat."""
    od = _io_module()
    od.node_id = 0x2A
    od[0x6200][1].value = 0x3C
    od[0x1017].value = 250
    path = tmp_path_factory.mktemp("io") / "io401_node42.dcf"
    cod.export_od(od, str(path))
    return path


def _rig(channel: str, devices):
    arm = SimArm(load_scenario("planar-ideal"), lockstep=True, extra_devices=devices)
    sim_bus = open_bus(f"virtual:{channel}")
    runner = SimRunner(sim_bus, arm).start()
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)

    def close():
        net.disconnect()
        runner.stop()
        sim_bus.shutdown()
    return net, arm, close


def _received(pdo) -> threading.Event:
    ev = threading.Event()
    pdo.add_callback(lambda _p: ev.set())
    return ev


def _tpdo1_at_sync(net, node) -> list:
    """``node`` to operational, one SYNC: the values of its TPDO1 as canopen decodes them
    (its mapping read before by ``node.tpdo.read()``)."""
    got = _received(node.tpdo[1])
    node.nmt.state = "OPERATIONAL"
    net.sync.transmit()
    assert got.wait(2.0), "no TPDO1 after the SYNC"
    return [v.raw for v in node.tpdo[1].map]


def _abort(fn) -> int:
    with pytest.raises(canopen.SdoAbortedError) as exc:
        fn()
    return exc.value.code


def test_io_module_served_to_canopen_remote_node(io_eds):
    dev = load_extra_node(parse_extra_node(f"{io_eds}:{IO_NODE}"), fd=False)
    assert (dev.node_id, dev.profile, dev.name) == (IO_NODE, 401, "IO-16 module")
    net, arm, close = _rig("eds-io", [dev])
    try:
        node = canopen.RemoteNode(IO_NODE, str(io_eds))
        net.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        assert node.sdo[0x1000].raw == 0x000F0191
        assert node.sdo["Manufacturer device name"].raw == "IO-16 module"  # segmented upload
        assert node.sdo[0x6401][1].raw == -1234 and node.sdo[0x6000][2].raw == 1
        node.sdo[0x6200][2].raw = 0x81
        assert node.sdo[0x6200][2].raw == 0x81 and arm.extra[0].store.get(0x6200, 2) == 0x81
        node.sdo[0x6423].raw = True
        assert node.sdo[0x6423].raw is True
        # access rights and limits as the EDS says them
        assert _abort(lambda: node.sdo.download(0x6000, 1, b"\x01")) == 0x06010002  # ro
        assert _abort(lambda: node.sdo.download(0x1008, 0, b"x")) == 0x06010002  # const
        assert _abort(lambda: node.sdo.download(0x6411, 1, (1001).to_bytes(2, "little", signed=True))) == 0x06090031
        assert _abort(lambda: node.sdo.download(0x6411, 1, (-1001).to_bytes(2, "little", signed=True))) == 0x06090032
        assert _abort(lambda: node.sdo.upload(0x6402, 0)) == 0x06020000
        assert _abort(lambda: node.sdo.upload(0x6401, 3)) == 0x06090011
        # TPDO1 as the EDS maps it, on SYNC, decoded by canopen
        node.tpdo.read()
        assert [(v.index, v.subindex) for v in node.tpdo[1].map] == [(0x6000, 1), (0x6401, 1)]
        node.rpdo.read()
        assert _tpdo1_at_sync(net, node) == [0x5A, -1234]
        # RPDO1 (event-driven): written into the dictionary at once
        node.rpdo[1].map[0].raw = 0xA5
        node.rpdo[1].map[1].raw = -700
        node.rpdo[1].transmit()
        for _ in range(100):
            if arm.extra[0].store.get(0x6411, 1) == -700:
                break
            threading.Event().wait(0.01)
        assert node.sdo[0x6200][1].raw == 0xA5 and node.sdo[0x6411][1].raw == -700
    finally:
        close()


def test_drive_file_served_as_its_dictionary(tmp_path):
    """A CiA 402 drive's EDS (a manufacturer's, with wo/rww objects, UNSIGNED64 and TPDOs
    whose COB-ID carries bit 30): refused without ``:dictionary``; with it, canopen reads and
    writes it and decodes its TPDO1 (velocity actual value, statusword; every SYNC)."""
    with pytest.raises(DeviceFileError, match=r"e35\.eds: a CiA 402 drive .*:dictionary to serve its dictionary"):
        load_extra_node(parse_extra_node(f"{E35}:{DRIVE_NODE}"), fd=False)
    dev = load_extra_node(parse_extra_node(f"{E35}:{DRIVE_NODE}:dictionary"), fd=False)
    assert dev.profile == 402
    net, arm, close = _rig("eds-drive", [dev])
    try:
        node = canopen.RemoteNode(DRIVE_NODE, str(E35))
        net.add_node(node)
        node.sdo.RESPONSE_TIMEOUT = 1.0
        assert node.sdo[0x1008].raw == "emcl"
        assert node.sdo[0x2FFE].raw == 0x657669724420794D  # UNSIGNED64, segmented
        node.sdo[0x2FFE].raw = 7
        assert node.sdo[0x2FFE].raw == 7
        wo = next(e for e in dev.od if e.access.value == "wo")
        assert _abort(lambda: node.sdo.upload(wo.index, wo.subindex)) == 0x06010001
        assert _abort(lambda: node.sdo.download(0x6041, 0, b"\x00\x00")) == 0x06010002
        node.tpdo.read()
        assert [(v.index, v.subindex) for v in node.tpdo[1].map] == [(0x606C, 0), (0x6041, 0)]
        arm.extra[0].store.set(0x606C, 0, -4321)
        arm.extra[0].store.set(0x6041, 0, 0x0237)
        assert _tpdo1_at_sync(net, node) == [-4321, 0x0237]
    finally:
        close()


def test_dcf_gives_node_id_and_configured_values(io_dcf):
    dev = load_device_file(io_dcf)
    assert dev.node_id == 0x2A
    assert dev.od.entry(0x6200, 1).default == 0x3C and dev.od.entry(0x1017, 0).default == 250
    assert dev.od.entry(0x1800, 1).default == 0x180 + 0x2A  # $NODEID resolved on the DCF's node
    assert load_device_file(io_dcf, 0x30).od.entry(0x1800, 1).default == 0x1B0


def test_extra_node_answers_sync_after_the_group_and_as_the_reference(io_eds):
    """Sans I/O: the compiled arm answers a SYNC in its kernel call, the extra node after it;
    the same frames as the reference path."""
    frames = []
    for compiled in (True, False):
        dev = load_device_file(io_eds, IO_NODE)
        arm = SimArm(load_scenario("planar-ideal"), lockstep=True, compiled=compiled, extra_devices=[dev])
        arm.power_on(0)
        arm.handle(COB_NMT, bytes([0x01, 0]), 1)
        out = [(f.cob_id, bytes(f.data)) for k in range(1, 4)
               for f in arm.handle(COB_SYNC, bytes([k]), 1_000_000 * k)]
        assert (0x180 + IO_NODE, bytes([0x5A]) + (-1234).to_bytes(2, "little", signed=True)) in out
        frames.append(out)
    assert frames[0] == frames[1]


def test_our_dcf_of_an_imported_dictionary_passes_dcfchk_and_reads_back(io_eds, tmp_path):
    """The imported dictionary is ours in full: the DCF our writer makes of it passes lely's
    dcfchk (warnings as errors), and canopen reads it back to the same values."""
    for src, node_id in ((io_eds, IO_NODE), (E35, DRIVE_NODE)):
        dev = load_device_file(src, node_id)
        path = tmp_path / f"{src.stem}_{node_id}.dcf"
        path.write_text(generate_dcf(dev.od, node_id, path.name, eds_name=src.name, node_name=dev.name,
                                     network_name="test"), encoding="ascii")
        r = subprocess.run([sys.executable, "-W", "error", "-m", "dcf.cli", str(path)],
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and r.stderr == "", f"dcfchk {path.name}: rc {r.returncode}\n{r.stderr}"
        again = load_device_file(path)
        assert again.node_id == node_id
        assert [(e.index, e.subindex, e.dtype, e.access, e.default, e.low, e.high, e.pdo_mappable) for e in dev.od] \
            == [(e.index, e.subindex, e.dtype, e.access, e.default, e.low, e.high, e.pdo_mappable) for e in again.od]


def _edit(path: Path, tmp_path: Path, old: str, new: str, name: str = "bad.eds") -> Path:
    text = path.read_text(encoding="utf-8")
    assert old in text, old
    out = tmp_path / name
    out.write_text(text.replace(old, new, 1), encoding="utf-8")
    return out


@pytest.mark.parametrize("old, new, message", [
    ("[6423]\nParameterName=Analogue input global interrupt enable\nObjectType=0x7",
     "[6423]\nParameterName=Analogue input global interrupt enable\nObjectType=0x2",
     r"object 0x6423 is of object type DOMAIN: not supported"),
    ("DataType=0x0001", "DataType=0x0011", r"object 0x6423:0 .*data type REAL64 is not supported: one of BOOLEAN"),
    ("ParameterName=Analogue output 1\nObjectType=0x7\nDataType=0x0003\nAccessType=rw",
     "ParameterName=Analogue output 1\nObjectType=0x7\nDataType=0x0003\nAccessType=rx",
     r"object 0x6411:1 .*AccessType='rx': one of ro, wo, rw, rwr, rww, const expected"),
    ("DefaultValue=0xF0191", "DefaultValue=0xF019Z", r"object 0x1000:0 .*defaultvalue '0xF019Z' does not parse"),
    ("DefaultValue=-1234", "DefaultValue=0x-4D2", r"object 0x6401:1 .*defaultvalue '0x-4D2' does not parse"),
    ("DefaultValue=0x5A", "DefaultValue=0x15A", r"object 0x6000:1 .*value 346: 346 does not fit UNSIGNED8"),
    ("LowLimit=-1000", "LowLimit=low", r"object 0x6411:1 .*lowlimit 'low': an integer limit expected"),
    ("DefaultValue=0x60000108", "DefaultValue=0x60230108",
     r"TPDO1: 0x1A00 sub 1 maps 0x6023:1 \(8 bits\), which the node refuses"),
    ("DefaultValue=0x64010110", "DefaultValue=0x64010108", r"TPDO1: 0x1A00 sub 2 maps 0x6401:1 \(8 bits\)"),
    ("DefaultValue=0x62000108", "DefaultValue=0x60000108", r"RPDO1: 0x1600 sub 1 maps 0x6000:1"),
    ("[1001]", "[1801]", r"object 0x1001 \(error register\) missing"),
])
def test_files_that_cannot_be_served_are_refused_naming_the_object(io_eds, tmp_path, old, new, message):
    bad = _edit(io_eds, tmp_path, old, new)
    with pytest.raises(DeviceFileError, match=r"bad\.eds: " + message):
        load_device_file(bad, IO_NODE)


def test_foreign_files_refused_for_what_our_dictionary_cannot_hold(tmp_path):
    with pytest.raises(DeviceFileError, match=r"sample\.eds: object 0x3004: CompactSubObj is not supported"):
        load_device_file(DATA / "sample.eds")
    with pytest.raises(DeviceFileError, match=r"datatypes\.eds: object 0x200A:0 \(OCTET_STRING\): data type "
                                              r"OCTET_STRING is not supported"):
        load_device_file(DATA / "datatypes.eds", 1)
    with pytest.raises(DeviceFileError, match=r"e35\.eds: no node id: give one \(FILE:NODE_ID\)"):
        load_device_file(E35)
    with pytest.raises(DeviceFileError, match=r"e35\.eds: node id 128: 1\.\.127 expected"):
        load_device_file(E35, 128)
    compact = _edit(E35, tmp_path, "NrOfRXPDO=4", "CompactPDO=1\nNrOfRXPDO=4")
    with pytest.raises(DeviceFileError, match=r"CompactPDO is set: the PDO objects it implies are not supported"):
        load_device_file(compact, 5)
    garbled = _edit(E35, tmp_path, "NrOfRXPDO=4", "CompactPDO=maybe\nNrOfRXPDO=4", "garbled.eds")
    with pytest.raises(DeviceFileError, match=r"garbled\.eds: \[DeviceInfo\] CompactPDO='maybe': a number expected"):
        load_device_file(garbled, 5)
    fifth = tmp_path / "fifth.eds"
    fifth.write_text(E35.read_text(encoding="ascii").replace("[1803", "[1804"), encoding="ascii")
    with pytest.raises(DeviceFileError, match=r"fifth\.eds: object 0x1804 .*at most 4 TPDOs are served"):
        load_device_file(fifth, 5)
    with pytest.raises(DeviceFileError, match=r"x\.txt: an \.eds or \.dcf file expected"):
        load_device_file(tmp_path / "x.txt", 5)


def test_extra_node_spec_and_bus_profile(tmp_path):
    assert parse_extra_node("a.eds").node_id is None
    s = parse_extra_node("dir/a.dcf:0x10:dictionary")
    assert (s.path, s.node_id, s.dictionary) == (Path("dir/a.dcf"), 16, True)
    for bad in ("a.eds:0", "a.eds:5:6", "a.eds:joint=0", ":5"):
        with pytest.raises(ValueError, match="--extra-node"):
            parse_extra_node(bad)
    wide = tmp_path / "wide.eds"  # TPDO1 of 72 bits: a CAN FD PDO only
    cod.export_od(_io_module(tpdo1=(0x64010110, 0x64010210, 0x64110110, 0x64110210, 0x60000108)), str(wide))
    with pytest.raises(DeviceFileError, match=r"wide\.eds: TPDO1 \(0x1A00\) maps 72 bits: at most 64 on the "
                                              r"classic CAN profile"):
        load_extra_node(parse_extra_node(f"{wide}:{IO_NODE}"), fd=False)
    assert load_extra_node(parse_extra_node(f"{wide}:{IO_NODE}"), fd=True).node_id == IO_NODE


@pytest.mark.parametrize("spec, message", [
    (f"{E35}:3:dictionary", r"node id 3 is the arm's joint 3 already"),
    (f"{E35}:5", r"a CiA 402 drive"),
    (f"{DATA / 'sample.eds'}", r"CompactSubObj is not supported"),
    (f"{E35}:1:joint=2", r"node id 1 is the arm's joint 1 already"),
    (f"{E35}:5:joint=9", r"joint=9: the plant has joints 1\.\.3"),
    (f"{E35}:5:joint=0", r"joint=K with K a plant joint"),
])
def test_cli_refuses_an_extra_node_it_cannot_serve(spec, message):
    """``python -m sim_target --extra-node``: exit 2, one line naming the file, before any bus is opened."""
    r = subprocess.run([sys.executable, "-m", "sim_target", "--robot", "planar3", "--bus", "socketcan:vcan0",
                        "--extra-node", spec], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("sim_target: ") and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert re.search(message, r.stderr), r.stderr


def run_sim_target(python_exe, specs, nodes, talk) -> str:
    """``python -m sim_target --robot planar3 --bus socketcan:vcan0 --lockstep`` with an
    ``--extra-node`` for each of ``specs`` in its own process, canopen's ``nodes`` on vcan0:
    ``talk(net)`` once the first of them booted; the process's stdout after its clean exit."""
    net = canopen.Network()
    net.connect(interface="socketcan", channel="vcan0")
    sim = None
    try:
        for node in nodes:
            net.add_node(node)
        booted = threading.Event()
        nodes[0].nmt.add_heartbeat_callback(lambda state: booted.set() if state == 0 else None)
        sim = subprocess.Popen([python_exe, "-m", "sim_target", "--robot", "planar3", "--bus", "socketcan:vcan0",
                                "--lockstep", *(a for spec in specs for a in ("--extra-node", spec))],
                               cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert booted.wait(120), f"no boot-up from node 0x{nodes[0].id:02X} within 120 s"
        talk(net)
    finally:
        net.disconnect()
        if sim is not None:
            stop(sim)
    out = sim.stdout.read()
    assert sim.returncode == 0, sim.stderr.read()
    return out


@pytest.mark.vcan
def test_vcan_extra_nodes_of_a_sim_target_process(python_exe, io_dcf):
    """``python -m sim_target --robot planar3 --bus socketcan:vcan0 --extra-node DCF
    --extra-node EDS:ID:dictionary`` in its own process: both devices boot beside the arm,
    canopen reads them by SDO and decodes the I/O module's TPDO1 on its SYNC."""
    io = canopen.RemoteNode(0x2A, str(io_dcf))
    drive = canopen.RemoteNode(DRIVE_NODE, str(E35))

    def talk(net):
        for node in (io, drive):
            node.sdo.RESPONSE_TIMEOUT = 2.0
        assert io.sdo[0x6200][1].raw == 0x3C  # the DCF's ParameterValue
        assert drive.sdo[0x1008].raw == "emcl"
        io.tpdo.read()
        assert _tpdo1_at_sync(net, io) == [0x5A, -1234]
    out = run_sim_target(python_exe, [str(io_dcf), f"{E35}:{DRIVE_NODE}:dictionary"], [io, drive], talk)
    assert f"and IO-16 module (io401_node42.dcf) 42 and example (e35.eds) {DRIVE_NODE}" in out, out


def test_an_arm_node_back_from_bus_off_keeps_the_extra_node_on_the_bus(io_eds):
    """A joint's bus-off and recovery rebuild the arm's nodes in order: the extra device
    stays served (its TPDO still answers the SYNC)."""
    arm = SimArm(load_scenario("planar-ideal"), lockstep=True, compiled=True,
                 extra_devices=[load_device_file(io_eds, IO_NODE)])
    arm.power_on(0)
    arm.handle(COB_NMT, bytes([0x01, 0]), 1)
    arm.bus_off(2, 2)
    assert arm.joints[1] not in arm.nodes and arm.extra[0] in arm.nodes
    arm.back_on_bus(2, 3)
    assert arm.nodes == [*arm.joints, arm.ft, *arm.extra]
    assert 0x80 + 2 in [f.cob_id for f in arm.tick(4)]  # its EMCY 0x8140
    assert 0x180 + IO_NODE in [f.cob_id for f in arm.handle(COB_SYNC, b"\x01", 1_000_000)]
