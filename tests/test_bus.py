"""LeanVirtualBus keeps python-can's ``VirtualBus`` contract (drivers/bus.py)."""
from __future__ import annotations

import itertools

import can

from drivers.bus import LeanVirtualBus

_ids = itertools.count()


def _channel() -> str:
    return f"lean-{next(_ids)}"


def test_channel_defaults_like_virtual_bus():
    a, b = LeanVirtualBus(), can.interfaces.virtual.VirtualBus()
    try:
        assert a.channel_id == b.channel_id == "channel-0"
        a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        assert b.recv(1.0).arbitration_id == 0x123
    finally:
        a.shutdown()
        b.shutdown()


def test_the_senders_message_is_left_as_it_was():
    ch = _channel()
    a, b = LeanVirtualBus(ch), LeanVirtualBus(ch)
    try:
        msg = can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False, timestamp=1.5)
        a.send(msg)
        got = b.recv(1.0)
        assert (msg.timestamp, msg.channel, msg.is_rx) == (1.5, None, True)
        assert got is not msg
        assert got.timestamp != 1.5 and got.channel == ch and got.is_rx
        assert got.arbitration_id == 0x181 and got.data == bytearray(b"\x01\x02") and not got.is_extended_id
    finally:
        a.shutdown()
        b.shutdown()


def test_every_receiver_gets_its_own_instance_and_data():
    ch = _channel()
    a, b, c = LeanVirtualBus(ch, receive_own_messages=True), LeanVirtualBus(ch), LeanVirtualBus(ch)
    try:
        msg = can.Message(arbitration_id=0x300, data=[2, 1, 3], is_extended_id=False)
        a.send(msg)
        rb, rc, own = b.recv(1.0), c.recv(1.0), a.recv(1.0)
        assert len({id(rb), id(rc), id(own), id(msg)}) == 4
        assert rb.is_rx and rc.is_rx and not own.is_rx
        rb.data[0] = 4
        rb.arbitration_id = 0x301
        assert rc.data == own.data == msg.data == bytearray([2, 1, 3])
        assert rc.arbitration_id == own.arbitration_id == 0x300
    finally:
        for bus in (a, b, c):
            bus.shutdown()


def test_preserve_timestamps_and_a_bounded_queue_as_virtual_bus_has_them():
    ch = _channel()
    a, b = LeanVirtualBus(ch, preserve_timestamps=True), LeanVirtualBus(ch, rx_queue_size=1)
    try:
        a.send(can.Message(arbitration_id=0x1, data=b"", is_extended_id=False, timestamp=2.25))
        assert b.recv(1.0).timestamp == 2.25
        a.send(can.Message(arbitration_id=0x2, is_extended_id=False))
        try:
            a.send(can.Message(arbitration_id=0x3, is_extended_id=False), timeout=0.01)
        except can.CanOperationError as exc:
            assert "one or more recipients" in str(exc)
        else:
            raise AssertionError("a full bounded receive queue must refuse the send")
    finally:
        a.shutdown()
        b.shutdown()


def test_the_projects_buses_are_python_can_interfaces():
    """pyproject.toml registers them (``can.interface`` entry points): any python-can user
    opens them by name, and open_bus opens its specs with the same classes."""
    import can

    from drivers.bus import LeanVirtualBus, open_bus
    a = can.Bus(interface="lwa3_virtual", channel="registry-test")
    b = open_bus("virtual:registry-test")
    try:
        assert type(a) is LeanVirtualBus and type(b) is LeanVirtualBus
        b.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = a.recv(1.0)
        assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()
