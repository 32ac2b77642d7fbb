"""CiA 301 / CiA 402 details of the generic slave (drivers/slave) that third-party masters
rely on, frame by frame and with explicit times: event-driven TPDOs (inhibit time, event
timer), the transmission types a node accepts, the mode display following the mode,
quick stop option codes and asynchronous RPDOs."""
from __future__ import annotations

import struct

import pytest

from drivers.protocol.ds402 import Ds402State
from drivers.protocol.od import (
    JOINT_TPDO2_EVENT_TIMER_MS, JOINT_TPDO2_INHIBIT_100US, MODE_CSP, MODE_CST, MODE_CSV, JointParams, TX_EVENT_DRIVEN,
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
    assert [(f.cob_id, f.data[:2]) for f in ev] == [(TPDO2, b"\x31\x02")]  # ready to switch on, voltage enabled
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


# ---------------------------------------------------------------------- issue 32: the findings

SDO_TX = 0x580 + NID
RPDO1 = 0x200 + NID
EMCY = 0x080 + NID
u32 = lambda v: struct.pack("<I", v)  # noqa: E731


def sdo_raw(node, req: bytes, now: int) -> bytes:
    """One SDO request frame in, its answer out."""
    resp = [f.data for f in node.handle(0x600 + NID, req, now) if f.cob_id == SDO_TX]
    assert len(resp) == 1
    return bytes(resp[0])


def abort_of(resp: bytes) -> tuple[int, int, int] | None:
    """(index, sub-index, code) of an SDO abort answer, else None."""
    return struct.unpack("<HBI", resp[1:8]) if resp[0] == 0x80 else None


def emcys(frames) -> list[tuple[int, int, bytes]]:
    """(code, error register, manufacturer bytes) of the node's EMCY frames."""
    return [(struct.unpack_from("<H", f.data)[0], f.data[2], bytes(f.data[3:8])) for f in frames if f.cob_id == EMCY]


def enable(j: JointNode, now: int, *, by_sdo: bool = True, mode: int = MODE_CST) -> None:
    assert sdo_write(j, 0x6060, 0, bytes([mode]), now)[0] == 0
    for cw in (0x06, 0x07, 0x0F):
        sdo_write(j, 0x6040, 0, bytes([cw, 0]), now)
    assert j.state is Ds402State.OPERATION_ENABLED


def map_rpdo1_target(j: JointNode, entry: int) -> None:
    """RPDO1 = 0x6040 + ``entry`` (a mapping entry as a UNSIGNED32), by CiA 301's procedure:
    the PDO invalid, its count 0, the entry, the count, valid again."""
    assert sdo_write(j, 0x1400, 1, u32(0x8000_0000 | RPDO1), 0)[0] == 0
    assert sdo_write(j, 0x1600, 0, b"\x00", 0)[0] == 0
    assert sdo_write(j, 0x1600, 2, u32(entry), 0)[0] == 0
    assert sdo_write(j, 0x1600, 0, b"\x02", 0)[0] == 0
    assert sdo_write(j, 0x1400, 1, u32(RPDO1), 0)[0] == 0


@pytest.fixture
def rt_joint():
    """A joint paced by real time (its watchdogs run)."""
    j = JointNode(NID, JointParams(), JointIO(), period_ns=MS, realtime=True)
    j.power_on(0)
    return j


# --- SDO

@pytest.mark.parametrize("index, data, value", [(0x6060, bytes([MODE_CST, 0xAA, 0xBB, 0xCC]), MODE_CST),
                                                (0x1017, struct.pack("<H", 250) + b"\xAA\xBB", 250)])
def test_expedited_download_without_size_indication_uses_the_objects_length(joint, index, data, value):
    """Command 0x22 (expedited, no size): CiA 301 allows it, the object's own length counts."""
    resp = sdo_raw(joint, bytes([0x22, index & 0xFF, index >> 8, 0]) + data, 0)
    assert resp[0] == 0x60, abort_of(resp)
    assert joint.store.get(index) == value


def test_master_sdo_client_takes_an_expedited_upload_without_size_indication():
    """The mirror case: a server answering 0x42 (4 data bytes, no size) to a 1- or 2-byte object."""
    from drivers.master.sdo_client import SdoClient
    from drivers.protocol.datatypes import DataType

    class Wire:  # the bus as the client sees it: each request answered by a server of our own rules
        now = 0

        def __init__(self, answer):
            self.answer, self.client = answer, None

        def send(self, frame):
            self.client.on_response(NID, self.answer(frame.data))

        def clock(self):
            return self.now

        def lose(self, nodes):
            return nodes

    wire = Wire(lambda req: bytes([0x42]) + bytes(req[1:4]) + bytes([MODE_CST, 0xAA, 0xBB, 0xCC]))
    client = SdoClient(wire, lambda s: None, 0.1)
    wire.client = client
    assert client.read_value(NID, 0x6061, 0, DataType.INTEGER8) == MODE_CST
    wire.answer = lambda req: bytes([0x42]) + bytes(req[1:4]) + struct.pack("<H", 100) + b"\xAA\xBB"
    assert client.read_value(NID, 0x1017, 0, DataType.UNSIGNED16) == 100


@pytest.mark.parametrize("index, code", [(0x1008, 0x06010002), (0x5FFF, 0x06020000)])
def test_segmented_download_to_a_const_or_missing_object_is_aborted_at_its_initiate(joint, index, code):
    resp = sdo_raw(joint, bytes([0x21, index & 0xFF, index >> 8, 0]) + u32(20), 0)
    assert abort_of(resp) == (index, 0, code)


@pytest.mark.parametrize("request_byte", [0xC6, 0xA4])  # block download initiate (size), block upload initiate
def test_a_block_transfer_request_to_a_missing_object_is_aborted_with_the_index_asked(joint, request_byte):
    resp = sdo_raw(joint, bytes([request_byte, 0xFF, 0x5F, 0]) + u32(2), 0)
    assert abort_of(resp) == (0x5FFF, 0, 0x06020000)


# --- objects

def test_sync_counter_overflow_1_is_reserved(joint):
    assert sdo_write(joint, 0x1019, 0, b"\x01", 0)[0] == 0x06090030
    assert sdo_write(joint, 0x1019, 0, b"\x02", 0)[0] == 0 and joint.store.get(0x1019) == 2


@pytest.mark.parametrize("cob", [0x000, 0x001, 0x07F, 0x080, 0x080 + NID, 0x101, 0x581, 0x580 + NID, 0x600 + NID,
                                 0x601, 0x6E0, 0x701, 0x77F, 0x7E5])
def test_restricted_pdo_cob_ids_are_refused(joint, cob):
    """CiA 301's restricted CAN-IDs, the node's SYNC (0x080) and its EMCY: 0x06090030, also for an invalid PDO."""
    for comm in (0x1400, 0x1800):
        assert sdo_write(joint, comm, 1, u32(0x8000_0000 | cob), 0)[0] == 0x06090030, hex(comm)
    assert sdo_write(joint, 0x1800, 1, u32(0x8000_0000 | 0x1A5), 0)[0] == 0  # an unrestricted id: taken


@pytest.mark.parametrize("bits", [0x4000_0000, 0x2000_0000])
def test_sync_cob_id_with_the_producer_or_extended_bit_is_refused(joint, bits):
    """0x1005 bit 30: this node would generate SYNC (no node here can); bit 29: a 29-bit id."""
    assert sdo_write(joint, 0x1005, 0, u32(bits | 0x080), 0)[0] == 0x06090030
    assert joint.store.get(0x1005) == 0x080


@pytest.mark.parametrize("sub", [3, 6])
def test_inhibit_time_and_sync_start_change_only_while_the_pdo_is_invalid(joint, sub):
    data = struct.pack("<H", 5) if sub == 3 else b"\x05"
    assert sdo_write(joint, 0x1800, sub, data, 0)[0] == 0x06090030
    assert sdo_write(joint, 0x1800, 1, u32(0x8000_0000 | 0x180 + NID), 0)[0] == 0
    assert sdo_write(joint, 0x1800, sub, data, 0)[0] == 0 and joint.store.get(0x1800, sub) == 5


def test_emcy_cob_id_object_names_the_emcy_the_node_sends(joint):
    assert joint.store.get(0x1014) == EMCY
    assert sdo_write(joint, 0x1014, 0, u32(0x100), 0)[0] == 0x06010002


def test_several_consumer_heartbeat_entries_node_id_0_unused_a_second_for_one_node_refused(rt_joint):
    j = rt_joint
    assert sdo_write(j, 0x1016, 1, u32(127 << 16 | 100), 0)[0] == 0  # the master
    assert sdo_write(j, 0x1016, 2, u32(5 << 16 | 50), 0)[0] == 0  # another node
    assert sdo_write(j, 0x1016, 3, u32(0 << 16 | 10), 0)[0] == 0  # node id 0: accepted, not used
    assert sdo_write(j, 0x1016, 4, u32(5 << 16 | 80), 0)[0] == 0x06040043  # node 5 twice
    assert sdo_write(j, 0x1016, 4, u32(1 << 24 | 6 << 16 | 80), 0)[0] == 0x06090030  # reserved bits
    sdo_write(j, 0x6040, 0, b"\x06\x00", 0)  # switched on: the power stage the 0x6007 reaction acts on
    sdo_write(j, 0x6040, 0, b"\x07\x00", 0)
    start(j, 0)
    j.handle(0x77F, b"\x05", 1 * MS)
    j.handle(0x705, b"\x05", 1 * MS)
    assert emcys(j.tick(40 * MS)) == []
    j.handle(0x77F, b"\x05", 45 * MS)  # the master goes on, node 5 falls silent
    out = emcys(j.tick(52 * MS))
    assert [(c, m[0]) for c, m in [(c, m) for c, _, m in out]] == [(0x8130, 5)]  # the lost node's id
    assert j.state is Ds402State.FAULT  # 0x6007 = 1 (default): fault
    assert emcys(j.tick(60 * MS)) == []  # once, not at every tick


# --- PDOs

def test_an_rpdo_of_the_wrong_length_is_an_emcy(joint):
    start(joint, 0)
    out = emcys(joint.handle(RPDO1, b"\x06\x00\x01", MS))  # 3 bytes, the mapping has 4
    assert [c for c, _, _ in out] == [0x8210]
    assert emcys(joint.handle(RPDO1, b"\x06\x00\x01", MS)) == []  # once per run of them
    assert emcys(joint.handle(RPDO1, b"\x06\x00\x01\x00", MS)) == []  # a good one ends the run
    out = emcys(joint.handle(RPDO1, b"\x06\x00\x01\x00\x00", MS))  # 5 bytes
    assert [c for c, _, _ in out] == [0x8220]
    joint.handle(0x080, b"", 2 * MS)
    assert joint.state is Ds402State.READY_TO_SWITCH_ON  # the first 4 bytes were used


def _tpdo1_syncs(node, counters, now0=MS) -> list[int]:
    sent = []
    for k, counter in enumerate(counters):
        if any(f.cob_id == 0x180 + NID for f in node.handle(0x080, bytes([counter]), now0 + k * MS)):
            sent.append(k + 1)
    return sent


@pytest.mark.parametrize("compiled", [False, True])
def test_a_tpdo_of_type_n_goes_every_nth_sync_whatever_the_counter_overflow(compiled):
    """0x1019 = 10, type 4: every 4th SYNC after the start, not at the counter's multiples
    of 4 (which gave intervals 4, 6, 4, 6)."""
    j = JointNode(NID, JointParams(), JointIO(), period_ns=MS, compiled=compiled)
    j.power_on(0)
    assert sdo_write(j, 0x1019, 0, b"\x0A", 0)[0] == 0
    assert sdo_write(j, 0x1800, 1, u32(0x8000_0000 | 0x180 + NID), 0)[0] == 0
    assert sdo_write(j, 0x1800, 2, b"\x04", 0)[0] == 0
    assert sdo_write(j, 0x1800, 1, u32(0x180 + NID), 0)[0] == 0
    start(j, 0)
    counters = [(k % 10) + 1 for k in range(2, 26)]  # the master's counter is at 3 when the node starts
    sent = _tpdo1_syncs(j, counters)
    assert sent == [4, 8, 12, 16, 20, 24]


@pytest.mark.parametrize("compiled", [False, True])
def test_a_tpdo_with_a_sync_start_value_starts_at_that_counter(compiled):
    j = JointNode(NID, JointParams(), JointIO(), period_ns=MS, compiled=compiled)
    j.power_on(0)
    assert sdo_write(j, 0x1019, 0, b"\x0A", 0)[0] == 0
    assert sdo_write(j, 0x1800, 1, u32(0x8000_0000 | 0x180 + NID), 0)[0] == 0
    assert sdo_write(j, 0x1800, 2, b"\x04", 0)[0] == 0
    assert sdo_write(j, 0x1800, 6, b"\x07", 0)[0] == 0
    assert sdo_write(j, 0x1800, 1, u32(0x180 + NID), 0)[0] == 0
    start(j, 0)
    counters = [(k % 10) + 1 for k in range(2, 20)]  # 3, 4, ..., 10, 1, ...
    sent = _tpdo1_syncs(j, counters)
    assert [counters[k - 1] for k in sent][0] == 7 and sent == [5, 9, 13, 17]


# --- CiA 402

def test_a_controlword_by_rpdo_is_stored_in_0x6040(joint):
    sdo_write(joint, 0x6060, 0, bytes([MODE_CST]), 0)
    start(joint, 0)
    for k, cw in enumerate((0x06, 0x07, 0x0F), 1):
        joint.handle(RPDO1, struct.pack("<Hh", cw, 0), k * MS)
        joint.handle(0x080, b"", k * MS)
    assert joint.state is Ds402State.OPERATION_ENABLED
    resp = sdo_raw(joint, bytes([0x40, 0x40, 0x60, 0]) + bytes(4), 5 * MS)
    assert resp[0] == 0x4B and struct.unpack_from("<H", resp, 4)[0] == 0x0F


def test_statusword_bits_4_11_12_follow_the_state_the_mode_and_the_clamp(joint):
    sdo_write(joint, 0x6060, 0, bytes([MODE_CST]), 0)
    sdo_write(joint, 0x6040, 0, b"\x06\x00", 0)
    assert joint.store.get(0x6041) & 0x0010  # bit 4 voltage enabled in ready to switch on
    sdo_write(joint, 0x6040, 0, b"\x0F\x00", 0)
    assert joint.store.get(0x6041) & 0x1000  # bit 12: CST, the target torque is used
    start(joint, 0)
    assert sdo_write(joint, 0x6072, 0, struct.pack("<H", 100), 0)[0] == 0  # 10 % of the rated torque
    joint.handle(RPDO1, struct.pack("<Hh", 0x0F, 100), MS)  # 1 N m: inside the limit
    joint.handle(0x080, b"", 2 * MS)
    assert not joint.store.get(0x6041) & 0x0800
    joint.handle(RPDO1, struct.pack("<Hh", 0x0F, 5000), 3 * MS)  # 50 N m: clamped to 17.6 N m
    joint.handle(0x080, b"", 4 * MS)
    assert joint.io.tau_command == pytest.approx(17.6)
    assert joint.store.get(0x6041) & 0x0800  # bit 11: internal limit active
    sdo_write(joint, 0x6040, 0, b"\x07\x00", 5 * MS)
    assert not joint.store.get(0x6041) & 0x1000  # switched on: no target used


@pytest.mark.parametrize("compiled", [False, True])
def test_0x6071_is_the_target_torque_in_per_mille_of_the_rated_torque(compiled):
    """A master mapping RPDO1 = 0x6040 + 0x6071 (the usual CST mapping) gets its torque on
    the plant; 0x2003 written later takes over again (the one written last is in force)."""
    j = JointNode(NID, JointParams(), JointIO(), period_ns=MS, compiled=compiled)
    j.power_on(0)
    map_rpdo1_target(j, 0x6071_0010)
    enable(j, 0)
    start(j, 0)
    j.handle(RPDO1, struct.pack("<Hh", 0x0F, 50), MS)  # 5 % of 176 N m
    j.handle(0x080, b"", 2 * MS)
    assert j.io.tau_command == pytest.approx(8.8) and j.store.get(0x6071) == 50
    j.handle(RPDO1, struct.pack("<Hh", 0x0F, -1200), 3 * MS)  # beyond 0x6072 = 1000: clamped
    j.handle(0x080, b"", 4 * MS)
    assert j.io.tau_command == pytest.approx(-176.0)
    assert sdo_write(j, 0x2003, 0, struct.pack("<h", 150), 5 * MS)[0] == 0  # 1.5 N m at 0.01 N m/count
    j.handle(0x080, b"", 6 * MS)
    assert j.io.tau_command == pytest.approx(1.5)


def test_nmt_reset_communication_keeps_a_drive_fault(rt_joint):
    j = rt_joint
    assert sdo_write(j, 0x1016, 1, u32(127 << 16 | 50), 0)[0] == 0
    enable(j, 0)
    start(j, 0)
    j.handle(0x77F, b"\x05", MS)
    out = emcys(j.tick(60 * MS))
    assert [c for c, _, _ in out] == [0x8130] and j.state is Ds402State.FAULT
    boot = j.handle(0x000, bytes([0x82, NID]), 70 * MS)  # reset communication
    assert [f.cob_id for f in boot] == [0x700 + NID]
    assert j.state is Ds402State.FAULT
    assert j.store.get(0x603F) == 0x8130 and j.store.get(0x1001) == 0x11
    assert j.store.get(0x6041) & 0x4F == 0x08
    assert [e & 0xFFFF for e in (j.store.get(0x1003, 1),)] == [0x8130]  # the history is kept
    sdo_write(j, 0x6040, 0, b"\x80\x00", 80 * MS)  # only a fault reset clears it
    assert j.state is Ds402State.SWITCH_ON_DISABLED and j.store.get(0x1001) == 0


def test_loss_of_the_master_is_seen_in_every_drive_state(rt_joint):
    """A master silent while the drive is switched on (not enabled): EMCY 0x8130 and the
    0x6007 reaction (fault); the NMT state per 0x1029."""
    j = rt_joint
    assert sdo_write(j, 0x1016, 1, u32(127 << 16 | 100), 0)[0] == 0
    sdo_write(j, 0x6040, 0, b"\x06\x00", 0)
    sdo_write(j, 0x6040, 0, b"\x07\x00", 0)
    assert j.state is Ds402State.SWITCHED_ON
    start(j, 0)
    j.handle(0x77F, b"\x05", MS)
    assert emcys(j.tick(100 * MS)) == []
    out = emcys(j.tick(202 * MS))
    assert [(c, m[0]) for c, _, m in out] == [(0x8130, 127)]
    assert j.state is Ds402State.FAULT and j.nmt.name == "OPERATIONAL"  # 0x1029 = 1: no NMT change


@pytest.mark.parametrize("behaviour, nmt", [(0, "PRE_OPERATIONAL"), (1, "OPERATIONAL"), (2, "STOPPED")])
def test_error_behaviour_0x1029_sets_the_nmt_state_on_a_communication_error(rt_joint, behaviour, nmt):
    j = rt_joint
    assert sdo_write(j, 0x1029, 1, b"\x03", 0)[0] == 0x06090031
    assert sdo_write(j, 0x1029, 1, bytes([behaviour]), 0)[0] == 0
    assert sdo_write(j, 0x1016, 1, u32(127 << 16 | 20), 0)[0] == 0
    start(j, 0)
    j.handle(0x77F, b"\x05", MS)
    j.tick(30 * MS)
    assert j.nmt.name == nmt


@pytest.mark.parametrize("option, state, reg", [(0, Ds402State.OPERATION_ENABLED, 0x11),
                                                (1, Ds402State.FAULT, 0x11),
                                                (2, Ds402State.SWITCH_ON_DISABLED, 0x11),
                                                (3, Ds402State.QUICK_STOP_ACTIVE, 0x11)])
def test_abort_connection_option_code_0x6007(rt_joint, option, state, reg):
    j = rt_joint
    assert sdo_write(j, 0x6007, 0, struct.pack("<h", option), 0)[0] == 0
    assert sdo_write(j, 0x1016, 1, u32(127 << 16 | 20), 0)[0] == 0
    enable(j, 0)
    start(j, 0)
    j.handle(0x77F, b"\x05", MS)
    out = emcys(j.tick(30 * MS))
    assert [(c, r) for c, r, _ in out] == [(0x8130, reg)]
    assert j.state is state
    if option != 1:  # the master is back: the communication error is over
        j.handle(0x77F, b"\x05", 40 * MS)
        assert [(c, r) for c, r, _ in emcys(j.tick(41 * MS))] == [(0x0000, 0)]
        assert j.store.get(0x1001) == 0


def test_error_history_0x1003_holds_the_emcy_codes_sent_newest_first(rt_joint):
    j = rt_joint
    start(j, 0)
    j.handle(RPDO1, b"\x06", MS)  # 0x8210
    j.handle(RPDO1, b"\x06\x00\x00\x00", MS)
    j.handle(RPDO1, b"\x06\x00\x00\x00\x00", MS)  # 0x8220
    assert j.store.get(0x1003, 0) == 2
    assert [j.store.get(0x1003, k) & 0xFFFF for k in (1, 2)] == [0x8220, 0x8210]
    resp = sdo_raw(j, bytes([0x40, 0x03, 0x10, 1]) + bytes(4), 2 * MS)
    assert struct.unpack_from("<H", resp, 4)[0] == 0x8220
    assert sdo_write(j, 0x1003, 0, b"\x01", 2 * MS)[0] == 0x06090030
    assert sdo_write(j, 0x1003, 0, b"\x00", 2 * MS)[0] == 0
    assert j.store.get(0x1003, 0) == 0 and j.store.get(0x1003, 1) == 0


def test_an_rpdo_deadline_without_a_fault_reaction_ends_with_an_error_reset(rt_joint):
    """0x6007 = 0: the RPDO timeout is an EMCY with the communication bit, the drive goes
    on; the next RPDO ends the error (EMCY 0x0000, 0x1001 clear)."""
    j = rt_joint
    assert sdo_write(j, 0x6007, 0, struct.pack("<h", 0), 0)[0] == 0
    assert sdo_write(j, 0x1400, 5, struct.pack("<H", 20), 0)[0] == 0
    enable(j, 0)
    start(j, 0)
    j.handle(RPDO1, struct.pack("<Hh", 0x0F, 0), MS)
    out = emcys(j.tick(25 * MS))
    assert [(c, r, m[0]) for c, r, m in out] == [(0x8250, 0x11, 1)]  # RPDO1
    assert j.state is Ds402State.OPERATION_ENABLED and j.store.get(0x1001) == 0x11
    assert emcys(j.tick(50 * MS)) == []
    j.handle(RPDO1, struct.pack("<Hh", 0x0F, 0), 60 * MS)
    assert [(c, r) for c, r, _ in emcys(j.tick(61 * MS))] == [(0x0000, 0)]
    assert j.store.get(0x1001) == 0


@pytest.mark.parametrize("enable", [False, True])
def test_loss_of_the_master_without_power_is_an_emcy_not_a_fault(rt_joint, enable):
    """After a master's clean stop (disable voltage: switch on disabled) or before it
    enables (ready to switch on), a lost master heartbeat is an EMCY 0x8130 and nothing
    else: the 0x6007 reaction is the power stage's, and a drive left in fault by its last
    master's clean stop would greet the next run with a fault to reset."""
    j = rt_joint
    assert sdo_write(j, 0x1016, 1, u32(127 << 16 | 100), 0)[0] == 0
    if enable:
        sdo_write(j, 0x6040, 0, b"\x06\x00", 0)
        assert j.state is Ds402State.READY_TO_SWITCH_ON
    else:
        assert j.state is Ds402State.SWITCH_ON_DISABLED
    start(j, 0)
    j.handle(0x77F, b"\x05", MS)
    out = emcys(j.tick(202 * MS))
    assert [(c, m[0]) for c, _, m in out] == [(0x8130, 127)]
    assert j.state in (Ds402State.SWITCH_ON_DISABLED, Ds402State.READY_TO_SWITCH_ON)


# ---------------------------------------------------------------- cyclic synchronous position / velocity

def sdo_read_u32(j: JointNode, index: int, sub: int, now: int) -> int:
    resp = sdo_raw(j, bytes([0x40, index & 0xFF, index >> 8, sub]) + bytes(4), now)
    assert resp[0] & 0xE0 == 0x40, resp.hex()
    return struct.unpack_from("<I", resp, 4)[0]


def test_csp_and_csv_are_offered_and_a_switch_while_enabled_is_taken_at_the_next_sync(joint):
    """0x6502 says csp, csv, cst (canopen's BaseNode402 checks it); 0x6060 = 8 or 9 is
    accepted, enable operation in them too; a switch while enabled shows in 0x6061 (and its
    TPDO2 event) at the next SYNC, "no mode" is refused while enabled, other modes always."""
    assert sdo_read_u32(joint, 0x6502, 0, 0) == 0x380
    assert sdo_write(joint, 0x6060, 0, bytes([1]), 0)[0] == 0x06090030  # profile position: not offered
    enable(joint, 0, mode=MODE_CSP)
    assert joint.store.get(0x6061) == MODE_CSP and joint.store.get(0x6041) & 0x1000  # bit 12: follows the target
    start(joint, MS)
    assert sdo_write(joint, 0x6060, 0, bytes([MODE_CSV]), 2 * MS)[0] == 0
    assert joint.store.get(0x6061) == MODE_CSP  # not before the SYNC
    out = joint.handle(0x080, b"", 3 * MS)
    assert joint.store.get(0x6061) == MODE_CSV
    assert [f.data[3] for f in out if f.cob_id == TPDO2] == [MODE_CSV]
    assert sdo_write(joint, 0x6060, 0, bytes([MODE_CST]), 4 * MS)[0] == 0
    joint.handle(0x080, b"", 5 * MS)
    assert joint.store.get(0x6061) == MODE_CST and joint.state is Ds402State.OPERATION_ENABLED
    assert sdo_write(joint, 0x6060, 0, b"\x00", 6 * MS)[0] == 0x08000022
    assert sdo_write(joint, 0x6060, 0, bytes([MODE_CSP]), 7 * MS)[0] == 0
    sdo_write(joint, 0x6040, 0, b"\x07\x00", 7 * MS)  # disabled before the SYNC: the display follows at once
    assert joint.store.get(0x6061) == MODE_CSP and not joint.store.get(0x6041) & 0x1000


def test_csp_holds_the_actual_position_without_a_target_and_follows_one_by_rpdo(joint):
    """Enable in csp without 0x607A written: the actual position is the target (no jump).
    RPDO1 = 0x6040 + 0x607A (the usual csp mapping): the target, clamped to 0x607D, goes
    through the loop law: tau = K_v (K_p (target - q) + 0x60B1 - dq) + I + 0x60B2."""
    joint.io.q, joint.io.dq = 0.5, 0.1
    enable(joint, 0, mode=MODE_CSP)
    assert joint.store.get(0x607A) == 500_000
    map_rpdo1_target(joint, 0x607A_0020)
    start(joint, 0)
    kp, kv, rated = 10.0, 10.0, JointParams().rated_torque  # JointParams' defaults 0x2020, 0x2021
    joint.handle(RPDO1, struct.pack("<Hi", 0x0F, 510_000), MS)
    joint.handle(0x080, b"", 2 * MS)
    assert joint.io.tau_command == pytest.approx(kv * (kp * 0.01 - 0.1))
    assert joint.store.get(0x60F4) == 10_000  # following error actual value [urad]
    assert sdo_write(joint, 0x60B1, 0, struct.pack("<i", 200), 3 * MS)[0] == 0  # 0.2 rad/s feed-forward
    assert sdo_write(joint, 0x60B2, 0, struct.pack("<h", 10), 3 * MS)[0] == 0  # 1 % of the rated torque
    integral = 100.0 * (kp * 0.01 - 0.1) * 1e-3  # K_i e_v T of the first SYNC
    joint.handle(0x080, b"", 4 * MS)
    assert joint.io.tau_command == pytest.approx(kv * (kp * 0.01 + 0.2 - 0.1) + integral + 0.01 * rated)
    # a target beyond the software position limit 0x607D:2 is clamped to it, the velocity
    # demand to 0x607F (2 rad/s)
    joint.handle(RPDO1, struct.pack("<Hi", 0x0F, 4_000_000), 5 * MS)
    before = joint._integral
    joint.handle(0x080, b"", 6 * MS)
    assert joint.store.get(0x60F4) == joint.store.get(0x607D, 2) - 500_000
    assert joint.io.tau_command == pytest.approx(kv * (2.0 - 0.1) + before + 0.01 * rated)


def test_csv_follows_the_target_velocity_with_the_offsets_limited_by_0x6072(joint):
    joint.io.dq = 0.05
    enable(joint, 0, mode=MODE_CSV)
    start(joint, 0)
    assert sdo_write(joint, 0x60FF, 0, struct.pack("<i", 250), MS)[0] == 0  # 0.25 rad/s
    joint.handle(0x080, b"", 2 * MS)
    assert joint.io.tau_command == pytest.approx(10.0 * 0.2)
    assert sdo_write(joint, 0x6072, 0, struct.pack("<H", 5), 3 * MS)[0] == 0  # 0.88 N m
    assert sdo_write(joint, 0x60B1, 0, struct.pack("<i", -1000), 3 * MS)[0] == 0
    joint.handle(0x080, b"", 4 * MS)
    assert joint.io.tau_command == pytest.approx(-0.88) and joint.store.get(0x6041) & 0x0800
    joint.io.q = 3.2  # beyond 0x607D:2: no velocity further out
    assert sdo_write(joint, 0x60B1, 0, b"\0\0\0\0", 5 * MS)[0] == 0
    assert sdo_write(joint, 0x6072, 0, struct.pack("<H", 1000), 5 * MS)[0] == 0
    before = joint._integral
    joint.handle(0x080, b"", 6 * MS)
    assert joint.io.tau_command == pytest.approx(10.0 * -0.05 + before)


def test_a_following_error_beyond_the_window_for_its_time_is_a_fault_with_emcy_0x8611(joint):
    """The joint does not move (no plant): 0x607A 0.2 rad away, window 0x6065 = 0.1 rad,
    time 0x6066 = 5 ms at a 1 ms SYNC: the fault at the SYNC 5 ms after the error left the
    window, EMCY 0x8611 with 0x60F4 in its manufacturer bytes, statusword bit 13 until the
    fault reset; the torque is off and the brake closed."""
    assert sdo_write(joint, 0x6066, 0, struct.pack("<H", 5), 0)[0] == 0
    enable(joint, 0, mode=MODE_CSP)
    start(joint, 0)
    assert sdo_write(joint, 0x607A, 0, struct.pack("<i", 200_000), 0)[0] == 0
    for k in range(1, 6):
        out = joint.handle(0x080, b"", k * MS)
        assert joint.state is Ds402State.OPERATION_ENABLED and not [f for f in out if f.cob_id == EMCY]
    out = joint.handle(0x080, b"", 6 * MS)
    emcy = [f.data for f in out if f.cob_id == EMCY]
    assert emcy == [struct.pack("<HB", 0x8611, 0x01) + struct.pack("<i", 200_000) + b"\0"]
    assert joint.state is Ds402State.FAULT and not joint.io.brake_released and joint.io.tau_command == 0.0
    assert joint.store.get(0x603F) == 0x8611 and joint.store.get(0x6041) & 0x2000
    sdo_write(joint, 0x6040, 0, b"\x80\x00", 7 * MS)  # fault reset
    assert joint.state is Ds402State.SWITCH_ON_DISABLED and not joint.store.get(0x6041) & 0x2000
    assert sdo_write(joint, 0x6065, 0, u32(0xFFFF_FFFF), 8 * MS)[0] == 0  # monitoring off
    enable(joint, 8 * MS, mode=MODE_CSP)
    assert joint.store.get(0x607A) == 0  # the actual position: the old target was before the fault
    assert sdo_write(joint, 0x607A, 0, struct.pack("<i", 200_000), 8 * MS)[0] == 0
    for k in range(9, 30):
        joint.handle(0x080, b"", k * MS)
    assert joint.state is Ds402State.OPERATION_ENABLED
