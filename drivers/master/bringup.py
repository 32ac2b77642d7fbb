"""The master's bring-up and stop (DESIGN 2, issue 3 order): one master per bus, wait for
the nodes, NMT reset, read each joint over SDO, configure heartbeats, watchdogs and PDO
mappings, NMT start, CiA 402 enable; the clean stop (brakes, disable, NMT stop).

:class:`BringUp` is one half of :class:`~drivers.master.driver.ArmDriver` (the state it
works on is set up in ``ArmDriver.__init__``); it drives the SDO client transfers of
:mod:`drivers.protocol.sdo` over the bus, waiting on the receive side of
:class:`~drivers.master.cyclic.CyclicExchange`. Every wait is timed by the driver's clock (ns).
"""
from __future__ import annotations

from typing import Iterable, Sequence

from drivers.bus import profile_mismatch
from drivers.errors import BusBusyError, BusError, DriverError, NodeFault, NodeTimeout, ProtocolError, SdoAbortError
from drivers.master.state import JointInfo
from drivers.protocol import codec as c
from drivers.protocol import ds402
from drivers.protocol.codec import DataType, Frame, MappingEntry
from drivers.protocol.constants import (
    COB_NMT, COB_SYNC, MASTER_NODE_ID, Abort, NmtCommand, heartbeat_cob, rpdo_cob, sdo_rx_cob, tpdo_cob,
)
from drivers.protocol.ds402 import Command, Ds402State
from drivers.protocol.od import (
    DEVICE_TYPE_FT, DEVICE_TYPE_HUB, DEVICE_TYPE_JOINT, FT_TPDO1_MAP, FT_TPDO2_EVERY, FT_TPDO2_MAP,
    HUB_JOINT_IDS_INDEX, HUB_PRODUCT_CODE, JOINT_RPDO1_MAP, JOINT_TPDO1_MAP, JOINT_TPDO2_MAP, MODE_CST,
    PDO_COB_INVALID, PDO_EVENT_TIMER_SUB, SYNC_WATCHDOG_INDEX, hub_tpdo_map,
)
from drivers.protocol.sdo import ClientTransfer, DownloadTransfer, UploadTransfer

U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
I8, I32 = DataType.INTEGER8, DataType.INTEGER32


class BringUp:
    """SDO client, bring-up to "operation enabled", quick stop and clean shutdown."""

    # ------------------------------------------------------------------ SDO
    def _sdo(self, node: int, transfer: ClientTransfer) -> bytes | None:
        error = self._sdo_each({node: transfer}).get(node)
        if error is not None:
            raise error
        return transfer.result

    def _sdo_each(self, transfers: dict[int, ClientTransfer]) -> dict[int, DriverError]:
        """Run one SDO transfer per node, all at once (each node's server answers only its
        own): the wait is that of the slowest node, at most the SDO timeout per step, not
        the sum over the nodes. Returns the error of each node that failed (a node that
        timed out is marked lost, see :meth:`_still_heard`); a refused send raises BusError."""
        timeout_ns = int(self.sdo_timeout_s * 1e9)
        errors: dict[int, DriverError] = {}
        deadline: dict[int, int] = {}
        for node, transfer in transfers.items():
            self._sdo_pending.pop(node, None)
            self._send(Frame(sdo_rx_cob(node), transfer.first()))
            deadline[node] = self.clock() + timeout_ns
        while deadline:
            for node in list(deadline):
                transfer = transfers[node]
                if self._sdo_pending.get(node):
                    try:
                        req = transfer.step(self._sdo_pending[node].pop(0))
                    except SdoAbortError as exc:
                        if exc.node_id is None:
                            exc.node_id = node
                        errors[node] = exc
                        del deadline[node]
                        continue
                    if req is None:
                        del deadline[node]
                    else:
                        self._send(Frame(sdo_rx_cob(node), req))
                        deadline[node] = self.clock() + timeout_ns
                elif self.clock() >= deadline[node]:
                    del deadline[node]
                    self._send(Frame(sdo_rx_cob(node), transfer.abort_request(Abort.TIMEOUT)))
                    errors[node] = NodeTimeout(
                        f"node {node}: no SDO answer within {self.sdo_timeout_s * 1000:.0f} ms for "
                        f"0x{transfer.index:04X}:{transfer.subindex:02X} (is the node powered and "
                        "on this bus, with this node id?)", self._lose((node,)))
            if deadline:
                self._pump(min(0.05, max(0, min(deadline.values()) - self.clock()) * 1e-9))
        return errors

    def sdo_read(self, node: int, index: int, subindex: int = 0) -> bytes:
        return self._sdo(node, UploadTransfer(index, subindex, node_id=node))

    def sdo_write(self, node: int, index: int, subindex: int, data: bytes) -> None:
        self._sdo(node, DownloadTransfer(index, subindex, data, node_id=node))

    def _read_u(self, node: int, index: int, sub: int = 0, dtype: DataType = U32) -> int:
        raw = self.sdo_read(node, index, sub)
        try:
            return c.unpack_value(dtype, raw)
        except ProtocolError as exc:
            raise ProtocolError(f"node {node}: 0x{index:04X}:{sub:02X}: {exc}") from None

    def _write(self, node: int, index: int, sub: int, dtype: DataType, value: int) -> None:
        self.sdo_write(node, index, sub, c.pack_value(dtype, value))

    # ------------------------------------------------------------------ bring-up
    def wait_for_nodes(self, timeout_s: float | None = None, *, bootup_only: bool = False) -> None:
        """Wait until every node has sent a boot-up (or, unless ``bootup_only``, a heartbeat)."""
        timeout_s = self.boot_timeout_s if timeout_s is None else timeout_s
        deadline = self.clock() + int(timeout_s * 1e9)
        while True:
            seen = self._booted if bootup_only else (self._booted | set(self._last_seen_ns))
            missing = [n for n in self.node_ids if n not in seen]
            if not missing:
                return
            left = deadline - self.clock()
            if left <= 0:
                what = "boot-up message" if bootup_only else "boot-up or heartbeat"
                raise NodeTimeout(
                    f"node{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} sent no "
                    f"{what} within {timeout_s:g} s: check power, wiring/bus spec and node ids "
                    f"(expected {', '.join(map(str, self.node_ids))}){self._hub_note(missing)}", self._lose(missing))
            self._pump(min(left * 1e-9, 0.05))

    def check_no_other_master(self, listen_s: float = 0.3) -> None:
        """One controller per bus: listen before sending anything; a SYNC, an NMT command or
        a master heartbeat (0x77F) heard now comes from another master (our own frames
        cannot echo yet: nothing has been sent). Raises :class:`BusBusyError`."""
        master_hb = heartbeat_cob(MASTER_NODE_ID)
        deadline = self.clock() + int(listen_s * 1e9)
        while (left := deadline - self.clock()) > 0:
            msg = self._recv(left * 1e-9)
            if msg is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            if msg.is_fd != self.fd:  # the profiles are never mixed on one bus
                raise BusError(f"controller: {profile_mismatch(msg, self.fd)}")
            cob = msg.arbitration_id
            if cob in (COB_SYNC, COB_NMT, master_hb):
                what = {COB_SYNC: f"a SYNC (0x{COB_SYNC:03X})", COB_NMT: f"an NMT command (0x{COB_NMT:03X})"}.get(
                    cob, f"a master heartbeat (0x{master_hb:03X})")
                raise BusBusyError(f"another master is active on this bus: {what} was heard before this "
                                   "controller sent anything; one controller per bus (stop the other "
                                   "daemon or use another channel)")
            self._dispatch(msg, self.clock())  # boot-ups and heartbeats of the nodes still count

    def bring_up(self, *, check_master: bool = True, enable: bool = True) -> list[JointInfo]:
        """Full bring-up to "operation enabled" (DESIGN 2 / issue 3 order); with
        ``enable=False`` up to NMT operational with the drives not enabled (brakes closed):
        :meth:`enable` then opens them (``controller.robot``'s configure / activate)."""
        if check_master:
            self.check_no_other_master()
        self.wait_for_nodes()
        self._booted.clear()
        self._send(c.encode_nmt(NmtCommand.RESET_COMMUNICATION, 0))
        self.wait_for_nodes(bootup_only=True)
        self.joints = []
        for nid in self.joint_ids:
            self.joints.append(self._read_joint(nid))
        self._scales = [j.torque_scale for j in self.joints]
        # a position step no joint can make in one period at 2x its velocity limit (+1 mrad)
        self._jump_limit = [2.0 * j.velocity_max * self.period_ns * 1e-9 + 1e-3 for j in self.joints]
        for nid in self.node_ids:
            self._configure_common(nid)
        for nid in self.joint_ids:
            self._configure_joint(nid)
        if self.ft_id is not None:
            self._configure_ft(self.ft_id)
        if self.hub_id is not None:
            self._configure_hub(self.hub_id)
        self._send(c.encode_nmt(NmtCommand.START, 0))
        for i, nid in enumerate(self.joint_ids):  # a valid "last value" before the first TPDO
            self._q[i] = c.position_from_counts(self._read_u(nid, 0x6064, 0, I32))
            self._dq[i] = c.velocity_from_counts(self._read_u(nid, 0x606C, 0, I32))
        self._cycle = -1
        if enable:
            self.enable()
        return self.joints

    def enable(self) -> None:
        """Every joint to "operation enabled", after :meth:`bring_up` with ``enable=False``.
        The enable last: from here the brakes are open, so the caller's first SYNC should
        follow at once (the daemon warms up before bring-up)."""
        if not self.joints:
            raise DriverError("enable before bring-up: no joint configured (bring_up(enable=False) first)")
        for nid in self.joint_ids:
            self.enable_joint(nid)
        self._enabled = True

    def _read_joint(self, nid: int) -> JointInfo:
        dev = self._read_u(nid, 0x1000)
        if dev & 0xFFFF != DEVICE_TYPE_JOINT & 0xFFFF:
            raise ProtocolError(f"node {nid}: device type 0x{dev:08X} is not a CiA 402 drive "
                                f"(expected low 16 bits 0x{DEVICE_TYPE_JOINT & 0xFFFF:04X}); wrong node id?")
        motor = self._read_u(nid, 0x6091, 1)
        shaft = self._read_u(nid, 0x6091, 2)
        if shaft == 0:
            raise ProtocolError(f"node {nid}: gear ratio 0x6091 has 0 shaft revolutions")
        return JointInfo(
            node_id=nid, gear_ratio=motor / shaft,
            torque_scale=self._read_u(nid, 0x2000) * 1e-6,  # uN m/count -> N m/count
            rated_torque=self._read_u(nid, 0x6076) * 1e-3,  # mN m -> N m
            position_min=c.position_from_counts(self._read_u(nid, 0x607D, 1, I32)),
            position_max=c.position_from_counts(self._read_u(nid, 0x607D, 2, I32)),
            velocity_max=c.velocity_from_counts(self._read_u(nid, 0x607F)),
            name=self.sdo_read(nid, 0x1008).decode("ascii", "replace"),
        )

    def _configure_common(self, nid: int) -> None:
        self._write(nid, 0x1017, 0, U16, self.heartbeat_ms)
        # consume the master's heartbeat (produced every heartbeat_ms): one may be late
        self._write(nid, 0x1016, 1, U32, MASTER_NODE_ID << 16 | min(0xFFFF, self.heartbeat_consumer_ms))
        self._write(nid, 0x1006, 0, U32, self.period_ns // 1000)

    def _map_pdo(self, nid: int, comm: int, mapping: int, entries: Iterable[MappingEntry],
                 cob: int, ttype: int) -> None:
        """CiA 301 mapping procedure: invalidate, clear, write entries, set count, validate."""
        entries = list(entries)
        self._write(nid, comm, 1, U32, PDO_COB_INVALID | cob)
        self._write(nid, mapping, 0, U8, 0)
        for k, e in enumerate(entries, 1):
            self._write(nid, mapping, k, U32, e.to_u32())
        self._write(nid, mapping, 0, U8, len(entries))
        self._write(nid, comm, 2, U8, ttype)
        self._write(nid, comm, 1, U32, cob)

    def _configure_joint(self, nid: int) -> None:
        if self.hub_id is None:
            self._map_pdo(nid, 0x1800, 0x1A00, JOINT_TPDO1_MAP, tpdo_cob(1, nid), 1)
        else:  # the CAN FD arm hub sends this joint's q, dq, tau: its own TPDO1 is switched off (CiA 301 valid bit)
            self._write(nid, 0x1800, 1, U32, PDO_COB_INVALID | tpdo_cob(1, nid))
        self._map_pdo(nid, 0x1801, 0x1A01, JOINT_TPDO2_MAP, tpdo_cob(2, nid), 0)
        if self.fd:  # RPDO1 = this joint's slot (controlword + torque) of the CAN FD arm RPDO
            slot = self.joint_ids.index(nid)
            dummy = MappingEntry(int(DataType.UNSIGNED32), 0, 32)  # another joint's 4 bytes
            entries = [dummy] * slot + JOINT_RPDO1_MAP + [dummy] * (len(self.joint_ids) - slot - 1)
            self._map_pdo(nid, 0x1400, 0x1600, entries, self.fd_rpdo_cob_id, 1)
        else:
            self._map_pdo(nid, 0x1400, 0x1600, JOINT_RPDO1_MAP, rpdo_cob(1, nid), 1)
        # deadline monitoring (real time): on the RPDO that carries the torque every cycle;
        # with packed RPDOs, RPDO1 goes out only when the controlword changes
        rpdo_ms = 0 if self.lockstep else self.rpdo_timeout_ms
        self._write(nid, 0x1400, PDO_EVENT_TIMER_SUB, U16, 0 if self.packed_rpdo else rpdo_ms)
        self._write(nid, SYNC_WATCHDOG_INDEX, 0, U16, 0 if self.lockstep else self.sync_watchdog_ms)
        if self.packed_rpdo:  # RPDO2 = this joint's slot of a packed torque frame
            i = self.joint_ids.index(nid)
            frame, slot = divmod(i, 4)
            in_frame = min(4, len(self.joint_ids) - 4 * frame)
            dummy = MappingEntry(int(DataType.INTEGER16), 0, 16)
            entries = [dummy] * slot + [MappingEntry(0x2003, 0, 16)] + [dummy] * (in_frame - slot - 1)
            self._map_pdo(nid, 0x1401, 0x1601, entries, self.packed_cob_ids[frame], 1)
            self._write(nid, 0x1401, PDO_EVENT_TIMER_SUB, U16, rpdo_ms)
        self._write(nid, 0x6060, 0, I8, MODE_CST)
        self._write(nid, 0x6072, 0, U16, 1000)

    def _configure_ft(self, nid: int) -> None:
        dev = self._read_u(nid, 0x1000)
        if dev & 0xFFFF != DEVICE_TYPE_FT & 0xFFFF:
            raise ProtocolError(f"node {nid}: device type 0x{dev:08X} is not the F/T sensor "
                                f"(expected low 16 bits 0x{DEVICE_TYPE_FT & 0xFFFF:04X})")
        self._map_pdo(nid, 0x1800, 0x1A00, FT_TPDO1_MAP, tpdo_cob(1, nid), 1)
        self._map_pdo(nid, 0x1801, 0x1A01, FT_TPDO2_MAP, tpdo_cob(2, nid), FT_TPDO2_EVERY)

    def _configure_hub(self, nid: int) -> None:
        """The CAN FD arm hub: checked to be one (device type, product code) carrying exactly
        this arm's joints in joint order (0x2203), then its TPDO1 mapped (the CiA 301
        procedure, 3 entries per joint, CiA 1301 allows 64) to every SYNC."""
        dev, product = self._read_u(nid, 0x1000), self._read_u(nid, 0x1018, 2)
        if dev != DEVICE_TYPE_HUB or product != HUB_PRODUCT_CODE:
            raise ProtocolError(f"node {nid}: device type 0x{dev:08X}, product code 0x{product:08X} is not the CAN FD "
                                f"arm hub (expected 0x{DEVICE_TYPE_HUB:08X}, 0x{HUB_PRODUCT_CODE:08X}); wrong "
                                "bus.fd_hub_node_id?")
        n = self._read_u(nid, HUB_JOINT_IDS_INDEX, 0, U8)
        carried = [self._read_u(nid, HUB_JOINT_IDS_INDEX, k, U8) for k in range(1, n + 1)]
        if carried != list(self.joint_ids):
            raise ProtocolError(f"node {nid}: the CAN FD arm hub carries joints {carried} (0x{HUB_JOINT_IDS_INDEX:04X}), "
                                f"expected this arm's {list(self.joint_ids)} in joint order")
        self._map_pdo(nid, 0x1800, 0x1A00, hub_tpdo_map(len(self.joint_ids)), tpdo_cob(1, nid), 1)

    def joint_state(self, nid: int) -> Ds402State:
        return ds402.state_from_statusword(self._read_u(nid, 0x6041, 0, U16))

    def enable_joint(self, nid: int) -> None:
        """Drive one joint to operation enabled through the CiA 402 state machine (SDO)."""
        state = self.joint_state(nid)
        for cmd in ds402.path_to_enabled(state):
            self._write(nid, 0x6040, 0, U16, ds402.CONTROLWORD[cmd])
        final = self.joint_state(nid)
        if final is not Ds402State.OPERATION_ENABLED:
            raise NodeFault(f"node {nid}: CiA 402 enable stopped in '{final.value}' "
                            f"(started in '{state.value}'); check 0x6060 mode and 0x603F error code",
                            node_id=nid)
        self._sw[self.joint_ids.index(nid)] = ds402.statusword(final)

    # ------------------------------------------------------------------ stopping
    def quick_stop(self) -> None:
        """CiA 402 quick stop on every joint (torque off, brake closes), without waiting on
        any node: the quick-stop controlword goes out in every joint's RPDO and a SYNC
        makes the nodes latch it (a lost node cannot delay the others)."""
        try:
            self.send_torques([0.0] * len(self.joint_ids), controlword=ds402.CONTROLWORD[Command.QUICK_STOP])
            self.sync()
        except DriverError:
            pass

    def shutdown(self, hold_torque: Sequence[float] | None = None, *, sdo_timeout_s: float | None = None) -> list[str]:
        """Clean stop: hold, close the brakes (CiA 402 shutdown), disable voltage, NMT stop.

        Returns the problems met. The controlword SDOs go to every joint still heard at
        once (the stop waits at most ``sdo_timeout_s`` per step, not per node; after a
        fault give a short one); a node a NodeTimeout named and not heard since gets none.
        The hold torques and the NMT stop are unconfirmed: sent once, to all."""
        problems: list[str] = []
        if sdo_timeout_s is not None:
            self.sdo_timeout_s = sdo_timeout_s
        if self._enabled and hold_torque is not None:
            try:
                self.send_torques(hold_torque)
                self.sync()
            except DriverError as exc:
                problems.append(str(exc))
        gone = [nid for nid in self.joint_ids if not self._still_heard(nid)]
        if gone:
            problems.append(f"node{'s' if len(gone) > 1 else ''} {', '.join(map(str, gone))}: not heard since "
                            "they were lost, no SDO sent (quick stop and NMT stop go to all)")
        for cmd in (Command.SHUTDOWN, Command.DISABLE_VOLTAGE):
            data = c.pack_value(U16, ds402.CONTROLWORD[cmd])
            try:
                errors = self._sdo_each({nid: DownloadTransfer(0x6040, 0, data, node_id=nid)
                                         for nid in self.joint_ids if self._still_heard(nid)})
            except DriverError as exc:
                problems.append(f"{cmd.value}: {exc}")
                break
            problems.extend(f"node {nid}: {cmd.value}: {exc}" for nid, exc in errors.items())
        try:
            self._send(c.encode_nmt(NmtCommand.STOP, 0))
        except DriverError as exc:
            problems.append(str(exc))
        self._enabled = False
        return problems
