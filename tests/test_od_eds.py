"""Object dictionary vs EDS files vs codec layouts, and the object store's SDO checks."""
from __future__ import annotations

import canopen
import pytest

from drivers.protocol import codec as c
from drivers.protocol.eds import EDS_DIR, EDS_FILES, generate_eds
from drivers.errors import SdoAbortError
from drivers.protocol.od import (
    DUMMY_TYPES,
    FT_TPDO1_MAP, FT_TPDO2_MAP, JOINT_RPDO1_MAP, JOINT_TPDO1_MAP, JOINT_TPDO2_MAP, Access,
    MappingEntry, ObjectStore, ft_dictionary, joint_dictionary,
)
from drivers.protocol.constants import Abort


@pytest.mark.parametrize("name", sorted(EDS_FILES))
def test_shipped_eds_is_generated_from_the_dictionary(name):
    shipped = (EDS_DIR / name).read_text(encoding="ascii")
    assert shipped == generate_eds(EDS_FILES[name](), name), (
        f"drivers/eds/{name} is stale: run 'python -m drivers.protocol.eds'")


@pytest.mark.parametrize("name,node_id", [("lwa3_joint.eds", 3), ("ft_sensor.eds", 16), ("lwa3_fd_hub.eds", 32)])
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
    """The CAN FD arm hub's TPDO1 mapping (3 entries per joint, 64 allowed by CiA 1301) packs
    its arrays into the codec's arm TPDO, which is the joints' TPDO1s one after the other."""
    from drivers.protocol.od import HUB_MAX_MAPPED, hub_dictionary, hub_tpdo_map
    od = hub_dictionary((4, 5, 6))
    s = ObjectStore(od, 32)
    assert s.get(0x1800, 1) == 0x1A0 and s.get(0x1800, 2) == 1  # TPDO1 of node 32, every SYNC
    assert s.mapping(0x1A00) == hub_tpdo_map(3) and od.entry(0x1A00, 0).high == HUB_MAX_MAPPED == 64
    assert od.has_object(0x1A00) and od.entry(0x1A00, 64).default == 0  # mapping subs 1..64
    assert [s.get(0x2203, k) for k in (1, 2, 3)] == [4, 5, 6]  # which joint each slot holds
    counts = [(500_000, -1250, 321), (-7, 3, -32768), (2_000_000_000, 32767, 0)]
    layout = c.PdoLayout([s.check_mappable(m, rpdo=False) for m in hub_tpdo_map(3)])
    raw = layout.pack([v for joint in counts for v in joint])
    scales = (0.01, 0.05, 0.002)
    assert raw == b"".join(c.encode_joint_tpdo1(p * c.POSITION_SCALE, v * c.VELOCITY_SCALE, t * sc, sc)
                           for (p, v, t), sc in zip(counts, scales))
    assert c.fd_padded(raw) == c.encode_fd_arm_tpdo([p * 1e-6 for p, _, _ in counts], [v * 1e-3 for _, v, _ in counts],
                                                    [t * sc for (_, _, t), sc in zip(counts, scales)], scales)
    with pytest.raises(ValueError, match="1..8 joints"):
        hub_dictionary(range(1, 10))
