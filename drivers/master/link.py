"""The master's link to its arm: :class:`Link`, the one state the master's services share
(:mod:`.bringup`, :mod:`.cyclic`, :mod:`.sdo_client`, :mod:`.monitor`).

What is on this bus (the bus, its profile, the node ids, the COB-IDs the master sends), the
clock, the counters every service adds to, when each node was last heard and which a
NodeTimeout named, and the sending every service does. No service reads another's
attributes: what two of them need is a declared field here (``__slots__``), everything
else is one service's own.
"""
from __future__ import annotations

from typing import Callable, Sequence

import can

from drivers.bus import drops_frames_in_lockstep, echoes_own_frames, fast_recv, message_of, send_frame
from drivers.errors import DriverError
from drivers.master.state import DriverStats
from drivers.protocol.codec import Frame
from drivers.protocol.constants import COB_NMT, COB_SYNC, MASTER_NODE_ID, heartbeat_cob, rpdo_cob, sdo_rx_cob, tpdo_cob


class Link:
    """One master's bus, arm and shared counters (the module docstring)."""

    __slots__ = ("bus", "fd", "clock", "recv", "echoes", "stats", "frame_tap", "joint_ids", "ft_id", "hub_id",
                 "node_ids", "period_ns", "lockstep", "heartbeat_ms", "heartbeat_consumer_ms", "packed_rpdo",
                 "packed_cob_ids", "fd_rpdo_cob_id", "own", "last_seen_ns", "lost", "send_failed", "last_send_error",
                 "bus_off", "bus_off_nodes", "lossy")

    def __init__(self, bus: can.BusABC, joint_ids: Sequence[int], ft_id: int | None, hub_id: int | None, *,
                 fd: bool, lockstep: bool, period_ns: int, heartbeat_ms: int, heartbeat_consumer_ms: int | None,
                 packed_rpdo: bool, packed_cob_ids: Sequence[int], fd_rpdo_cob_id: int,
                 clock: Callable[[], int]):
        self.bus = bus
        self.fd = fd
        """CAN FD profile: every frame sent as an FD frame with bit-rate switch, the torques in
        one CAN FD arm RPDO on ``fd_rpdo_cob_id`` (each joint's RPDO1 maps its slot)"""
        self.clock = clock
        """the driver's clock [ns]: every time a service measures or waits for"""
        self.recv = fast_recv(bus)
        """the bus's receive (timeout [s] -> message or None)"""
        self.echoes = echoes_own_frames(bus)
        """the bus gives back what we send (udp_multicast): those frames are not received ones"""
        self.stats = DriverStats()
        self.frame_tap: Callable[[int, int, bytes, bool], None] | None = None
        """optional (t_ns, cob_id, data, transmitted) callback for every frame sent and received"""
        self.joint_ids = tuple(joint_ids)
        self.ft_id = ft_id
        self.hub_id = hub_id
        """the CAN FD arm hub's node id (needs ``fd``): every joint's q, dq, tau come in its one
        TPDO (its TPDO1), the joints' own TPDO1 are switched off at bring-up; None: one TPDO1
        per joint"""
        if hub_id is not None and not fd:
            raise DriverError(f"the CAN FD arm hub (node {hub_id}) sends a CAN FD frame of up to 64 bytes: it "
                              "needs fd=True (on classic CAN every joint sends its own TPDO1)")
        self.node_ids = (self.joint_ids + ((ft_id,) if ft_id is not None else ())
                         + ((hub_id,) if hub_id is not None else ()))
        """every node of the arm: the joints in order, then the F/T sensor, then the CAN FD arm hub"""
        if len(set(self.node_ids)) != len(self.node_ids):
            raise DriverError(f"node ids must be unique, got {self.node_ids}")
        self.period_ns = int(period_ns)
        self.lockstep = lockstep
        self.lossy = lockstep and drops_frames_in_lockstep(bus)
        """lock-step on a bus that loses cyclic frames by design (``bus.loss``): a cycle's wait
        ends when nothing more is queued, and what did not come is missing as at the real-time
        receive deadline (the stale rule), not a lock-step watchdog fault"""
        self.heartbeat_ms = heartbeat_ms
        """the nodes' heartbeat producer time (0x1017) and the master's own"""
        self.heartbeat_consumer_ms = int(heartbeat_consumer_ms if heartbeat_consumer_ms is not None
                                         else 2.5 * heartbeat_ms)
        """the nodes' time for the master's heartbeat (0x1016) and the master's for theirs"""
        if self.heartbeat_consumer_ms < 2 * heartbeat_ms:
            raise DriverError(f"heartbeat consumer time {self.heartbeat_consumer_ms} ms is shorter than twice the "
                              f"producer time {heartbeat_ms} ms: one late heartbeat would be a fault")
        self.packed_rpdo = packed_rpdo
        """the torques of 4 joints a frame (RPDO2 of each joint maps its slot), the steady
        "enable operation" controlword implied"""
        n_packed = -(-len(self.joint_ids) // 4)
        if packed_rpdo and len(packed_cob_ids) < n_packed:
            raise DriverError(f"packed RPDO: {len(self.joint_ids)} joints need {n_packed} COB-IDs, "
                              f"got {len(packed_cob_ids)}")
        self.packed_cob_ids = tuple(packed_cob_ids[:n_packed]) if packed_rpdo else ()
        if fd and packed_rpdo:
            raise DriverError("packed RPDOs are the classic-CAN packing: with fd=True every joint's torque goes "
                              "in the one CAN FD arm RPDO (give packed_rpdo=False)")
        if fd and len(self.joint_ids) > 7:  # n - 1 dummy entries + 2 in the 8 of 0x1600
            raise DriverError(f"the CAN FD arm RPDO maps into each joint's RPDO1 (8 mapping entries): at most "
                              f"7 joints, got {len(self.joint_ids)}")
        self.fd_rpdo_cob_id = fd_rpdo_cob_id if fd else None
        own = {COB_NMT, COB_SYNC, heartbeat_cob(MASTER_NODE_ID)}
        own |= {sdo_rx_cob(nid) for nid in self.node_ids}
        own |= {rpdo_cob(1, nid) for nid in self.joint_ids}
        own |= set(self.packed_cob_ids)
        if self.fd_rpdo_cob_id is not None:
            own.add(self.fd_rpdo_cob_id)
        self.own = frozenset(own)
        """every COB-ID the master sends on: a frame on one of them is an echo or another station's"""
        self.last_seen_ns: dict[int, int] = {}
        """when each node was last heard (TPDO, heartbeat) [ns, driver clock]"""
        self.lost: dict[int, int] = {}
        """nodes a NodeTimeout named, with when [ns, driver clock]: the stop sends them no SDO
        unless they were heard again since"""
        self.send_failed = False
        """a frame was refused since the cyclic exchange last looked (its lasting-failure rule)"""
        self.last_send_error = ""
        self.bus_off = ""
        """why the master's own CAN controller is known bus-off (its error frame, its
        interface's ``BusState.ERROR``); "": not known to be"""
        self.bus_off_nodes: dict[int, int] = {}
        """nodes that said they were bus-off (EMCY 0x8140, recovered from bus-off), with when [ns]"""

    # ------------------------------------------------------------------ send
    def send(self, frame: Frame) -> None:
        """Send that raises BusError (bring-up, SDO, NMT: a refusal there ends the step)."""
        send_frame(self.bus, frame, self.fd)
        self.sent(frame.cob_id, frame.data, None)

    def sent(self, cob: int, data: bytes | bytearray, t_ns: int | None) -> None:
        """Account for a frame the interface took: count it, show it to the frame tap (as
        bytes: the compiled path's frames are rewritten every cycle)."""
        self.stats.frames_tx[len(data)] += 1
        if self.frame_tap is not None:
            self.frame_tap(self.clock() if t_ns is None else t_ns, cob, bytes(data), True)

    def send_raw(self, cob: int, data: bytes, t_ns: int | None = None) -> bool:
        """Cyclic send that never raises: a refused frame (e.g. ENOBUFS, "No buffer space
        available", from a full socketcan tx queue, or a bus-off adapter) is counted and
        dropped (:meth:`send_refused`); the nodes then miss one RPDO/SYNC/heartbeat, which
        their own watchdogs and the stale rule cover."""
        # the CAN FD profile: every frame an FD frame with bit-rate switch
        return self.send_message(message_of(cob, data, self.fd), t_ns)

    def send_message(self, msg: can.Message, t_ns: int | None = None) -> bool:
        """:meth:`send_raw` of a built message (the compiled path's are built once)."""
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self.send_refused(msg, exc)
            return False
        self.sent(msg.arbitration_id, msg.data, t_ns)
        return True

    def send_refused(self, msg: can.Message, exc: Exception) -> None:
        """Count a cyclic frame the interface refused, for the cyclic exchange's lasting-failure rule."""
        self.stats.send_failures += 1
        self.send_failed = True
        self.last_send_error = f"send of 0x{msg.arbitration_id:03X} failed: {exc}"
        if not self.bus_off and getattr(self.bus, "state", None) is can.BusState.ERROR:
            self.bus_off = "its interface reports BusState.ERROR"

    # ------------------------------------------------------------------ lost nodes
    def lose(self, nodes) -> tuple[int, ...]:
        """Mark ``nodes`` lost now (a NodeTimeout names them); returns them as a tuple."""
        now = self.clock()
        for n in nodes:
            self.lost[n] = now
        return tuple(nodes)

    def still_heard(self, node: int) -> bool:
        """False for a node marked lost and not heard from (TPDO, heartbeat) since."""
        lost_at = self.lost.get(node)
        return lost_at is None or self.last_seen_ns.get(node, lost_at) > lost_at

    def bus_off_note(self, nodes) -> str:
        """What a NodeTimeout adds for the nodes among ``nodes`` that said they were bus-off."""
        said = [n for n in nodes if n in self.bus_off_nodes]
        if not said:
            return ""
        return (f"; node{'s' if len(said) > 1 else ''} {', '.join(map(str, said))} "
                f"{'were' if len(said) > 1 else 'was'} bus-off (EMCY 0x8140, recovered from bus-off)")

    def hub_note(self, nodes) -> str:
        """What a NodeTimeout adds when it names the CAN FD arm hub: whose values it carries."""
        if self.hub_id is None or self.hub_id not in nodes:
            return ""
        return (f"; node {self.hub_id} is the CAN FD arm hub, whose one TPDO (0x{tpdo_cob(1, self.hub_id):03X}) "
                f"carries the q, dq and tau of joints {', '.join(map(str, self.joint_ids))}")
