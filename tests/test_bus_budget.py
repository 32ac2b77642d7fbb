"""Bus spec parsing, auto resolution, refusals; the DESIGN 3.3 bus budget."""
from __future__ import annotations

import pytest

from drivers import bus as busmod
from drivers.budget import (
    BudgetLevel, PeriodicFrame, arm_cycle_budget, arm_cycle_frames, bits_for_counts, check_budget, cycle_budget,
    fd_frame_bits, frame_bits, frame_time_ns, largest_rate_hz,
)
from drivers.bus import BusSpec, open_bus, parse_bus_spec, resolve_bus_spec
from drivers.errors import BusError, BusSpecError
from drivers.protocol import codec as c


def test_parse_specs():
    assert parse_bus_spec("socketcan:vcan0") == BusSpec("socketcan", "vcan0")
    assert parse_bus_spec("udp_multicast:239.74.163.2") == BusSpec("udp_multicast", "239.74.163.2")
    assert parse_bus_spec("auto") is None
    for bad in ("", "vcan0", "socketcan:", ":vcan0"):
        with pytest.raises(BusSpecError, match="expected"):
            parse_bus_spec(bad)
    with pytest.raises(BusSpecError, match="unknown python-can interface 'nosuch'"):
        parse_bus_spec("nosuch:x")


def test_auto_without_vcan(monkeypatch):
    monkeypatch.setattr(busmod, "socketcan_available", lambda ch="vcan0": False)
    spec, note = resolve_bus_spec("auto", standalone=False)
    assert spec.interface == "virtual" and "in-process virtual bus" in note
    with pytest.raises(BusSpecError, match="standalone process cannot use an in-process virtual bus"):
        resolve_bus_spec("auto", standalone=True)
    with pytest.raises(BusSpecError, match="virtual bus exists only inside one process"):
        resolve_bus_spec("virtual:x", standalone=True)


def test_auto_with_vcan(monkeypatch):
    monkeypatch.setattr(busmod, "socketcan_available", lambda ch="vcan0": True)
    assert resolve_bus_spec("auto", standalone=True) == (BusSpec("socketcan", "vcan0"), None)


def test_open_virtual_bus_exchanges_frames():
    import can
    a, b = open_bus("virtual:test-open"), open_bus("virtual:test-open")
    try:
        a.send(can.Message(arbitration_id=0x80, data=b"\x01", is_extended_id=False))
        m = b.recv(1.0)
        assert m.arbitration_id == 0x80 and bytes(m.data) == b"\x01"
    finally:
        a.shutdown(), b.shutdown()


def test_open_missing_socketcan_says_why():
    if busmod.socketcan_available("lwa3nosuch0"):
        pytest.skip("unexpected interface")
    with pytest.raises(BusError, match="cannot open bus socketcan:lwa3nosuch0"):
        open_bus("socketcan:lwa3nosuch0")


@pytest.mark.parametrize("n,bits", [(0, 47 + 8), (1, 55 + 10), (2, 63 + 12), (4, 79 + 16), (8, 111 + 24)])
def test_frame_bits(n, bits):
    assert frame_bits(n) == bits  # 8n + 47 + floor((33 + 8n) / 4)
    assert frame_bits(n, stuffing=False) == 8 * n + 47


def test_budget_levels_and_rule():
    # lwa3 at 333 Hz: SYNC 65 + 7 x 135 + 7 x 95 + F/T 135 + F/T TPDO2 135/4 = 1843.75 bits
    b = arm_cycle_budget(7, 3_003_003)
    assert b.bits_worst == pytest.approx(65 + 7 * 135 + 7 * 95 + 135 + 135 / 4)
    assert b.level is BudgetLevel.OK and check_budget(b).exit_code is None
    w = arm_cycle_budget(7, 2_000_000)  # 500 Hz: 92%
    assert w.level is BudgetLevel.WARN and "above 70%" in check_budget(w).message
    r = arm_cycle_budget(7, 1_000_000)  # 1 kHz: 184%
    v = check_budget(r)
    assert r.level is BudgetLevel.REFUSE and v.exit_code == 2 and "--force" in v.message
    assert "184.4%" in v.message
    assert check_budget(r, force=True).exit_code is None
    # packing lowers the load: 7 joints -> one 8-byte and one 6-byte RPDO
    p = arm_cycle_budget(7, 2_000_000, packed=True)
    assert p.bits_worst == pytest.approx(65 + 7 * 135 + 135 + 115 + 135 + 135 / 4)


def test_cycle_budget_validates():
    with pytest.raises(ValueError):
        cycle_budget([9], 1000)
    with pytest.raises(ValueError):
        cycle_budget([1], 0)


def test_lean_virtual_bus_interoperates_with_python_can_virtual():
    import can
    from drivers.bus import LeanVirtualBus
    lean = open_bus("virtual:lean-interop", receive_own_messages=True)
    assert isinstance(lean, LeanVirtualBus)
    plain = can.Bus(interface="virtual", channel="lean-interop")
    try:
        lean.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        got = plain.recv(1.0)
        assert got.arbitration_id == 0x181 and bytes(got.data) == b"\x01\x02" and got.is_rx
        own = lean.recv(1.0)  # receive_own_messages: a copy marked as sent
        assert own.arbitration_id == 0x181 and not own.is_rx
        plain.send(can.Message(arbitration_id=0x201, data=b"\x0f\x00", is_extended_id=False))
        back = lean.recv(1.0)
        assert back.arbitration_id == 0x201 and back.timestamp > 0
        assert lean.recv(0.0) is None
    finally:
        lean.shutdown(), plain.shutdown()


# --------------------------------------------------------------------------- CAN FD

def _stuffed(bits: list[int]) -> tuple[list[int], list[int]]:
    """Dynamic bit stuffing (ISO 11898-1:2015 10.5): after 5 equal bits a complementary bit
    (which starts the next run). Returns the stuffed stream and the index, in ``bits``, of
    the bit after which each stuff bit went in."""
    out, where, run, last = [], [], 0, None
    for i, b in enumerate(bits):
        out.append(b)
        run = run + 1 if b == last else 1
        last = b
        if run == 5:
            out.append(1 - b)
            where.append(i)
            last, run = 1 - b, 1
    return out, where


def test_fd_frame_hand_counted_bit_by_bit():
    """One CAN FD frame, 8 data bytes, counted field by field (ISO 11898-1:2015 10.4.2)."""
    nominal = {"SOF": 1, "identifier": 11, "RRS": 1, "IDE": 1, "FDF": 1, "res": 1, "BRS": 1,
               "CRC delimiter": 1, "ACK slot": 1, "ACK delimiter": 1, "EOF": 7, "IFS": 3}
    data = {"ESI": 1, "DLC": 4, "data": 64, "stuff count": 4, "CRC-17": 17,
            "fixed stuff bits": 6}  # before the stuff count, then after bits 4, 8, 12, 16, 20 of 21
    assert sum(nominal.values()) == 30 and sum(data.values()) == 96
    # worst-case dynamic stuffing over SOF..data, 17 + 5 + 64 = 86 bits: one after the first
    # 5, then one every 4: floor(85 / 4) = 21, of which floor(16 / 4) = 4 in the 17
    # arbitration bits (after bits 5, 9, 13, 17 of the stuffed stream's source)
    assert fd_frame_bits(8) == (30 + 4, 96 + 21 - 4)
    assert fd_frame_bits(8, stuffing=False) == (30, 96)
    # 32 bytes: CRC-21, 7 fixed stuff bits (4 + 21 = 25 bits: before, after 4, ..., 24)
    assert fd_frame_bits(32) == (34, 1 + 4 + 256 + 4 + 21 + 7 + (17 + 5 + 256 - 1) // 4 - 4)
    assert fd_frame_bits(16)[1] - 128 == fd_frame_bits(0)[1] + (17 + 5 + 128 - 1) // 4 - (17 + 5 - 1) // 4
    # 16 -> 20 bytes: 32 data bits, CRC-17 -> CRC-21 (+4, one more fixed stuff bit), 8 more dynamic stuff bits
    assert fd_frame_bits(20)[1] - fd_frame_bits(16)[1] == 32 + 4 + 1 + 8
    # 5 Mbit/s data phase at 1 Mbit/s nominal: 34 us + 113 / 5 us
    assert frame_time_ns(8, 1e6, 5e6) == pytest.approx(34_000 + 113 * 200)
    assert frame_time_ns(8, 1e6) == frame_bits(8) * 1000  # classic unchanged


@pytest.mark.parametrize("cob,fill", [(0x000, 0x00), (0x1F0, 0x00), (0x7FF, 0xFF), (0x0F0, 0x0F), (0x555, 0x55)])
def test_real_stuffing_of_fd_frames_stays_within_the_worst_case(cob, fill):
    """Actual dynamic stuffing of concrete frames (all-dominant, all-recessive, alternating
    content) never exceeds the worst case, in total and within the arbitration field."""
    for n in (0, 1, 8, 12, 32, 64):
        dlc = c.FD_DATA_LENGTHS.index(n)
        arb = [0] + [cob >> (10 - k) & 1 for k in range(11)] + [0, 0, 1, 0, 1]  # SOF ID RRS IDE FDF res BRS
        ctrl = [0] + [dlc >> (3 - k) & 1 for k in range(4)]  # ESI, DLC
        payload = [fill >> (7 - k) & 1 for _ in range(n) for k in range(8)]
        bits = arb + ctrl + payload
        _, where = _stuffed(bits)
        in_arb = sum(1 for i in where if i < len(arb))
        nominal, data = fd_frame_bits(n)
        assert in_arb <= nominal - 30
        assert len(where) <= nominal - 30 + data - fd_frame_bits(n, stuffing=False)[1]


def test_fd_arm_budget_lwa3_at_1khz_with_the_arm_hub_is_within_50_percent():
    """The CAN FD profile as it defaults (the arm hub on): SYNC (1 byte) + the hub's one arm
    TPDO (7 x 8 = 56 -> 64 bytes) + the FD arm RPDO (28 -> 32) + F/T TPDO1 (8) + F/T TPDO2
    (8) every 4th, all FD frames, 1 Mbit/s nominal, 5 Mbit/s data: 38.9% at 1 kHz (issue 22:
    <= 50%). The 64-byte frame counted here field by field, by hand."""
    nominal = 1 + 11 + 1 + 1 + 1 + 1 + 1 + 1 + 1 + 1 + 7 + 3  # SOF ID RRS IDE FDF res BRS; CRC del, ACK, ACK del, EOF, IFS
    arbitration_stuff = 4  # worst case in the 17 arbitration bits: after bits 5, 9, 13, 17
    data = 1 + 4 + 64 * 8 + 4 + 21 + 7  # ESI, DLC, data, stuff count, CRC-21, fixed stuff bits (before, +6 of 25)
    dynamic = (17 + 5 + 64 * 8 - 1) // 4  # SOF..data, 534 bits: 1 after the first 5, then 1 per 4 = 133
    assert (nominal, data, dynamic) == (30, 549, 133)
    hub = (nominal + arbitration_stuff, data + dynamic - arbitration_stuff)
    assert fd_frame_bits(64) == hub == (34, 678)
    sync, tpdo, rpdo = fd_frame_bits(1), fd_frame_bits(8), fd_frame_bits(32)
    assert (sync, tpdo, rpdo) == ((34, 43), (34, 113), (34, 358))
    b = arm_cycle_budget(7, 1_000_000, fd=True)
    assert [(f.name, f.n_bytes) for f in b.frames] == [("SYNC", 1), ("FD arm TPDO (hub)", 64), ("FD arm RPDO", 32),
                                                       ("F/T TPDO1", 8), ("F/T TPDO2", 8)]
    assert all(f.fd for f in b.frames) and b.frames[-1].every == 4
    # nominal bit times per cycle: 42.6 + 169.6 + 105.6 + 56.6 + 56.6 / 4
    assert (34 + 43 / 5, 34 + 678 / 5, 34 + 358 / 5, 34 + 113 / 5) == pytest.approx((42.6, 169.6, 105.6, 56.6))
    assert b.bits_worst == pytest.approx(42.6 + 169.6 + 105.6 + 56.6 + 56.6 / 4) == pytest.approx(388.55)
    assert b.load_worst == pytest.approx(0.38855) and b.load_worst <= 0.50  # the target
    assert b.frames_per_cycle == pytest.approx(4.25)
    assert "CAN FD data phase at 5 Mbit/s" in b.describe()
    assert largest_rate_hz(7, fd=True) == pytest.approx(0.8e6 / 388.55)  # 2058.9 Hz
    assert largest_rate_hz(7, packed=True) == pytest.approx(559.9, abs=0.1)  # docs/BENCHMARKS.md, classic


def test_fd_arm_budget_planar3_with_the_hub_and_both_arms_without_it():
    """planar3: the hub's frame is 3 x 8 + 2 (status, counter) = 26 bytes, padded to 32
    (CRC-21: 32 > 16), 28.4% at 1 kHz. bus.fd_arm_tpdo: false, one 8-byte TPDO1 per joint:
    the lwa3 61.5%, planar3 34.8%."""
    assert fd_frame_bits(32) == (34, 1 + 4 + 256 + 4 + 21 + 7 + (17 + 5 + 256 - 1) // 4 - 4) == (34, 358)
    b = arm_cycle_budget(3, 1_000_000, fd=True)
    assert [f.n_bytes for f in b.frames] == [1, 32, 12, 8, 8]
    assert b.bits_worst == pytest.approx(42.6 + 105.6 + 64.6 + 56.6 + 56.6 / 4) == pytest.approx(283.55)
    off7 = arm_cycle_budget(7, 1_000_000, fd=True, fd_arm_tpdo=False)
    assert [f.n_bytes for f in off7.frames] == [1] + [8] * 7 + [32, 8, 8]
    assert off7.bits_worst == pytest.approx(42.6 + 7 * 56.6 + 105.6 + 56.6 + 56.6 / 4)  # 615.15
    assert off7.load_worst == pytest.approx(0.61515)
    assert arm_cycle_budget(3, 1_000_000, fd=True, fd_arm_tpdo=False).load_worst == pytest.approx(0.34775)
    # the classic frames ignore the key: classic CAN has no hub
    assert arm_cycle_budget(7, 1_000_000, fd_arm_tpdo=True).bits_worst == arm_cycle_budget(7, 1_000_000).bits_worst


def test_the_budget_of_a_scenario_follows_its_fd_keys():
    from drivers.budget import bus_cycle_budget
    from scenario import load_scenario
    on = load_scenario("lwa3-sinusoid", ["bus.fd=true", "run.rate_hz=1000"])
    off = load_scenario("lwa3-sinusoid", ["bus.fd=true", "bus.fd_arm_tpdo=false", "run.rate_hz=1000"])
    classic = load_scenario("lwa3-sinusoid")
    assert bus_cycle_budget(on.bus, 7, on.run.period_ns).load_worst == pytest.approx(0.38855)
    assert bus_cycle_budget(off.bus, 7, off.run.period_ns).load_worst == pytest.approx(0.61515)
    assert bus_cycle_budget(classic.bus, 7, classic.run.period_ns).bits_worst == pytest.approx(1843.75)


def test_fd_and_classic_are_never_mixed_in_one_budget():
    with pytest.raises(ValueError, match="CAN FD frame in a classic CAN budget"):
        cycle_budget([PeriodicFrame(8, fd=True)], 1_000_000)
    with pytest.raises(ValueError, match="classic CAN frame in a CAN FD budget"):
        cycle_budget([PeriodicFrame(8)], 1_000_000, data_bitrate_bps=5_000_000)
    with pytest.raises(ValueError, match="pad to the next valid length"):
        cycle_budget([9], 1_000_000, data_bitrate_bps=5_000_000)
    with pytest.raises(ValueError, match="below the nominal"):
        cycle_budget([8], 1_000_000, data_bitrate_bps=500_000)
    with pytest.raises(ValueError, match="packed RPDOs are the classic-CAN packing"):
        arm_cycle_frames(7, packed=True, fd=True)
    assert cycle_budget([12, 64], 1_000_000, data_bitrate_bps=2_000_000).frames[1].fd


def test_fd_bits_for_counts_in_nominal_bit_times():
    counts = [0] * 65
    counts[1], counts[8], counts[32] = 10, 70, 10
    expect = 10 * (34 + 43 / 5) + 70 * (34 + 113 / 5) + 10 * (34 + 358 / 5)
    assert bits_for_counts(counts, bitrate_bps=1e6, data_bitrate_bps=5e6) == pytest.approx(expect)
    assert bits_for_counts([0, 2] + [0] * 63) == 2 * frame_bits(1)  # classic: zeros past 8 bytes are no frames


def test_open_socketcan_for_fd_refuses_a_classic_mtu(monkeypatch):
    monkeypatch.setattr(busmod, "socketcan_mtu", lambda ch: 16)
    with pytest.raises(BusError, match=r"vcan0 has MTU 16, a classic-CAN-only interface; expected MTU 72 "
                                       r"\('ip link set vcan0 mtu 72'"):
        open_bus("socketcan:vcan0", fd=True)


def test_fd_frames_cross_the_virtual_bus_as_fd():
    from drivers.bus import profile_mismatch, send_frame
    from drivers.protocol.codec import Frame
    a, b = open_bus("virtual:fd-cross", fd=True), open_bus("virtual:fd-cross", fd=True)
    try:
        send_frame(a, Frame(0x1F0, bytes(range(32))), fd=True)
        m = b.recv(1.0)
        assert m.is_fd and m.bitrate_switch and bytes(m.data) == bytes(range(32)) and m.dlc == 32
        assert profile_mismatch(m, fd=True) is None
        assert "a CAN FD frame 0x1F0 [32 bytes] on a classic CAN bus profile (bus.fd: false)" in profile_mismatch(m, False)
        send_frame(a, Frame(0x601, bytes(8)))
        assert "a classic CAN frame 0x601 [8 bytes] on a CAN FD bus profile (bus.fd: true)" in \
            profile_mismatch(b.recv(1.0), True)
    finally:
        a.shutdown()
        b.shutdown()


def test_a_length_the_profile_cannot_carry_is_counted_as_the_wire_would_need_it():
    """A foreign frame of 12 bytes on a permissive bus (udp_multicast, the in-process one)
    counts as an 8-byte classic frame, or as the 12-byte FD frame; 13 bytes on FD as 16;
    never an error at the end of a run (the daemon's stop sequence starts with this)."""
    from drivers.budget import bits_for_counts, fd_frame_bits, frame_bits
    twelve = [0] * 12 + [1]
    assert bits_for_counts(twelve) == frame_bits(8)
    n, d = fd_frame_bits(12)
    assert bits_for_counts(twelve, bitrate_bps=1e6, data_bitrate_bps=5e6) == pytest.approx(n + d / 5)
    n, d = fd_frame_bits(16)
    assert bits_for_counts([0] * 13 + [1], bitrate_bps=1e6, data_bitrate_bps=5e6) == pytest.approx(n + d / 5)
