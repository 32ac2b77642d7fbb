"""CiA 301 / CiA 402 details of the generic slave (drivers/slave) that third-party masters
rely on, frame by frame and with explicit times: event-driven TPDOs (inhibit time, event
timer), the transmission types a node accepts, the mode display following the mode,
quick stop option codes and asynchronous RPDOs."""
from __future__ import annotations

import struct

import pytest

from drivers.protocol.ds402 import Ds402State
from drivers.protocol.od import (
    JOINT_TPDO2_EVENT_TIMER_MS, JOINT_TPDO2_INHIBIT_100US, MODE_CST, JointParams, TX_EVENT_DRIVEN,
)
from sim_target.devices import JointIO, JointNode

NID = 3
TPDO2 = 0x280 + NID
MS = 1_000_000


def sdo_write(node: JointNode, index: int, sub: int, data: bytes, now: int):
    """Expedited SDO download; returns (abort code or 0, the other frames the node sent)."""
    req = bytes([0x23 | ((4 - len(data)) << 2), index & 0xFF, index >> 8, sub]) + data.ljust(4, b"\0")
    out = node.handle(0x600 + NID, req, now)
    resp = [f for f in out if f.cob_id == 0x580 + NID]
    assert len(resp) == 1
    abort = struct.unpack_from("<I", resp[0].data, 4)[0] if resp[0].data[0] == 0x80 else 0
    return abort, [f for f in out if f.cob_id != 0x580 + NID]


@pytest.fixture
def joint():
    j = JointNode(NID, JointParams(), JointIO(), period_ns=MS)
    j.power_on(0)
    return j


def start(j: JointNode, now: int):
    return j.handle(0x000, bytes([0x01, NID]), now)


def test_statusword_tpdo_is_event_driven_with_inhibit_time_and_event_timer(joint):
    assert joint.store.get(0x1801, 2) == TX_EVENT_DRIVEN
    out = start(joint, 0)  # entering operational: the event-driven TPDO goes out once
    assert [f.cob_id for f in out] == [TPDO2]
    assert out[0].data == bytes([0x40, 0x02, 0x00, 0x00])  # switch on disabled, remote; no error; mode 0
    assert joint.tick(1 * MS) == []  # nothing changed
    # a change is sent at once ...
    _, ev = sdo_write(joint, 0x6040, 0, b"\x06\x00", 2 * MS)
    assert [(f.cob_id, f.data[:2]) for f in ev] == [(TPDO2, b"\x21\x02")]
    # ... but not again inside the inhibit time: it is sent when the inhibit time ends
    inhibit = JOINT_TPDO2_INHIBIT_100US * 100_000
    _, ev = sdo_write(joint, 0x6040, 0, b"\x07\x00", 2 * MS + inhibit // 2)
    assert ev == []
    assert joint.tick(2 * MS + inhibit - 1) == []
    late = joint.tick(2 * MS + inhibit)
    assert [(f.cob_id, f.data[:2]) for f in late] == [(TPDO2, b"\x33\x02")]
    # without a change, every event timer
    t0 = 2 * MS + inhibit
    assert [f for f in joint.tick(t0 + JOINT_TPDO2_EVENT_TIMER_MS * MS - 1) if f.cob_id == TPDO2] == []
    rep = [f for f in joint.tick(t0 + JOINT_TPDO2_EVENT_TIMER_MS * MS) if f.cob_id == TPDO2]
    assert [f.data[:2] for f in rep] == [b"\x33\x02"]
    # an event-driven TPDO is never sent on SYNC, and not before operational
    assert [f for f in joint.handle(0x080, b"", t0 + JOINT_TPDO2_EVENT_TIMER_MS * MS + 1) if f.cob_id == TPDO2] == []
    joint.handle(0x000, bytes([0x80, NID]), t0 + 200 * MS)  # pre-operational
    assert [f for f in joint.tick(t0 + 400 * MS) if f.cob_id == TPDO2] == []


def test_transmission_type_0_sends_the_statusword_only_at_the_sync_after_a_change(joint):
    """What our own master configures at bring-up (DESIGN 3.2)."""
    for sub, data in ((1, struct.pack("<I", 0x8000_0000 | TPDO2)), (2, b"\x00"), (1, struct.pack("<I", TPDO2))):
        assert sdo_write(joint, 0x1801, sub, data, 0)[0] == 0
    assert start(joint, 0) == []
    assert [f.cob_id for f in joint.handle(0x080, b"", MS)].count(TPDO2) == 1  # first SYNC: sent
    assert [f.cob_id for f in joint.handle(0x080, b"", 2 * MS)].count(TPDO2) == 0  # unchanged
    assert sdo_write(joint, 0x6040, 0, b"\x06\x00", 2 * MS)[1] == []  # a change: not at once
    assert all(f.cob_id != TPDO2 for f in joint.tick(500 * MS))  # no event, no timer
    assert [f.cob_id for f in joint.handle(0x080, b"", 501 * MS)].count(TPDO2) == 1


@pytest.mark.parametrize("ttype, abort", [(0xF1, 0x06090030), (0xFB, 0x06090030), (0xFC, 0x06090030),
                                          (0xFD, 0x06090030), (0xFE, 0), (0xFF, 0), (0, 0), (240, 0)])
def test_reserved_and_rtr_only_transmission_types_are_refused(joint, ttype, abort):
    assert sdo_write(joint, 0x1800, 2, bytes([ttype]), 0)[0] == abort
    assert joint.store.get(0x1800, 2) == (ttype if not abort else 1)


def test_mode_display_follows_the_mode_at_once(joint):
    assert sdo_write(joint, 0x6060, 0, bytes([MODE_CST]), 0)[0] == 0
    assert joint.store.get(0x6061) == MODE_CST
    assert sdo_write(joint, 0x6060, 0, bytes([3]), 0)[0] == 0x06090030  # not offered: display unchanged
    assert joint.store.get(0x6061) == MODE_CST
    for cw in (0x06, 0x07, 0x0F):
        sdo_write(joint, 0x6040, 0, bytes([cw, 0]), 0)
    assert joint.state is Ds402State.OPERATION_ENABLED
    # leaving the only torque mode while producing torque: refused, device state
    assert sdo_write(joint, 0x6060, 0, b"\x00", 0)[0] == 0x08000022
    assert joint.store.get(0x6061) == MODE_CST
    sdo_write(joint, 0x6040, 0, b"\x06\x00", 0)
    assert sdo_write(joint, 0x6060, 0, b"\x00", 0)[0] == 0
    assert joint.store.get(0x6061) == 0


@pytest.mark.parametrize("option, final", [(0, Ds402State.SWITCH_ON_DISABLED), (2, Ds402State.SWITCH_ON_DISABLED),
                                           (4, Ds402State.SWITCH_ON_DISABLED), (5, Ds402State.QUICK_STOP_ACTIVE),
                                           (6, Ds402State.QUICK_STOP_ACTIVE), (8, Ds402State.QUICK_STOP_ACTIVE)])
def test_quick_stop_option_code(joint, option, final):
    assert joint.store.get(0x605A) == 6  # default: stay in quick stop active
    assert sdo_write(joint, 0x605A, 0, struct.pack("<h", option), 0)[0] == 0
    sdo_write(joint, 0x6060, 0, bytes([MODE_CST]), 0)
    for cw in (0x06, 0x07, 0x0F):
        sdo_write(joint, 0x6040, 0, bytes([cw, 0]), 0)
    assert joint.io.brake_released
    sdo_write(joint, 0x6040, 0, b"\x02\x00", 0)
    assert joint.state is final and not joint.io.brake_released
    assert sdo_write(joint, 0x605A, 0, struct.pack("<h", 9), 0)[0] == 0x06090031


def test_asynchronous_rpdo_is_applied_on_arrival_synchronous_at_the_next_sync(joint):
    sdo_write(joint, 0x6060, 0, bytes([MODE_CST]), 0)
    start(joint, 0)
    rpdo1 = 0x200 + NID
    joint.handle(rpdo1, bytes([0x06, 0, 0, 0]), MS)  # type 1: latched
    assert joint.state is Ds402State.SWITCH_ON_DISABLED
    joint.handle(0x080, b"", 2 * MS)
    assert joint.state is Ds402State.READY_TO_SWITCH_ON
    for sub, data in ((1, struct.pack("<I", 0x8000_0000 | rpdo1)), (2, b"\xFF"), (1, struct.pack("<I", rpdo1))):
        assert sdo_write(joint, 0x1400, sub, data, 3 * MS)[0] == 0
    out = joint.handle(rpdo1, bytes([0x07, 0, 0, 0]), 4 * MS)  # type 0xFF: at once, statusword event follows
    assert joint.state is Ds402State.SWITCHED_ON
    assert [f.data[:2] for f in out if f.cob_id == TPDO2] == [b"\x33\x02"]


def test_synchronous_rpdos_without_a_sync_keep_one_value_per_object(joint):
    """RPDOs that arrive without SYNCs (a stalled or foreign master) are held one value per
    mapped object, the latest winning at the next SYNC: 10,000 of them hold 2 values, not
    20,000 (held as a list, each RPDO copied the whole list: quadratic time)."""
    sdo_write(joint, 0x6060, 0, bytes([MODE_CST]), 0)
    start(joint, 0)
    rpdo1 = 0x200 + NID
    for k in range(10_000):
        joint.handle(rpdo1, struct.pack("<Hh", 0x06, k % 1000), MS)
    assert len(joint._latched) == 2  # controlword 0x6040, target torque 0x2003
    joint.handle(0x080, b"", 2 * MS)
    assert joint.state is Ds402State.READY_TO_SWITCH_ON and joint.store.get(0x2003) == 999
    assert joint._latched is None


def test_an_unused_mapping_entry_may_be_cleared_but_not_counted(joint):
    assert sdo_write(joint, 0x1800, 1, struct.pack("<I", 0x8000_0000 | 0x180 + NID), 0)[0] == 0
    assert sdo_write(joint, 0x1A00, 0, b"\x00", 0)[0] == 0
    assert sdo_write(joint, 0x1A00, 4, struct.pack("<I", 0), 0)[0] == 0  # its default: accepted
    assert sdo_write(joint, 0x1A00, 4, struct.pack("<I", 0x1234_0010), 0)[0] == 0x06020000  # no such object
    assert sdo_write(joint, 0x1A00, 0, b"\x04", 0)[0] == 0x06020000  # sub 4 (0x0000:00) counted: refused
    assert sdo_write(joint, 0x1A00, 0, b"\x03", 0)[0] == 0


def test_sync_counter_overflow_changes_only_while_the_cycle_period_is_zero(joint):
    assert sdo_write(joint, 0x1006, 0, struct.pack("<I", 1000), 0)[0] == 0
    assert sdo_write(joint, 0x1019, 0, b"\x00", 0)[0] == 0x08000022
    assert sdo_write(joint, 0x1006, 0, struct.pack("<I", 0), 0)[0] == 0
    assert sdo_write(joint, 0x1019, 0, b"\x00", 0)[0] == 0 and joint.store.get(0x1019) == 0


def test_mode_written_by_an_rpdo_is_displayed_and_a_refused_one_counted(joint):
    rpdo2 = 0x300 + NID
    assert sdo_write(joint, 0x1601, 1, struct.pack("<I", 0x6060_0008), 0)[0] == 0
    assert sdo_write(joint, 0x1601, 0, b"\x01", 0)[0] == 0
    assert sdo_write(joint, 0x1401, 1, struct.pack("<I", rpdo2), 0)[0] == 0
    start(joint, 0)
    joint.handle(rpdo2, bytes([MODE_CST]), MS)
    assert joint.store.get(0x6061) == 0  # synchronous: at the next SYNC
    out = joint.handle(0x080, b"", 2 * MS)
    assert joint.store.get(0x6060) == joint.store.get(0x6061) == MODE_CST
    assert [f.data[3] for f in out if f.cob_id == TPDO2] == [MODE_CST]  # the display change is an event
    joint.handle(rpdo2, bytes([4]), 3 * MS)  # a mode this drive does not offer
    joint.handle(0x080, b"", 4 * MS)
    assert joint.store.get(0x6061) == MODE_CST and joint.counters["refused_mode"] == 1


def test_a_new_sync_cob_id_and_a_remapped_tpdo_cob_id_take_effect_at_once(joint):
    """The node keeps the SYNC COB-ID (0x1005) and its PDOs' COB-IDs at hand (not read per
    frame): an SDO write of either takes effect with the next frame, and a reset
    communication brings the defaults back."""
    start(joint, 0)
    tpdo1 = [f.cob_id for f in joint.handle(0x080, b"\x01", 1 * MS)]
    assert 0x180 + NID in tpdo1
    assert sdo_write(joint, 0x1005, 0, struct.pack("<I", 0x081), 2 * MS)[0] == 0
    assert joint.handle(0x080, b"\x02", 3 * MS) == []  # no longer the SYNC
    assert 0x180 + NID in [f.cob_id for f in joint.handle(0x081, b"\x02", 4 * MS)]
    # TPDO1 to another COB-ID: invalid, new id, valid again (CiA 301)
    assert sdo_write(joint, 0x1800, 1, struct.pack("<I", 0x8000_0000 | (0x180 + NID)), 5 * MS)[0] == 0
    assert sdo_write(joint, 0x1800, 1, struct.pack("<I", 0x8000_0000 | 0x1A5), 5 * MS)[0] == 0
    assert sdo_write(joint, 0x1800, 1, struct.pack("<I", 0x1A5), 5 * MS)[0] == 0
    ids = [f.cob_id for f in joint.handle(0x081, b"\x03", 6 * MS)]
    assert 0x1A5 in ids and 0x180 + NID not in ids
    joint.handle(0x000, bytes([0x82, NID]), 7 * MS)  # reset communication: the defaults
    start(joint, 8 * MS)
    assert 0x180 + NID in [f.cob_id for f in joint.handle(0x080, b"\x04", 9 * MS)]


@pytest.mark.parametrize("fd", [False, True])
def test_pdo_length_limit_and_padding_follow_the_bus_profile(fd):
    """Classic CAN: a mapping over 64 bits is refused (0x06040042), a frame over 8 bytes is
    malformed. CAN FD (CiA 1301): up to 512 bits; a 10-byte TPDO goes out padded to 12
    bytes, an RPDO padded to the next FD length is taken without complaint."""
    j = JointNode(NID, JointParams(), JointIO(), period_ns=MS, fd=fd)
    j.power_on(0)
    u32 = lambda v: struct.pack("<I", v)
    assert sdo_write(j, 0x1800, 1, u32(0x8000_0000 | 0x180 + NID), 0)[0] == 0
    assert sdo_write(j, 0x1A00, 0, b"\x00", 0)[0] == 0
    for k, e in enumerate((0x6064_0020, 0x606C_0020, 0x2002_0010), 1):  # 80 bits: q, dq (INT32), tau
        assert sdo_write(j, 0x1A00, k, u32(e), 0)[0] == 0
    assert sdo_write(j, 0x1A00, 0, b"\x03", 0)[0] == (0 if fd else 0x06040042)
    if not fd:
        assert j.handle(0x200 + NID, bytes(12), 0) == [] and j.counters["malformed"] == 1
        return
    assert sdo_write(j, 0x1800, 1, u32(0x180 + NID), 0)[0] == 0
    start(j, 0)
    tpdo1 = [f for f in j.handle(0x080, b"\x01", MS) if f.cob_id == 0x180 + NID]
    assert len(tpdo1) == 1 and len(tpdo1[0].data) == 12 and tpdo1[0].data[10:] == b"\0\0"
    # RPDO1 mapped to 10 bytes (dummies of 32 and 16 bits, controlword, torque): 12 on the wire
    assert sdo_write(j, 0x1400, 1, u32(0x8000_0000 | 0x1F0), 0)[0] == 0
    assert sdo_write(j, 0x1600, 0, b"\x00", 0)[0] == 0
    for k, e in enumerate((0x0007_0020, 0x0006_0010, 0x6040_0010, 0x2003_0010), 1):
        assert sdo_write(j, 0x1600, k, u32(e), 0)[0] == 0
    assert sdo_write(j, 0x1600, 0, b"\x04", 0)[0] == 0
    assert sdo_write(j, 0x1400, 1, u32(0x1F0), 0)[0] == 0
    j.handle(0x1F0, bytes(6) + struct.pack("<Hh", 0x06, 123) + bytes(2), 2 * MS)  # 10 mapped + 2 padding
    j.handle(0x080, b"\x02", 2 * MS)  # synchronous: latched at the next SYNC
    assert j.store.get(0x2003) == 123 and j.counters["rpdo_too_long"] == 0
    j.handle(0x1F0, bytes(6) + struct.pack("<Hh", 0x06, 124) + bytes(6), 3 * MS)  # 16: beyond the padding
    assert j.counters["rpdo_too_long"] == 1 and j.counters["malformed"] == 0


def test_the_arm_routes_each_frame_by_its_nodes_present_cob_ids():
    """SimArm asks each node once per COB-ID whether a frame concerns it and keeps the
    answer: an SDO write of a node's SYNC COB-ID to one that nobody wanted re-routes at once
    (that node answers the new SYNC only, the others the old one), and a node taken off the
    bus hears nothing."""
    from scenario import load_scenario
    from sim_target.arm import SimArm
    arm = SimArm(load_scenario("planar-ideal", ()), lockstep=True)
    arm.power_on(0)
    arm.handle(0x000, bytes([0x01, 0]), 0)  # NMT start all
    tpdo1s = lambda frames: sorted(f.cob_id for f in frames if 0x181 <= f.cob_id <= 0x183)  # noqa: E731
    assert tpdo1s(arm.handle(0x080, b"\x01", MS)) == [0x181, 0x182, 0x183]
    assert arm.handle(0x100, b"\x01", MS) == []  # nobody's: so remembered
    req = bytes([0x23, 0x05, 0x10, 0]) + struct.pack("<I", 0x100)  # node 2: SYNC COB-ID 0x100
    assert [f.data[0] for f in arm.handle(0x602, req, 2 * MS) if f.cob_id == 0x582] == [0x60]
    assert tpdo1s(arm.handle(0x080, b"\x02", 3 * MS)) == [0x181, 0x183]
    assert tpdo1s(arm.handle(0x100, b"\x02", 3 * MS)) == [0x182]
    other = arm.joints[0].counters["other_traffic"]
    arm.handle(0x100, b"\x03", 4 * MS)
    assert arm.joints[0].counters["other_traffic"] == other + 1  # not its SYNC: counted, ignored
    arm.nodes.remove(arm.joints[2])
    assert tpdo1s(arm.handle(0x080, b"\x04", 5 * MS)) == [0x181]


def test_the_producer_heartbeat_time_written_over_sdo_takes_effect_at_once(joint):
    """0x1017 is kept at hand (not read per tick): an SDO write changes the heartbeat
    production with the next tick, 0 stops it, and a reset communication brings the
    default (100 ms) back."""
    hb = lambda frames: [f for f in frames if f.cob_id == 0x700 + NID]  # noqa: E731
    start(joint, 0)
    assert hb(joint.tick(100 * MS)) and not hb(joint.tick(150 * MS))
    assert sdo_write(joint, 0x1017, 0, struct.pack("<H", 10), 150 * MS)[0] == 0
    assert len(hb(joint.tick(151 * MS))) == 1  # 51 ms since the last: at once
    assert hb(joint.tick(155 * MS)) == [] and len(hb(joint.tick(161 * MS))) == 1
    assert sdo_write(joint, 0x1017, 0, struct.pack("<H", 0), 161 * MS)[0] == 0
    assert not any(hb(joint.tick(t * MS)) for t in range(170, 1000, 10))
    joint.handle(0x000, bytes([0x82, NID]), 1000 * MS)  # reset communication: 0x1017 = 100 ms again
    assert joint.store.get(0x1017) == 100
    assert hb(joint.tick(1100 * MS)) and not hb(joint.tick(1150 * MS))
