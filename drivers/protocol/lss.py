"""CiA 305 layer setting services (LSS), sans I/O: the frames and the slave's state machine.

Every LSS frame has 8 data bytes: the command specifier, then its fields (little endian),
the rest zero. The master sends on 0x7E5, the slaves answer on 0x7E4. :class:`LssSlave` is
the slave's side as a pure server (like :class:`drivers.protocol.sdo.SdoServer`): fed each
request, it returns its answer or None, and keeps the LSS state (waiting/configuration),
the pending and stored node id and bit timing; the node that owns it
(:class:`drivers.slave.node.Cia301Node`) takes a new node id at its next NMT reset.
"""
from __future__ import annotations

import enum
import struct
from typing import Callable

from drivers.errors import ProtocolError
from drivers.protocol.constants import COB_LSS_SLAVE, MAX_NODE_ID, UNCONFIGURED_NODE_ID
from drivers.protocol.frame import Frame, need_length

LSS_FRAME_BYTES = 8


class LssCommand(enum.IntEnum):
    """LSS command specifiers (the first byte of an LSS frame, CiA 305)."""

    SWITCH_STATE_GLOBAL = 0x04
    CONFIGURE_NODE_ID = 0x11
    CONFIGURE_BIT_TIMING = 0x13
    ACTIVATE_BIT_TIMING = 0x15
    STORE_CONFIGURATION = 0x17
    SWITCH_SELECTIVE_VENDOR = 0x40
    SWITCH_SELECTIVE_PRODUCT = 0x41
    SWITCH_SELECTIVE_REVISION = 0x42
    SWITCH_SELECTIVE_SERIAL = 0x43
    SWITCH_SELECTIVE_ANSWER = 0x44
    IDENTIFY_VENDOR = 0x46
    IDENTIFY_PRODUCT = 0x47
    IDENTIFY_REVISION_LOW = 0x48
    IDENTIFY_REVISION_HIGH = 0x49
    IDENTIFY_SERIAL_LOW = 0x4A
    IDENTIFY_SERIAL_HIGH = 0x4B
    IDENTIFY_NON_CONFIGURED = 0x4C
    IDENTIFY_SLAVE_ANSWER = 0x4F
    IDENTIFY_NON_CONFIGURED_ANSWER = 0x50
    FASTSCAN = 0x51
    INQUIRE_VENDOR = 0x5A
    INQUIRE_PRODUCT = 0x5B
    INQUIRE_REVISION = 0x5C
    INQUIRE_SERIAL = 0x5D
    INQUIRE_NODE_ID = 0x5E


class LssMode(enum.IntEnum):
    """The LSS slave's state (the byte of switch state global)."""

    WAITING = 0
    CONFIGURATION = 1


LSS_OK = 0
"""error code of a configure/store answer: done"""
LSS_REFUSED = 1
"""error code: node id out of range, bit timing not supported (configure), storing not
supported (store)"""

BIT_TIMINGS_BPS = {0: 1_000_000, 1: 800_000, 2: 500_000, 3: 250_000, 4: 125_000, 6: 50_000, 7: 20_000, 8: 10_000}
"""CiA 305 bit timing table 0: index -> bit rate [bit/s]; 5 is reserved and 9 (automatic bit
rate detection) is not offered: both refused with :data:`LSS_REFUSED`."""
DEFAULT_BIT_TIMING = 0
"""a node's bit timing until one is stored: 1 Mbit/s (``constants.BITRATE_BPS``)"""
FASTSCAN_CONFIRM = 0x80
"""fastscan's bit-check value that asks "is a non-configured slave there?" and restarts its scan"""

_SELECTIVE = (LssCommand.SWITCH_SELECTIVE_VENDOR, LssCommand.SWITCH_SELECTIVE_PRODUCT,
              LssCommand.SWITCH_SELECTIVE_REVISION, LssCommand.SWITCH_SELECTIVE_SERIAL)
_IDENTIFY = (LssCommand.IDENTIFY_VENDOR, LssCommand.IDENTIFY_PRODUCT, LssCommand.IDENTIFY_REVISION_LOW,
             LssCommand.IDENTIFY_REVISION_HIGH, LssCommand.IDENTIFY_SERIAL_LOW, LssCommand.IDENTIFY_SERIAL_HIGH)
_INQUIRE = (LssCommand.INQUIRE_VENDOR, LssCommand.INQUIRE_PRODUCT, LssCommand.INQUIRE_REVISION,
            LssCommand.INQUIRE_SERIAL)
_CONFIGURATION_ONLY = {LssCommand.CONFIGURE_NODE_ID, LssCommand.CONFIGURE_BIT_TIMING, LssCommand.ACTIVATE_BIT_TIMING,
                       LssCommand.STORE_CONFIGURATION, *_INQUIRE, LssCommand.INQUIRE_NODE_ID}


def lss_frame(cob_id: int, command: LssCommand, body: bytes = b"") -> Frame:
    """An LSS frame on ``cob_id`` (0x7E5 request, 0x7E4 answer): the command specifier, then
    ``body`` (up to 7 bytes), zero-padded to 8 bytes."""
    if len(body) > LSS_FRAME_BYTES - 1:
        raise ProtocolError(f"LSS: a frame holds 7 bytes after the command specifier, got {len(body)}")
    return Frame(cob_id, bytes((int(LssCommand(command)),)) + bytes(body).ljust(LSS_FRAME_BYTES - 1, b"\0"))


def _u32(data: bytes) -> int:
    return struct.unpack_from("<I", data, 1)[0]


def node_id_valid(node_id: int) -> bool:
    """1..127 or 0xFF (CiA 305: "unconfigured", which configure node id may also set)."""
    return 1 <= node_id <= MAX_NODE_ID or node_id == UNCONFIGURED_NODE_ID


class LssSlave:
    """One node's LSS slave (CiA 305), fed the master's frames (0x7E5) by :meth:`handle`.

    ``identity``: returns the node's LSS address (vendor id, product code, revision number,
    serial number: 0x1018 sub 1..4), read at each request so the dictionary stays its one
    source; ``node_id``: the node's id now. ``pending_node_id`` is what configure node id set, taken by the node at its
    next NMT reset; ``stored_node_id`` / ``stored_bit_timing`` are what store configuration
    kept (None: nothing stored, the device's default applies). They live in this object,
    that is in the simulated device's memory: they survive :meth:`power_on` (a power
    cycle of the node) but not the process."""

    def __init__(self, identity: Callable[[], tuple[int, int, int, int]], node_id: int):
        self.identity = identity
        self.mode = LssMode.WAITING
        self.pending_node_id = node_id
        self.stored_node_id: int | None = None
        self.bit_timing = DEFAULT_BIT_TIMING
        """the active bit timing (table 0 index); activate bit timing sets it"""
        self.pending_bit_timing: int | None = None
        """what configure bit timing set, until activate bit timing"""
        self.stored_bit_timing: int | None = None
        self._selective = 0
        """switch state selective: how many of its four frames matched in a row"""
        self._identify = 0
        """identify remote slave: how many of its six frames matched in a row"""
        self._fastscan = 0
        """fastscan: the part of the LSS address (0..3) being scanned"""

    @property
    def bitrate_bps(self) -> int:
        """The bit rate of the active bit timing [bit/s]."""
        return BIT_TIMINGS_BPS[self.bit_timing]

    def power_on(self, node_id: int) -> None:
        """Power-on with ``node_id`` (the stored one, else the device's): waiting state, the
        stored bit timing active, nothing pending, every sequence restarted."""
        self.mode = LssMode.WAITING
        self.pending_node_id = node_id
        self.bit_timing = DEFAULT_BIT_TIMING if self.stored_bit_timing is None else self.stored_bit_timing
        self.pending_bit_timing = None
        self._selective = self._identify = self._fastscan = 0

    @property
    def configured(self) -> bool:
        """Whether the node has (or will take at its next reset) a valid node id; a
        non-configured one answers identify non-configured and fastscan."""
        return self.pending_node_id != UNCONFIGURED_NODE_ID

    def handle(self, data: bytes, active_node_id: int) -> Frame | None:
        """One request (0x7E5 data, 8 bytes) -> the answer on 0x7E4, or None (a command
        without an answer, or one this slave does not take part in: CiA 305 answers
        nothing then). ``active_node_id``: the node's id now (inquire node id).
        ProtocolError for a frame that is not an LSS request."""
        need_length(data, LSS_FRAME_BYTES, "LSS")
        try:
            cs = LssCommand(data[0])
        except ValueError:
            raise ProtocolError(f"LSS: unknown command specifier 0x{data[0]:02X}") from None
        if cs in _CONFIGURATION_ONLY and self.mode is not LssMode.CONFIGURATION:
            return None
        if cs is LssCommand.SWITCH_STATE_GLOBAL:
            try:
                self.mode = LssMode(data[1])
            except ValueError:
                raise ProtocolError(f"LSS switch state global: mode {data[1]} is neither 0 (waiting) "
                                    "nor 1 (configuration)") from None
            self._selective = 0
            return None
        if cs in _SELECTIVE:
            return self._switch_selective(_SELECTIVE.index(cs), _u32(data))
        if cs in _IDENTIFY:
            return self._identify_remote(_IDENTIFY.index(cs), _u32(data))
        if cs is LssCommand.IDENTIFY_NON_CONFIGURED:
            return None if self.configured else self._answer(LssCommand.IDENTIFY_NON_CONFIGURED_ANSWER)
        if cs is LssCommand.FASTSCAN:
            return self._fastscan_step(_u32(data), data[5], data[6], data[7])
        if cs in _INQUIRE:
            return self._answer(cs, struct.pack("<I", self.identity()[_INQUIRE.index(cs)]))
        if cs is LssCommand.INQUIRE_NODE_ID:
            return self._answer(cs, bytes((active_node_id,)))
        if cs is LssCommand.CONFIGURE_NODE_ID:
            ok = node_id_valid(data[1])
            if ok:
                self.pending_node_id = data[1]
            return self._answer(cs, bytes((LSS_OK if ok else LSS_REFUSED, 0)))
        if cs is LssCommand.CONFIGURE_BIT_TIMING:
            ok = data[1] == 0 and data[2] in BIT_TIMINGS_BPS  # table selector 0: the CiA 305 table
            if ok:
                self.pending_bit_timing = data[2]
            return self._answer(cs, bytes((LSS_OK if ok else LSS_REFUSED, 0)))
        if cs is LssCommand.ACTIVATE_BIT_TIMING:
            if self.pending_bit_timing is not None:
                self.bit_timing, self.pending_bit_timing = self.pending_bit_timing, None
            return None
        if cs is LssCommand.STORE_CONFIGURATION:
            self.stored_node_id = self.pending_node_id
            self.stored_bit_timing = self.bit_timing if self.pending_bit_timing is None else self.pending_bit_timing
            return self._answer(cs, bytes((LSS_OK, 0)))
        raise ProtocolError(f"LSS: 0x{cs:02X} ({cs.name}) is an answer, not a request")

    @staticmethod
    def _answer(cs: LssCommand, body: bytes = b"") -> Frame:
        return lss_frame(COB_LSS_SLAVE, cs, body)

    def _switch_selective(self, step: int, value: int) -> Frame | None:
        """Vendor, product, revision, serial, in this order, each equal to the slave's: the
        fourth switches it to configuration and is answered 0x44 (waiting state only)."""
        if self.mode is not LssMode.WAITING:
            return None
        matched = (step == 0 or self._selective == step) and value == self.identity()[step]
        self._selective = step + 1 if matched and step < 3 else 0
        if matched and step == 3:
            self.mode = LssMode.CONFIGURATION
            return self._answer(LssCommand.SWITCH_SELECTIVE_ANSWER)
        return None

    def _identify_remote(self, step: int, value: int) -> Frame | None:
        """Vendor (equal), product (equal), revision low/high, serial low/high (bounds,
        inclusive), in this order: a slave inside all of them answers 0x4F (any state)."""
        vendor, product, revision, serial = self.identity()
        ok = (vendor == value, product == value, revision >= value, revision <= value,
              serial >= value, serial <= value)[step]
        matched = (step == 0 or self._identify == step) and ok
        self._identify = step + 1 if matched and step < 5 else 0
        return self._answer(LssCommand.IDENTIFY_SLAVE_ANSWER) if matched and step == 5 else None

    def _fastscan_step(self, id_number: int, bit_check: int, sub: int, nxt: int) -> Frame | None:
        """Fastscan (non-configured slaves in waiting state): bit check 0x80 restarts the scan
        at the vendor id and is answered by every such slave; otherwise a slave at part
        ``sub`` whose address part equals ``id_number`` in bits 31..``bit_check`` answers,
        and at bit check 0 it moves on to part ``nxt``: after the serial number (back to
        the vendor id) it is the one found and enters configuration."""
        if self.configured or self.mode is not LssMode.WAITING:
            return None
        if not (bit_check <= 31 or bit_check == FASTSCAN_CONFIRM) or sub > 3 or nxt > 3:
            raise ProtocolError(f"LSS fastscan: bit check {bit_check} (0..31 or 0x80), LSS sub {sub} and "
                                f"LSS next {nxt} (0..3 each) expected")
        if bit_check == FASTSCAN_CONFIRM:
            self._fastscan = 0
            return self._answer(LssCommand.IDENTIFY_SLAVE_ANSWER)
        if sub != self._fastscan or (self.identity()[sub] ^ id_number) & (0xFFFF_FFFF << bit_check) & 0xFFFF_FFFF:
            return None
        if bit_check == 0:
            self._fastscan = nxt
            if sub == 3 and nxt == 0:
                self.mode = LssMode.CONFIGURATION
        return self._answer(LssCommand.IDENTIFY_SLAVE_ANSWER)
