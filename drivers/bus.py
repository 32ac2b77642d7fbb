"""Bus spec parsing and opening (DESIGN 3.1): ``--bus INTERFACE:CHANNEL`` for any
python-can interface, plus ``auto``; the lean in-process bus (:class:`LeanVirtualBus`),
and the two send/receive helpers both sides use (:func:`send_frame`, :func:`fast_recv`).

- ``socketcan:vcan0``, ``virtual:NAME`` (in-process only), ``udp_multicast:GROUP``
  (only inside a private network namespace on the project's machines).
- ``auto`` = ``socketcan:vcan0`` if that interface exists; otherwise an in-process virtual
  bus for ``hil run`` (``standalone=False``), and a refusal for a standalone process.
- The CAN FD profile (``bus.fd: true``): the bus is opened with python-can's ``fd=True``
  where the interface takes it (socketcan: the interface must have the CAN FD MTU of 72,
  ``ip link set vcan0 mtu 72``; the in-process virtual bus carries FD frames as they are),
  and every frame goes out with ``is_fd`` and ``bitrate_switch`` set.
"""
from __future__ import annotations

import copy
import errno
import os
import queue
import select
import socket
import time
from dataclasses import dataclass

import can
import numpy as np
from can.interfaces.udp_multicast import UdpMulticastBus
from can.interfaces.virtual import VirtualBus, channels_lock as virtual_channels_lock

from drivers.errors import BusError, BusSpecError

AUTO_CHANNEL = "vcan0"
CANFD_MTU = 72
"""MTU of a SocketCAN interface that carries CAN FD frames (``struct canfd_frame``; 16 = classic only)"""


@dataclass(frozen=True)
class BusSpec:
    """A parsed bus spec: python-can interface name and channel."""

    interface: str
    channel: str

    def __str__(self) -> str:
        return f"{self.interface}:{self.channel}"

    @property
    def in_process_only(self) -> bool:
        return self.interface == "virtual"


def known_interfaces() -> list[str]:
    from can.interfaces import VALID_INTERFACES
    return sorted(VALID_INTERFACES)


def parse_bus_spec(spec: str) -> BusSpec | None:
    """Parse ``INTERFACE:CHANNEL``; ``auto`` gives None. BusSpecError says what was expected."""
    if not isinstance(spec, str) or not spec.strip():
        raise BusSpecError("bus spec is empty: expected INTERFACE:CHANNEL (e.g. socketcan:vcan0) or auto")
    spec = spec.strip()
    if spec == "auto":
        return None
    iface, sep, channel = spec.partition(":")
    if not sep or not iface or not channel:
        raise BusSpecError(
            f"bus spec {spec!r}: expected INTERFACE:CHANNEL (e.g. socketcan:vcan0, "
            "virtual:test, udp_multicast:239.74.163.2) or auto"
        )
    if iface not in known_interfaces():
        raise BusSpecError(
            f"bus spec {spec!r}: unknown python-can interface {iface!r}; "
            f"expected one of {', '.join(known_interfaces())}"
        )
    return BusSpec(iface, channel)


def socketcan_available(channel: str = AUTO_CHANNEL) -> bool:
    """True if AF_CAN exists and the network interface ``channel`` is present."""
    if not hasattr(socket, "AF_CAN"):
        return False
    if not os.path.exists(f"/sys/class/net/{channel}"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    s.close()
    return True


def resolve_bus_spec(spec: str, *, standalone: bool, virtual_fallback: str = "hil") -> tuple[BusSpec, str | None]:
    """Resolve ``auto`` and apply the standalone refusals.

    Returns (spec, note): ``note`` says what ``auto`` chose when it fell back to a virtual
    bus. A standalone process (``python -m sim_target`` / ``python -m controller``) is
    refused a virtual bus: two processes cannot share one.
    """
    parsed = parse_bus_spec(spec)
    note = None
    if parsed is None:
        if socketcan_available(AUTO_CHANNEL):
            parsed = BusSpec("socketcan", AUTO_CHANNEL)
        elif standalone:
            raise BusSpecError(
                "--bus auto: no socketcan interface vcan0 here (create it with "
                "'modprobe vcan && ip link add vcan0 type vcan && ip link set vcan0 up'), "
                "and a standalone process cannot use an in-process virtual bus: "
                "give --bus socketcan:IFACE or udp_multicast:GROUP, or use 'hil run'"
            )
        else:
            parsed = BusSpec("virtual", virtual_fallback)
            note = f"--bus auto: vcan0 not available, using an in-process virtual bus ({parsed})"
    if standalone and parsed.in_process_only:
        raise BusSpecError(
            f"--bus {parsed}: a virtual bus exists only inside one process, so a standalone "
            "process has no peer on it; give --bus socketcan:IFACE or udp_multicast:GROUP, "
            "or use 'hil run' which runs both ends in one process on a virtual bus"
        )
    return parsed, note


def _received_copy(msg: can.Message, timestamp: float, channel, is_rx: bool) -> can.Message:
    """A copy of ``msg`` as one receiver gets it: its own instance and its own ``data``
    (a receiver may change either), stamped with the send time and the channel.

    Built slot by slot: ``Message.__copy__`` runs ``Message.__init__`` and its checks
    again, ``deepcopy`` walks every attribute; the data is the only mutable field.
    """
    m = _new_message(can.Message)
    m.timestamp = timestamp
    m.arbitration_id = msg.arbitration_id
    m.is_extended_id = msg.is_extended_id
    m.is_remote_frame = msg.is_remote_frame
    m.is_error_frame = msg.is_error_frame
    m.channel = channel
    m.dlc = msg.dlc
    m.data = bytearray(msg.data)
    m.is_fd = msg.is_fd
    m.is_rx = is_rx
    m.bitrate_switch = msg.bitrate_switch
    m.error_state_indicator = msg.error_state_indicator
    return m


_new_message = object.__new__


# ------------------------------------------------------------------ CAN error frames
# linux/can/error.h: an error frame's COB-ID field holds its classes, its 8 data bytes the details
CAN_ERR_TX_TIMEOUT, CAN_ERR_LOSTARB, CAN_ERR_CRTL, CAN_ERR_PROT = 0x001, 0x002, 0x004, 0x008
CAN_ERR_TRX, CAN_ERR_ACK, CAN_ERR_BUSOFF, CAN_ERR_BUSERROR = 0x010, 0x020, 0x040, 0x080
CAN_ERR_RESTARTED, CAN_ERR_CNT = 0x100, 0x200
CAN_ERR_MASK = 0x1FFFFFFF
"""every error class: the error filter (CAN_RAW_ERR_FILTER) python-can's socketcan sets"""
CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE, CAN_ERR_CRTL_ACTIVE = 0x10, 0x20, 0x40
CAN_ERR_PROT_STUFF = 0x04
BUS_OFF_RECOVERY_BITS = 128 * 11
"""ISO 11898-1: a bus-off controller is back (error active) after 128 x 11 recessive bits"""

_ERR_CLASSES = ((CAN_ERR_TX_TIMEOUT, "TX timeout"), (CAN_ERR_LOSTARB, "lost arbitration"),
                (CAN_ERR_CRTL, "controller problem"), (CAN_ERR_PROT, "protocol violation"),
                (CAN_ERR_TRX, "transceiver problem"), (CAN_ERR_ACK, "no ACK on transmission"),
                (CAN_ERR_BUSOFF, "bus-off"), (CAN_ERR_BUSERROR, "bus error"),
                (CAN_ERR_RESTARTED, "controller restarted"), (CAN_ERR_CNT, "error counters"))
_ERR_CRTL = ((0x01, "RX buffer overflow"), (0x02, "TX buffer overflow"), (0x04, "RX error warning level"),
             (0x08, "TX error warning level"), (0x10, "RX error passive"), (0x20, "TX error passive"),
             (0x40, "back to error active"))
_ERR_PROT = ((0x01, "single bit error"), (0x02, "frame format error"), (0x04, "bit stuffing error"),
             (0x08, "unable to send a dominant bit"), (0x10, "unable to send a recessive bit"),
             (0x20, "bus overload"), (0x40, "active error announcement"), (0x80, "on transmission"))
_ERR_TRX = {0x04: "CANH no wire", 0x05: "CANH short to battery", 0x06: "CANH short to VCC",
            0x07: "CANH short to ground", 0x40: "CANL no wire", 0x50: "CANL short to battery",
            0x60: "CANL short to VCC", 0x70: "CANL short to ground", 0x80: "CANL short to CANH"}


def bus_off_recovery_s(bitrate: int) -> float:
    """The bus-off recovery time at ``bitrate`` [bit/s]: 128 x 11 recessive bits [s] (1.408 ms at 1 Mbit/s)."""
    return BUS_OFF_RECOVERY_BITS / bitrate


def fault_cycle(at_s: float, period_ns: int) -> int:
    """The cycle a ``bus.faults`` entry acts from: ``round(at_s / period)``, the station
    missing that cycle's SYNC if it goes bus-off (the controller's side and the sim's alike)."""
    return round(at_s * 1e9 / period_ns)


def restart_s(restart_ms: float | None, bitrate: int) -> float:
    """A bus-off's restart time [s]: ``restart_ms``, default the bus-off recovery at ``bitrate``."""
    return restart_ms / 1e3 if restart_ms is not None else bus_off_recovery_s(bitrate)


def bus_error_frame() -> can.Message:
    """The bus error ``bus.faults``' error_frame signals, as SocketCAN reports one: a
    protocol violation (a bit-stuffing error) and a bus error."""
    return error_frame(CAN_ERR_PROT | CAN_ERR_BUSERROR, prot=CAN_ERR_PROT_STUFF)


def error_frame(classes: int, *, crtl: int = 0, prot: int = 0, trx: int = 0, tx_errors: int = 0,
                rx_errors: int = 0) -> can.Message:
    """An error frame as python-can gives SocketCAN's (``is_error_frame``, the classes in
    ``arbitration_id``, ``CAN_ERR_DLC`` = 8 data bytes: data[1] controller, data[2]
    protocol, data[4] transceiver, data[6]/data[7] TX/RX error counters)."""
    data = bytearray(8)
    data[1], data[2], data[4], data[6], data[7] = crtl, prot, trx, tx_errors, rx_errors
    return can.Message(arbitration_id=classes, is_extended_id=False, is_error_frame=True, data=data, dlc=8)


def describe_error_frame(msg: can.Message) -> str:
    """What an error frame says, in words (linux/can/error.h), e.g. "controller problem
    (RX error passive, TX error passive)" or "bus-off"."""
    classes, d = msg.arbitration_id, bytes(msg.data).ljust(8, b"\0")
    said = []
    for bit, name in _ERR_CLASSES:
        if not classes & bit:
            continue
        detail = []
        if bit == CAN_ERR_CRTL:
            detail = [w for b, w in _ERR_CRTL if d[1] & b]
        elif bit == CAN_ERR_PROT:
            detail = [w for b, w in _ERR_PROT if d[2] & b] + ([f"location 0x{d[3]:02X}"] if d[3] else [])
        elif bit == CAN_ERR_TRX and d[4]:
            detail = [_ERR_TRX.get(d[4], f"status 0x{d[4]:02X}")]
        elif bit == CAN_ERR_LOSTARB and d[0]:
            detail = [f"at bit {d[0]}"]
        elif bit == CAN_ERR_CNT:
            detail = [f"TX {d[6]}, RX {d[7]}"]
        said.append(f"{name} ({', '.join(detail)})" if detail else name)
    return "; ".join(said) if said else f"error frame without a class (0x{classes:03X})"


class UncheckedRecv:
    """A mixin for the project's own buses: ``recv_unchecked``, the bus's own receive hook
    without ``BusABC.recv``'s software filters and per-frame debug log (for a bus with no
    filters set; :func:`fast_recv` picks it)."""

    def recv_unchecked(self, timeout: float | None) -> can.Message | None:
        return self._recv_internal(timeout)[0]


class ErrorStates:
    """A mixin for the project's own buses: the CAN error state of the station this bus is,
    as python-can reports a real adapter's (:attr:`state`, a ``can.BusState``), set from a
    scenario's ``bus.faults`` or a test (:meth:`set_error_state`), and error frames injected
    (:meth:`inject_error_frame`).

    - error passive (``BusState.PASSIVE``): the station keeps sending and receiving;
    - bus-off (``BusState.ERROR``): it sends nothing (``send`` raises
      ``can.CanOperationError`` with ENETDOWN, as SocketCAN's ``sendmsg`` does) and
      receives nothing (what reaches it is lost, counted in :attr:`frames_lost_bus_off`),
      until ``restart_s`` has passed (the bus-off recovery, :func:`bus_off_recovery_s`, or
      a configured restart as SocketCAN's ``restart-ms``; None: until set active again);
    - every change is reported to the station itself as SocketCAN's kernel reports it, an
      error frame in its own receive queue (``CAN_ERR_CRTL`` error passive / active,
      ``CAN_ERR_BUSOFF``, ``CAN_ERR_RESTARTED``; :func:`error_frame`, :meth:`report_error`),
      which a master takes as it takes the kernel's.

    No cost per frame while the station is error active with nothing to report: the
    faulted send and receive are instance attributes over the class's own, put there by a
    fault and taken away when it is over."""

    _error_state = can.BusState.ACTIVE
    _recover_at: float | None = None
    """bus-off: when the controller is back on the bus [s, time.monotonic]; None: not by itself"""
    _pending: "list[can.Message] | None" = None
    """received before the bus: the error frames the station's own controller reported, and
    the frames that came after a bus-off's restart, before it was noticed"""
    frames_lost_bus_off = 0
    """frames that reached this station while it was bus-off (lost)"""

    @property
    def state(self) -> can.BusState:
        """python-can's ``BusState`` of this station (bus-off ends by itself after ``restart_s``)."""
        self._recovered()
        return self._error_state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self.set_error_state(new_state)

    def set_error_state(self, state: can.BusState, *, restart_s: float | None = None) -> None:
        """Put this station into ``state``: ``BusState.ACTIVE``, ``PASSIVE`` (error passive)
        or ``ERROR`` (bus-off, back after ``restart_s`` [s]; None: until set active)."""
        if not isinstance(state, can.BusState):
            raise TypeError(f"error state: expected a can.BusState (ACTIVE, PASSIVE, ERROR), got {state!r}")
        if restart_s is not None and (state is not can.BusState.ERROR or not restart_s >= 0):
            raise ValueError(f"restart_s: a time >= 0 [s] for a bus-off (BusState.ERROR) only, got {restart_s!r} "
                             f"with {state}")
        was = self._error_state
        if state is was and state is not can.BusState.ERROR:
            return
        self._error_state = state
        if state is can.BusState.ERROR:
            self._recover_at = None if restart_s is None else time.monotonic() + restart_s
            self.report_error(error_frame(CAN_ERR_BUSOFF))
            self.send = self._send_bus_off
            if hasattr(type(self), "send_data_frame"):
                self.send_data_frame = self._send_data_frame_bus_off
        else:
            if was is can.BusState.ERROR:
                self._back_on_bus()
            self.report_error(error_frame(CAN_ERR_CRTL, crtl=CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE
                                     if state is can.BusState.PASSIVE else CAN_ERR_CRTL_ACTIVE))

    def inject_error_frame(self, msg: can.Message | None = None) -> None:
        """Send an error frame to every other station (default: a bus error, a bit-stuffing
        error seen on reception: :func:`error_frame`), as a controller that saw a bus error
        reports it to its host; ``msg``: another one (``is_error_frame`` set)."""
        msg = bus_error_frame() if msg is None else msg
        if not msg.is_error_frame:
            raise ValueError(f"inject_error_frame: expected an error frame (is_error_frame=True), got {msg}")
        self.send(msg)

    def _recovered(self) -> bool:
        """Whether the station is on the bus; a bus-off past its restart ends here."""
        if self._error_state is not can.BusState.ERROR:
            return True
        if self._recover_at is None or time.monotonic() < self._recover_at:
            return False
        self._error_state = can.BusState.ACTIVE
        self._back_on_bus()
        return True

    def _back_on_bus(self) -> None:
        """Leave bus-off: what reached the station while off is lost (what came after the
        restart is kept, in order); the restart reported."""
        self.__dict__.pop("send", None)
        self.__dict__.pop("send_data_frame", None)
        back = time.time() - (0.0 if self._recover_at is None else max(0.0, time.monotonic() - self._recover_at))
        self._recover_at = None
        kept = []
        while (msg := type(self)._recv_internal(self, 0.0)[0]) is not None:
            if msg.timestamp < back:
                self.frames_lost_bus_off += 1
            else:
                kept.append(msg)
        self.report_error(error_frame(CAN_ERR_RESTARTED))
        self._pending += kept

    def report_error(self, msg: can.Message) -> None:
        """An error frame of the station's own controller (``msg``), received by it before
        anything else, as SocketCAN's kernel reports its controller's state to its sockets."""
        msg.timestamp = time.time()
        if self._pending is None:
            self._pending = []
        self._pending.append(msg)
        self._recv_internal = self._recv_faulted

    def _send_bus_off(self, msg: can.Message, timeout: float | None = None) -> None:
        if not self._recovered():
            raise self._bus_off_error()
        self.send(msg, timeout)

    def _send_data_frame_bus_off(self, cob_id: int, data: bytes, fd: bool = False) -> None:
        if not self._recovered():
            raise self._bus_off_error()
        self.send_data_frame(cob_id, data, fd)

    @staticmethod
    def _bus_off_error() -> can.CanOperationError:
        return can.CanOperationError(f"bus-off: this station's CAN controller is off the bus "
                                     f"({os.strerror(errno.ENETDOWN)})", error_code=errno.ENETDOWN)

    def _recv_faulted(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        """The receive while the station has reports or is bus-off (then it receives nothing)."""
        own = type(self)._recv_internal
        if self._recovered():
            if self._pending:
                return self._pending.pop(0), False
            self._pending = None
            self.__dict__.pop("_recv_internal", None)
            return own(self, timeout)
        if self._pending:
            return self._pending.pop(0), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            left = None if deadline is None else deadline - time.monotonic()
            if self._recover_at is not None:
                to_restart = self._recover_at - time.monotonic()
                left = to_restart if left is None else min(left, to_restart)
            msg = own(self, max(0.0, left) if left is not None else None)[0]
            if msg is not None:
                self.frames_lost_bus_off += 1
            if self._recovered() or self._pending:
                return self._recv_faulted(None if deadline is None else max(0.0, deadline - time.monotonic()))
            if msg is None and deadline is not None and time.monotonic() >= deadline:
                return None, False


class FrameLoss:
    """Frames lost on the wire by design (a scenario's ``bus.loss``), deterministic: a frame
    of a lossy kind is lost with that kind's probability, drawn from a generator of its own
    per kind (numpy's ``default_rng([*seed, k])``, k the kind's place in ``rates``), in the
    order the frames pass, so that a kind's pattern depends on its own rate and frames
    only. Knows no protocol: a kind is a set of COB-IDs the caller names. Frames pass
    unharmed until :attr:`active` is set (the caller's start of the cyclic phase).
    :attr:`passed` and :attr:`lost_count` count, per kind, the frames that could have been
    lost and those that were."""

    BLOCK = 4096
    """draws taken from a kind's generator at a time (the same sequence as one by one)"""

    def __init__(self, rates: dict[str, float], cob_ids: dict[str, "set[int] | frozenset[int]"], seed) -> None:
        self.rates = dict(rates)
        for kind, p in self.rates.items():
            if not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
                raise ValueError(f"frame loss {kind}: expected a probability in [0, 1], got {p!r}")
            if kind not in cob_ids:
                raise ValueError(f"frame loss {kind}: no COB-IDs given for it (kinds with COB-IDs: "
                                 f"{', '.join(cob_ids) or 'none'})")
        self._kind_of: dict[int, str] = {}
        for kind, cobs in cob_ids.items():
            if not self.rates.get(kind):
                continue
            for cob in cobs:
                other = self._kind_of.setdefault(cob, kind)
                if other != kind:
                    raise ValueError(f"frame loss: COB-ID 0x{cob:03X} is both {other} and {kind}; expected each "
                                     "COB-ID in one kind")
        words = list(seed) if isinstance(seed, (list, tuple)) else [seed]
        self._rng = {kind: np.random.default_rng([*words, k]) for k, kind in enumerate(self.rates)}
        self._draws = {kind: self._rng[kind].random(self.BLOCK).tolist() for kind in self.rates}
        self._at = dict.fromkeys(self.rates, 0)
        self.passed = dict.fromkeys(self.rates, 0)
        self.lost_count = dict.fromkeys(self.rates, 0)
        self.active = False
        """frames are drawn for only while this is set"""

    def lost(self, cob_id: int) -> bool:
        """Whether this frame (by COB-ID) is lost; counted."""
        kind = self._kind_of.get(cob_id)
        if kind is None or not self.active:
            return False
        self.passed[kind] += 1
        at = self._at[kind]
        if at == self.BLOCK:
            self._draws[kind] = self._rng[kind].random(self.BLOCK).tolist()
            at = 0
        self._at[kind] = at + 1
        if self._draws[kind][at] < self.rates[kind]:
            self.lost_count[kind] += 1
            return True
        return False

    def summary(self) -> str:
        """What was lost of each lossy kind (rate > 0), in words ("tpdo 41 of 2000 (2.05%), rpdo ...")."""
        return ", ".join(f"{k} {self.lost_count[k]} of {self.passed[k]}"
                         + (f" ({100 * self.lost_count[k] / self.passed[k]:.2f}%)" if self.passed[k] else "")
                         for k, p in self.rates.items() if p > 0) or "none lossy"


def sole_master(bus: can.BusABC) -> bool:
    """Whether ``bus`` can carry no other master: its only other station is a simulated
    arm that answers every frame within ``send`` (``answers_in_send``, the in-process
    lock-step bus ``sim_target.inline``'s). The master's listen for another one before
    bring-up (0.3 s of every start) is then skipped; on any other bus it listens."""
    return bool(getattr(bus, "answers_in_send", False))


def drops_frames_in_lockstep(bus: can.BusABC) -> bool:
    """Whether ``bus`` is a lock-step bus that loses cyclic frames by design (a
    :class:`FrameLoss` as its ``frame_loss``): its far end answers every frame within
    ``send`` (``answers_in_send``, the in-process lock-step bus ``sim_target.inline``'s), so
    once nothing is queued every answer has come or was lost. The master then ends a
    cycle's wait there and takes what did not come as missing at the receive deadline, as
    real time does, instead of waiting out the lock-step watchdog for it."""
    return bool(getattr(bus, "answers_in_send", False)) and getattr(bus, "frame_loss", None) is not None


class LeanVirtualBus(ErrorStates, UncheckedRecv, VirtualBus):
    """python-can's in-process ``virtual`` bus, with the contract of ``VirtualBus`` and
    without its per-receiver ``deepcopy``.

    ``VirtualBus``'s time per frame is almost all ``copy.deepcopy`` (docs/BENCHMARKS.md,
    "In-process bus"). Like ``VirtualBus``, the sender's
    :class:`can.Message` is left as it was, and every receiver (its own queue too with
    ``receive_own_messages``) gets its own instance with its own data, stamped with the
    send time, the channel and ``is_rx``; the copy is made field by field
    (:func:`_received_copy`). Its receive queue is the C ``queue.SimpleQueue`` unless a
    bounded ``rx_queue_size`` is asked for. It joins the same channel registry as plain
    ``VirtualBus``, so third-party code (e.g. ``canopen`` connecting with
    ``interface="virtual"``) shares the channel with it.
    """

    def __init__(self, channel="channel-0", receive_own_messages: bool = False, rx_queue_size: int = 0,
                 **kwargs):
        super().__init__(channel=channel, receive_own_messages=receive_own_messages, rx_queue_size=rx_queue_size,
                         **kwargs)
        if rx_queue_size <= 0:  # unbounded: the C queue (same put/get(block, timeout) signature)
            with virtual_channels_lock:
                i = self.channel.index(self.queue)
                self.queue = queue.SimpleQueue()
                self.channel[i] = self.queue

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        own, channel_id, all_sent = self.queue, self.channel_id, True
        for q in self.channel:
            if q is own and not self.receive_own_messages:
                continue
            try:
                q.put(_received_copy(msg, timestamp, channel_id, q is not own), True, timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError("Could not send message to one or more recipients")


class EchoFreeUdpMulticastBus(ErrorStates, UncheckedRecv, UdpMulticastBus):
    """python-can's ``udp_multicast`` bus, with the same wire format (python-can's
    ``pack_message``/``unpack_message``, so it talks to any python-can peer) and without
    the cost of the frames it gets back from itself.

    Every member of a multicast group on one host gets each datagram, the sender too
    (python-can leaves IP_MULTICAST_LOOP on: that is how processes on one host hear each
    other), so a process gets back each of its own frames: half of what a sim target or a
    master receives per cycle. ``UdpMulticastBus`` turns every datagram into a checked
    ``can.Message`` (select, recvmsg with its time stamp, msgpack, ``Message(check=True)``),
    several times the bare ``recv`` (docs/BENCHMARKS.md, ``bench_udp.py``). This bus
    remembers the datagrams it sent (the last ``ECHO_MEMORY``, as a multiset of their
    bytes) and drops each one's first return at the socket, before any decoding; it counts
    them in :attr:`echoes_dropped`. A datagram of another station is never one of ours:
    python-can packs the message's own time stamp, 0.0 for a new message, so only
    byte-identical frames (same COB-ID, data, flags and time stamp) could be mistaken, and
    on udp_multicast a frame on one of our COB-IDs is taken for our echo anyway
    (:func:`echoes_own_frames`). The rest is python-can's: its socket, its unpacking and
    checks; a received message's ``timestamp`` is this process's ``time.time()`` at the
    read (no kernel time stamp: nothing of the stack reads it). It waits with ``poll``
    only when nothing is queued (a queued datagram is read at once)."""

    ECHO_MEMORY = 1024
    """sent datagrams remembered: far more than a cycle's frames; an echo that never came
    back (a full receive buffer) is forgotten after this many more sends"""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        from collections import deque

        import msgpack
        from can.interfaces.udp_multicast.utils import pack_message, unpack_message
        self._pack, self._unpack, self._packb = pack_message, unpack_message, msgpack.packb
        mc = self._multicast
        self._sock, self._dest, self._max = mc._socket, mc._send_destination, mc.max_buffer
        self._sent: dict[bytes, int] = {}
        self._order: deque[bytes] = deque()
        self._templates: dict[tuple, tuple[bytes, bytes]] = {}
        """(a frame's fields but its data) -> (its datagram's bytes before the data, after it)"""
        self._poller = select.poll()
        self._poller.register(self._sock.fileno(), select.POLLIN)
        self.echoes_dropped = 0
        """own datagrams dropped on their return"""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.is_fd and self.protocol is not can.CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        data = msg.data
        parts = self._templates.get((msg.arbitration_id, len(data), msg.dlc, msg.is_fd, msg.bitrate_switch,
                                     msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame,
                                     msg.error_state_indicator, msg.channel, msg.timestamp))
        datagram = self._template_for(msg) if parts is None else parts[0] + data + parts[1]
        self._multicast.send(datagram, timeout)
        self._remember(datagram)

    def send_data_frame(self, cob_id: int, data: bytes, fd: bool = False) -> None:
        """Send an 11-bit data frame (``fd``: CAN FD with bit-rate switch) without a
        ``can.Message``: the datagram python-can's ``pack_message`` makes of
        ``drivers.bus.to_message``'s message (time stamp 0.0; the tests hold the two byte
        for byte together), from the frame's datagram template (:meth:`_template_for`)."""
        if fd and self.protocol is not can.CanProtocol.CAN_FD:
            raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
        parts = self._templates.get((cob_id, len(data), fd))
        if parts is None:
            datagram = self._template_for(message_of(cob_id, data, fd), (cob_id, len(data), fd))
        else:
            datagram = parts[0] + data + parts[1]
        try:
            if self._sock.sendto(datagram, self._dest) < len(datagram):
                raise can.CanOperationError("failed to send via socket: datagram cut")
        except OSError as exc:
            raise can.CanOperationError(f"failed to send via socket: {exc}") from exc
        self._remember(datagram)

    TEMPLATES_MAX = 4096
    """datagram templates kept (one per COB-ID, length and flags a process sends: tens)"""

    def _template_for(self, msg: can.Message, key: tuple | None = None) -> bytes:
        """python-can's datagram of ``msg`` (``pack_message``), and its template kept for
        the next message with the same fields but the data: msgpack writes the map's
        entries in order and the data as a bin header of its length and the bytes, so a
        frame's datagram is (the bytes before the data) + data + (the bytes after it). The
        split is checked once against ``pack_message``, with the frame's data and with a
        second payload unlike it in every byte (byte-identical both times or no template);
        each later frame then costs two concatenations instead of a dict and a pack
        (``benchmarks/bench_udp.py``). A stamped message (forwarded, its time stamp not
        0.0) gets no template: its stamp is one of its fields."""
        datagram = self._pack(msg)
        if msg.timestamp != 0.0 or len(self._templates) >= self.TEMPLATES_MAX:
            return datagram
        data = bytes(msg.data)
        before = len(datagram) - len(data) - len(self._after_data(msg))
        prefix, suffix = datagram[:before], datagram[before + len(data):]
        other = bytes(b ^ 0xFF for b in data)  # a second payload, unlike the first in every byte
        probe = copy.copy(msg)  # the same fields, the other payload
        probe.data = bytearray(other)
        if prefix + data + suffix == datagram and prefix + other + suffix == self._pack(probe):
            if key is None:
                key = (msg.arbitration_id, len(data), msg.dlc, msg.is_fd, msg.bitrate_switch, msg.is_extended_id,
                       msg.is_remote_frame, msg.is_error_frame, msg.error_state_indicator, msg.channel,
                       msg.timestamp)
            self._templates[key] = (prefix, suffix)
        return datagram

    def _after_data(self, msg: can.Message) -> bytes:
        """The packed map entries after ``data`` (python-can's order: is_fd,
        bitrate_switch, error_state_indicator)."""
        pk = self._packb
        return b"".join(pk(k) + pk(v) for k, v in (("is_fd", msg.is_fd), ("bitrate_switch", msg.bitrate_switch),
                                                   ("error_state_indicator", msg.error_state_indicator)))

    def _remember(self, data: bytes) -> None:
        """A datagram sent: its first return is ours (an echo), dropped when it comes."""
        sent, order = self._sent, self._order
        sent[data] = sent.get(data, 0) + 1
        order.append(data)
        if len(order) > self.ECHO_MEMORY:
            self._forget(order.popleft())

    def _forget(self, data: bytes) -> None:
        n = self._sent.get(data, 0)
        if n > 1:
            self._sent[data] = n - 1
        elif n:
            del self._sent[data]

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        sock, sent = self._sock, self._sent
        deadline = None
        while True:
            try:
                data = sock.recv(self._max, socket.MSG_DONTWAIT)
            except BlockingIOError:
                if timeout is not None and timeout <= 0:
                    return None, False
                if deadline is None and timeout is not None:
                    deadline = time.monotonic() + timeout
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                try:
                    ready = self._poller.poll(None if left is None else left * 1e3)
                except OSError as exc:
                    raise can.CanOperationError(f"Failed to wait for IP/UDP socket: {exc}") from exc
                if not ready:
                    return None, False
                continue
            except OSError as exc:
                raise can.CanOperationError(f"Failed to receive from IP/UDP socket: {exc}") from exc
            if data in sent:  # our own datagram back: dropped before any decoding
                self._forget(data)
                self.echoes_dropped += 1
                continue
            try:
                msg = self._unpack(data, replace={"timestamp": time.time()}, check=True)
            except Exception as exc:
                raise can.CanOperationError("could not unpack received message") from exc
            if msg.is_fd and self.protocol is not can.CanProtocol.CAN_FD:
                continue  # as UdpMulticastBus: an FD frame on a classic bus is not received
            return msg, False


def socketcan_mtu(channel: str) -> int | None:
    """MTU of network interface ``channel`` (72: CAN FD, 16: classic CAN), None if unknown."""
    try:
        with open(f"/sys/class/net/{channel}/mtu") as fh:
            return int(fh.read())
    except (OSError, ValueError):
        return None


OWN_BUSES: dict[str, type] = {"virtual": LeanVirtualBus, "udp_multicast": EchoFreeUdpMulticastBus}
"""spec interface -> the project's bus that opens it (``LeanVirtualBus``,
``EchoFreeUdpMulticastBus``); the same classes are python-can interfaces for anyone else
(pyproject.toml's ``can.interface`` entry points ``lwa3_virtual``, ``lwa3_udp_multicast``)"""


def open_bus(spec: BusSpec | str, *, receive_own_messages: bool = False, fd: bool = False) -> can.BusABC:
    """Open a python-can bus for a resolved spec. BusError names the spec and the cause.

    ``fd``: the CAN FD profile. A socketcan interface without the CAN FD MTU is refused
    (its socket would refuse every FD frame); the in-process virtual bus needs nothing."""
    if isinstance(spec, str):
        parsed = parse_bus_spec(spec)
        if parsed is None:
            raise BusSpecError("open_bus needs a resolved spec; call resolve_bus_spec for 'auto'")
        spec = parsed
    kwargs: dict = {}
    if spec.interface in ("virtual", "socketcan"):
        kwargs["receive_own_messages"] = receive_own_messages
    if fd and spec.interface != "virtual":
        kwargs["fd"] = True
    if fd and spec.interface == "socketcan":
        mtu = socketcan_mtu(spec.channel)
        if mtu is not None and mtu != CANFD_MTU:
            raise BusError(f"cannot open bus {spec} for CAN FD (bus.fd: true): {spec.channel} has MTU {mtu}, "
                           f"a classic-CAN-only interface; expected MTU {CANFD_MTU} "
                           f"('ip link set {spec.channel} mtu {CANFD_MTU}', with the link down on real CAN), "
                           "or bus.fd: false")
    try:
        own = OWN_BUSES.get(spec.interface)
        if own is not None:  # the project's bus for it (built here: no install needed for the registry)
            return own(spec.channel, **kwargs)
        return can.Bus(interface=spec.interface, channel=spec.channel, **kwargs)
    except (OSError, can.CanError, ImportError, ValueError, NotImplementedError) as exc:
        hint = ""
        if spec.interface == "socketcan":
            if not hasattr(socket, "AF_CAN"):
                hint = " (this kernel has no AF_CAN: use a kernel with SocketCAN (CONFIG_CAN_VCAN; .ci/run boots one), or a virtual bus via 'hil run')"
            elif not os.path.exists(f"/sys/class/net/{spec.channel}"):
                hint = f" (no interface {spec.channel}: 'ip link add {spec.channel} type vcan && ip link set {spec.channel} up')"
        raise BusError(f"cannot open bus {spec}: {exc}{hint}") from exc


def to_message(frame, fd: bool = False, *, timestamp: float = 0.0, channel=None, is_rx: bool = True) -> can.Message:
    """A codec Frame as a python-can message: :func:`message_of` its COB-ID and data."""
    return message_of(frame.cob_id, frame.data, fd, timestamp=timestamp, channel=channel, is_rx=is_rx)


def message_of(cob_id: int, data, fd: bool = False, *, timestamp: float = 0.0, channel=None,
               is_rx: bool = True) -> can.Message:
    """A frame as a python-can message (11-bit id, data frame): the one place a frame
    becomes one. ``fd``: a CAN FD frame with bit-rate switch (the FD profile sends every
    frame so); ``timestamp`` [s], ``channel`` and ``is_rx`` as python-can has them (its
    defaults: 0.0, none, received)."""
    return can.Message(timestamp=timestamp, arbitration_id=cob_id, data=data, is_extended_id=False,
                       channel=channel, is_rx=is_rx, is_fd=fd, bitrate_switch=fd)


def profile_mismatch(msg: can.Message, fd: bool) -> str | None:
    """Why a received data frame does not belong to this bus profile (None if it does):
    a classic frame on the CAN FD profile or an FD frame on classic CAN. The two are
    never mixed on one bus; the message says what came, where, and what was expected."""
    if msg.is_fd == fd or msg.is_error_frame:
        return None
    got, want = ("a CAN FD", "classic CAN") if msg.is_fd else ("a classic CAN", "CAN FD")
    return (f"{got} frame 0x{msg.arbitration_id:03X} [{len(msg.data)} bytes] on a {want} bus profile "
            f"(bus.fd: {'true' if fd else 'false'}): every station on one bus must use the same profile; expected "
            f"{want} frames only (set bus.fd alike for every process{'; the canopen package speaks classic CAN only' if not msg.is_fd else ''})")


def send_frame(bus: can.BusABC, frame, fd: bool = False) -> None:
    """Send a codec Frame (``fd``: as a CAN FD frame); BusError (with the frame) if the
    interface refuses it. A bus with ``send_data_frame`` (the echo-free udp_multicast bus)
    takes it without a ``can.Message``."""
    try:
        direct = getattr(bus, "send_data_frame", None)
        if direct is not None:
            direct(frame.cob_id, frame.data, fd)
            return
        bus.send(to_message(frame, fd))
    except (can.CanError, OSError) as exc:
        raise BusError(f"send of 0x{frame.cob_id:03X} [{frame.data.hex()}] failed: {exc}") from exc


def echoes_own_frames(bus: can.BusABC) -> bool:
    """Whether ``bus`` hands this process back the frames it sent: udp_multicast always
    (every member of the group gets each datagram, the sender too: python-can leaves
    IP_MULTICAST_LOOP on, which is how processes on one host hear each other); the
    in-process virtual bus when opened with ``receive_own_messages``; socketcan never as
    :func:`open_bus` opens it (CAN_RAW_RECV_OWN_MSGS off, python-can's default)."""
    return isinstance(bus, UdpMulticastBus) or bool(getattr(bus, "receive_own_messages", False))


def fast_recv(bus: can.BusABC):
    """A ``recv(timeout) -> Message | None`` for the cyclic paths (the master, the sim target).

    ``BusABC.recv`` wraps the backend hook ``_recv_internal`` with a software-filter check
    and a debug log call per frame; with no filters set, both are dead weight on the hot
    path (~2 us per frame, docs/BENCHMARKS.md). The project's own buses (the in-process
    ``LeanVirtualBus``, ``EchoFreeUdpMulticastBus``, the lock-step ``InlineSimBus``) offer
    :class:`UncheckedRecv`'s ``recv_unchecked``, their own hook without the two; any other
    bus (python-can's socketcan, a USB adapter, or one with filters) is read through its
    public ``recv``, as BusABC asks: its hook is never called from outside it.
    """
    if bus.filters is None and isinstance(bus, UncheckedRecv):
        return bus.recv_unchecked
    return bus.recv
