"""The PDO layouts come from the object dictionary: a mapping the codec does not fill, or
an entry whose length is not its type's, is refused with what differs."""
import pytest

from drivers.protocol import pdo
from drivers.protocol.od import (
    JOINT_TPDO1_MAP, POSITION_ACTUAL_INDEX, TORQUE_PDO_INDEX, VELOCITY_PDO_INDEX, MappingEntry, joint_dictionary,
    mapped_types,
)


def test_a_mapping_other_than_the_objects_the_codec_fills_is_refused_naming_both():
    od = joint_dictionary()
    swapped = [JOINT_TPDO1_MAP[0], JOINT_TPDO1_MAP[2], JOINT_TPDO1_MAP[1]]
    with pytest.raises(ValueError, match=r"the codec fills 0x6064:0, 0x2001:0, 0x2002:0, "
                                         r"the mapping maps 0x6064:0, 0x2002:0, 0x2001:0"):
        pdo.mapped_layout(od, swapped, ((POSITION_ACTUAL_INDEX, 0), (VELOCITY_PDO_INDEX, 0), (TORQUE_PDO_INDEX, 0)))


def test_a_mapping_entry_whose_length_is_not_its_types_or_whose_object_is_missing_is_refused():
    od = joint_dictionary()
    with pytest.raises(ValueError, match=r"0x6064:0 maps 16 bits, its type INTEGER32 has 32"):
        mapped_types(od, [MappingEntry(POSITION_ACTUAL_INDEX, 0, 16)])
    with pytest.raises(ValueError, match=r"the joint dictionary: it has no object 0x2100:1"):
        mapped_types(od, [MappingEntry(0x2100, 1, 16)])


def test_the_layouts_follow_the_dictionarys_types_and_offsets():
    assert pdo.JOINT_TPDO1.struct.format == "<ihh" and pdo.JOINT_TPDO1.offsets == (0, 4, 6)
    assert pdo.arm_tpdo_layout(3).struct.format == "<" + "ihh" * 3 + "BB"  # the joints, then status and counter
    assert pdo.FT_TPDO1.size == pdo.FT_TPDO2.size == 8 and pdo.JOINT_RPDO1.offsets == (0, 2)


def test_the_compiled_master_decodes_the_codecs_bytes_at_its_offsets():
    from drivers.protocol import master_kernels as mk
    assert (mk.POS_AT, mk.VEL_AT, mk.TAU_AT) == pdo.JOINT_TPDO1.offsets
    assert mk.decodes_the_codecs_bytes()
