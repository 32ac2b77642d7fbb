"""The generic CiA 402 drive on the CiA 301 node: the power state machine driven by the
controlword (SDO or RPDO), the statusword, synchronous RPDOs latched until the next SYNC,
the fault reaction (EMCY, error register, 0x603F) and, on top of the node's consumed
heartbeats (0x1016), the drive's watchdogs, which are times as CANopen has them (real time
only): SYNC loss against the SYNC watchdog time (0x2010, while 0x1006 is set) and RPDO
deadline monitoring per RPDO against its event timer (0x1400+n sub 5); a lost connection
acts as the abort connection option code 0x6007 says. A reset communication keeps the
drive's state and its fault.

What the drive does with the target and where its actual values come from is the
device's: a subclass implements :meth:`Cia402Drive.apply_target`, :meth:`Cia402Drive.sample`
and :meth:`Cia402Drive.on_power_state` (e.g. ``sim_target.devices.JointNode`` on a plant).
"""
from __future__ import annotations

from drivers.errors import ProtocolError, SdoAbortError
from drivers.protocol import ds402
from drivers.protocol import node_kernels as nk
from drivers.protocol.frame import Frame
from drivers.protocol.constants import Abort
from drivers.protocol.ds402 import Command, Ds402State
from drivers.protocol.nmt import NmtState
from drivers.protocol.od import (
    ABORT_CONNECTION_FAULT, ABORT_CONNECTION_INDEX, CONTROLWORD_INDEX, CYCLE_PERIOD_INDEX, ERROR_CODE_INDEX,
    DUMMY_TYPES, ERROR_REGISTER_INDEX, MODE_CSP, MODE_CST, MODE_CSV, MODES_DISPLAY_INDEX, MODES_OF_OPERATION_INDEX,
    PDO_EVENT_TIMER_SUB,
    QUICK_STOP_OPTION_INDEX, RPDO_COMM_INDEX, STATUSWORD_INDEX, SYNC_WATCHDOG_INDEX, ObjectStore,
)
from drivers.slave.node import (
    EMCY_ERROR_RESET, EMCY_RPDO_TIMEOUT, ERR_COMMUNICATION, ERR_GENERIC, Cia301Node, ctl_property,
)

EMCY_SYNC_LOST = 0x8100
CYCLIC_MODES = (MODE_CSP, MODE_CSV, MODE_CST)
"""the modes of operation the drive offers: cyclic synchronous position, velocity, torque"""


_HOLDING = frozenset({(Ds402State.OPERATION_ENABLED, Command.ENABLE_OPERATION),
                      (Ds402State.SWITCHED_ON, Command.SWITCH_ON),
                      (Ds402State.READY_TO_SWITCH_ON, Command.SHUTDOWN),
                      (Ds402State.SWITCH_ON_DISABLED, Command.DISABLE_VOLTAGE),
                      (Ds402State.QUICK_STOP_ACTIVE, Command.QUICK_STOP)})
"""(state, command) pairs that hold the state: a repeated command, not a transition"""

OPTION_DEFAULTS = {QUICK_STOP_OPTION_INDEX: 2, ABORT_CONNECTION_INDEX: ABORT_CONNECTION_FAULT, SYNC_WATCHDOG_INDEX: 0,
                   CYCLE_PERIOD_INDEX: 0}
"""objects the drive acts on that a foreign dictionary (a device file's) may not have, and
the value it acts on then: CiA 402's default quick stop option code 2 (stop, then switch on
disabled) and abort connection option code 1 (fault), no SYNC watchdog"""


class Cia402Drive(Cia301Node):
    """A CiA 402 drive in the cyclic synchronous modes (:data:`CYCLIC_MODES`): what it
    does with each mode's target is the device's (:meth:`apply_target`).

    Compiled (see :class:`Cia301Node`): the synchronous RPDO values are latched per image
    slot (``_tables``: value, insertion order) for the kernel to apply; ``_latched`` reads
    them back as the reference's dict."""

    _last_sync_ns = ctl_property(nk.C_LAST_SYNC_NS, none=True, doc="when the last SYNC came [ns] (None: none yet)")

    def __init__(self, node_id: int, store: ObjectStore, *, realtime: bool = False, fd: bool = False,
                 compiled: bool = False):
        self.state = Ds402State.NOT_READY_TO_SWITCH_ON
        self._error_register = 0
        """0x1001 of the fault in force (0: none): kept across a reset communication"""
        self._last_cw = 0
        self._latched_dict: dict | None = None
        super().__init__(node_id, store, realtime=realtime, fd=fd, compiled=compiled)
        self._absent = {i: v for i, v in OPTION_DEFAULTS.items() if not store.od.has_entry(i, 0)}
        """the ``OPTION_DEFAULTS`` the dictionary has not: index -> the value acted on"""
        self._last_sync_ns = None
        self.store.on_write(CONTROLWORD_INDEX, 0, lambda e, v: self._controlword(v))
        self.store.on_write(MODES_OF_OPERATION_INDEX, 0, self._mode_hook)

    @property
    def _latched(self) -> dict | None:
        """synchronous RPDO values since the last SYNC: (index, sub-index) -> (entry, value),
        in the order the objects were first latched (None: nothing latched)"""
        if not self.compiled:
            return self._latched_dict
        t = self._tables
        slots = sorted((seq, slot) for slot, seq in enumerate(t.lf) if seq)
        if not slots:
            return None
        store = self.store
        return {store.image_keys[slot]: (store.entry_of_slot(slot), t.lv[slot]) for _, slot in slots}

    @_latched.setter
    def _latched(self, value: dict | None) -> None:
        if not self.compiled:
            self._latched_dict = value
            return
        if value:
            raise ValueError("a compiled drive latches RPDO values through on_rpdo only")
        self._tables.latch_first[self._tables.latch_row] = 0
        self._cyc[nk.C_LATCH_SEQ] = 0

    def _latch(self, values) -> None:
        """Compiled: latch synchronous RPDO values per image slot, the latest value of each
        object kept, its first latching's order too (as the reference dict keeps them)."""
        slot_of = self.store.slot
        values = list(values)
        self._latch_values(tuple(slot_of[e.index, e.subindex] for e, _ in values), tuple(v for _, v in values))

    def _latch_values(self, slots: tuple[int, ...], values: tuple[int, ...]) -> None:
        t, cyc = self._tables, self._cyc
        lv, lf = t.lv, t.lf
        seq = cyc[nk.C_LATCH_SEQ]
        for slot, v in zip(slots, values):
            lv[slot] = v
            if not lf[slot]:
                seq += 1
                lf[slot] = seq
        cyc[nk.C_LATCH_SEQ] = seq

    def _latchable_rpdos(self) -> dict:
        """Compiled, with this class's RPDO handling: every valid synchronous RPDO (type
        0..240) that maps no dummy and no BOOLEAN, latched by ``handle`` straight into the
        image slots (one struct unpack and the loop of :meth:`_latch_values`: what the
        generic path does for them, ~5x fewer steps; tests/test_node_kernels.py holds both
        paths to the reference's frames)."""
        if not self.compiled or type(self).on_rpdo is not Cia402Drive.on_rpdo:
            return {}
        slot_of = self.store.slot
        return {cob: (p, p.layout.struct.unpack, tuple(slot_of[k] for k in p.keys))
                for cob, p in self._rpdo_by_cob.items()
                if p.ttype <= 240 and not p.layout.has_boolean and not any(e.index in DUMMY_TYPES for e in p.entries)}

    def _kernel_ready(self) -> bool:
        """Also: in operation enabled, no EMCY pending; the holding controlword noted (a
        latched controlword other than it takes the Python path)."""
        cmd = ds402.decode_controlword(self._last_cw)
        self._cyc[nk.C_NOOP_CW] = self._last_cw if cmd is Command.ENABLE_OPERATION else -1
        return (super()._kernel_ready() and self.state is Ds402State.OPERATION_ENABLED and not self._pending
                and self.store.get(MODES_OF_OPERATION_INDEX) == self.store.get(MODES_DISPLAY_INDEX))

    # ------------------------------------------------------------------ the device's part
    def apply_target(self) -> None:
        """At each SYNC, after the latched RPDOs were applied: act on the target."""

    def sample(self) -> None:
        """Copy the device's actual values into the dictionary (at each SYNC, before SDO)."""

    def on_power_state(self) -> None:
        """The power state changed (``self.state``): e.g. close the brake, drop the torque."""

    def internal_limit(self) -> bool:
        """Statusword bit 11: the device limits its output (current or max torque)."""
        return False

    def mode_status(self) -> int:
        """Statusword bits the device adds for its mode (e.g. bit 13, following error); bit
        12 in operation enabled is the drive's."""
        return 0

    def on_mode(self, old: int, new: int) -> None:
        """The mode display 0x6061 changed from ``old`` to ``new`` (in operation enabled: at
        the SYNC after 0x6060 was written, before :meth:`apply_target`)."""

    # ------------------------------------------------------------------ lifecycle
    def on_boot(self, now_ns: int) -> None:
        self.state = Ds402State.SWITCH_ON_DISABLED  # transitions 0 + 1: self test done
        self._error_register = 0
        self._latched = None
        self._restart_watchdogs()
        self._publish_state()

    def on_reset_communication(self, now_ns: int) -> None:
        """NMT reset communication resets the communication, not the application (CiA 301):
        the power state stays (a drive in operation enabled disables, as when it leaves
        operational, since PDOs stop), and so does a fault: 0x603F keeps its code and the
        reloaded error register 0x1001 shows it again, until a fault reset."""
        self._latched = None
        self._restart_watchdogs()
        if self.state is Ds402State.FAULT:
            self.store.set(ERROR_REGISTER_INDEX, 0, self._error_register)
        if self.state is Ds402State.OPERATION_ENABLED:
            self.state = Ds402State.SWITCH_ON_DISABLED
        self._publish_state()

    def _option(self, index: int) -> int:
        """An object of ``OPTION_DEFAULTS``: the dictionary's value, else its default."""
        absent = self._absent
        return absent[index] if index in absent else self.store.get(index)

    def _mode_hook(self, entry, value):
        self._set_mode(value)

    def _set_mode(self, value: int) -> None:
        """0x6060 written (SDO or RPDO). The drive offers the cyclic synchronous modes and
        "no mode" (0); others are refused (0x06090030). While the drive produces torque a
        switch between the cyclic synchronous modes is taken at the next SYNC (CiA 402: the
        mode display 0x6061 follows then); "no mode" is refused (0x08000022: the drive has
        no mode to continue in). Without torque, 0x6061 follows at once."""
        if value not in (0, *CYCLIC_MODES):
            raise SdoAbortError(Abort.VALUE_RANGE, index=MODES_OF_OPERATION_INDEX, subindex=0)
        if value not in CYCLIC_MODES and self.state.torque_applied:
            raise SdoAbortError(Abort.DEVICE_STATE, index=MODES_OF_OPERATION_INDEX, subindex=0)
        self.store.set(MODES_OF_OPERATION_INDEX, 0, value)
        if not self.state.torque_applied:
            self._follow_mode()
        self._refresh_fast()

    def _follow_mode(self) -> None:
        """The mode display 0x6061 takes the mode 0x6060 (and the device is told)."""
        old, new = self.store.get(MODES_DISPLAY_INDEX), self.store.get(MODES_OF_OPERATION_INDEX)
        if old != new:
            self.store.set(MODES_DISPLAY_INDEX, 0, new)
            self.on_mode(old, new)

    def _apply_rpdo_values(self, values) -> None:
        for e, v in values:
            index = e.index
            if index == CONTROLWORD_INDEX and not e.subindex:
                self._controlword(v)
                self.store.set(CONTROLWORD_INDEX, 0, v)  # 0x6040 holds what came, as by SDO
            elif index == MODES_OF_OPERATION_INDEX and not e.subindex:
                try:
                    self._set_mode(v)
                except SdoAbortError:
                    self.counters["refused_mode"] += 1
            else:
                self.store.set(index, e.subindex, v)

    # ------------------------------------------------------------------ DS402
    def _controlword(self, cw: int) -> None:
        self._transition(cw)
        self._refresh_fast()

    def _transition(self, cw: int) -> None:
        """The CiA 402 transition a controlword asks for (none for a repeat that holds the state)."""
        rising_reset = bool(cw & 0x80) and not self._last_cw & 0x80
        self._last_cw = cw
        cmd = ds402.decode_controlword(cw)
        if cmd is Command.FAULT_RESET and not rising_reset:
            return
        if cmd is None:
            return
        if (self.state, cmd) in _HOLDING:
            return  # holding the current state (a cyclic RPDO repeats it): not a transition
        if cmd is Command.ENABLE_OPERATION and self.store.get(MODES_OF_OPERATION_INDEX) not in CYCLIC_MODES:
            self.counters["refused_transition"] += 1  # no mode of operation to enable in
            return
        try:
            nxt = ds402.ds402_transition(self.state, cmd)
        except ProtocolError:
            self.counters["refused_transition"] += 1
            return
        if nxt is Ds402State.QUICK_STOP_ACTIVE and self._option(QUICK_STOP_OPTION_INDEX) <= 4:
            # quick stop option codes 0-4 end in switch on disabled (transition 12 once the
            # drive stopped: a torque drive drops its torque and closes the brake at once);
            # 5-8 stay in quick stop active until disable voltage or enable operation
            self.state = nxt
            self.on_power_state()
            nxt = Ds402State.SWITCH_ON_DISABLED
        if self.state is Ds402State.FAULT and nxt is Ds402State.SWITCH_ON_DISABLED:
            self._error_register = 0
            self.store.set(ERROR_REGISTER_INDEX, 0, 0)
            self.store.set(ERROR_CODE_INDEX, 0, 0)
            self._comm_errors.clear()
            self._pending.append(self.emcy(EMCY_ERROR_RESET, 0))
        if nxt is Ds402State.OPERATION_ENABLED:
            self._restart_watchdogs()
        self.state = nxt
        self._publish_state()

    def fault(self, code: int, now_ns: int, manufacturer: bytes = b"") -> None:
        """Transition 13: fault reaction (torque off, brake closes), EMCY, then fault."""
        if self.state in (Ds402State.FAULT, Ds402State.FAULT_REACTION_ACTIVE):
            return
        self.state = ds402.fault(self.state)
        reg = ERR_GENERIC | (ERR_COMMUNICATION if code >> 8 == 0x81 or code >> 8 == 0x82 else 0)
        self._error_register = reg
        self.store.set(ERROR_REGISTER_INDEX, 0, reg)
        self.store.set(ERROR_CODE_INDEX, 0, code)
        self._pending.append(self.emcy(code, reg, manufacturer))
        self.on_power_state()
        # 0x605E fault reaction: 0 = disable drive at once; 1/2 = ramp (the torque is already
        # zero in a torque drive, so both end in fault within this cycle)
        self.state = Ds402State.FAULT  # transition 14
        self._publish_state()

    def _publish_state(self) -> None:
        if not self.state.torque_applied:
            self._follow_mode()  # a switch written while the drive produced torque, not yet taken
        extra = ds402.SW_REMOTE | (ds402.SW_INTERNAL_LIMIT if self.internal_limit() else 0) | self.mode_status()
        if self.state is Ds402State.OPERATION_ENABLED and self.store.get(MODES_DISPLAY_INDEX) in CYCLIC_MODES:
            extra |= ds402.SW_TARGET_USED  # the drive follows the target (csp, csv, cst: CiA 402)
        self.store.set(STATUSWORD_INDEX, 0, ds402.statusword(self.state, extra))
        self.on_power_state()
        self._refresh_fast()

    def _publish_internal_limit(self) -> None:
        """Statusword bit 11 follows :meth:`internal_limit` (called by ``sample``)."""
        sw = self.store.get(STATUSWORD_INDEX)
        limited = (sw | ds402.SW_INTERNAL_LIMIT) if self.internal_limit() else (sw & ~ds402.SW_INTERNAL_LIMIT)
        self.store.set(STATUSWORD_INDEX, 0, limited)

    def on_nmt_state(self, state: NmtState, now_ns: int) -> None:
        if state is not NmtState.OPERATIONAL and self.state is Ds402State.OPERATION_ENABLED:
            # leaving operational stops PDOs: the drive disables rather than run open loop
            self.state = Ds402State.SWITCH_ON_DISABLED
            self._publish_state()

    # ------------------------------------------------------------------ cyclic
    def on_rpdo(self, values, now_ns: int, *, synchronous: bool = True) -> None:
        if not synchronous:  # transmission type 0xFE/0xFF: applied on arrival
            self._apply_rpdo_values(values)
            self.apply_target()  # (an EMCY it caused goes out with the next tick)
            return
        # applied at the next SYNC (CiA 301 synchronous RPDO); RPDOs of one cycle merge (a
        # packed torque RPDO and an RPDO1 with a new controlword both count), the latest
        # value of each object wins, as on a device that keeps one buffer per object: held
        # per object, so RPDOs without SYNCs (a stalled or foreign master) cannot pile up
        if self.compiled:
            self._latch(values)
            return
        latched = self._latched
        if latched is None:
            latched = self._latched = {}
        for e, v in values:
            latched[e.index, e.subindex] = (e, v)

    def on_sync(self, now_ns: int) -> list[Frame]:
        self._last_sync_ns = now_ns
        latched = self._latched
        if latched is not None:
            self._apply_rpdo_values(latched.values())
            self._latched = None
        if self.store.get(MODES_OF_OPERATION_INDEX) != self.store.get(MODES_DISPLAY_INDEX):
            self._follow_mode()  # a switch between the cyclic synchronous modes: at this SYNC
            self._publish_state()
        self.apply_target()
        self.sample()
        out, self._pending = self._pending, []
        if out:
            self._refresh_fast()
        return out

    def before_sdo(self) -> None:
        self.sample()  # SDO reads of the actual values between SYNCs see the present state

    # ------------------------------------------------------------------ watchdogs
    def _restart_watchdogs(self) -> None:
        """SYNC and RPDO monitoring start afresh with the first SYNC / RPDO after this."""
        self._last_sync_ns = None
        for p in self._pdos:
            p.last_rx_ns = None

    def check_connections(self, now_ns: int) -> None:
        """Also, while the drive applies torque (operation enabled, quick stop active) in
        NMT operational: SYNC loss against the SYNC watchdog time 0x2010 (while 0x1006 is
        set; EMCY 0x8100) and each valid RPDO's deadline, its event timer 0x1400+n sub 5
        (EMCY 0x8250), each from its first SYNC / RPDO after the drive was enabled. A drive
        without torque has no target to lose, and a master that disables its drives stops
        the cyclic frames first (ours does at its clean stop)."""
        super().check_connections(now_ns)
        if self.nmt is not NmtState.OPERATIONAL or not self.state.torque_applied:
            return
        sync_ms = self._option(SYNC_WATCHDOG_INDEX)
        if sync_ms and self._option(CYCLE_PERIOD_INDEX) and self._last_sync_ns is not None \
                and now_ns - self._last_sync_ns > sync_ms * 1_000_000:
            self._last_sync_ns = None
            self.communication_error(("sync", 0), EMCY_SYNC_LOST, now_ns)
            return
        for p in list(self._rpdo_by_cob.values()):
            timer_ms = self._comm_sub(p, PDO_EVENT_TIMER_SUB)
            if timer_ms and p.last_rx_ns is not None and now_ns - p.last_rx_ns > timer_ms * 1_000_000:
                p.last_rx_ns = None
                self.communication_error(("rpdo", p.comm), EMCY_RPDO_TIMEOUT, now_ns,
                                         (p.comm - RPDO_COMM_INDEX + 1).to_bytes(1, "little"))
                return

    def connection_back(self, what: tuple[str, int]) -> bool:
        """Also: the SYNC (a SYNC came since), an RPDO (it came again)."""
        kind, comm = what
        if kind == "sync":
            return self._last_sync_ns is not None
        if kind == "rpdo":
            return any(p.comm == comm and p.last_rx_ns is not None for p in self._pdos)
        return super().connection_back(what)

    def on_communication_error(self, code: int, now_ns: int, manufacturer: bytes) -> bool:
        """The abort connection option code 0x6007 (CiA 402): 1 fault (EMCY from the fault
        reaction), 2 disable voltage, 3 quick stop, 0 no action on the drive (with 0, 2, 3
        the node sends the EMCY with the communication bit). The reaction is the power
        stage's: in the states without it (switch on disabled, ready to switch on: after a
        clean stop's disable, or before a master enables) there is nothing to stop, and the
        drive does nothing but send the EMCY, so a master's clean stop does not leave its
        drives in fault for the next run."""
        if self.state in (Ds402State.NOT_READY_TO_SWITCH_ON, Ds402State.SWITCH_ON_DISABLED,
                          Ds402State.READY_TO_SWITCH_ON):
            return False
        option = self._option(ABORT_CONNECTION_INDEX)
        if option == ABORT_CONNECTION_FAULT and self.state not in (Ds402State.FAULT,
                                                                   Ds402State.FAULT_REACTION_ACTIVE):
            self.fault(code, now_ns, manufacturer)
            return True
        cmd = {2: Command.DISABLE_VOLTAGE, 3: Command.QUICK_STOP}.get(option)
        if cmd is not None and self.state not in (Ds402State.FAULT, Ds402State.FAULT_REACTION_ACTIVE):
            self._transition(ds402.CONTROLWORD[cmd])
        return False

    def communication_recovered(self, now_ns: int) -> None:
        """A drive in fault keeps its error register until the fault reset."""
        if self.state is not Ds402State.FAULT:
            super().communication_recovered(now_ns)
