"""Bus spec parsing, auto resolution, refusals; the DESIGN 3.3 bus budget."""
from __future__ import annotations

import pytest

from drivers import bus as busmod
from drivers.budget import BudgetLevel, arm_cycle_budget, check_budget, cycle_budget, frame_bits
from drivers.bus import BusSpec, open_bus, parse_bus_spec, resolve_bus_spec
from drivers.errors import BusError, BusSpecError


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
