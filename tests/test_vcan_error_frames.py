"""Real SocketCAN (marker ``vcan``): the master takes the kernel's error frames.

vcan generates no bus errors of its own, but the kernel takes a frame with CAN_ERR_FLAG
written to vcan0 by a raw socket and delivers it, as an error frame, to every socket
whose error filter (CAN_RAW_ERR_FILTER) has its classes: the way a real controller's
driver (``can_bus_off``, ``can_change_state``) hands its errors to the sockets."""
from __future__ import annotations

import socket
import struct

import can
import pytest

from drivers.bus import (CAN_ERR_BUSOFF, CAN_ERR_CNT, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE,
                         CAN_ERR_MASK, CAN_ERR_PROT, CAN_ERR_BUSERROR, open_bus)
from drivers.errors import BusError
from drivers.master.driver import ArmDriver
from helpers import CycleClock

pytestmark = pytest.mark.vcan

CAN_ERR_FLAG = 0x20000000
CAN_RAW_ERR_FILTER = 2  # linux/can/raw.h (the socket module lacks the name)


def _kernel_error_frame(classes: int, data: bytes) -> None:
    """Write an error frame (``struct can_frame`` with CAN_ERR_FLAG) to vcan0 from a raw socket."""
    with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as raw:
        raw.bind(("vcan0",))
        assert raw.send(struct.pack("=IB3x8s", CAN_ERR_FLAG | classes, 8, data)) == 16


def _driver():
    bus = open_bus("socketcan:vcan0")
    drv = ArmDriver(bus, [1, 2], ft_id=None, period_ns=10_000_000, lockstep=False, rx_deadline_ns=1_000_000,
                    clock=CycleClock(10_000_000, cap_ns=2_000_000))
    drv.exchange._cycle = 5
    return drv, bus


def test_the_master_sets_the_error_filter_and_says_what_the_kernels_error_frames_were():
    """The master's socket has every error class in its filter (python-can's default, kept
    by ``open_bus``); a socket without it gets none of them. An error-passive report with
    its counters is said in words, counted as error passive and as an error frame."""
    drv, bus = _driver()
    deaf = can.Bus(interface="socketcan", channel="vcan0", ignore_rx_error_frames=True)
    try:
        flt = struct.unpack("=I", bus.socket.getsockopt(socket.SOL_CAN_RAW, CAN_RAW_ERR_FILTER, 4))[0]
        assert flt == CAN_ERR_MASK
        _kernel_error_frame(CAN_ERR_CRTL | CAN_ERR_CNT,
                            bytes([0, CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE, 0, 0, 0, 0, 140, 3]))
        _kernel_error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR, bytes([0, 0, 0x04, 0, 0, 0, 0, 0]))
        drv.exchange.receive(1.0)
        st = drv.stats
        assert st.counters["error_frames"] == 2 and st.error_passive == 1
        assert dict(st.error_frame_kinds) == {
            "controller problem (RX error passive, TX error passive); error counters (TX 140, RX 3)": 1,
            "protocol violation (bit stuffing error); bus error": 1}
        assert deaf.recv(0.2) is None
    finally:
        deaf.shutdown()
        bus.shutdown()


def test_the_kernels_bus_off_error_frame_stops_the_master_at_the_next_sync():
    drv, bus = _driver()
    try:
        _kernel_error_frame(CAN_ERR_BUSOFF, bytes(8))
        drv.exchange.receive(1.0)
        with pytest.raises(BusError, match=r"bus-off: the master's CAN controller is off the bus \(error frame: "
                                           r"bus-off\)"):
            drv.sync()
    finally:
        bus.shutdown()
