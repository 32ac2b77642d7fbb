"""The master side: :class:`ArmDriver` brings an arm up over SDO/NMT/DS402 and runs the
cyclic SYNC -> TPDO -> RPDO exchange on any python-can bus.

The driver owns no clock policy: the controller's loop decides when to call
:meth:`ArmDriver.sync`; the driver only measures (SYNC to last TPDO) and enforces the
receive deadline (real-time) or the >= 1 s watchdog (lock-step).
"""
from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Callable, Iterable, Sequence

import can
import numpy as np

from drivers import codec as c
from drivers import ds402
from drivers.bus import fast_recv, send_frame
from drivers.codec import DataType, Frame, MappingEntry
from drivers.ds402 import Command, Ds402State
from drivers.errors import BusBusyError, BusError, DriverError, NodeFault, NodeTimeout, ProtocolError, SdoAbortError
from drivers.od import (
    DEVICE_TYPE_FT, DEVICE_TYPE_JOINT, FT_TPDO1_MAP, FT_TPDO2_MAP, JOINT_RPDO1_MAP, JOINT_TPDO1_MAP,
    JOINT_TPDO2_MAP, MODE_CST, PDO_COB_INVALID, PDO_EVENT_TIMER_SUB, SYNC_WATCHDOG_INDEX,
)
from drivers.protocol import COB_NMT, COB_SYNC, PACKED_RPDO_COB_IDS, FrameKind, HeartbeatState, NmtCommand, classify, emcy_meaning
from drivers.sdo import DownloadTransfer, UploadTransfer

U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
I8, I32 = DataType.INTEGER8, DataType.INTEGER32
FT_TPDO2_EVERY = 4
"""The F/T TPDO2 (torque) is configured as transmission type 4: it is sent at the SYNCs
whose counter is a multiple of 4, and the master waits for it in those cycles."""
MASTER_NODE_ID = 0x7F
"""Node id under which the master produces its heartbeat (0x77F)."""


@dataclass(frozen=True)
class JointInfo:
    """What the master read from one joint at bring-up (SI units)."""

    node_id: int
    gear_ratio: float
    """motor revolutions per joint revolution (0x6091:1 / 0x6091:2)"""
    torque_scale: float
    """PDO torque scale [N m/count] (0x2000)"""
    rated_torque: float
    """joint torque limit [N m] (0x6076)"""
    position_min: float
    """software position limit [rad] (0x607D:1)"""
    position_max: float
    """software position limit [rad] (0x607D:2)"""
    velocity_max: float
    """joint velocity limit [rad/s] (0x607F)"""
    name: str = ""


@dataclass(frozen=True)
class ArmState:
    """One cycle's measurements of the whole arm, decoded (SI units, joint order)."""

    cycle: int
    """global cycle index (0 = first SYNC after bring-up)"""
    q: np.ndarray
    """joint positions [rad]"""
    dq: np.ndarray
    """joint velocities [rad/s]"""
    tau: np.ndarray
    """current-derived joint torques k_t * i * N [N m]"""
    force: np.ndarray
    """F/T sensor force, sensor frame, raw (not tared) [N]"""
    torque: np.ndarray
    """F/T sensor torque, sensor frame, raw [N m] (updated every 4th cycle)"""
    statuswords: tuple[int, ...]
    """last CiA 402 statusword of each joint"""
    rx_ns: int
    """time from sending SYNC to the last TPDO of this cycle [ns]"""
    missing: tuple[int, ...] = ()
    """node ids whose TPDO1 did not arrive by the deadline (their values are the last ones)"""


@dataclass
class DriverStats:
    cycles: int = 0
    deadline_misses: int = 0
    stale_uses: int = 0
    """cycles x nodes whose TPDO was missing at the receive deadline (the last value reused)"""
    late_frames: int = 0
    """TPDOs that arrived after their cycle's receive deadline (taken before the next SYNC)"""
    send_failures: int = 0
    """cyclic frames the interface refused (counted and dropped)"""
    frames_tx: list = field(default_factory=lambda: [0] * 9)
    """frames sent, by data length 0..8"""
    frames_rx: list = field(default_factory=lambda: [0] * 9)
    """frames received from other nodes (own echoes excluded), by data length 0..8"""
    echo_ignored: int = 0
    foreign_ignored: int = 0
    malformed: int = 0
    emcy: int = 0
    counters: Counter = field(default_factory=Counter)


class ArmDriver:
    """Master of one arm (joints + F/T sensor) on a python-can bus.

    ``with ArmDriver(bus, [1, 2, 3]) as drv: drv.bring_up(); ...`` shuts the arm down
    cleanly on exit (brakes closed, drives disabled, nodes stopped).

    Watchdogs are times, as CANopen has them (real time only; lock-step has its >= 1 s
    watchdog instead): ``max_stale_ms``, the master's own rule, allows a node's TPDO to be
    missing (its last value reused, every use counted) until that long after the last one
    arrived; ``rpdo_timeout_ms`` (RPDO event timer, 0x1400+n sub 5) and ``sync_watchdog_ms``
    (0x2010) are written to every joint at bring-up; ``heartbeat_consumer_ms`` is both the
    nodes' time for the master's heartbeat (0x1016) and the master's for theirs, and must
    be at least twice the producer time, so that one late heartbeat is no fault.
    """

    def __init__(self, bus: can.BusABC, joint_ids: Sequence[int], ft_id: int | None = 16, *,
                 period_ns: int = 1_000_000, lockstep: bool = True, heartbeat_ms: int = 100,
                 rx_deadline_ns: int | None = None, watchdog_s: float = 2.0, sdo_timeout_s: float = 0.5,
                 boot_timeout_s: float = 3.0, max_stale_ms: float = 20.0, rpdo_timeout_ms: int = 20,
                 sync_watchdog_ms: int = 20, heartbeat_consumer_ms: int | None = None, packed_rpdo: bool = False,
                 packed_cob_ids: Sequence[int] = PACKED_RPDO_COB_IDS,
                 clock: Callable[[], int] = time.monotonic_ns):
        self.bus = bus
        self.joint_ids = tuple(joint_ids)
        self.ft_id = ft_id
        self.node_ids = self.joint_ids + ((ft_id,) if ft_id is not None else ())
        if len(set(self.node_ids)) != len(self.node_ids):
            raise DriverError(f"node ids must be unique, got {self.node_ids}")
        self.period_ns = int(period_ns)
        self.lockstep = lockstep
        self.heartbeat_ms = heartbeat_ms
        self.rx_deadline_ns = rx_deadline_ns if rx_deadline_ns is not None else self.period_ns // 2
        self.watchdog_s = max(1.0, watchdog_s)
        self.sdo_timeout_s = sdo_timeout_s
        self.boot_timeout_s = boot_timeout_s
        self.max_stale_ns = int(max_stale_ms * 1e6)
        self.rpdo_timeout_ms = int(rpdo_timeout_ms)
        self.sync_watchdog_ms = int(sync_watchdog_ms)
        self.heartbeat_consumer_ms = int(heartbeat_consumer_ms if heartbeat_consumer_ms is not None
                                         else 2.5 * heartbeat_ms)
        if self.heartbeat_consumer_ms < 2 * heartbeat_ms:
            raise DriverError(f"heartbeat consumer time {self.heartbeat_consumer_ms} ms is shorter than twice the "
                              f"producer time {heartbeat_ms} ms: one late heartbeat would be a fault")
        self.packed_rpdo = packed_rpdo
        n_packed = -(-len(self.joint_ids) // 4)
        if packed_rpdo and len(packed_cob_ids) < n_packed:
            raise DriverError(f"packed RPDO: {len(self.joint_ids)} joints need {n_packed} COB-IDs, "
                              f"got {len(packed_cob_ids)}")
        self.packed_cob_ids = tuple(packed_cob_ids[:n_packed]) if packed_rpdo else ()
        self.clock = clock
        self.stats = DriverStats()
        self.joints: list[JointInfo] = []
        self.emcy_events: list[tuple[int, int, int]] = []  # (node, code, error register)
        n = len(self.joint_ids)
        self._q = np.zeros(n)
        self._dq = np.zeros(n)
        self._tau = np.zeros(n)
        self._force = np.zeros(3)
        self._torque = np.zeros(3)
        self._sw = [0] * n
        n_nodes = n + (ft_id is not None)
        self._stale = [0] * n_nodes
        """consecutive cycles each node's TPDO1 was missing (joints in order, then the F/T sensor)"""
        self._tpdo_ns = [clock()] * n_nodes
        """when each node's TPDO1 last arrived [ns, driver clock] (the stale-TPDO time runs from it)"""
        self._scales = [0.01] * n
        self._last_seen_ns: dict[int, int] = {}
        self._booted: set[int] = set()
        self._sdo_pending: dict[int, list[bytes]] = {}
        self._sync_counter = 0
        self._cycle = -1
        self._t_sync = 0
        self._last_hb_sent = 0
        self._enabled = False
        self._recv = fast_recv(bus)
        self._seen: set[int] = set()
        self._jump_limit = [float("inf")] * n  # set from the velocity limits at bring-up
        self._send_failed_this_cycle = False
        self._send_fail_cycles = 0
        self._last_send_error = ""
        self.frame_tap: Callable[[int, int, bytes, bool], None] | None = None
        """optional (t_ns, cob_id, data, transmitted) callback for every frame sent and received"""
        self._build_dispatch()

    # ------------------------------------------------------------------ receive
    def _build_dispatch(self) -> None:
        self._tpdo1 = {0x180 + nid: i for i, nid in enumerate(self.joint_ids)}
        self._rpdo_cobs = [0x200 + nid for nid in self.joint_ids]
        self._tpdo2 = {0x280 + nid: i for i, nid in enumerate(self.joint_ids)}
        self._ft_tpdo1 = 0x180 + self.ft_id if self.ft_id is not None else -1
        self._ft_tpdo2 = 0x280 + self.ft_id if self.ft_id is not None else -1
        own = {COB_NMT, COB_SYNC, 0x700 + MASTER_NODE_ID}
        own |= {0x600 + nid for nid in self.node_ids}
        own |= {0x200 + nid for nid in self.joint_ids}
        own |= set(self.packed_cob_ids)
        self._own = own

    def _dispatch(self, msg: can.Message, now: int) -> int | None:
        """Handle one received frame; returns the joint index for a joint TPDO1, -2 for the
        F/T TPDO1, -3 for the F/T TPDO2, else None."""
        if self.frame_tap is not None:
            self.frame_tap(now, msg.arbitration_id, bytes(msg.data), False)
        if msg.is_error_frame:
            self.stats.counters["error_frames"] += 1  # bus errors reported by the adapter
            return None
        if msg.is_remote_frame or msg.is_extended_id:
            self.stats.counters["non_data_frames"] += 1
            return None
        cob = msg.arbitration_id
        data = msg.data
        self.stats.frames_rx[len(data) if len(data) <= 8 else 8] += 1
        i = self._tpdo1.get(cob)
        try:
            if i is not None:
                p, v, t = c.decode_joint_tpdo1_counts(data)
                if i in self._seen:
                    # a second TPDO1 of one node in one cycle: a foreign frame reusing its
                    # COB-ID, or the previous cycle's answer still in flight at SYNC followed
                    # by this cycle's; counted, and the newer value is used (keeping the
                    # first would keep the stale one in the second case)
                    self.stats.counters["duplicate_tpdo"] += 1
                self._seen.add(i)
                q_new = p * c.POSITION_SCALE
                if abs(q_new - self._q[i]) > self._jump_limit[i]:
                    self.stats.counters["implausible_jump"] += 1  # counted; the value is used
                self._q[i] = q_new
                self._dq[i] = v * c.VELOCITY_SCALE
                self._tau[i] = t * self._scales[i]
                self._last_seen_ns[self.joint_ids[i]] = now
                self._tpdo_ns[i] = now
                return i
            if cob == self._ft_tpdo1:
                ft = c.decode_ft_tpdo1(data)
                self._force[:] = ft.force
                self._last_seen_ns[self.ft_id] = now
                self._tpdo_ns[-1] = now
                return -2
            if cob == self._ft_tpdo2:
                self._torque[:] = c.decode_ft_tpdo2(data).torque
                return -3
            j = self._tpdo2.get(cob)
            if j is not None:
                self._sw[j] = c.decode_joint_tpdo2(data).statusword
                return None
            if cob in self._own:
                self.stats.echo_ignored += 1  # our own frame echoed (udp_multicast)
                self.stats.frames_rx[len(data) if len(data) <= 8 else 8] -= 1
                return None
            kind, node = classify(cob)
            if node not in self.node_ids:
                self.stats.foreign_ignored += 1
                return None
            if kind is FrameKind.SDO_TX:
                self._sdo_pending.setdefault(node, []).append(data)
            elif kind is FrameKind.HEARTBEAT:
                st = c.decode_heartbeat(data)
                self._last_seen_ns[node] = now
                if st is HeartbeatState.BOOTUP:
                    self._booted.add(node)
            elif kind is FrameKind.EMCY:
                e = c.decode_emcy(data)
                self.stats.emcy += 1
                self.emcy_events.append((node, e.code, e.error_register))
            else:
                self.stats.counters[f"unexpected_{kind.value}"] += 1
        except ProtocolError:
            self.stats.malformed += 1
        return None

    def _pump(self, timeout_s: float) -> None:
        self._produce_heartbeat(self.clock())  # also while waiting (bring-up, SDO)
        msg = self._recv(timeout_s)
        while msg is not None:
            self._dispatch(msg, self.clock())
            msg = self._recv(0.0)

    def _send(self, frame: Frame) -> None:
        """Send that raises BusError (bring-up, SDO, NMT: a refusal there ends the step)."""
        send_frame(self.bus, frame)
        self._sent(frame.cob_id, frame.data, None)

    def _sent(self, cob: int, data: bytes, t_ns: int | None) -> None:
        """Account for a frame the interface took: count it, show it to the frame tap."""
        self.stats.frames_tx[len(data)] += 1
        if self.frame_tap is not None:
            self.frame_tap(self.clock() if t_ns is None else t_ns, cob, data, True)

    def _send_raw(self, cob: int, data: bytes, t_ns: int | None = None) -> bool:
        """Cyclic send that never raises on the first failures: a refused frame (e.g.
        ENOBUFS, "No buffer space available", from a full socketcan tx queue, or a bus-off
        adapter) is counted and dropped; the nodes then miss one RPDO/SYNC, which their
        own watchdogs and the stale rule cover. :meth:`sync` gives up (BusError) once
        sends failed in consecutive cycles for longer than the stale-TPDO time ``max_stale_ms``."""
        try:
            self.bus.send(can.Message(arbitration_id=cob, is_extended_id=False, data=data))
        except (can.CanError, OSError) as exc:
            self.stats.send_failures += 1
            self._send_failed_this_cycle = True
            self._last_send_error = f"send of 0x{cob:03X} failed: {exc}"
            return False
        self._sent(cob, data, t_ns)
        return True

    # ------------------------------------------------------------------ SDO
    def _sdo(self, node: int, transfer) -> bytes | None:
        req = transfer.first()
        self._sdo_pending.pop(node, None)
        while req is not None:
            self._send(Frame(0x600 + node, req))
            deadline = time.monotonic() + self.sdo_timeout_s
            while not self._sdo_pending.get(node):
                left = deadline - time.monotonic()
                if left <= 0:
                    self._send(Frame(0x600 + node, transfer.abort_request(0x05040000)))
                    raise NodeTimeout(
                        f"node {node}: no SDO answer within {self.sdo_timeout_s * 1000:.0f} ms for "
                        f"0x{transfer.index:04X}:{transfer.subindex:02X} (is the node powered and "
                        "on this bus, with this node id?)", (node,))
                self._pump(min(left, 0.05))
            resp = self._sdo_pending[node].pop(0)
            try:
                req = transfer.step(resp)
            except SdoAbortError as exc:
                if exc.node_id is None:
                    exc.node_id = node
                raise
        return transfer.result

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
        deadline = time.monotonic() + timeout_s
        while True:
            seen = self._booted if bootup_only else (self._booted | set(self._last_seen_ns))
            missing = [n for n in self.node_ids if n not in seen]
            if not missing:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                what = "boot-up message" if bootup_only else "boot-up or heartbeat"
                raise NodeTimeout(
                    f"node{'s' if len(missing) > 1 else ''} {', '.join(map(str, missing))} sent no "
                    f"{what} within {timeout_s:g} s: check power, wiring/bus spec and node ids "
                    f"(expected {', '.join(map(str, self.node_ids))})", tuple(missing))
            self._pump(min(left, 0.05))

    def check_no_other_master(self, listen_s: float = 0.3) -> None:
        """One controller per bus: listen before sending anything; a SYNC, an NMT command or
        a master heartbeat (0x77F) heard now comes from another master (our own frames
        cannot echo yet: nothing has been sent). Raises :class:`BusBusyError`."""
        deadline = time.monotonic() + listen_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self._recv(left)
            if msg is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                continue
            cob = msg.arbitration_id
            if cob in (COB_SYNC, COB_NMT, 0x700 + MASTER_NODE_ID):
                what = {COB_SYNC: "a SYNC (0x080)", COB_NMT: "an NMT command (0x000)"}.get(
                    cob, f"a master heartbeat (0x{0x700 + MASTER_NODE_ID:03X})")
                raise BusBusyError(f"another master is active on this bus: {what} was heard before this "
                                   "controller sent anything; one controller per bus (stop the other "
                                   "daemon or use another channel)")
            self._dispatch(msg, self.clock())  # boot-ups and heartbeats of the nodes still count

    def bring_up(self, *, check_master: bool = True) -> list[JointInfo]:
        """Full bring-up to "operation enabled" (DESIGN 2 / issue 3 order)."""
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
        self._send(c.encode_nmt(NmtCommand.START, 0))
        for nid in self.joint_ids:
            self.enable_joint(nid)
        for i, nid in enumerate(self.joint_ids):  # a valid "last value" before the first TPDO
            self._q[i] = self._read_u(nid, 0x6064, 0, I32) * c.POSITION_SCALE
            self._dq[i] = self._read_u(nid, 0x606C, 0, I32) * c.VELOCITY_SCALE
        self._enabled = True
        self._cycle = -1
        self._tpdo_ns = [self.clock()] * len(self._tpdo_ns)
        return self.joints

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
            torque_scale=self._read_u(nid, 0x2000) * 1e-6,
            rated_torque=self._read_u(nid, 0x6076) * 1e-3,
            position_min=self._read_u(nid, 0x607D, 1, I32) * 1e-6,
            position_max=self._read_u(nid, 0x607D, 2, I32) * 1e-6,
            velocity_max=self._read_u(nid, 0x607F) * 1e-3,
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
        self._map_pdo(nid, 0x1800, 0x1A00, JOINT_TPDO1_MAP, 0x180 + nid, 1)
        self._map_pdo(nid, 0x1801, 0x1A01, JOINT_TPDO2_MAP, 0x280 + nid, 0)
        self._map_pdo(nid, 0x1400, 0x1600, JOINT_RPDO1_MAP, 0x200 + nid, 1)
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
        self._map_pdo(nid, 0x1800, 0x1A00, FT_TPDO1_MAP, 0x180 + nid, 1)
        self._map_pdo(nid, 0x1801, 0x1A01, FT_TPDO2_MAP, 0x280 + nid, 4)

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

    def positions(self) -> np.ndarray:
        """The last joint positions received (after bring-up: read over SDO) [rad]."""
        return self._q.copy()

    # ------------------------------------------------------------------ cyclic
    def sync(self) -> int:
        """Send SYNC (counter 1..240); returns the new cycle index.

        Frames still queued from earlier cycles (a TPDO that missed its receive deadline)
        are taken first, counted as ``late_frames``, and cannot be mistaken for answers to
        this SYNC: without this, one late TPDO would shift every later cycle by one."""
        recv, dispatch = self._recv, self._dispatch
        msg = recv(0.0)
        while msg is not None:
            if dispatch(msg, self.clock()) is not None:
                self.stats.late_frames += 1
            msg = recv(0.0)
        if self._send_failed_this_cycle:
            self._send_failed_this_cycle = False
            self._send_fail_cycles += 1
            if self._send_fail_cycles * self.period_ns > self.max_stale_ns:
                raise BusError(f"cycle {self._cycle}: sends failed in {self._send_fail_cycles} consecutive "
                               f"cycles ({self.stats.send_failures} frames in all); last: {self._last_send_error}")
        else:
            self._send_fail_cycles = 0
        self._seen.clear()
        self._sync_counter = c.next_sync_counter(self._sync_counter)
        self._cycle += 1
        self._t_sync = self.clock()
        data = c.encode_sync(self._sync_counter).data
        self._send_raw(COB_SYNC, data, self._t_sync)
        return self._cycle

    def collect(self) -> ArmState:
        """Collect this cycle's TPDOs: until all arrived, or the receive deadline
        (real-time) / watchdog (lock-step) passes."""
        need = set(range(len(self.joint_ids)))
        ft_needed = self.ft_id is not None
        ft2_needed = ft_needed and self._sync_counter % FT_TPDO2_EVERY == 0
        t0 = self._t_sync
        last = t0
        if self.lockstep or self._cycle == 0:
            # lock-step: the >= 1 s watchdog; real time: the first cycle after bring-up too
            # (the nodes' first SYNC answer), the receive deadline from then on
            limit = t0 + int(self.watchdog_s * 1e9)
        else:
            limit = t0 + self.rx_deadline_ns
        recv, clock, dispatch = self._recv, self.clock, self._dispatch
        now = clock()
        while need or ft_needed or ft2_needed:
            left = limit - now
            # at the deadline, frames already queued still count: they arrived in time and
            # waited for this process (a loaded machine), they are not missing
            msg = recv(left * 1e-9) if left > 0 else recv(0.0)
            if msg is None and left <= 0:
                break
            now = clock()
            if msg is None:
                continue
            r = dispatch(msg, now)
            if r is not None:
                if r >= 0:
                    need.discard(r)
                elif r == -2:
                    ft_needed = False
                else:
                    ft2_needed = False
                last = now
        self.stats.cycles += 1
        missing: tuple[int, ...] = ()
        if need or ft_needed or ft2_needed:
            missing = self._missed(need, ft_needed or ft2_needed)
        else:
            self._stale = [0] * len(self._stale)
        if self.emcy_events:
            node, code, reg = self.emcy_events[-1]
            if code != 0x0000:
                raise NodeFault(f"node {node}: EMCY 0x{code:04X} ({emcy_meaning(code)}), "
                                f"error register 0x{reg:02X}", node_id=node, code=code)
            self.emcy_events.clear()
        return ArmState(self._cycle, self._q.copy(), self._dq.copy(), self._tau.copy(),
                        self._force.copy(), self._torque.copy(), tuple(self._sw), last - t0, missing)

    def _missed(self, need: set[int], ft_missing: bool) -> tuple[int, ...]:
        """Account for the TPDOs that did not arrive this cycle; raise when that is fatal."""
        missing = tuple(self.joint_ids[i] for i in sorted(need)) + ((self.ft_id,) if ft_missing else ())
        self.stats.deadline_misses += 1
        if self.lockstep or self._cycle == 0:
            what = "lock-step watchdog" if self.lockstep else "start-up watchdog of the first cycle"
            raise NodeTimeout(
                f"cycle {self._cycle}: no TPDO from node{'s' if len(missing) > 1 else ''} "
                f"{', '.join(map(str, missing))} within the {self.watchdog_s:g} s {what}", missing)
        now = self.clock()
        over = []
        for i in range(len(self._stale)):
            is_ft = i == len(self.joint_ids)
            if not (ft_missing if is_ft else i in need):
                self._stale[i] = 0
                continue
            self._stale[i] += 1
            self.stats.stale_uses += 1
            if now - self._tpdo_ns[i] > self.max_stale_ns:
                over.append(i)
        if over:
            i = over[0]
            nodes = [self.node_ids[j] for j in over]
            raise NodeTimeout(
                f"cycle {self._cycle}: node{'s' if len(nodes) > 1 else ''} {', '.join(map(str, nodes))} missed "
                f"{'their' if len(nodes) > 1 else 'its'} TPDO for {self._stale[i]} consecutive cycles, "
                f"{(now - self._tpdo_ns[i]) / 1e6:.1f} ms since the last (stale-TPDO time "
                f"{self.max_stale_ns / 1e6:g} ms; receive deadline {self.rx_deadline_ns / 1e6:.2f} ms after SYNC)",
                tuple(nodes))
        return missing

    def send_torques(self, tau: Sequence[float], controlword: int = 0x0F) -> None:
        """Send the target torques (applied by the nodes at the next SYNC): one RPDO1
        (controlword + torque) per joint, or, with packed RPDOs and the steady "enable
        operation" controlword, one frame per 4 joints (a different controlword, e.g. quick
        stop, always goes out in every joint's RPDO1)."""
        values = tau.tolist() if isinstance(tau, np.ndarray) else list(tau)
        if self.packed_rpdo and controlword == 0x0F:
            for f, cob in enumerate(self.packed_cob_ids):
                sl = slice(4 * f, 4 * f + 4)
                try:
                    data = c.encode_packed_torques(values[sl], self._scales[sl])
                except ProtocolError as exc:
                    raise ProtocolError(f"joints {', '.join(map(str, self.joint_ids[sl]))}: {exc}") from None
                self._send_raw(cob, data)
        else:
            encode = c.encode_joint_rpdo1
            for nid, cob, scale, value in zip(self.joint_ids, self._rpdo_cobs, self._scales, values):
                try:
                    data = encode(controlword, value, scale)
                except ProtocolError as exc:
                    raise ProtocolError(f"joint {nid}: {exc} (+-{0x7FFF * scale:.1f} N m)") from None
                self._send_raw(cob, data)
        self.service()

    def service(self) -> None:
        """Housekeeping each cycle: the master's heartbeat and the heartbeat consumer."""
        now = self.clock()
        self._produce_heartbeat(now)
        if not self.lockstep:
            self.check_heartbeats(now)

    def _produce_heartbeat(self, now: int) -> None:
        if now - self._last_hb_sent >= self.heartbeat_ms * 1_000_000:
            self._last_hb_sent = now
            f = c.encode_heartbeat(MASTER_NODE_ID, HeartbeatState.OPERATIONAL)
            self._send_raw(f.cob_id, f.data, now)  # a refusal is counted

    def check_heartbeats(self, now: int | None = None) -> None:
        """NodeTimeout naming every node silent for longer than the heartbeat consumer time."""
        now = self.clock() if now is None else now
        limit = self.heartbeat_consumer_ms * 1_000_000
        silent = [n for n in self.node_ids if now - self._last_seen_ns.get(n, now) > limit]
        if silent:
            raise NodeTimeout(f"node{'s' if len(silent) > 1 else ''} {', '.join(map(str, silent))} "
                              f"silent for more than {self.heartbeat_consumer_ms} ms (heartbeat consumer time; "
                              f"producer time {self.heartbeat_ms} ms)", tuple(silent))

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

        Returns the problems met (each node is tried even if another fails; after a fault
        give a short ``sdo_timeout_s`` so that lost nodes do not hold up the stop)."""
        problems: list[str] = []
        if sdo_timeout_s is not None:
            self.sdo_timeout_s = sdo_timeout_s
        if self._enabled and hold_torque is not None:
            try:
                self.send_torques(hold_torque)
                self.sync()
            except DriverError as exc:
                problems.append(str(exc))
        for nid in self.joint_ids:
            for cmd in (Command.SHUTDOWN, Command.DISABLE_VOLTAGE):
                try:
                    self._write(nid, 0x6040, 0, U16, ds402.CONTROLWORD[cmd])
                except DriverError as exc:
                    problems.append(f"node {nid}: {cmd.value}: {exc}")
                    break
        try:
            self._send(c.encode_nmt(NmtCommand.STOP, 0))
        except DriverError as exc:
            problems.append(str(exc))
        self._enabled = False
        return problems

    def __enter__(self) -> "ArmDriver":
        return self

    def __exit__(self, *exc) -> None:
        if self._enabled:
            self.shutdown()

