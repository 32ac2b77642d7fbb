"""Object dictionary vs EDS and DCF files (lely's dcfchk, canopen's importer, CiA 306 fields)
vs codec layouts, and the object store's SDO checks."""
from __future__ import annotations

import configparser
import re
import struct
import subprocess
import sys
from datetime import datetime

import canopen
import pytest

from drivers.protocol import codec as c
from drivers.protocol.eds import EDS_DIR, EDS_FILES, generate_eds
from drivers.errors import SdoAbortError
from drivers.protocol.od import (
    DUMMY_TYPES,
    FT_TPDO1_MAP, FT_TPDO2_MAP, JOINT_RPDO1_MAP, JOINT_TPDO1_MAP, JOINT_TPDO2_MAP, Access,
    MappingEntry, NodeRelative, ObjectStore, ft_dictionary, joint_dictionary,
)
from drivers.protocol.constants import Abort


@pytest.mark.parametrize("name", sorted(EDS_FILES))
def test_shipped_eds_is_generated_from_the_dictionary(name):
    shipped = (EDS_DIR / name).read_text(encoding="ascii")
    assert shipped == generate_eds(EDS_FILES[name](), name), (
        f"drivers/eds/{name} is stale: run 'python -m drivers.protocol.eds'")


@pytest.mark.parametrize("name,node_id", [("lwa3_joint.eds", 3), ("ft_sensor.eds", 16), ("lwa3_fd_hub.eds", 32),
                                          ("planar3_fd_hub.eds", 32)])
def test_third_party_tool_loads_the_same_objects(name, node_id):
    """The canopen package parses the EDS into exactly our entries (type, access, default)."""
    ours = EDS_FILES[name]()
    theirs = canopen.objectdictionary.import_od(str(EDS_DIR / name), node_id)
    access_map = {"ro": Access.RO, "rw": Access.RW, "wo": Access.WO, "const": Access.CONST}
    for o in ours.objects:  # object names, as a tool shows them (records and arrays too)
        assert theirs[o.index].name == o.name, hex(o.index)
    n = 0
    for e in ours:
        obj = theirs[e.index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[e.subindex]
        assert var.data_type == int(e.dtype), (hex(e.index), e.subindex)
        assert access_map[var.access_type] is e.access, (hex(e.index), e.subindex)
        assert var.default == e.default_for(node_id), (hex(e.index), e.subindex)
        assert bool(var.pdo_mappable) == e.pdo_mappable, (hex(e.index), e.subindex)
        if e.low is not None:
            assert var.min == e.low
        if e.high is not None:
            assert var.max == e.high
        n += 1
    total = sum(len(o) if not isinstance(o, canopen.objectdictionary.ODVariable) else 1
                for o in theirs.values() if o.index >= 0x1000)
    assert n == total  # nothing in the EDS that the code does not have
    # [DummyUsage]: the tool offers exactly our dummy mapping objects (only with RPDOs)
    dummies = {o.index for o in theirs.values() if o.index < 0x1000}
    has_rpdo = any(0x1400 <= o.index < 0x1600 for o in ours.objects)
    assert dummies == (set(DUMMY_TYPES) if has_rpdo else set())


def _layout_of(mapping, od):
    return [od.entry(m.index, m.subindex).dtype for m in mapping]


def test_default_mappings_match_codec_layouts():
    """The fixed codec layouts (struct formats) are the default PDO mappings of the dictionary."""
    jod, fod = joint_dictionary(), ft_dictionary()
    D = c.DataType
    assert _layout_of(JOINT_TPDO1_MAP, jod) == [D.INTEGER32, D.INTEGER16, D.INTEGER16]
    assert _layout_of(JOINT_TPDO2_MAP, jod) == [D.UNSIGNED16, D.UNSIGNED8, D.INTEGER8]
    assert _layout_of(JOINT_RPDO1_MAP, jod) == [D.UNSIGNED16, D.INTEGER16]
    assert _layout_of(FT_TPDO1_MAP, fod) == [D.INTEGER16] * 3 + [D.UNSIGNED16]
    assert _layout_of(FT_TPDO2_MAP, fod) == [D.INTEGER16] * 3 + [D.UNSIGNED16]
    # generic packing of the mapped values gives the codec's bytes
    raw = c.pack_pdo([(D.INTEGER32, 500000), (D.INTEGER16, -1250), (D.INTEGER16, 321)])
    assert raw == c.encode_joint_tpdo1(0.5, -1.25, 3.21, 0.01)
    assert c.unpack_pdo([D.UNSIGNED16, D.INTEGER16], c.encode_joint_rpdo1(15, -1.0, 0.01)) == [15, -100]
    for m in JOINT_TPDO1_MAP + JOINT_TPDO2_MAP + JOINT_RPDO1_MAP:
        assert jod.entry(m.index, m.subindex).pdo_mappable


def test_joint_dictionary_has_design_objects():
    od = joint_dictionary()
    for idx in (0x1000, 0x1001, 0x1005, 0x1006, 0x1008, 0x1016, 0x1017, 0x1018, 0x1019, 0x1400,
                0x1600, 0x1800, 0x1A00, 0x605E, 0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x606C,
                0x6071, 0x6072, 0x6076, 0x6077, 0x607D, 0x6091):
        assert od.has_object(idx), hex(idx)
    assert od.entry(0x1000, 0).default & 0xFFFF == 402
    assert od.entry(0x1019, 0).default == 240
    assert od.entry(0x6091, 1).dtype is c.DataType.UNSIGNED32


def test_object_store_sdo_checks():
    s = ObjectStore(joint_dictionary(), 4)
    assert s.get(0x1800, 1) == 0x184
    with pytest.raises(SdoAbortError) as e:
        s.write(0x6041, 0, b"\0\0")
    assert e.value.code == Abort.READ_ONLY
    with pytest.raises(SdoAbortError) as e:
        s.read(0x5555, 0)
    assert e.value.code == Abort.NO_OBJECT
    with pytest.raises(SdoAbortError) as e:
        s.read(0x1018, 9)
    assert e.value.code == Abort.NO_SUBINDEX
    with pytest.raises(SdoAbortError) as e:
        s.write(0x1017, 0, b"\x01")
    assert e.value.code == Abort.LENGTH_TOO_LOW
    with pytest.raises(SdoAbortError) as e:
        s.write(0x6072, 0, (1001).to_bytes(2, "little"))
    assert e.value.code == Abort.VALUE_TOO_HIGH
    with pytest.raises(SdoAbortError) as e:
        s.write(0x6060, 0, (-1).to_bytes(1, "little", signed=True))
    assert e.value.code == Abort.VALUE_TOO_LOW
    s.write(0x1017, 0, (50).to_bytes(2, "little"))
    assert s.get(0x1017) == 50
    assert "0x06010002" in str(SdoAbortError(Abort.READ_ONLY, 4, 0x6041, 0))
    assert "write a read only object" in str(SdoAbortError(Abort.READ_ONLY, 4, 0x6041, 0))


def test_mapping_checks():
    s = ObjectStore(joint_dictionary(), 1)
    assert s.check_mappable(MappingEntry(0x2003, 0, 16), rpdo=True) is c.DataType.INTEGER16
    assert s.check_mappable(MappingEntry(0x0006, 0, 16), rpdo=True) is c.DataType.UNSIGNED16  # dummy
    with pytest.raises(SdoAbortError) as e:
        s.check_mappable(MappingEntry(0x1017, 0, 16), rpdo=True)
    assert e.value.code == Abort.NOT_MAPPABLE
    with pytest.raises(SdoAbortError) as e:
        s.check_mappable(MappingEntry(0x6041, 0, 16), rpdo=True)  # read-only into an RPDO
    assert e.value.code == Abort.NOT_MAPPABLE
    with pytest.raises(SdoAbortError) as e:
        s.check_mappable(MappingEntry(0x2003, 0, 32), rpdo=True)
    assert e.value.code == Abort.LENGTH_MISMATCH
    assert [m for m in s.mapping(0x1A00)] == JOINT_TPDO1_MAP


def test_the_fd_arm_hubs_default_mapping_is_the_codecs_arm_tpdo():
    """The CAN FD arm hub's TPDO1 mapping (3 entries per joint, 64 allowed by CiA 1301, then
    its joint sample status and sample counter) packs its arrays into the codec's arm TPDO,
    which is the joints' TPDO1s one after the other, then the status and counter bytes."""
    from drivers.protocol.od import HUB_MAX_MAPPED, hub_dictionary, hub_tpdo_map
    od = hub_dictionary((4, 5, 6))
    s = ObjectStore(od, 32)
    assert s.get(0x1800, 1) == 0x1A0 and s.get(0x1800, 2) == 1  # TPDO1 of node 32, every SYNC
    assert s.mapping(0x1A00) == hub_tpdo_map(3) and od.entry(0x1A00, 0).high == HUB_MAX_MAPPED == 64
    assert od.has_object(0x1A00) and od.entry(0x1A00, 64).default == 0  # mapping subs 1..64
    assert [s.get(0x2203, k) for k in (1, 2, 3)] == [4, 5, 6]  # which joint each slot holds
    counts = [(500_000, -1250, 321), (-7, 3, -32768), (2_000_000_000, 32767, 0)]
    layout = c.PdoLayout([s.check_mappable(m, rpdo=False) for m in hub_tpdo_map(3)])
    raw = layout.pack([v for joint in counts for v in joint] + [0b110, 17])  # then status and counter
    scales = (0.01, 0.05, 0.002)
    assert raw == b"".join(c.encode_joint_tpdo1(p * c.POSITION_SCALE, v * c.VELOCITY_SCALE, t * sc, sc)
                           for (p, v, t), sc in zip(counts, scales)) + bytes([0b110, 17])
    assert c.fd_padded(raw) == c.encode_fd_arm_tpdo([p * 1e-6 for p, _, _ in counts], [v * 1e-3 for _, v, _ in counts],
                                                    [t * sc for (_, _, t), sc in zip(counts, scales)], scales,
                                                    status=0b110, counter=17)
    assert hub_tpdo_map(3)[-2:] == [MappingEntry(0x2204, 0, 8), MappingEntry(0x2205, 0, 8)]
    with pytest.raises(ValueError, match="1..7 joints"):
        hub_dictionary(range(1, 9))


# --------------------------------------------------------------------------- DCFs, dcfchk, CiA 306 fields

SHIPPED_EDS = sorted(EDS_DIR.glob("*.eds"))
SHIPPED_DCF = sorted(EDS_DIR.glob("*.dcf"))


def _dcf_files():
    from sim_target.dcf import dcf_files
    return dcf_files()


def _ini(path) -> configparser.ConfigParser:
    cfg = configparser.ConfigParser(interpolation=None, strict=True)
    cfg.optionxform = str  # CiA 306 keys keep their case
    cfg.read_string(path.read_text(encoding="ascii"))
    return cfg


def test_every_shipped_eds_is_one_of_ours_and_the_planar_hub_has_one():
    assert sorted(p.name for p in SHIPPED_EDS) == sorted(EDS_FILES)
    od = EDS_FILES["planar3_fd_hub.eds"]()
    assert [od.entry(0x2203, k).default for k in (1, 2, 3)] == [1, 2, 3]
    assert od.entry(0x2203, 0).default == 3 and od.entry(0x1A00, 0).default == 3 * 3 + 2  # + status, counter


def test_shipped_dcfs_are_generated_from_each_nodes_dictionary():
    from sim_target.dcf import generate_all
    generated = generate_all()
    assert sorted(p.name for p in SHIPPED_DCF) == sorted(generated), "run 'python -m sim_target.dcf'"
    for p in SHIPPED_DCF:
        assert p.read_text(encoding="ascii") == generated[p.name], (
            f"drivers/eds/{p.name} is stale: run 'python -m sim_target.dcf'")


def test_one_dcf_per_node_of_every_shipped_robot():
    files = _dcf_files()
    by_robot = {}
    for name, (robot, eds, node) in files.items():
        by_robot.setdefault(robot, set()).add(node.node_id)
        assert eds in EDS_FILES, name
    assert by_robot == {"lwa3": {*range(1, 8), 16, 32}, "planar3": {1, 2, 3, 16, 32}}


@pytest.mark.parametrize("path", SHIPPED_EDS + SHIPPED_DCF, ids=lambda p: p.name)
def test_lely_dcfchk_accepts_every_shipped_eds_and_dcf(path):
    """lely-core's ``dcfchk`` (PyPI ``dcf-tools``: console script ``dcfchk`` = ``dcf.cli``),
    warnings as errors; an EDS is checked as node 1 (it has ``$NODEID`` defaults)."""
    node = ["-n", "1"] if path.suffix == ".eds" else []
    r = subprocess.run([sys.executable, "-W", "error", "-m", "dcf.cli", *node, str(path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stderr == "", f"dcfchk {path.name}: rc {r.returncode}\n{r.stderr}"


def test_lely_dcfchk_rejects_a_broken_dcf(tmp_path):
    """The check above can fail: a default too large for its type, an unknown key."""
    text = SHIPPED_DCF[0].read_text(encoding="ascii")
    for bad in (text.replace("[1017]\n", "[1017]\nBogusKey=1\n", 1),
                re.sub(r"(\[1017\]\n(?:.*\n)*?DefaultValue=)\w+", r"\g<1>0x10000", text, count=1)):
        assert bad != text
        p = tmp_path / "bad.dcf"
        p.write_text(bad, encoding="ascii")
        r = subprocess.run([sys.executable, "-W", "error", "-m", "dcf.cli", str(p)], capture_output=True, text=True,
                           timeout=120)
        assert r.returncode != 0, bad[:200]


_TIME = re.compile(r"(0[1-9]|1[0-2]):[0-5][0-9](AM|PM)")
_DATE = re.compile(r"(0[1-9]|1[0-2])-(0[1-9]|[12][0-9]|3[01])-[0-9]{4}")


@pytest.mark.parametrize("path", SHIPPED_EDS + SHIPPED_DCF, ids=lambda p: p.name)
def test_file_info_and_commissioning_fields_are_cia306(path):
    """What dcfchk does not check: [FileInfo] names the file, has its creation and
    modification times (CiA 306 hh:mm(AM|PM), mm-dd-yyyy) and authors; a DCF names its EDS
    (LastEDS), has [DeviceComissioning] and a ParameterValue in every object entry, an EDS
    neither."""
    cfg = _ini(path)
    fi = cfg["FileInfo"]
    assert fi["FileName"] == path.name and fi["EDSVersion"] == "4.0"
    for what in ("Creation", "Modification"):
        assert _TIME.fullmatch(fi[f"{what}Time"]), (path.name, fi[f"{what}Time"])
        assert _DATE.fullmatch(fi[f"{what}Date"]), (path.name, fi[f"{what}Date"])
    assert fi["CreatedBy"] and fi["ModifiedBy"]
    stamp = {w: datetime.strptime(fi[f"{w}Date"] + fi[f"{w}Time"], "%m-%d-%Y%I:%M%p")
             for w in ("Creation", "Modification")}
    assert stamp["Creation"] <= stamp["Modification"], path.name
    entries = [s for s in cfg.sections() if re.fullmatch(r"[0-9A-F]{4}(sub[0-9A-F]+)?", s)
               and cfg[s].get("ObjectType", "0x7") == "0x7"]
    if path.suffix == ".eds":
        assert "LastEDS" not in fi and not cfg.has_section("DeviceComissioning")
        assert not [s for s in entries if cfg.has_option(s, "ParameterValue")]
        return
    assert fi["LastEDS"] in EDS_FILES
    dc = cfg["DeviceComissioning"]
    assert 1 <= int(dc["NodeID"]) <= 127 and dc["NodeName"] and int(dc["Baudrate"]) == 1000
    assert [s for s in entries if not cfg.has_option(s, "ParameterValue")] == []
    # the DCF is its EDS's objects, entry by entry (type, access, mapping): a tool matches them
    eds = _ini(EDS_DIR / fi["LastEDS"])
    keys = ("ParameterName", "ObjectType", "DataType", "AccessType", "PDOMapping", "SubNumber")
    assert [s for s in cfg.sections() if re.fullmatch(r"[0-9A-F]{4}(sub[0-9A-F]+)?", s)] == \
        [s for s in eds.sections() if re.fullmatch(r"[0-9A-F]{4}(sub[0-9A-F]+)?", s)], path.name
    for s in entries:
        assert {k: cfg[s].get(k) for k in keys} == {k: eds[s].get(k) for k in keys}, (path.name, s)


def test_the_files_are_deterministic():
    """Regeneration gives the same bytes (no clock in the text): the times are fixed values."""
    from drivers.protocol.eds import MODIFIED
    name = "lwa3_joint.eds"
    assert generate_eds(EDS_FILES[name](), name) == generate_eds(EDS_FILES[name](), name)
    assert f"ModificationDate={MODIFIED:%m-%d-%Y}" in generate_eds(EDS_FILES[name](), name)


def test_each_dcf_carries_its_nodes_own_values():
    """canopen imports every DCF into the node's values as the node holds them at power-on
    (ParameterValue; the node id from [DeviceComissioning]); each lwa3 joint's node-specific
    objects differ from its device type's EDS defaults, which is why the DCFs exist."""
    eds_defaults = canopen.objectdictionary.import_od(str(EDS_DIR / "lwa3_joint.eds"), 1)
    differ = set()
    for name, (robot, eds, node) in _dcf_files().items():
        theirs = canopen.objectdictionary.import_od(str(EDS_DIR / name))
        assert theirs.node_id == node.node_id, name
        for e in node.store.od:
            obj = theirs[e.index]
            var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[e.subindex]
            assert var.value == node.store.get(e.index, e.subindex), (name, hex(e.index), e.subindex)
            if robot == "lwa3" and eds == "lwa3_joint.eds":
                theirs_default = eds_defaults[e.index]
                if not isinstance(theirs_default, canopen.objectdictionary.ODVariable):
                    theirs_default = theirs_default[e.subindex]
                if var.value != theirs_default.default and e.index not in (0x1400, 0x1401, 0x1800, 0x1801):
                    differ.add(e.index)
    assert {0x1008, 0x2000, 0x6076, 0x607D, 0x6091} <= differ, sorted(map(hex, differ))


def test_pdo_cob_id_defaults_are_node_relative():
    """Every PDO's default COB-ID is ``$NODEID``-relative (RPDO2's too, invalid as it powers on)."""
    for name, builder in EDS_FILES.items():
        for e in builder():
            if (0x1400 <= e.index < 0x1600 or 0x1800 <= e.index < 0x1A00) and e.subindex == 1:
                assert isinstance(e.default, NodeRelative), (name, hex(e.index))
    s = ObjectStore(joint_dictionary(), 5)
    assert s.get(0x1401, 1) == 0x8000_0305 and s.get(0x1400, 1) == 0x205
    assert "DefaultValue=$NODEID+0x80000300" in (EDS_DIR / "lwa3_joint.eds").read_text()


PROFILE_OBJECTS = {402: (0x603F, 0x6040, 0x6041, 0x6060, 0x6061, 0x6502)}
"""the objects a device type's profile (0x1000 low 16 bits) brings that the nodes have"""


@pytest.mark.parametrize("name", sorted(EDS_FILES))
def test_a_device_type_claims_only_a_profile_whose_objects_it_has(name):
    """0x1000 names a device profile only with that profile's objects (CiA 301: 0 = none);
    the F/T sensor has only manufacturer objects, so it is device type 0."""
    od = EDS_FILES[name]()
    profile = od.entry(0x1000, 0).default & 0xFFFF
    if profile == 0:
        assert not [hex(o.index) for o in od.objects if 0x6000 <= o.index < 0xA000], name
    else:
        assert profile in PROFILE_OBJECTS, f"{name}: device type claims CiA {profile} without its objects"
        assert all(od.has_object(i) for i in PROFILE_OBJECTS[profile]), name


def _sdo_download(node, nid: int, index: int, sub: int, data: bytes) -> int:
    """An expedited SDO download to ``node``, frames in and out: the abort code, or 0."""
    req = bytes([0x23 | ((4 - len(data)) << 2), index & 0xFF, index >> 8, sub]) + data.ljust(4, b"\0")
    resp = [f for f in node.handle(0x600 + nid, req, 1_000_000) if f.cob_id == 0x580 + nid]
    assert len(resp) == 1
    return struct.unpack_from("<I", resp[0].data, 4)[0] if resp[0].data[0] == 0x80 else 0


def test_start_up_writes_of_common_masters_are_accepted():
    """CODESYS, ros2_canopen and others write the interpolation period 0x60C2 and the torque
    offset 0x60B2 at start-up: accepted (0x60B2 within +-1000 per mille of the rated torque)."""
    from drivers.protocol.od import JointParams
    from sim_target.devices import JointIO, JointNode
    j = JointNode(3, JointParams(), JointIO(), period_ns=1_000_000, compiled=False)
    j.power_on(0)
    assert _sdo_download(j, 3, 0x60C2, 1, b"\x02") == 0 and j.store.get(0x60C2, 1) == 2
    assert _sdo_download(j, 3, 0x60C2, 2, struct.pack("<b", -3)) == 0 and j.store.get(0x60C2, 2) == -3
    assert _sdo_download(j, 3, 0x60B2, 0, struct.pack("<h", 0)) == 0
    assert _sdo_download(j, 3, 0x60B2, 0, struct.pack("<h", 1001)) == Abort.VALUE_TOO_HIGH
