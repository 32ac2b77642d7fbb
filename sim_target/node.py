"""Simulated CANopen nodes, sans I/O: ``handle(frame) -> frames`` and ``tick(now) -> frames``.

Slave side of the same protocol the master speaks, built on the shared codec, object
dictionary, SDO server and state machines of :mod:`drivers`. A node never raises on a bad
frame: SDO requests get the right abort, everything else that does not fit is counted in
``counters`` and ignored. The runner (:mod:`sim_target.runner`) does the I/O.
"""
from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from drivers import codec as c
from drivers import ds402
from drivers.codec import DataType, Frame, MappingEntry
from drivers.ds402 import Command, Ds402State
from drivers.errors import ProtocolError, SdoAbortError
from drivers.nmt import NmtEvent, NmtState, PDO_ALLOWED, SDO_ALLOWED, nmt_transition
from drivers.od import (
    DUMMY_TYPES, MODE_CST, PDO_COB_INVALID, PDO_EVENT_TIMER_SUB, SYNC_WATCHDOG_INDEX, JointParams, ObjectStore,
    ft_dictionary, joint_dictionary,
)
from drivers.protocol import Abort, COB_NMT, FrameKind, HeartbeatState, classify

MASTER_HEARTBEAT_ID = 0x7F
"""Node id of the master's heartbeat (0x77F); joints consume it via 0x1016."""
ERR_GENERIC = 0x01
ERR_CURRENT = 0x02
ERR_COMMUNICATION = 0x10
EMCY_SYNC_LOST = 0x8100
EMCY_RPDO_TIMEOUT = 0x8250
EMCY_HEARTBEAT = 0x8130
EMCY_PDO_LENGTH = 0x8210


@dataclass
class _Pdo:
    comm: int  # 0x1400.. / 0x1800..
    mapping: int  # 0x1600.. / 0x1A00..
    rx: bool
    dtypes: tuple[DataType, ...] = ()
    entries: tuple[MappingEntry, ...] = ()
    last_sent: bytes | None = None
    last_rx_ns: int | None = None
    """RPDO: when it last arrived (deadline monitoring, sub 5); None until the first one"""


class SimNode:
    """Common CiA 301 behaviour: NMT, SDO server, SYNC, heartbeat, PDO mapping."""

    def __init__(self, node_id: int, store: ObjectStore, *, realtime: bool = False):
        from drivers.sdo import SdoServer

        self.node_id = node_id
        self.store = store
        self.sdo = SdoServer(store)
        self.realtime = realtime
        self.nmt = NmtState.INITIALISING
        self.counters: Counter[str] = Counter()
        self.sync_count = 0
        self._sync_phase = 0
        self._expected_sync: int | None = None
        self._last_hb_ns: int | None = None
        self._master_hb_ns: int | None = None
        self._pdos: list[_Pdo] = []
        self._rpdo_by_cob: dict[int, _Pdo] = {}
        for base_c, base_m, rx in ((0x1400, 0x1600, True), (0x1800, 0x1A00, False)):
            for i in range(4):
                if store.od.has_object(base_c + i):
                    self._pdos.append(_Pdo(base_c + i, base_m + i, rx))
        for p in self._pdos:
            store.on_write(p.mapping, 0, self._mapping_count_hook(p))
            for sub in range(1, 9):
                store.on_write(p.mapping, sub, self._mapping_entry_hook(p))
            store.on_write(p.comm, 1, self._cob_hook(p))
        self._refresh_pdos()

    # ------------------------------------------------------------------ lifecycle
    def power_on(self, now_ns: int) -> list[Frame]:
        """Boot: load defaults, enter pre-operational, send the boot-up message."""
        self.store.reset()
        return self._boot(now_ns)

    def _boot(self, now_ns: int) -> list[Frame]:
        self._refresh_pdos()
        self.nmt = NmtState.PRE_OPERATIONAL
        self._expected_sync = None
        self._last_hb_ns = now_ns
        self.on_boot(now_ns)
        return [c.encode_heartbeat(self.node_id, HeartbeatState.BOOTUP)]

    def on_boot(self, now_ns: int) -> None:
        """Device-specific reset (overridden)."""

    # ------------------------------------------------------------------ frames in
    def handle(self, cob_id: int, data: bytes, now_ns: int, *, rtr: bool = False) -> list[Frame]:
        """Process one received frame; returns the frames to send (never raises)."""
        if rtr:
            self.counters["rtr_ignored"] += 1
            return []
        if len(data) > 8:
            self.counters["malformed"] += 1
            return []
        try:
            return self._handle(cob_id, bytes(data), now_ns)
        except ProtocolError:
            self.counters["malformed"] += 1
            return []

    def _handle(self, cob_id: int, data: bytes, now_ns: int) -> list[Frame]:
        if cob_id == COB_NMT:
            return self._on_nmt(data, now_ns)
        if self.nmt is NmtState.INITIALISING:
            return []
        if cob_id == (self.store.get(0x1005) & 0x7FF):
            return self._on_sync(data, now_ns)
        if cob_id == 0x600 + self.node_id:
            if self.nmt not in SDO_ALLOWED:
                self.counters["sdo_ignored_stopped"] += 1
                return []
            self.before_sdo()
            resp = self.sdo.handle(data)
            return [] if resp is None else [Frame(0x580 + self.node_id, resp)]
        pdo = self._rpdo_by_cob.get(cob_id)
        if pdo is not None:
            if self.nmt not in PDO_ALLOWED:
                self.counters["pdo_ignored_not_operational"] += 1
                return []
            return self._on_rpdo(pdo, data, now_ns)
        kind, node = classify(cob_id)
        if kind is FrameKind.HEARTBEAT and node == self._consumed_node():
            self._master_hb_ns = now_ns
            return []
        if node == self.node_id and kind is not FrameKind.UNKNOWN:
            self.counters["own_id_unexpected"] += 1  # e.g. a TPDO/EMCY with our id from elsewhere
        else:
            self.counters["other_traffic"] += 1  # addressed to another node: normal
        return []

    def _on_nmt(self, data: bytes, now_ns: int) -> list[Frame]:
        msg = c.decode_nmt(data)
        if msg.node_id not in (0, self.node_id):
            return []
        if self.nmt is NmtState.INITIALISING:
            return []
        try:
            nxt, event = nmt_transition(self.nmt, msg.command)
        except ProtocolError:
            self.counters["nmt_refused"] += 1
            return []
        if event is NmtEvent.RESET_APPLICATION:
            self.store.reset()
            return self._boot(now_ns)
        if event is NmtEvent.RESET_COMMUNICATION:
            self.store.reset(idx for idx in {e.index for e in self.store.od} if 0x1000 <= idx < 0x2000)
            return self._boot(now_ns)
        self.nmt = nxt
        self.on_nmt_state(nxt, now_ns)
        return []

    def on_nmt_state(self, state: NmtState, now_ns: int) -> None:
        """Hook: NMT state changed by a command (overridden)."""

    def before_sdo(self) -> None:
        """Hook: an SDO request is about to be served (a joint refreshes its actual values)."""

    def wants(self, cob_id: int) -> bool:
        """Cheap pre-filter: could this frame concern this node? (NMT, SYNC, its SDO
        requests, its RPDOs, the heartbeat it consumes; anything else is other traffic.)"""
        return (cob_id == COB_NMT or cob_id == (self.store.get(0x1005) & 0x7FF) or cob_id == 0x600 + self.node_id
                or cob_id in self._rpdo_by_cob or (cob_id & 0x780) == 0x700 or (cob_id & 0x7F) == self.node_id)

    def _on_sync(self, data: bytes, now_ns: int) -> list[Frame]:
        overflow = self.store.get(0x1019)
        counter = c.decode_sync(data)
        if overflow and counter is None:
            self.counters["sync_without_counter"] += 1
        if counter is not None and self._expected_sync is not None and counter != self._expected_sync:
            self.counters["sync_lost"] += (counter - self._expected_sync) % (overflow or 240)
        if counter is not None:
            self._expected_sync = c.next_sync_counter(counter, overflow or 240)
        self.sync_count += 1
        # cyclic TPDOs of type n go out when the SYNC counter is a multiple of n (so the
        # master knows which SYNC carries them); without a counter, every n-th SYNC received
        self._sync_phase = counter if counter is not None else self.sync_count
        if self.nmt is not NmtState.OPERATIONAL:
            return []
        frames = self.on_sync(now_ns)
        frames += self._tpdo_frames()
        return frames

    def on_sync(self, now_ns: int) -> list[Frame]:
        """Hook: apply latched commands and sample the device (overridden)."""
        return []

    def _on_rpdo(self, pdo: _Pdo, data: bytes, now_ns: int) -> list[Frame]:
        need = sum(dt.size for dt in pdo.dtypes)
        if len(data) < need:
            self.counters["rpdo_too_short"] += 1
            return []
        if len(data) > need:
            self.counters["rpdo_too_long"] += 1
            data = data[:need]
        values = c.unpack_pdo(pdo.dtypes, data)
        pdo.last_rx_ns = now_ns
        self.on_rpdo([(e, v) for e, v in zip(pdo.entries, values) if e.index not in DUMMY_TYPES], now_ns)
        return []

    def on_rpdo(self, values: list[tuple[MappingEntry, int]], now_ns: int) -> None:
        """Hook: an RPDO arrived (latched by the joint until the next SYNC)."""
        for e, v in values:
            self.store.set(e.index, e.subindex, v)

    # ------------------------------------------------------------------ time
    def tick(self, now_ns: int) -> list[Frame]:
        """Heartbeat production (0x1017); call often (every cycle at least)."""
        if self.nmt is NmtState.INITIALISING:
            return []
        hb_ms = self.store.get(0x1017)
        if hb_ms and (self._last_hb_ns is None or now_ns - self._last_hb_ns >= hb_ms * 1_000_000):
            self._last_hb_ns = now_ns
            return [c.encode_heartbeat(self.node_id, self.nmt.heartbeat)]
        return []

    def _consumed_node(self) -> int | None:
        if not self.store.od.has_object(0x1016):
            return None
        v = self.store.get(0x1016, 1)
        return (v >> 16) & 0x7F if v & 0xFFFF else None

    # ------------------------------------------------------------------ PDOs
    def _tpdo_frames(self) -> list[Frame]:
        out = []
        for p in self._pdos:
            if p.rx:
                continue
            cob = self.store.get(p.comm, 1)
            if cob & PDO_COB_INVALID or not p.entries:
                continue
            ttype = self.store.get(p.comm, 2)
            data = c.pack_pdo([(dt, self.store.get(e.index, e.subindex)) for dt, e in zip(p.dtypes, p.entries)])
            if ttype == 0:
                if data == p.last_sent:
                    continue
            elif 1 <= ttype <= 240:
                if self._sync_phase % ttype:
                    continue
            else:
                continue  # event-driven types are not produced on SYNC
            p.last_sent = data
            out.append(Frame(cob & 0x7FF, data))
        return out

    def _refresh_pdos(self) -> None:
        self._rpdo_by_cob = {}
        for p in self._pdos:
            n = self.store.get(p.mapping, 0)
            entries = tuple(MappingEntry.from_u32(self.store.get(p.mapping, i)) for i in range(1, n + 1))
            p.entries = entries
            p.dtypes = tuple(self.store.check_mappable(e, p.rx) for e in entries)
            p.last_sent = None
            cob = self.store.get(p.comm, 1)
            if p.rx and not cob & PDO_COB_INVALID and entries:
                self._rpdo_by_cob[cob & 0x7FF] = p

    def _mapping_count_hook(self, p: _Pdo):
        def hook(entry, value):
            if not self.store.get(p.comm, 1) & PDO_COB_INVALID:
                raise SdoAbortError(Abort.DEVICE_STATE, index=p.mapping, subindex=0)
            entries = [MappingEntry.from_u32(self.store.get(p.mapping, i)) for i in range(1, value + 1)]
            for e in entries:
                self.store.check_mappable(e, p.rx)
            if sum(e.bits for e in entries) > 64:
                raise SdoAbortError(Abort.PDO_LENGTH, index=p.mapping, subindex=0)
            self.store.set(p.mapping, 0, value)
            self._refresh_pdos()
        return hook

    def _mapping_entry_hook(self, p: _Pdo):
        def hook(entry, value):
            if self.store.get(p.mapping, 0) != 0:
                raise SdoAbortError(Abort.DEVICE_STATE, index=p.mapping, subindex=entry.subindex)
            self.store.check_mappable(MappingEntry.from_u32(value), p.rx)
        return hook

    def _cob_hook(self, p: _Pdo):
        def hook(entry, value):
            cur = self.store.get(p.comm, 1)
            # CiA 301: the COB-ID may only change while the PDO is invalid (bit 31 set)
            if not cur & PDO_COB_INVALID and not value & PDO_COB_INVALID and (value & 0x7FF) != (cur & 0x7FF):
                raise SdoAbortError(Abort.VALUE_RANGE, index=p.comm, subindex=1)
            if value & 0x7FF == 0 or value & 0x2000_0000:
                raise SdoAbortError(Abort.VALUE_RANGE, index=p.comm, subindex=1)
            self.store.set(p.comm, 1, value)
            self._refresh_pdos()
        return hook


# ====================================================================== joint

@dataclass
class JointIO:
    """What a joint node and the plant exchange for one joint (SI units)."""

    q: float = 0.0
    """joint position [rad]"""
    dq: float = 0.0
    """joint velocity [rad/s]"""
    tau_measured: float = 0.0
    """current-derived joint torque [N m]"""
    tau_command: float = 0.0
    """torque the drive is asked to produce [N m]"""
    brake_released: bool = False
    """holding brake open (only in operation enabled)"""
    torque_limited: bool = False
    """the drive could not produce tau_command (current or max-torque limit)"""


class JointNode(SimNode):
    """A CiA 402 joint drive in cyclic synchronous torque mode."""

    def __init__(self, node_id: int, params: JointParams, io: JointIO, *, period_ns: int,
                 realtime: bool = False):
        super().__init__(node_id, ObjectStore(joint_dictionary(params), node_id), realtime=realtime)
        self.params = params
        self.io = io
        self.period_ns = period_ns
        self.torque_scale = params.torque_scale_unm * 1e-6
        self.state = Ds402State.NOT_READY_TO_SWITCH_ON
        self._latched: list[tuple[MappingEntry, int]] | None = None
        self._last_cw = 0
        self._last_sync_ns: int | None = None
        self.emcy_log: list[int] = []
        self._pending: list[Frame] = []
        self.store.on_write(0x6040, 0, lambda e, v: self._controlword(v))
        self.store.on_write(0x6060, 0, self._mode_hook)

    def on_boot(self, now_ns: int) -> None:
        self.state = Ds402State.SWITCH_ON_DISABLED  # transitions 0 + 1: self test done
        self._latched = None
        self._restart_watchdogs()
        self._master_hb_ns = None  # CiA 301: consumer monitoring starts with the first heartbeat
        self._publish_state()

    def _mode_hook(self, entry, value):
        if value not in (0, MODE_CST):
            raise SdoAbortError(Abort.VALUE_RANGE, index=0x6060, subindex=0)

    # ------------------------------------------------------------------ DS402
    def _controlword(self, cw: int) -> None:
        rising_reset = bool(cw & 0x80) and not self._last_cw & 0x80
        self._last_cw = cw
        cmd = ds402.decode_controlword(cw)
        if cmd is Command.FAULT_RESET and not rising_reset:
            return
        if cmd is None:
            return
        if (self.state, cmd) in ((Ds402State.OPERATION_ENABLED, Command.ENABLE_OPERATION),
                                 (Ds402State.SWITCHED_ON, Command.SWITCH_ON),
                                 (Ds402State.READY_TO_SWITCH_ON, Command.SHUTDOWN),
                                 (Ds402State.SWITCH_ON_DISABLED, Command.DISABLE_VOLTAGE)):
            return  # holding the current state: not a transition
        if cmd is Command.ENABLE_OPERATION and self.store.get(0x6060) != MODE_CST:
            self.counters["refused_transition"] += 1  # only cyclic synchronous torque is offered
            return
        try:
            nxt = ds402.ds402_transition(self.state, cmd)
        except ProtocolError:
            self.counters["refused_transition"] += 1
            return
        if self.state is Ds402State.FAULT and nxt is Ds402State.SWITCH_ON_DISABLED:
            self.store.set(0x1001, 0, 0)
            self.store.set(0x603F, 0, 0)
            self._pending.append(c.encode_emcy(self.node_id, 0x0000, 0))
        if nxt is Ds402State.OPERATION_ENABLED:
            self._restart_watchdogs()
        self.state = nxt
        self._publish_state()

    def fault(self, code: int, now_ns: int) -> None:
        """Transition 13: fault reaction (torque off, brake closes), EMCY, then fault."""
        if self.state in (Ds402State.FAULT, Ds402State.FAULT_REACTION_ACTIVE):
            return
        self.state = ds402.fault(self.state)
        reg = ERR_GENERIC | (ERR_COMMUNICATION if code >> 8 == 0x81 or code >> 8 == 0x82 else 0)
        self.store.set(0x1001, 0, reg)
        self.store.set(0x603F, 0, code)
        self.emcy_log.append(code)
        self._pending.append(c.encode_emcy(self.node_id, code, reg))
        self.io.tau_command = 0.0
        self.io.brake_released = False
        # 0x605E fault reaction: 0 = disable drive at once; 1/2 = ramp (the torque is already
        # zero in a torque drive, so both end in fault within this cycle)
        self.state = Ds402State.FAULT  # transition 14
        self._publish_state()

    def _publish_state(self) -> None:
        extra = ds402.SW_REMOTE | (ds402.SW_INTERNAL_LIMIT if self.io.torque_limited else 0)
        self.store.set(0x6041, 0, ds402.statusword(self.state, extra))
        self.store.set(0x6061, 0, self.store.get(0x6060))
        self.io.brake_released = self.state.brake_released
        if not self.state.brake_released:
            self.io.tau_command = 0.0

    def on_nmt_state(self, state: NmtState, now_ns: int) -> None:
        if state is not NmtState.OPERATIONAL and self.state is Ds402State.OPERATION_ENABLED:
            # leaving operational stops PDOs: the drive disables rather than run open loop
            self.state = Ds402State.SWITCH_ON_DISABLED
            self._publish_state()

    # ------------------------------------------------------------------ cyclic
    def on_rpdo(self, values, now_ns: int) -> None:
        # applied at the next SYNC (CiA 301 synchronous RPDO); RPDOs of one cycle merge (a
        # packed torque RPDO and an RPDO1 with a new controlword both count)
        self._latched = values if self._latched is None else self._latched + values

    def on_sync(self, now_ns: int) -> list[Frame]:
        self._last_sync_ns = now_ns
        if self._latched is not None:
            for e, v in self._latched:
                if (e.index, e.subindex) == (0x6040, 0):
                    self._controlword(v)
                else:
                    self.store.set(e.index, e.subindex, v)
            self._latched = None
        self._apply_target()
        self.sample()
        out, self._pending = self._pending, []
        return out

    def _apply_target(self) -> None:
        if self.state is not Ds402State.OPERATION_ENABLED:
            self.io.tau_command = 0.0
            return
        rated = self.params.rated_torque_mnm * 1e-3
        limit = rated * min(self.store.get(0x6072), 1000) / 1000.0
        tau = self.store.get(0x2003) * self.torque_scale
        self.io.tau_command = max(-limit, min(limit, tau))

    def sample(self) -> None:
        """Copy the plant's joint state into the dictionary (clamped to the PDO ranges)."""
        io = self.io
        q = io.q if math.isfinite(io.q) else 0.0
        self.store.set(0x6064, 0, _clamp(round(q * 1e6), -0x8000_0000, 0x7FFF_FFFF))
        v = round(io.dq * 1e3) if math.isfinite(io.dq) else 0
        self.store.set(0x606C, 0, _clamp(v, -0x8000_0000, 0x7FFF_FFFF))
        self.store.set(0x2001, 0, _clamp(v, -0x8000, 0x7FFF))
        t = io.tau_measured if math.isfinite(io.tau_measured) else 0.0
        self.store.set(0x2002, 0, _clamp(round(t / self.torque_scale), -0x8000, 0x7FFF))
        rated = self.params.rated_torque_mnm * 1e-3
        self.store.set(0x6077, 0, _clamp(round(1000 * t / rated), -0x8000, 0x7FFF))
        sw = self.store.get(0x6041)
        limited = (sw | ds402.SW_INTERNAL_LIMIT) if io.torque_limited else (sw & ~ds402.SW_INTERNAL_LIMIT)
        self.store.set(0x6041, 0, limited)

    def before_sdo(self) -> None:
        self.sample()  # SDO reads of 0x6064/0x606C/0x6077 between SYNCs see the present state

    def _restart_watchdogs(self) -> None:
        """SYNC and RPDO monitoring start afresh with the first SYNC / RPDO after this."""
        self._last_sync_ns = None
        for p in self._pdos:
            p.last_rx_ns = None

    def tick(self, now_ns: int) -> list[Frame]:
        out = super().tick(now_ns)
        if self.realtime and self.state is Ds402State.OPERATION_ENABLED and self.nmt is NmtState.OPERATIONAL:
            # the watchdogs are times, as CiA 301 has them (a stall shorter than one is ridden through):
            # SYNC loss against the SYNC watchdog time (monitored while 0x1006 is set); RPDO
            # deadline monitoring per valid RPDO against its event timer (0x1400+n sub 5)
            sync_ms = self.store.get(SYNC_WATCHDOG_INDEX)
            if sync_ms and self.store.get(0x1006) and self._last_sync_ns is not None \
                    and now_ns - self._last_sync_ns > sync_ms * 1_000_000:
                self.fault(EMCY_SYNC_LOST, now_ns)
            else:
                for p in self._rpdo_by_cob.values():
                    timer_ms = self.store.get(p.comm, PDO_EVENT_TIMER_SUB)
                    if timer_ms and p.last_rx_ns is not None and now_ns - p.last_rx_ns > timer_ms * 1_000_000:
                        self.fault(EMCY_RPDO_TIMEOUT, now_ns)
                        break
        hb = self.store.get(0x1016, 1)
        if self.realtime and hb & 0xFFFF and self._master_hb_ns is not None \
                and self.state is Ds402State.OPERATION_ENABLED \
                and now_ns - self._master_hb_ns > (hb & 0xFFFF) * 1_000_000:
            self.fault(EMCY_HEARTBEAT, now_ns)
        out += self._pending
        self._pending = []
        return out


# ====================================================================== F/T sensor

@dataclass
class WrenchIO:
    """What the plant gives the F/T node: the wrench the environment exerts on the robot,
    in the sensor (= end-effector) frame, SI units, noise and offset included."""

    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    status: int = 0


class FtNode(SimNode):
    """The force/torque sensor node (node 16 by default)."""

    def __init__(self, node_id: int, io: WrenchIO, *, realtime: bool = False):
        super().__init__(node_id, ObjectStore(ft_dictionary(), node_id), realtime=realtime)
        self.io = io
        self.samples = 0

    def on_sync(self, now_ns: int) -> list[Frame]:
        self.samples = (self.samples + 1) & 0xFFFF
        for i, f in enumerate(self.io.force, 1):
            self.store.set(0x2100, i, _clamp(round(f / c.FORCE_SCALE), -0x8000, 0x7FFF))
        for i, t in enumerate(self.io.torque, 1):
            self.store.set(0x2101, i, _clamp(round(t / c.FT_TORQUE_SCALE), -0x8000, 0x7FFF))
        self.store.set(0x2102, 0, self.io.status)
        self.store.set(0x2103, 0, self.samples)
        return []


def _clamp(v: int, lo: int, hi: int) -> int:
    return lo if v < lo else hi if v > hi else v
