"""The master's bring-up and stop (DESIGN 2, issue 3 order): one master per bus, wait for
the nodes, NMT reset, read each joint over SDO, configure heartbeats, watchdogs and PDO
mappings, NMT start, CiA 402 enable; the clean stop (brakes, disable, NMT stop).

:class:`BringUp` is one service of :class:`~drivers.master.driver.ArmDriver` over its
:class:`~drivers.master.link.Link`: it drives the other three through their methods (the
SDO client's transfers, the node monitor's NMT and boot-ups, the cyclic exchange's
receive side, torques and SYNC) and hands the exchange what it read (scales, jump
limits, the first positions). Every wait is timed by the link's clock (ns).
"""
from __future__ import annotations

from typing import Callable, Iterable, Sequence

from drivers.bus import profile_mismatch, sole_master
from drivers.errors import BusBusyError, BusError, DriverError, NodeFault, NodeTimeout, ProtocolError
from drivers.master.cyclic import CyclicExchange
from drivers.master.link import Link
from drivers.master.monitor import NodeMonitor
from drivers.master.sdo_client import SdoClient
from drivers.master.state import JointInfo
from drivers.protocol import codec as c
from drivers.protocol import ds402
from drivers.protocol.codec import DataType, MappingEntry
from drivers.protocol.constants import (
    COB_NMT, COB_SYNC, MASTER_NODE_ID, NmtCommand, emcy_meaning, heartbeat_cob, rpdo_cob, tpdo_cob,
)
from drivers.protocol.ds402 import Command, Ds402State
from drivers.protocol.od import (
    DEVICE_TYPE_FT, DEVICE_TYPE_HUB, DEVICE_TYPE_JOINT, FT_PRODUCT_CODE, FT_TPDO1_MAP, FT_TPDO2_EVERY, FT_TPDO2_MAP,
    HUB_JOINT_IDS_INDEX, HUB_PRODUCT_CODE, JOINT_RPDO1_MAP, JOINT_TPDO1_MAP, JOINT_TPDO2_MAP, MODE_CST,
    PDO_COB_INVALID, PDO_EVENT_TIMER_SUB, SYNC_WATCHDOG_INDEX, hub_tpdo_map,
)
from drivers.protocol.sdo import DownloadTransfer

U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
I8, I32 = DataType.INTEGER8, DataType.INTEGER32


class BringUp:
    """Bring-up to "operation enabled", quick stop and clean shutdown.

    ``wait(timeout_s)``: the driver's pump (frames handled, its heartbeat going on)."""

    def __init__(self, link: Link, sdo: SdoClient, monitor: NodeMonitor, exchange: CyclicExchange,
                 wait: Callable[[float], None], *, boot_timeout_s: float, rpdo_timeout_ms: int,
                 sync_watchdog_ms: int):
        self._link, self._sdo, self._monitor, self._exchange, self._wait = link, sdo, monitor, exchange, wait
        self.boot_timeout_s = boot_timeout_s
        self.rpdo_timeout_ms = int(rpdo_timeout_ms)
        """the joints' RPDO event timer (0x1400+n sub 5), written at bring-up (real time)"""
        self.sync_watchdog_ms = int(sync_watchdog_ms)
        """the joints' SYNC watchdog (0x2010), written at bring-up (real time)"""
        self.joints: list[JointInfo] = []
        """what bring-up read from each joint"""
        self.enabled = False
        """the drives were enabled by bring-up and not yet shut down"""

    # ------------------------------------------------------------------ bring-up
    def wait_for_nodes(self, timeout_s: float | None = None, *, bootup_only: bool = False) -> None:
        """Wait until every node has sent a boot-up (or, unless ``bootup_only``, a heartbeat)."""
        link = self._link
        timeout_s = self.boot_timeout_s if timeout_s is None else timeout_s
        deadline = link.clock() + int(timeout_s * 1e9)
        while True:
            seen = self._monitor.heard(bootup_only=bootup_only)
            missing = [n for n in link.node_ids if n not in seen]
            if not missing:
                return
            left = deadline - link.clock()
            if left <= 0:
                what = "boot-up message" if bootup_only else "boot-up or heartbeat"
                raise NodeTimeout(
                    f"node{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} sent no "
                    f"{what} within {timeout_s:g} s: check power, wiring/bus spec and node ids "
                    f"(expected {', '.join(map(str, link.node_ids))}){link.hub_note(missing)}", link.lose(missing))
            self._wait(min(left * 1e-9, 0.05))

    def check_no_other_master(self, listen_s: float = 0.3) -> None:
        """One controller per bus: listen before sending anything; a SYNC, an NMT command or
        a master heartbeat (0x77F) heard now comes from another master (our own frames
        cannot echo yet: nothing has been sent). Raises :class:`BusBusyError`. Not on a bus
        that cannot carry another master (:func:`drivers.bus.sole_master`: the in-process
        lock-step bus, whose far end is the simulated arm alone)."""
        link = self._link
        if sole_master(link.bus):
            return
        master_hb = heartbeat_cob(MASTER_NODE_ID)
        deadline = link.clock() + int(listen_s * 1e9)
        while (left := deadline - link.clock()) > 0:
            msg = link.recv(left * 1e-9)
            if msg is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            if msg.is_fd != link.fd:  # the profiles are never mixed on one bus
                raise BusError(f"master: {profile_mismatch(msg, link.fd)}")
            cob = msg.arbitration_id
            if cob in (COB_SYNC, COB_NMT, master_hb):
                what = {COB_SYNC: f"a SYNC (0x{COB_SYNC:03X})", COB_NMT: f"an NMT command (0x{COB_NMT:03X})"}.get(
                    cob, f"a master heartbeat (0x{master_hb:03X})")
                raise BusBusyError(f"another master is active on this bus: {what} was heard before this "
                                   "controller sent anything; one controller per bus (stop the other "
                                   "daemon or use another channel)")
            self._exchange.dispatch(msg, link.clock())  # boot-ups and heartbeats of the nodes still count

    def bring_up(self, *, check_master: bool = True, enable: bool = True) -> list[JointInfo]:
        """Full bring-up to "operation enabled" (DESIGN 2 / issue 3 order); with
        ``enable=False`` up to NMT operational with the drives not enabled (brakes closed):
        :meth:`enable` then opens them (``controller.robot``'s configure / activate)."""
        link, exchange, monitor = self._link, self._exchange, self._monitor
        if check_master:
            self.check_no_other_master()
        self.wait_for_nodes()
        monitor.forget_boot_ups()
        monitor.command(NmtCommand.RESET_COMMUNICATION)
        self.wait_for_nodes(bootup_only=True)
        # the EMCYs from before the reset are history: a drive fault still in force (a
        # reset communication keeps it) is read from the joint itself (_fault_left)
        monitor.emcy_events.clear()
        self.joints = []
        for nid in link.joint_ids:
            self.joints.append(self._read_joint(nid))
        exchange.scales = [j.torque_scale for j in self.joints]
        # a position step no joint can make in one period at 2x its velocity limit (+1 mrad)
        exchange.jump_limit = [2.0 * j.velocity_max * link.period_ns * 1e-9 + 1e-3 for j in self.joints]
        for nid in link.node_ids:
            self._configure_common(nid)
        for nid in link.joint_ids:
            self._configure_joint(nid)
        if link.ft_id is not None:
            self._configure_ft(link.ft_id)
        if link.hub_id is not None:
            self._configure_hub(link.hub_id)
        monitor.command(NmtCommand.START)
        # a valid "last value" before the first TPDO
        q = [c.position_from_counts(self._sdo.read_value(nid, 0x6064, 0, I32)) for nid in link.joint_ids]
        dq = [c.velocity_from_counts(self._sdo.read_value(nid, 0x606C, 0, I32)) for nid in link.joint_ids]
        exchange.start(q, dq)
        if enable:
            self.enable()
        return self.joints

    def enable(self) -> None:
        """Every joint to "operation enabled", after :meth:`bring_up` with ``enable=False``.
        The enable last: from here the brakes are open, so the caller's first SYNC should
        follow at once (the daemon warms up before bring-up)."""
        if not self.joints:
            raise DriverError("enable before bring-up: no joint configured (bring_up(enable=False) first)")
        # enabled before the first joint is: a refusal part-way leaves the joints before it
        # enabled (brakes open), and the shutdown (``with``, the daemon's stop) must know it
        self.enabled = True
        for nid in self._link.joint_ids:
            self.enable_joint(nid)

    def _read_joint(self, nid: int) -> JointInfo:
        dev = self._sdo.read_value(nid, 0x1000)
        if dev & 0xFFFF != DEVICE_TYPE_JOINT & 0xFFFF:
            raise ProtocolError(f"node {nid}: device type 0x{dev:08X} is not a CiA 402 drive "
                                f"(expected low 16 bits 0x{DEVICE_TYPE_JOINT & 0xFFFF:04X}); wrong node id?")
        fault = self._fault_left(nid)
        motor = self._sdo.read_value(nid, 0x6091, 1)
        shaft = self._sdo.read_value(nid, 0x6091, 2)
        if shaft == 0:
            raise ProtocolError(f"node {nid}: gear ratio 0x6091 has 0 shaft revolutions")
        return JointInfo(
            node_id=nid, gear_ratio=motor / shaft,
            torque_scale=self._sdo.read_value(nid, 0x2000) * 1e-6,  # uN m/count -> N m/count
            rated_torque=self._sdo.read_value(nid, 0x6076) * 1e-3,  # mN m -> N m
            position_min=c.position_from_counts(self._sdo.read_value(nid, 0x607D, 1, I32)),
            position_max=c.position_from_counts(self._sdo.read_value(nid, 0x607D, 2, I32)),
            velocity_max=c.velocity_from_counts(self._sdo.read_value(nid, 0x607F)),
            name=self._sdo.read(nid, 0x1008).decode("ascii", "replace"),
            fault_at_start=fault,
        )

    def _fault_left(self, nid: int) -> int | None:
        """A fault the joint is still in after the reset communication (left from the last
        run: a reset communication does not clear it, CiA 301): its error code 0x603F,
        reported in :attr:`JointInfo.fault_at_start` and cleared here explicitly by a fault
        reset (rising edge of controlword bit 7); NodeFault if the drive stays in fault."""
        if self.joint_state(nid) is not Ds402State.FAULT:
            return None
        code = self._sdo.read_value(nid, 0x603F, 0, U16)
        for cw in (ds402.CONTROLWORD[Command.DISABLE_VOLTAGE], ds402.CONTROLWORD[Command.FAULT_RESET]):
            self._sdo.write_value(nid, 0x6040, 0, U16, cw)
        if self.joint_state(nid) is Ds402State.FAULT:
            raise NodeFault(f"node {nid}: in fault at bring-up (0x603F = 0x{code:04X}, {emcy_meaning(code)}, "
                            "left from the last run) and a fault reset did not clear it", node_id=nid)
        return code

    def _configure_common(self, nid: int) -> None:
        link = self._link
        self._sdo.write_value(nid, 0x1017, 0, U16, link.heartbeat_ms)
        # consume the master's heartbeat (produced every heartbeat_ms): one may be late
        self._sdo.write_value(nid, 0x1016, 1, U32, MASTER_NODE_ID << 16 | min(0xFFFF, link.heartbeat_consumer_ms))
        self._sdo.write_value(nid, 0x1006, 0, U32, link.period_ns // 1000)

    def _map_pdo(self, nid: int, comm: int, mapping: int, entries: Iterable[MappingEntry],
                 cob: int, ttype: int, sync_start: int | None = None) -> None:
        """CiA 301 mapping procedure: invalidate, clear, write entries, set count, validate
        (``sync_start``: a TPDO's SYNC start value, sub 6, written while it is invalid)."""
        entries = list(entries)
        self._sdo.write_value(nid, comm, 1, U32, PDO_COB_INVALID | cob)
        self._sdo.write_value(nid, mapping, 0, U8, 0)
        for k, e in enumerate(entries, 1):
            self._sdo.write_value(nid, mapping, k, U32, e.to_u32())
        self._sdo.write_value(nid, mapping, 0, U8, len(entries))
        self._sdo.write_value(nid, comm, 2, U8, ttype)
        if sync_start is not None:
            self._sdo.write_value(nid, comm, 6, U8, sync_start)
        self._sdo.write_value(nid, comm, 1, U32, cob)

    def _configure_joint(self, nid: int) -> None:
        link = self._link
        if link.hub_id is None:
            self._map_pdo(nid, 0x1800, 0x1A00, JOINT_TPDO1_MAP, tpdo_cob(1, nid), 1)
        else:  # the CAN FD arm hub sends this joint's q, dq, tau: its own TPDO1 is switched off (CiA 301 valid bit)
            self._sdo.write_value(nid, 0x1800, 1, U32, PDO_COB_INVALID | tpdo_cob(1, nid))
        self._map_pdo(nid, 0x1801, 0x1A01, JOINT_TPDO2_MAP, tpdo_cob(2, nid), 0)
        if link.fd:  # RPDO1 = this joint's slot (controlword + torque) of the CAN FD arm RPDO
            slot = link.joint_ids.index(nid)
            dummy = MappingEntry(int(DataType.UNSIGNED32), 0, 32)  # another joint's 4 bytes
            entries = [dummy] * slot + JOINT_RPDO1_MAP + [dummy] * (len(link.joint_ids) - slot - 1)
            self._map_pdo(nid, 0x1400, 0x1600, entries, link.fd_rpdo_cob_id, 1)
        else:
            self._map_pdo(nid, 0x1400, 0x1600, JOINT_RPDO1_MAP, rpdo_cob(1, nid), 1)
        # deadline monitoring (real time): on the RPDO that carries the torque every cycle;
        # with packed RPDOs, RPDO1 goes out only when the controlword changes
        rpdo_ms = 0 if link.lockstep else self.rpdo_timeout_ms
        self._sdo.write_value(nid, 0x1400, PDO_EVENT_TIMER_SUB, U16, 0 if link.packed_rpdo else rpdo_ms)
        self._sdo.write_value(nid, SYNC_WATCHDOG_INDEX, 0, U16, 0 if link.lockstep else self.sync_watchdog_ms)
        if link.packed_rpdo:  # RPDO2 = this joint's slot of a packed torque frame
            i = link.joint_ids.index(nid)
            frame, slot = divmod(i, 4)
            in_frame = min(4, len(link.joint_ids) - 4 * frame)
            dummy = MappingEntry(int(DataType.INTEGER16), 0, 16)
            entries = [dummy] * slot + [MappingEntry(0x2003, 0, 16)] + [dummy] * (in_frame - slot - 1)
            self._map_pdo(nid, 0x1401, 0x1601, entries, link.packed_cob_ids[frame], 1)
            self._sdo.write_value(nid, 0x1401, PDO_EVENT_TIMER_SUB, U16, rpdo_ms)
        self._sdo.write_value(nid, 0x6060, 0, I8, MODE_CST)
        self._sdo.write_value(nid, 0x6072, 0, U16, 1000)

    def _configure_ft(self, nid: int) -> None:
        dev, product = self._sdo.read_value(nid, 0x1000), self._sdo.read_value(nid, 0x1018, 2)
        if dev != DEVICE_TYPE_FT or product != FT_PRODUCT_CODE:
            raise ProtocolError(f"node {nid}: device type 0x{dev:08X}, product code 0x{product:08X} is not the F/T "
                                f"sensor (expected 0x{DEVICE_TYPE_FT:08X}, 0x{FT_PRODUCT_CODE:08X}); wrong "
                                "robot.ft_node_id?")
        self._map_pdo(nid, 0x1800, 0x1A00, FT_TPDO1_MAP, tpdo_cob(1, nid), 1)
        # every 4th SYNC from the one with counter 4 on: the SYNCs whose counter is a multiple
        # of 4 (0x1019 = 240), which the exchange awaits it at
        self._map_pdo(nid, 0x1801, 0x1A01, FT_TPDO2_MAP, tpdo_cob(2, nid), FT_TPDO2_EVERY, sync_start=FT_TPDO2_EVERY)

    def _configure_hub(self, nid: int) -> None:
        """The CAN FD arm hub: checked to be one (device type, product code) carrying exactly
        this arm's joints in joint order (0x2203), then its TPDO1 mapped (the CiA 301
        procedure, 3 entries per joint, CiA 1301 allows 64) to every SYNC."""
        dev, product = self._sdo.read_value(nid, 0x1000), self._sdo.read_value(nid, 0x1018, 2)
        if dev != DEVICE_TYPE_HUB or product != HUB_PRODUCT_CODE:
            raise ProtocolError(f"node {nid}: device type 0x{dev:08X}, product code 0x{product:08X} is not the CAN FD "
                                f"arm hub (expected 0x{DEVICE_TYPE_HUB:08X}, 0x{HUB_PRODUCT_CODE:08X}); wrong "
                                "bus.fd_hub_node_id?")
        n = self._sdo.read_value(nid, HUB_JOINT_IDS_INDEX, 0, U8)
        carried = [self._sdo.read_value(nid, HUB_JOINT_IDS_INDEX, k, U8) for k in range(1, n + 1)]
        joint_ids = self._link.joint_ids
        if carried != list(joint_ids):
            raise ProtocolError(f"node {nid}: the CAN FD arm hub carries joints {carried} (0x{HUB_JOINT_IDS_INDEX:04X}), "
                                f"expected this arm's {list(joint_ids)} in joint order")
        self._map_pdo(nid, 0x1800, 0x1A00, hub_tpdo_map(len(joint_ids)), tpdo_cob(1, nid), 1)

    def joint_state(self, nid: int) -> Ds402State:
        return ds402.state_from_statusword(self._sdo.read_value(nid, 0x6041, 0, U16))

    def enable_joint(self, nid: int) -> None:
        """Drive one joint to operation enabled through the CiA 402 state machine (SDO)."""
        state = self.joint_state(nid)
        for cmd in ds402.path_to_enabled(state):
            self._sdo.write_value(nid, 0x6040, 0, U16, ds402.CONTROLWORD[cmd])
        final = self.joint_state(nid)
        if final is not Ds402State.OPERATION_ENABLED:
            raise NodeFault(f"node {nid}: CiA 402 enable stopped in '{final.value}' "
                            f"(started in '{state.value}'); check 0x6060 mode and 0x603F error code",
                            node_id=nid)
        self._exchange.note_statusword(self._link.joint_ids.index(nid), ds402.statusword(final))

    # ------------------------------------------------------------------ stopping
    def quick_stop(self) -> None:
        """CiA 402 quick stop on every joint (torque off, brake closes), without waiting on
        any node: the quick-stop controlword goes out in every joint's RPDO and a SYNC
        makes the nodes latch it (a lost node cannot delay the others)."""
        exchange = self._exchange
        try:
            exchange.send_torques([0.0] * len(self._link.joint_ids), controlword=ds402.CONTROLWORD[Command.QUICK_STOP])
            exchange.sync()
        except DriverError:
            pass

    def shutdown(self, hold_torque: Sequence[float] | None = None, *, sdo_timeout_s: float | None = None) -> list[str]:
        """Clean stop: hold, close the brakes (CiA 402 shutdown), disable voltage, NMT stop.

        Returns the problems met. The controlword SDOs go to every joint still heard at
        once (the stop waits at most ``sdo_timeout_s``, default the SDO client's timeout, per
        step, not per node; after a fault give a short one); a node a NodeTimeout named and not heard since gets none.
        The hold torques and the NMT stop are unconfirmed: sent once, to all."""
        link, exchange = self._link, self._exchange
        problems: list[str] = []
        if self.enabled and hold_torque is not None:
            try:
                exchange.send_torques(hold_torque)
                exchange.sync()
            except DriverError as exc:
                problems.append(str(exc))
        gone = [nid for nid in link.joint_ids if not link.still_heard(nid)]
        if gone:
            problems.append(f"node{'s' if len(gone) > 1 else ''} {', '.join(map(str, gone))}: not heard since "
                            "they were lost, no SDO sent (quick stop and NMT stop go to all)")
        for cmd in (Command.SHUTDOWN, Command.DISABLE_VOLTAGE):
            data = c.pack_value(U16, ds402.CONTROLWORD[cmd])
            try:
                errors = self._sdo.each({nid: DownloadTransfer(0x6040, 0, data, node_id=nid)
                                         for nid in link.joint_ids if link.still_heard(nid)}, sdo_timeout_s)
            except DriverError as exc:
                problems.append(f"{cmd.value}: {exc}")
                break
            problems.extend(f"node {nid}: {cmd.value}: {exc}" for nid, exc in errors.items())
        try:
            self._monitor.command(NmtCommand.STOP)
        except DriverError as exc:
            problems.append(str(exc))
        self.enabled = False
        return problems
