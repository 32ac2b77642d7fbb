"""The generic CiA 301 slave, sans I/O: ``handle(frame) -> frames`` and ``tick(now) -> frames``.

The slave side of the protocol the master speaks (:mod:`drivers.master`), built on the
shared codec, object dictionary, SDO server and NMT state machine of
:mod:`drivers.protocol`: NMT, the SDO server, SYNC (with counter), heartbeat production and
the consumed heartbeats (a lost one a communication error: EMCY, the error behaviour
0x1029), EMCY with the error history 0x1003, PDO mapping by SDO (CiA 301 procedure), the
CiA 301 checks of the communication objects, and the RPDO arrival times that deadline
monitoring needs. A node never raises on a bad frame: SDO requests get the
right abort, everything else that does not fit is counted in ``counters`` and ignored.
Whoever owns the bus (e.g. ``sim_target.runner``) does the I/O.
"""
from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass
from typing import Callable

import numpy as np

from drivers.errors import ProtocolError, SdoAbortError
from drivers.protocol import node_kernels as nk
from drivers.protocol.constants import (
    COB_LSS_MASTER, COB_NMT, EMCY_BUS_OFF_RECOVERED, EMCY_ERROR_PASSIVE, FUNCTION_MASK, HEARTBEAT_BASE,
    NODE_ID_MASK, SYNC_COUNTER_MAX, Abort, FrameKind, HeartbeatState, UNCONFIGURED_NODE_ID, NmtCommand, classify,
    emcy_cob, sdo_rx_cob, sdo_tx_cob,
)
from drivers.protocol.constants import COB_SYNC  # the default SYNC of a dictionary without 0x1005
from drivers.protocol.datatypes import DataType
from drivers.protocol.frame import Frame, fd_frame_length, fd_padded
from drivers.protocol.lss import LssMode, LssSlave, node_id_valid
from drivers.protocol.nmt import (
    PDO_ALLOWED, SDO_ALLOWED, NmtEvent, NmtState, decode_nmt, encode_heartbeat, nmt_transition,
)
from drivers.protocol.od import (
    COMMUNICATION_AREA, CONSUMER_HEARTBEAT_INDEX, CYCLE_PERIOD_INDEX, DUMMY_TYPES, ERROR_BEHAVIOUR_INDEX,
    ERROR_BEHAVIOUR_KEEP, ERROR_BEHAVIOUR_PREOP, ERROR_BEHAVIOUR_STOPPED, ERROR_HISTORY_INDEX, ERROR_REGISTER_INDEX, IDENTITY_INDEX,
    PDO_COB_INVALID,
    PDO_EVENT_TIMER_SUB, PRODUCER_HEARTBEAT_INDEX, RPDO_COMM_INDEX, RPDO_MAP_INDEX, SYNC_COB_ID_INDEX,
    SYNC_OVERFLOW_INDEX, TPDO_COMM_INDEX, TPDO_MAP_INDEX, ImageObjectStore, MappingEntry, ObjectStore,
)
from drivers.protocol.pdo import PdoLayout
from drivers.protocol.sdo import SdoServer
from drivers.protocol.sync_emcy import decode_sync, encode_emcy, next_sync_counter

ERR_GENERIC = 0x01
"""Error register (0x1001) bit 0: generic error."""
ERR_COMMUNICATION = 0x10
"""Error register (0x1001) bit 4: communication error."""
EMCY_ERROR_RESET = 0x0000
EMCY_HEARTBEAT = 0x8130
"""heartbeat consumer: a monitored node's heartbeat lost (manufacturer byte 0: its node id)"""
EMCY_PDO_LENGTH = 0x8210
"""an RPDO shorter than its mapping: not processed (CiA 301)"""
EMCY_PDO_LENGTH_EXCEEDED = 0x8220
"""an RPDO longer than its mapping: its first bytes used (CiA 301)"""
EMCY_RPDO_TIMEOUT = 0x8250
BUS_OFF = ("bus-off", 0)
"""the communication error of a node back from bus-off (in force until an NMT reset)"""

SYNC_COB_GENERATE = 0x4000_0000
"""0x1005 bit 30: the device generates SYNC (no node here can)"""
COB_EXTENDED = 0x2000_0000
"""bit 29 of a COB-ID entry: a 29-bit CAN-ID (not offered)"""
RESTRICTED_COB_IDS = (range(0x000, 0x080), range(0x101, 0x181), range(0x581, 0x600), range(0x601, 0x680),
                      range(0x6E0, 0x700), range(0x701, 0x780), range(0x780, 0x800))
"""CAN-IDs CiA 301 (table "restricted CAN-IDs") reserves: no PDO may use them (0x06090030)"""


_RESETS = (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION)


def restricted_cob(cob: int) -> bool:
    """An 11-bit CAN-ID in the restricted ranges of CiA 301."""
    return any(cob in r for r in RESTRICTED_COB_IDS)

REFERENCE_PATH_ENV = "HIL_REFERENCE_PATH"
"""``HIL_REFERENCE_PATH=1``: nodes and arms built without ``compiled=`` take the pure-Python
SYNC path (the reference the compiled one is checked against)"""


def default_compiled() -> bool:
    """Compiled SYNC answer unless ``HIL_REFERENCE_PATH=1`` is set."""
    return os.environ.get(REFERENCE_PATH_ENV) != "1"


def ctl_property(field: int, none: bool = False, doc: str = "") -> property:
    """A node's SYNC bookkeeping value, held in its control row (``_cyc``) so that the
    compiled SYNC answer reads and writes it in place; ``none``: -1 there is None."""
    if none:
        def get(self):
            v = self._cyc[field]
            return None if v < 0 else v

        def put(self, value):
            self._cyc[field] = -1 if value is None else value
    else:
        def get(self):
            return self._cyc[field]

        def put(self, value):
            self._cyc[field] = value
    return property(get, put, doc=doc)


def _tpdo_frame(cob: int, data: bytes) -> Frame:
    """A TPDO's frame: over 8 bytes (a mapping only the CAN FD profile allows) padded to
    the next valid CAN FD length, for the synchronous and the event-driven TPDOs alike."""
    return Frame(cob & 0x7FF, data if len(data) <= 8 else fd_padded(data))


@dataclass
class _Pdo:
    comm: int  # 0x1400.. / 0x1800..
    mapping: int  # 0x1600.. / 0x1A00..
    rx: bool
    dtypes: tuple[DataType, ...] = ()
    entries: tuple[MappingEntry, ...] = ()
    layout: PdoLayout = PdoLayout(())
    """the mapping's wire layout (built when the mapping changes)"""
    keys: tuple[tuple[int, int], ...] = ()
    """(index, sub-index) of each mapped object"""
    read: Callable[[], tuple] = tuple
    """the mapped objects' values, read from the store in one call (built with the layout)"""
    last_sent: bytes | None = None
    ttype: int = 0
    """transmission type (comm sub 2), cached: refreshed by its write hook"""
    cob: int = PDO_COB_INVALID
    """COB-ID entry (comm sub 1, valid bit included), cached: refreshed with the mapping"""
    last_sent_ns: int | None = None
    """event-driven TPDO: when it was last sent (inhibit time, event timer)"""
    last_rx_ns: int | None = None
    """RPDO: when it last arrived (deadline monitoring, sub 5); None until the first one"""
    length_error: bool = False
    """RPDO: the last one had the wrong length (its EMCY sent; the next good one clears it)"""
    start: int = 0
    """TPDO: its SYNC start value (sub 6), cached with the mapping"""
    sync_left: int = 0
    """synchronous TPDO of type n: SYNCs until it is due (0: counting starts at the next
    SYNC; -1: waiting for the SYNC counter to equal the SYNC start value, sub 6)"""


class Cia301Node:
    """Common CiA 301 behaviour: NMT, SDO server, SYNC, heartbeat, PDO mapping, RPDO
    deadline bookkeeping. Devices subclass it and fill in the hooks (``on_boot``,
    ``on_nmt_state``, ``before_sdo``, ``on_sync``, ``on_rpdo``).

    ``compiled`` (the store an :class:`ImageObjectStore`): the synchronous TPDOs are packed
    by :mod:`drivers.protocol.node_kernels` from the process image, and a :class:`SyncGroup`
    of such nodes answers a SYNC in one compiled call; the reference (``compiled=False``)
    is the pure-Python path. Both give the same frames.

    Every node is an LSS slave (CiA 305, :attr:`lss`). ``node_id`` 0xFF
    (``UNCONFIGURED_NODE_ID``): the node has no valid id; powered on, it waits for LSS (no
    boot-up, NMT, SDO or PDO) until it is given one (configure node id) and then either
    switched back to LSS waiting or sent an NMT reset (to all). A configured id replaces
    the current one at the next NMT reset; a stored one (store configuration) is the id
    the node powers on with. ``serial_number``: its 0x1018:4 (the LSS address's last part)
    instead of the dictionary's default."""

    sync_count = ctl_property(nk.C_SYNC_COUNT, doc="SYNCs received")
    _expected_sync = ctl_property(nk.C_EXPECTED, none=True, doc="the next SYNC counter expected (None: any)")
    _sync_phase = ctl_property(nk.C_PHASE, doc="the SYNC counter (or count) the cyclic TPDOs go by")
    _sync_overflow = ctl_property(nk.C_OVERFLOW, doc="0x1019, cached: refreshed by its write hook and at boot")

    def __init__(self, node_id: int, store: ObjectStore, *, realtime: bool = False, fd: bool = False,
                 compiled: bool = False, serial_number: int | None = None):
        if not node_id_valid(node_id):
            raise ValueError(f"node id {node_id}: 1..127 expected, or 0xFF for a node without one (it waits for LSS)")
        if serial_number is not None and not 0 <= serial_number <= 0xFFFF_FFFF:
            raise ValueError(f"serial number {serial_number}: 0..0xFFFFFFFF expected (0x1018:4, UNSIGNED32)")
        self.compiled = compiled
        if compiled and not isinstance(store, ImageObjectStore):
            raise ValueError("a compiled node keeps its PDO objects in a process image: an ImageObjectStore expected")
        self._tables = _NodeTables(store) if compiled else None
        """compiled: the node's rows of the kernel's arrays (its own until a SyncGroup binds them)"""
        self._cyc = self._tables.ctl_view if compiled else [0] * nk.CTL_WIDTH
        self.node_id = node_id
        self.default_node_id = node_id
        """the device's own node id: the one it powers on with until LSS stores another"""
        self.serial_number = serial_number
        self.lss = LssSlave(self._identity, node_id)
        self._lss_only = False
        """powered on (or reset) without a valid node id: LSS and NMT only (CiA 305)"""
        self.fd = fd
        """CAN FD profile: frames of up to 64 data bytes, PDOs of up to 512 bits (CiA 1301),
        an RPDO padded to a valid FD length taken as is; classic CAN: 8 bytes, 64 bits"""
        self._max_len = 64 if fd else 8
        self._max_pdo_bits = 8 * self._max_len
        self._sdo_rx, self._sdo_tx = sdo_rx_cob(node_id), sdo_tx_cob(node_id)  # 0x6FF/0x67F for 0xFF: never served
        self.store = store
        self.sdo = SdoServer(store)
        self.realtime = realtime
        self.nmt = NmtState.INITIALISING
        self.counters: Counter[str] = Counter()
        self.sync_count = 0
        self._sync_phase = 0
        self._expected_sync: int | None = None
        self._last_hb_ns: int | None = None
        self._pending: list[Frame] = []
        """EMCY frames to send (with the next tick or SYNC answer)"""
        self._hb_consumers: dict[int, int] = {}
        """consumer heartbeat (0x1016): monitored node -> its time [ns], entries in use only"""
        self._hb_seen: dict[int, int] = {}
        """monitored node -> when its heartbeat last came (monitoring starts with the first one)"""
        self._comm_errors: dict[tuple[str, int], int] = {}
        """communication errors in force (what was lost: ("heartbeat", node), a device's own
        kinds -> its EMCY code), until it comes back (:meth:`connection_back`)"""
        self.emcy_log: list[int] = []
        """every EMCY code sent (also in 0x1003 while it holds them)"""
        self.error_passive = False
        """the CAN controller is error passive (EMCY 0x8120 sent)"""
        self._pdos: list[_Pdo] = []
        self._expected_sync = None
        self._rpdo_by_cob: dict[int, _Pdo] = {}
        self._latch_rpdos: dict[int, tuple[_Pdo, Callable, tuple[int, ...]]] = {}
        """compiled drive: COB-ID -> (its synchronous RPDO, its struct's unpack, the image slot
        of each mapped value) for the RPDOs whose values :meth:`handle` latches directly
        (:meth:`_latchable_rpdos`); rebuilt with the PDOs"""
        for base_c, base_m, rx in ((RPDO_COMM_INDEX, RPDO_MAP_INDEX, True),
                                   (TPDO_COMM_INDEX, TPDO_MAP_INDEX, False)):
            for i in range(4):
                if store.od.has_object(base_c + i):
                    self._pdos.append(_Pdo(base_c + i, base_m + i, rx))
        for p in self._pdos:
            store.on_write(p.mapping, 0, self._mapping_count_hook(p))
            # 8 mapping entries (CiA 301), up to 64 in a CAN FD device's dictionary (CiA 1301)
            for sub in range(1, max(e.subindex for e in store.od if e.index == p.mapping) + 1):
                store.on_write(p.mapping, sub, self._mapping_entry_hook(p))
            store.on_write(p.comm, 1, self._cob_hook(p))
            store.on_write(p.comm, 2, self._ttype_hook(p))
            # inhibit time and SYNC start value are optional (CiA 301; a foreign EDS may lack them)
            if store.od.has_entry(p.comm, 3):
                store.on_write(p.comm, 3, self._while_invalid_hook(p, 3))
            if not p.rx and store.od.has_entry(p.comm, 6):
                store.on_write(p.comm, 6, self._while_invalid_hook(p, 6))
        if store.od.has_object(SYNC_OVERFLOW_INDEX):
            store.on_write(SYNC_OVERFLOW_INDEX, 0, self._sync_overflow_hook)
        if store.od.has_object(SYNC_COB_ID_INDEX):
            store.on_write(SYNC_COB_ID_INDEX, 0, self._sync_cob_hook)
        if store.od.has_object(PRODUCER_HEARTBEAT_INDEX):
            store.on_write(PRODUCER_HEARTBEAT_INDEX, 0, self._heartbeat_time_hook)
        if store.od.has_object(CONSUMER_HEARTBEAT_INDEX):
            for sub in range(1, store.get(CONSUMER_HEARTBEAT_INDEX, 0) + 1):
                store.on_write(CONSUMER_HEARTBEAT_INDEX, sub, self._consumer_hook)
        if store.od.has_object(ERROR_HISTORY_INDEX):
            store.on_write(ERROR_HISTORY_INDEX, 0, self._error_history_hook)
        self._hb_ns = 0
        """producer heartbeat time 0x1017 in ns (0: none), cached: refreshed by its write hook and at boot"""
        self._event_tpdos: list[_Pdo] = []
        """valid TPDOs of an event-driven type (0xFE/0xFF): checked after every frame and tick"""
        self._sync_tpdos: list[_Pdo] = []
        """valid TPDOs of a synchronous type (0..240) with a mapping: looked at at every SYNC"""
        self.on_routing_change: Callable[[], None] | None = None
        """called when what :meth:`wants` answers may have changed (the SYNC COB-ID, the
        RPDOs' COB-IDs): whoever caches it (``sim_target.arm.SimArm``) drops its cache"""
        self._refresh_pdos()

    # ------------------------------------------------------------------ lifecycle
    def power_on(self, now_ns: int) -> list[Frame]:
        """Boot: load defaults, enter pre-operational, send the boot-up message; with the
        node id LSS stored, else the device's own; without a valid one (0xFF): wait for LSS."""
        stored = self.lss.stored_node_id
        self._set_node_id(self.default_node_id if stored is None else stored)
        self.lss.power_on(self.node_id)
        self._reset_store()
        if self.node_id == UNCONFIGURED_NODE_ID:
            return self._wait_for_lss()
        return self._boot(now_ns)

    def _identity(self) -> tuple[int, int, int, int]:
        """The LSS address: 0x1018 sub 1..4."""
        get = self.store.get
        return get(IDENTITY_INDEX, 1), get(IDENTITY_INDEX, 2), get(IDENTITY_INDEX, 3), get(IDENTITY_INDEX, 4)

    def _reset_store(self, indices=None) -> None:
        """Load the defaults (all objects, or those in ``indices``), the serial number the
        node's own."""
        self.store.reset(indices)
        if self.serial_number is not None:
            self.store.set(IDENTITY_INDEX, 4, self.serial_number)

    def _set_node_id(self, node_id: int) -> None:
        """Use ``node_id`` from now on (its COB-IDs; the dictionary's node-relative defaults
        at its next reset)."""
        self.node_id = self.store.node_id = node_id
        self._sdo_rx, self._sdo_tx = sdo_rx_cob(node_id), sdo_tx_cob(node_id)

    def _wait_for_lss(self) -> list[Frame]:
        """No valid node id: NMT initialising, no boot-up; LSS and NMT only (CiA 305)."""
        self._lss_only = True
        self.nmt = NmtState.INITIALISING
        self._pending = []
        self._refresh_fast()
        if self.on_routing_change is not None:
            self.on_routing_change()
        return []

    def _on_lss(self, data: bytes, now_ns: int) -> list[Frame]:
        """An LSS request (0x7E5): the answer; a node waiting for an id that was given one
        and switched back to waiting boots with it (CiA 305)."""
        answer = self.lss.handle(data, self.node_id)
        out = [] if answer is None else [answer]
        if self._lss_only and self.lss.configured and self.lss.mode is LssMode.WAITING:
            out += self._start_with_lss_id(now_ns)
        return out

    def _start_with_lss_id(self, now_ns: int) -> list[Frame]:
        """A node that waited for LSS boots with the node id it was given."""
        self._set_node_id(self.lss.pending_node_id)
        self._reset_store()  # the node-relative defaults now with the new id
        return self._boot(now_ns)

    def _boot(self, now_ns: int, application: bool = True) -> list[Frame]:
        """Enter pre-operational after power-on or an NMT reset; ``application``: the
        device's own state resets too (power-on, reset node), not after a reset
        communication, which reloads the communication objects only (CiA 301)."""
        self._lss_only = False
        self._refresh_pdos()
        self._refresh_consumers()
        self.nmt = NmtState.PRE_OPERATIONAL
        self._expected_sync = None
        self._last_hb_ns = now_ns
        self._hb_seen = {}  # CiA 301: consumer monitoring starts with the first heartbeat
        self._comm_errors = {}
        self._pending = []
        if application:
            self.on_boot(now_ns)
        else:
            self.on_reset_communication(now_ns)
        self._refresh_fast()
        return [encode_heartbeat(self.node_id, HeartbeatState.BOOTUP)]

    def on_boot(self, now_ns: int) -> None:
        """Device-specific reset (overridden)."""

    def on_reset_communication(self, now_ns: int) -> None:
        """Hook: after an NMT reset communication (the device's state is kept; overridden)."""

    # ------------------------------------------------------------------ frames in
    def handle(self, cob_id: int, data: bytes, now_ns: int, *, rtr: bool = False) -> list[Frame]:
        """Process one received frame; returns the frames to send (never raises)."""
        latch = self._latch_rpdos.get(cob_id)
        if latch is not None and not rtr and self.nmt is NmtState.OPERATIONAL and cob_id != self._sync_cob:
            p, unpack, slots = latch
            if len(data) == p.layout.size:  # the common case of every cycle: no length error
                p.length_error = False
                p.last_rx_ns = now_ns
                self._latch_values(slots, unpack(data))
                return self.event_tpdo_frames(now_ns) if self._event_tpdos else []
        if rtr:
            self.counters["rtr_ignored"] += 1
            return []
        if len(data) > self._max_len:
            self.counters["malformed"] += 1
            return []
        try:
            out = self._handle(cob_id, bytes(data), now_ns)
        except ProtocolError:
            self.counters["malformed"] += 1
            return []
        if self._event_tpdos and self.nmt is NmtState.OPERATIONAL:
            out += self.event_tpdo_frames(now_ns)
        return out

    def _handle(self, cob_id: int, data: bytes, now_ns: int) -> list[Frame]:
        if cob_id == COB_NMT:
            return self._on_nmt(data, now_ns)
        if self.nmt is NmtState.INITIALISING:
            return self._on_lss(data, now_ns) if self._lss_only and cob_id == COB_LSS_MASTER else []
        if cob_id == self._sync_cob:
            return self._on_sync(data, now_ns)
        if cob_id == self._sdo_rx:
            if self.nmt not in SDO_ALLOWED:
                self.counters["sdo_ignored_stopped"] += 1
                return []
            self.before_sdo()
            return [Frame(self._sdo_tx, resp) for resp in self.sdo.serve(data, now_ns)]
        pdo = self._rpdo_by_cob.get(cob_id)
        if pdo is not None:
            if self.nmt not in PDO_ALLOWED:
                self.counters["pdo_ignored_not_operational"] += 1
                return []
            return self._on_rpdo(pdo, data, now_ns)
        if cob_id == COB_LSS_MASTER:
            return self._on_lss(data, now_ns)
        kind, node = classify(cob_id)
        if kind is FrameKind.HEARTBEAT and node in self._hb_consumers:
            self._hb_seen[node] = now_ns
            return []
        if node == self.node_id and kind is not FrameKind.UNKNOWN:
            self.counters["own_id_unexpected"] += 1  # e.g. a TPDO/EMCY with our id from elsewhere
        else:
            self.counters["other_traffic"] += 1  # addressed to another node: normal
        return []

    def _on_nmt(self, data: bytes, now_ns: int) -> list[Frame]:
        msg = decode_nmt(data)
        if msg.node_id not in (0, self.node_id):
            return []
        if self.nmt is NmtState.INITIALISING:
            # waiting for LSS: a reset (to all) starts the node once it was given an id
            if self._lss_only and self.lss.configured and msg.command in _RESETS:
                return self._start_with_lss_id(now_ns)
            return []
        try:
            nxt, event = nmt_transition(self.nmt, msg.command)
        except ProtocolError:
            self.counters["nmt_refused"] += 1
            return []
        if event is not NmtEvent.NONE and self.lss.pending_node_id != self.node_id:
            self._set_node_id(self.lss.pending_node_id)  # CiA 305: a configured id is taken at a reset
        if event is NmtEvent.RESET_APPLICATION:
            self._reset_store()
        elif event is NmtEvent.RESET_COMMUNICATION:
            # the communication objects reload; the error history 0x1003 is kept (it tells a
            # master what happened before), and so is the application (CiA 301)
            self._reset_store(idx for idx in {e.index for e in self.store.od}
                              if idx in COMMUNICATION_AREA and idx != ERROR_HISTORY_INDEX)
        if event is not NmtEvent.NONE:
            if self.node_id == UNCONFIGURED_NODE_ID:
                return self._wait_for_lss()
            return self._boot(now_ns, application=event is NmtEvent.RESET_APPLICATION)
        if nxt is NmtState.OPERATIONAL and self.nmt is not NmtState.OPERATIONAL:
            for p in self._event_tpdos:  # entering operational: event-driven TPDOs go out once
                p.last_sent = p.last_sent_ns = None
            self._restart_sync_tpdos()
        self.nmt = nxt
        self.on_nmt_state(nxt, now_ns)
        self._refresh_fast()
        return []

    def on_nmt_state(self, state: NmtState, now_ns: int) -> None:
        """Hook: NMT state changed by a command (overridden)."""

    def before_sdo(self) -> None:
        """Hook: an SDO request is about to be served (a joint refreshes its actual values)."""

    def wants(self, cob_id: int) -> bool:
        """Cheap pre-filter: could this frame concern this node? (NMT, SYNC, its SDO
        requests, its RPDOs, the heartbeat it consumes, LSS; anything else is other traffic;
        waiting for LSS: NMT and LSS only.)"""
        if self._lss_only:
            return cob_id == COB_NMT or cob_id == COB_LSS_MASTER
        return (cob_id == COB_NMT or cob_id == self._sync_cob or cob_id == self._sdo_rx
                or cob_id in self._rpdo_by_cob or (cob_id & FUNCTION_MASK) == HEARTBEAT_BASE
                or (cob_id & NODE_ID_MASK) == self.node_id or cob_id == COB_LSS_MASTER)

    def _on_sync(self, data: bytes, now_ns: int) -> list[Frame]:
        overflow = self._sync_overflow
        counter = decode_sync(data)
        if overflow and counter is None:
            self.counters["sync_without_counter"] += 1
        if counter is not None and self._expected_sync is not None and counter != self._expected_sync:
            self.counters["sync_lost"] += (counter - self._expected_sync) % (overflow or SYNC_COUNTER_MAX)
        if counter is not None:
            self._expected_sync = next_sync_counter(counter, overflow or SYNC_COUNTER_MAX)
        self.sync_count += 1
        # cyclic TPDOs of type n go out every n-th SYNC after their start, or from the SYNC
        # whose counter is their SYNC start value (0x1800+n sub 6) on (CiA 301)
        self._sync_phase = counter if counter is not None else 0
        if self.nmt is not NmtState.OPERATIONAL:
            return []
        frames = self.on_sync(now_ns)
        frames += self._tpdo_frames()
        return frames

    def on_sync(self, now_ns: int) -> list[Frame]:
        """Hook: apply latched commands and sample the device (overridden)."""
        return []

    def _on_rpdo(self, pdo: _Pdo, data: bytes, now_ns: int) -> list[Frame]:
        need = pdo.layout.size
        if len(data) < need:  # CiA 301: not processed, EMCY 0x8210 (once until a good one)
            self.counters["rpdo_too_short"] += 1
            return self._rpdo_length_error(pdo, EMCY_PDO_LENGTH)
        out = []
        if len(data) > need:
            if not (self.fd and len(data) == fd_frame_length(need)):  # FD: zero padding, not too long
                self.counters["rpdo_too_long"] += 1  # CiA 301: the first bytes used, EMCY 0x8220
                out = self._rpdo_length_error(pdo, EMCY_PDO_LENGTH_EXCEEDED)
            else:
                pdo.length_error = False
            data = data[:need]
        else:
            pdo.length_error = False
        values = pdo.layout.unpack(data)
        pdo.last_rx_ns = now_ns
        self.on_rpdo([(e, v) for e, v in zip(pdo.entries, values) if e.index not in DUMMY_TYPES], now_ns,
                     synchronous=pdo.ttype <= 240)
        return out

    def _rpdo_length_error(self, pdo: _Pdo, code: int) -> list[Frame]:
        """EMCY ``code`` for an RPDO of the wrong length, at the first of a run (a master
        sending the wrong length every cycle gets one, not one per cycle). A one-off event:
        the error register is not latched."""
        if pdo.length_error:
            return []
        pdo.length_error = True
        return [self.emcy(code, self.store.get(ERROR_REGISTER_INDEX) | ERR_COMMUNICATION,
                          (pdo.comm - RPDO_COMM_INDEX + 1).to_bytes(1, "little"))]

    # ------------------------------------------------------------------ EMCY and errors
    def emcy(self, code: int, register: int, manufacturer: bytes = b"") -> Frame:
        """One EMCY frame (0x1014), its code entered into the error history 0x1003 (newest
        first; the code in bits 0..15, the first two manufacturer bytes in 16..31) unless it
        is the error reset 0x0000."""
        self.emcy_log.append(code)
        store = self.store
        if code != EMCY_ERROR_RESET and store.od.has_object(ERROR_HISTORY_INDEX):
            depth = store.get(ERROR_HISTORY_INDEX, 0)
            cap = max(e.subindex for e in store.od if e.index == ERROR_HISTORY_INDEX)
            for sub in range(min(depth + 1, cap), 1, -1):
                store.set(ERROR_HISTORY_INDEX, sub, store.get(ERROR_HISTORY_INDEX, sub - 1))
            extra = int.from_bytes(bytes(manufacturer[:2]).ljust(2, b"\0"), "little")
            store.set(ERROR_HISTORY_INDEX, 1, code | extra << 16)
            store.set(ERROR_HISTORY_INDEX, 0, min(depth + 1, cap))
        return encode_emcy(self.node_id, code, register, manufacturer)

    def _error_history_hook(self, entry, value):
        # CiA 301: writing 0 to sub 0 clears the history; any other value is refused
        if value != 0:
            raise SdoAbortError(Abort.VALUE_RANGE, index=ERROR_HISTORY_INDEX, subindex=0)
        for sub in range(1, max(e.subindex for e in self.store.od if e.index == ERROR_HISTORY_INDEX) + 1):
            self.store.set(ERROR_HISTORY_INDEX, sub, 0)

    def check_connections(self, now_ns: int) -> None:
        """Loss monitoring (real time): every consumed heartbeat (0x1016) in every NMT state
        but initialising, from its first heartbeat on; a lost one is a communication error
        (EMCY 0x8130 with the node's id), monitored again from its next heartbeat. Devices
        add their own (a drive: RPDO deadline, SYNC watchdog)."""
        for node, limit in self._hb_consumers.items():
            seen = self._hb_seen.get(node)
            if seen is not None and now_ns - seen > limit:
                del self._hb_seen[node]
                self.communication_error(("heartbeat", node), EMCY_HEARTBEAT, now_ns, bytes([node]))
        back = [what for what in self._comm_errors if self.connection_back(what)]
        for what in back:
            del self._comm_errors[what]
        if back and not self._comm_errors:
            self.communication_recovered(now_ns)

    def connection_back(self, what: tuple[str, int]) -> bool:
        """Is the lost connection ``what`` back? (a heartbeat: heard again; a device's own
        kinds: overridden)"""
        kind, node = what
        return kind == "heartbeat" and node in self._hb_seen

    def communication_error(self, what: tuple[str, int], code: int, now_ns: int, manufacturer: bytes = b"") -> None:
        """A communication error (``what`` was lost): the device's reaction
        (:meth:`on_communication_error`), the EMCY, then the NMT state 0x1029:1 asks for
        (0: pre-operational if operational, 1: no change, 2: stopped; CiA 301)."""
        self._comm_errors[what] = code
        if not self.on_communication_error(code, now_ns, manufacturer):
            reg = self.store.get(ERROR_REGISTER_INDEX) | ERR_GENERIC | ERR_COMMUNICATION
            self.store.set(ERROR_REGISTER_INDEX, 0, reg)
            self._pending.append(self.emcy(code, reg, manufacturer))
        behaviour = (self.store.get(ERROR_BEHAVIOUR_INDEX, 1) if self.store.od.has_object(ERROR_BEHAVIOUR_INDEX)
                     else ERROR_BEHAVIOUR_KEEP)
        nxt = None
        if behaviour == ERROR_BEHAVIOUR_PREOP and self.nmt is NmtState.OPERATIONAL:
            nxt = NmtState.PRE_OPERATIONAL
        elif behaviour == ERROR_BEHAVIOUR_STOPPED and self.nmt is not NmtState.STOPPED:
            nxt = NmtState.STOPPED
        if nxt is not None:
            self.nmt = nxt
            self.on_nmt_state(nxt, now_ns)
        self._refresh_fast()

    # ------------------------------------------------------------------ CAN error states
    def can_error_passive(self, now_ns: int) -> None:
        """The node's CAN controller went error passive (its error counters past 127): EMCY
        0x8120 once (until it is error active again: :meth:`can_error_active`, a bus-off's
        recovery), with the communication bit 4 of the error register and not the generic
        bit 0; the node keeps working, in its NMT state (error passive is no communication
        error: 0x1029 is not applied)."""
        if self.error_passive:
            return
        self.error_passive = True
        self.counters["error_passive"] += 1
        reg = self.store.get(ERROR_REGISTER_INDEX) | ERR_COMMUNICATION
        self.store.set(ERROR_REGISTER_INDEX, 0, reg)
        self._pending.append(self.emcy(EMCY_ERROR_PASSIVE, reg))
        self._refresh_fast()

    def can_error_active(self, now_ns: int) -> None:
        """The controller is error active again: the next error passive is said again (the
        error register keeps its communication bit until an NMT reset or recovery)."""
        self.error_passive = False

    def can_bus_off(self, now_ns: int) -> None:
        """The node's CAN controller went bus-off: the frames it had queued are lost (it
        sends and receives nothing until :meth:`can_bus_off_recovered`; whoever holds its
        bus, ``sim_target.arm.SimArm``, keeps it off)."""
        self.counters["bus_off"] += 1
        self._pending = []
        self._refresh_fast()

    def can_bus_off_recovered(self, now_ns: int) -> None:
        """Back on the bus after bus-off (error active): EMCY 0x8140, a communication error
        (:meth:`communication_error`: the device's reaction, the generic and communication
        bits, the NMT state 0x1029:01 asks for), in force until an NMT reset."""
        self.error_passive = False
        self.communication_error(BUS_OFF, EMCY_BUS_OFF_RECOVERED, now_ns)

    def on_communication_error(self, code: int, now_ns: int, manufacturer: bytes) -> bool:
        """Hook: the device's reaction to a communication error; True if it sent the EMCY
        itself (a drive's fault), else the node sends it with the communication bit set."""
        return False

    def communication_recovered(self, now_ns: int) -> None:
        """Every lost connection is back: the communication bits of 0x1001 cleared, and
        when nothing else is set, the error reset EMCY 0x0000 (overridden by a drive in fault,
        which keeps its error until a fault reset)."""
        reg = self.store.get(ERROR_REGISTER_INDEX)
        if reg & ERR_COMMUNICATION:
            reg &= ~(ERR_COMMUNICATION | ERR_GENERIC)
            self.store.set(ERROR_REGISTER_INDEX, 0, reg)
            if not reg:
                self._pending.append(self.emcy(EMCY_ERROR_RESET, 0))

    def on_rpdo(self, values: list[tuple[MappingEntry, int]], now_ns: int, *, synchronous: bool = True) -> None:
        """Hook: an RPDO arrived. ``synchronous`` (transmission type 0..240): to be applied
        at the next SYNC (the joint latches it); otherwise (0xFE/0xFF) at once."""
        for e, v in values:
            self.store.set(e.index, e.subindex, v)

    # ------------------------------------------------------------------ time
    def tick(self, now_ns: int) -> list[Frame]:
        """Heartbeat production (0x1017), and in real time the watchdogs (consumer heartbeat,
        an SDO transfer whose client went silent); call often (every cycle at least)."""
        if self.nmt is NmtState.INITIALISING:
            return []
        out = []
        hb_ns = self._hb_ns
        if hb_ns and (self._last_hb_ns is None or now_ns - self._last_hb_ns >= hb_ns):
            self._last_hb_ns = now_ns
            out.append(encode_heartbeat(self.node_id, self.nmt.heartbeat))
        if self.realtime:
            self.check_connections(now_ns)
            late = self.sdo.expire(now_ns)  # a client silent in mid-transfer (0x05040000)
            if late is not None:
                out.append(Frame(self._sdo_tx, late))
        if self._pending:
            out += self._pending
            self._pending = []
            self._refresh_fast()
        if self._event_tpdos and self.nmt is NmtState.OPERATIONAL:
            out += self.event_tpdo_frames(now_ns)
        return out

    def _refresh_consumers(self) -> None:
        """The consumer heartbeat entries in use (0x1016): node id 1..127 with a time (CiA 301:
        an entry with node id 0 or a time of 0 is not used)."""
        self._hb_consumers = {}
        if not self.store.od.has_object(CONSUMER_HEARTBEAT_INDEX):
            return
        for sub in range(1, self.store.get(CONSUMER_HEARTBEAT_INDEX, 0) + 1):
            v = self.store.get(CONSUMER_HEARTBEAT_INDEX, sub)
            node, ms = (v >> 16) & 0xFF, v & 0xFFFF
            if 1 <= node <= 127 and ms:
                self._hb_consumers[node] = ms * 1_000_000
        self._hb_seen = {n: t for n, t in self._hb_seen.items() if n in self._hb_consumers}

    def _consumer_hook(self, entry, value):
        # CiA 301: bits 24..31 reserved; a second entry with a time for the same node id is
        # refused (0x06040043); node id 0 or > 127 (or time 0): the entry is not used
        node, ms = (value >> 16) & 0xFF, value & 0xFFFF
        if value >> 24:
            raise SdoAbortError(Abort.VALUE_RANGE, index=CONSUMER_HEARTBEAT_INDEX, subindex=entry.subindex)
        if 1 <= node <= 127 and ms:
            for sub in range(1, self.store.get(CONSUMER_HEARTBEAT_INDEX, 0) + 1):
                other = self.store.get(CONSUMER_HEARTBEAT_INDEX, sub)
                if sub != entry.subindex and (other >> 16) & 0xFF == node and other & 0xFFFF:
                    raise SdoAbortError(Abort.PARAMETER_INCOMPATIBLE, index=CONSUMER_HEARTBEAT_INDEX,
                                        subindex=entry.subindex)
        self.store.set(CONSUMER_HEARTBEAT_INDEX, entry.subindex, value)
        self._refresh_consumers()

    # ------------------------------------------------------------------ PDOs
    def _tpdo_frames(self) -> list[Frame]:
        """The synchronous TPDOs due at this SYNC (event-driven types: event_tpdo_frames)."""
        if self.compiled:
            return self._compiled_tpdo_frames()
        out = []
        phase = self._sync_phase
        for p in self._sync_tpdos:
            ttype = p.ttype
            if ttype and not self._sync_due(p, phase):
                continue  # cyclic type n: not this SYNC (nothing sampled for it, nothing packed)
            data = p.layout.pack(p.read())
            if not ttype and data == p.last_sent:
                continue  # acyclic synchronous (type 0): only a changed value goes out
            p.last_sent = data
            out.append(_tpdo_frame(p.cob, data))
        return out

    @staticmethod
    def _sync_due(p: _Pdo, counter: int) -> bool:
        """``nk.sync_due`` of the reference: every n-th SYNC after the TPDO's start, or from
        the SYNC whose counter is its SYNC start value on (``counter`` 0: SYNC without one)."""
        start = p.start if counter else 0
        left = p.sync_left
        if left == 0:
            left = -1 if start else p.ttype
        if left == -1:
            if counter != start:
                p.sync_left = -1
                return False
            left = 1
        left -= 1
        if left:
            p.sync_left = left
            return False
        p.sync_left = p.ttype
        return True

    def _restart_sync_tpdos(self) -> None:
        """Entering operational: the cyclic TPDOs count their SYNCs afresh (CiA 301)."""
        for p in self._sync_tpdos:
            p.sync_left = 0
        if self.compiled:
            self._tables.tp[:, nk.T_LEFT] = 0

    def _comm_sub(self, p: _Pdo, sub: int) -> int:
        """A PDO communication parameter's optional sub (3 inhibit time, 5 event timer,
        6 SYNC start value), 0 (off) where the dictionary does not have it."""
        return self.store.get(p.comm, sub) if self.store.od.has_entry(p.comm, sub) else 0

    def _compiled_tpdo_frames(self) -> list[Frame]:
        """:meth:`_tpdo_frames` packed by the kernel from the process image (the same
        frames; a value that does not fit its type raises the same ProtocolError)."""
        t = self._tables
        n = nk.pack_tpdos(t.image, t.tp, t.tp_last, self._sync_phase, t.out_data, t.out_meta, 0)
        if n < 0:
            p = self._sync_tpdos[-n - 1]
            p.layout.pack(p.read())  # raises: which value does not fit
        return t.frames(n)

    def _refresh_fast(self) -> None:
        """Compiled: whether a SYNC may be answered by the kernel (``C_FAST``), after any
        change of the state it depends on (NMT, the device's, the PDOs)."""
        if self.compiled:
            self._cyc[nk.C_FAST] = int(self._kernel_ready())

    def _kernel_ready(self) -> bool:
        """The node's state lets the kernel answer its SYNC: operational, no event-driven
        TPDO (checked in Python after every frame), no EMCY pending, and the device's own
        conditions."""
        return self.nmt is NmtState.OPERATIONAL and not self._event_tpdos and not self._pending

    def kernel_device(self, group_index: dict) -> tuple[int, dict[int, int], dict[int, float], list]:
        """What the kernel does for this device at a SYNC: (kind ``nk.K_*``, its control-row
        fields, its constants, its backplane copies (dst slot, src node, src slot));
        ``group_index``: node -> its row in the group. The generic node: bookkeeping only."""
        return nk.K_GENERIC, {}, {}, []

    def event_tpdo_frames(self, now_ns: int) -> list[Frame]:
        """Event-driven TPDOs (transmission type 0xFE/0xFF, CiA 301): sent when a
        mapped value changed, but not sooner than the inhibit time (sub 3, 100 us) after the
        previous one (a change inside it is sent when it ends), and at least every event
        timer (sub 5, ms) when that is set. The device-profile event of CiA 402 for the
        statusword TPDO is the same change of a mapped value."""
        out = []
        for p in self._event_tpdos:
            data = p.layout.pack(p.read())
            last = p.last_sent_ns
            if last is not None:
                since = now_ns - last
                if data == p.last_sent:
                    timer_ms = self._comm_sub(p, PDO_EVENT_TIMER_SUB)
                    if not timer_ms or since < timer_ms * 1_000_000:
                        continue
                elif since < self._comm_sub(p, 3) * 100_000:
                    continue  # inhibit time: sent at the first look after it ends
            p.last_sent = data
            p.last_sent_ns = now_ns
            out.append(_tpdo_frame(p.cob, data))
        return out

    def _refresh_pdos(self) -> None:
        """The PDOs' and the SYNC's cached settings, from the dictionary (at boot, and by the
        write hooks of the mapping, COB-ID and transmission type entries)."""
        get, has = self.store.get, self.store.od.has_object
        # without 0x1005 (optional in a foreign EDS) the pre-defined connection set's SYNC
        self._sync_cob = get(SYNC_COB_ID_INDEX) & 0x7FF if has(SYNC_COB_ID_INDEX) else COB_SYNC
        self._sync_overflow = get(SYNC_OVERFLOW_INDEX) if has(SYNC_OVERFLOW_INDEX) else 0
        self._hb_ns = get(PRODUCER_HEARTBEAT_INDEX) * 1_000_000 if has(PRODUCER_HEARTBEAT_INDEX) else 0
        self._rpdo_by_cob = {}
        for p in self._pdos:
            n = self.store.get(p.mapping, 0)
            entries = tuple(MappingEntry.from_u32(self.store.get(p.mapping, i)) for i in range(1, n + 1))
            p.entries = entries
            p.dtypes = tuple(self.store.check_mappable(e, p.rx) for e in entries)
            p.layout = PdoLayout(p.dtypes)
            p.keys = tuple((e.index, e.subindex) for e in entries)
            p.read = self.store.reader(p.keys)
            p.last_sent = None
            p.last_sent_ns = None
            p.sync_left = 0
            p.start = 0 if p.rx else self._comm_sub(p, 6)
            p.ttype = self.store.get(p.comm, 2)
            p.cob = cob = self.store.get(p.comm, 1)
            if p.rx and not cob & PDO_COB_INVALID and entries:
                self._rpdo_by_cob[cob & 0x7FF] = p
        self._latch_rpdos = self._latchable_rpdos()
        self._event_tpdos = [p for p in self._pdos if not p.rx and p.ttype > 240 and p.entries
                             and not p.cob & PDO_COB_INVALID]
        self._sync_tpdos = [p for p in self._pdos if not p.rx and p.ttype <= 240 and p.entries
                            and not p.cob & PDO_COB_INVALID]
        if self.compiled:
            self._tables.compile_tpdos(self.store, self._sync_tpdos)
            self._refresh_fast()
        if self.on_routing_change is not None:
            self.on_routing_change()

    def _latchable_rpdos(self) -> dict[int, tuple[_Pdo, Callable, tuple[int, ...]]]:
        """The RPDOs :meth:`handle` may latch without the generic path (see ``_latch_rpdos``),
        with the device's ``_latch_values(slots, values)``: none here; a compiled drive's
        synchronous ones (``drivers.slave.drive``)."""
        return {}

    def _mapping_count_hook(self, p: _Pdo):
        def hook(entry, value):
            if not self.store.get(p.comm, 1) & PDO_COB_INVALID:
                raise SdoAbortError(Abort.DEVICE_STATE, index=p.mapping, subindex=0)
            entries = [MappingEntry.from_u32(self.store.get(p.mapping, i)) for i in range(1, value + 1)]
            for e in entries:
                self.store.check_mappable(e, p.rx)
            if sum(e.bits for e in entries) > self._max_pdo_bits:
                raise SdoAbortError(Abort.PDO_LENGTH, index=p.mapping, subindex=0)
            self.store.set(p.mapping, 0, value)
            self._refresh_pdos()
        return hook

    def _mapping_entry_hook(self, p: _Pdo):
        def hook(entry, value):
            if self.store.get(p.mapping, 0) != 0:
                raise SdoAbortError(Abort.DEVICE_STATE, index=p.mapping, subindex=entry.subindex)
            if value:  # 0 = an unused entry (its default): accepted, checked if counted in sub 0
                self.store.check_mappable(MappingEntry.from_u32(value), p.rx)
        return hook

    def _sync_cob_hook(self, entry, value):
        # CiA 301: bit 30 = this device generates SYNC (none here can), bit 29 = 29-bit id (not offered)
        if value & (SYNC_COB_GENERATE | COB_EXTENDED):
            raise SdoAbortError(Abort.VALUE_RANGE, index=SYNC_COB_ID_INDEX, subindex=0)
        self._sync_cob = value & 0x7FF  # the store takes the value after this hook
        if self.on_routing_change is not None:
            self.on_routing_change()

    def _heartbeat_time_hook(self, entry, value):
        self._hb_ns = value * 1_000_000  # the store takes the value after this hook

    def _sync_overflow_hook(self, entry, value):
        # CiA 301 (0x1019): changed only while the communication cycle period 0x1006 is 0
        if self.store.od.has_object(CYCLE_PERIOD_INDEX) and self.store.get(CYCLE_PERIOD_INDEX):
            raise SdoAbortError(Abort.DEVICE_STATE, index=SYNC_OVERFLOW_INDEX, subindex=0)
        if value == 1:  # CiA 301: 0 = no counter, 1 reserved, 2..240 the overflow value
            raise SdoAbortError(Abort.VALUE_RANGE, index=SYNC_OVERFLOW_INDEX, subindex=0)
        self._sync_overflow = value  # the store takes the value after this hook

    def _ttype_hook(self, p: _Pdo):
        def hook(entry, value):
            # CiA 301: 0xF1..0xFB are reserved; 0xFC/0xFD (RTR only) are not offered, since
            # the nodes ignore remote frames
            if 241 <= value <= 253:
                raise SdoAbortError(Abort.VALUE_RANGE, index=p.comm, subindex=2)
            self.store.set(p.comm, 2, value)
            self._refresh_pdos()
        return hook

    def _cob_hook(self, p: _Pdo):
        def hook(entry, value):
            cur = self.store.get(p.comm, 1)
            # CiA 301: the COB-ID may only change while the PDO is invalid (bit 31 set)
            if not cur & PDO_COB_INVALID and not value & PDO_COB_INVALID and (value & 0x7FF) != (cur & 0x7FF):
                raise SdoAbortError(Abort.VALUE_RANGE, index=p.comm, subindex=1)
            # CiA 301: no 29-bit id, none of the restricted CAN-IDs, and not this node's SYNC
            # or EMCY (its own SDO ids are in the restricted ranges)
            cob = value & 0x7FF
            if value & COB_EXTENDED or restricted_cob(cob) or cob in (self._sync_cob, emcy_cob(self.node_id)):
                raise SdoAbortError(Abort.VALUE_RANGE, index=p.comm, subindex=1)
            self.store.set(p.comm, 1, value)
            self._refresh_pdos()
        return hook

    def _while_invalid_hook(self, p: _Pdo, sub: int):
        def hook(entry, value):
            # CiA 301: the inhibit time (sub 3) and the SYNC start value (sub 6) change only
            # while the PDO is not valid (COB-ID bit 31 set)
            if not self.store.get(p.comm, 1) & PDO_COB_INVALID and value != self.store.get(p.comm, sub):
                raise SdoAbortError(Abort.VALUE_RANGE, index=p.comm, subindex=sub)
            self.store.set(p.comm, sub, value)
            if sub == 6:
                self._refresh_pdos()
        return hook


class _NodeTables:
    """A compiled node's rows of the kernel's arrays (:mod:`drivers.protocol.node_kernels`):
    its control row (SYNC bookkeeping, device slots), its RPDO latch (value and insertion
    order per image slot), its synchronous TPDOs as slot/type rows with their last sent
    bytes, and its process image (the store's). Its own arrays until a :class:`SyncGroup`
    binds them into the group's."""

    def __init__(self, store: ImageObjectStore):
        n = store.image.size
        ctl = np.zeros((1, nk.CTL_WIDTH), dtype=np.int64)
        ctl[0, [nk.C_EXPECTED, nk.C_LAST_SYNC_NS, nk.C_NOOP_CW, nk.C_IO_ROW]] = -1
        latch = np.zeros((2, 1, n), dtype=np.int64)
        tp = np.zeros((nk.TPDOS_PER_NODE, nk.TP_WIDTH), dtype=np.int64)
        tp_last = np.zeros((nk.TPDOS_PER_NODE, nk.FRAME_BYTES), dtype=np.uint8)
        self.store = store
        self.out_data = np.zeros(nk.TPDOS_PER_NODE * nk.FRAME_BYTES, dtype=np.uint8)
        self.out_meta = np.zeros((nk.TPDOS_PER_NODE, 3), dtype=np.int64)
        self._use(ctl[0], latch[0], latch[1], 0, tp, tp_last)
        nk.pack_tpdos(self.image, tp[:0], tp_last[:0], 1, self.out_data, self.out_meta, 0)  # loaded now, not at a SYNC

    def _use(self, ctl_row, latch_val, latch_first, row, tp, tp_last) -> None:
        self.ctl_row, self.ctl_view = ctl_row, memoryview(ctl_row)
        self.latch_val, self.latch_first = latch_val, latch_first
        self.latch_row = row
        """this node's row in ``latch_val``/``latch_first`` (2-D: the kernel's shape)"""
        self.lv, self.lf = memoryview(latch_val[row]), memoryview(latch_first[row])
        self.tp, self.tp_last = tp, tp_last
        self.image = self.store.image

    def bind(self, group: "SyncGroup", i: int) -> None:
        """Move these rows into row ``i`` of ``group``'s arrays (values kept)."""
        base = i * nk.TPDOS_PER_NODE
        tp, tp_last = group.tp[base:base + nk.TPDOS_PER_NODE], group.tp_last[base:base + nk.TPDOS_PER_NODE]
        n = self.image.size
        group.ctl[i] = self.ctl_row
        group.latch_val[i, :n], group.latch_first[i, :n] = self.latch_val[self.latch_row], self.latch_first[self.latch_row]
        tp[:], tp_last[:] = self.tp, self.tp_last
        self.store.bind_image(group.image[i])
        self._use(group.ctl[i], group.latch_val, group.latch_first, i, tp, tp_last)

    def compile_tpdos(self, store: ImageObjectStore, sync_tpdos: list[_Pdo]) -> None:
        """The synchronous TPDOs as kernel rows, in the node's order (their last sent
        bytes dropped, as ``_refresh_pdos`` drops ``last_sent``)."""
        if len(sync_tpdos) > nk.TPDOS_PER_NODE:
            raise ValueError(f"at most {nk.TPDOS_PER_NODE} TPDOs per node, got {len(sync_tpdos)}")
        self.tp[:] = 0
        for row, p in zip(self.tp, sync_tpdos):
            nk.tpdo_row(row, p.cob, p.ttype, [store.slot[k] for k in p.keys], p.dtypes, p.start)

    def frames(self, n: int) -> list[Frame]:
        """The first ``n`` frames the kernel packed into this node's buffers."""
        return _packed_frames(n, self.out_data, self.out_meta)


def _packed_frames(n: int, out_data: np.ndarray, out_meta: np.ndarray) -> list[Frame]:
    """The first ``n`` frames a kernel packed: ``out_meta`` rows (COB-ID, offset, length)
    into ``out_data``."""
    if n <= 0:
        return []
    raw = out_data.tobytes()
    return [Frame(cob, raw[o:o + ln]) for cob, o, ln in out_meta[:n].tolist()]


class SyncGroup:
    """Compiled nodes that answer a SYNC in one compiled call (``sim_target.arm.SimArm``:
    all nodes of an arm, the hub after the joints). It owns the arrays the kernel works
    on, the nodes' rows bound into them; ``io`` is the plant IO array (float64, one row per
    device that has one, ``nk.IO_WIDTH`` wide) the devices' IO objects are rows of.
    :meth:`answer` returns the frames, or None when a node needs the Python path (then
    the caller hands the SYNC to each node's ``handle``)."""

    def __init__(self, nodes: list[Cia301Node], io: np.ndarray | None = None):
        if not nodes or not all(n.compiled for n in nodes):
            raise ValueError("a SyncGroup takes one or more compiled nodes")
        self.nodes = tuple(nodes)
        n, width = len(nodes), max(node.store.image.size for node in nodes)
        self.image = np.zeros((n, width), dtype=np.int64)
        self.ctl = np.zeros((n, nk.CTL_WIDTH), dtype=np.int64)
        self.latch_val = np.zeros((n, width), dtype=np.int64)
        self.latch_first = np.zeros((n, width), dtype=np.int64)
        self.tp = np.zeros((n * nk.TPDOS_PER_NODE, nk.TP_WIDTH), dtype=np.int64)
        self.tp_last = np.zeros((n * nk.TPDOS_PER_NODE, nk.FRAME_BYTES), dtype=np.uint8)
        self.io = np.zeros((1, nk.IO_WIDTH)) if io is None else io
        self.fp = np.zeros((n, nk.FP_WIDTH))
        self.out_data = np.zeros(n * nk.TPDOS_PER_NODE * nk.FRAME_BYTES, dtype=np.uint8)
        self.out_meta = np.zeros((n * nk.TPDOS_PER_NODE, 3), dtype=np.int64)
        self.kernel_calls = 0
        """SYNCs the kernel answered (the Python path's are not counted)"""
        index = {node: i for i, node in enumerate(nodes)}
        copies = []
        for i, node in enumerate(nodes):
            node._tables.bind(self, i)
            node._cyc = node._tables.ctl_view
            kind, fields, consts, node_copies = node.kernel_device(index)
            self.ctl[i, nk.C_KIND] = kind
            self.ctl[i, nk.C_COPY_START], self.ctl[i, nk.C_COPY_COUNT] = len(copies), len(node_copies)
            for f, v in fields.items():
                self.ctl[i, f] = v
            for f, v in consts.items():
                self.fp[i, f] = v
            copies += node_copies
        self.copies = np.array(copies or [(0, 0, 0)], dtype=np.int64).reshape(-1, 3)
        for node in nodes:
            node._refresh_fast()
        self._call(0, 0)  # compiled or loaded from the cache now, not at the first SYNC (counter 0: refused)

    def _call(self, counter: int, now_ns: int) -> int:
        return nk.sync_answer(self.image, self.ctl, self.latch_val, self.latch_first, self.tp, self.tp_last,
                              self.io, self.fp, self.copies, self.out_data, self.out_meta, counter, now_ns)

    def answer(self, counter: int, now_ns: int) -> list[Frame] | None:
        """Every node's answer to a SYNC with ``counter`` (1..240), in node order, or None
        (nothing done) when a node needs the Python path."""
        n = self._call(counter, now_ns)
        if n < 0:
            return None
        self.kernel_calls += 1
        return _packed_frames(n, self.out_data, self.out_meta)
