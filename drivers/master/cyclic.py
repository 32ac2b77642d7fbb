"""The cyclic exchange of the master (DESIGN 2): SYNC, collect the TPDOs into one
:class:`~drivers.master.state.ArmState`, send the torque RPDOs; the stale-TPDO rule and
the lasting send-failure rule.

:class:`CyclicExchange` is one service of :class:`~drivers.master.driver.ArmDriver` over
its :class:`~drivers.master.link.Link`; its state is its own. Its receive side,
:meth:`CyclicExchange.dispatch`, handles every frame the master gets, in bring-up too: the
cyclic PDOs itself; an SDO answer, a heartbeat or an EMCY it hands to the service that
serves it (the SDO client, the node monitor). ``collect`` ends with the node monitor's
cycle step (EMCY faults, the master's heartbeat, the heartbeat consumer): what that step
detects is raised from ``collect``, never from ``send_torques``.

Two paths, one behaviour (``ArmDriver(compiled=...)``): the compiled one keeps each cyclic
TPDO's data for one call of :func:`drivers.protocol.master_kernels.decode_tpdos` once the
cycle's frames are in (:meth:`_decode_pending`) and encodes the torque RPDOs with one call
of :func:`~drivers.protocol.master_kernels.encode_torques` into frames built once; the
reference decodes and encodes every PDO in interpreted Python through the codec.
"""
from __future__ import annotations

from collections import deque
from typing import Callable, Sequence

import can
import numpy as np

from drivers.bus import (CAN_ERR_BUSOFF, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE, CAN_ERR_CRTL_TX_PASSIVE,
                         describe_error_frame, profile_mismatch, to_message)
from drivers.errors import BusError, NodeTimeout, ProtocolError
from drivers.master.link import Link
from drivers.master.state import ArmState
from drivers.protocol import codec as c
from drivers.protocol.codec import Frame
from drivers.protocol.constants import COB_SYNC, SYNC_COUNTER_MAX, FrameKind, classify, rpdo_cob, tpdo_cob
from drivers.protocol.ds402 import CONTROLWORD, Command
from drivers.protocol.od import FT_TPDO2_EVERY

ENABLE_OPERATION = CONTROLWORD[Command.ENABLE_OPERATION]
F64 = np.dtype(np.float64)
"""the dtype of a torque vector the compiled encode reads in place (any other is copied)"""
ANOMALY_WINDOW = 100
"""cycles over which :meth:`CyclicExchange.tpdo_anomalies` reports duplicate and
implausible TPDOs (the last ones before a fault)"""
ANOMALY_MIN = 3
"""duplicate TPDOs of one COB-ID in the window before it is named when none of them was an
implausible jump: a stall of the machine leaves one duplicate per COB-ID (last cycle's
answer, plausible, arriving with this cycle's); a second station sends its frames cycle
after cycle, and a frame of other data is an implausible jump, named at once"""


class CyclicExchange:
    """SYNC -> TPDO -> RPDO on the bus, and every received frame's dispatch.

    ``on_sdo(node, data)``, ``on_heartbeat(node, data, now)``, ``on_emcy(node, data)``:
    the services of the frames that are not PDOs (a malformed one raises ProtocolError,
    counted as ``malformed``); ``cycle_step()``: the last step of :meth:`collect`."""

    def __init__(self, link: Link, *, compiled: bool, poll_rx: bool, rx_deadline_ns: int, watchdog_s: float,
                 max_stale_ms: float, on_sdo: Callable[[int, bytes], None],
                 on_heartbeat: Callable[[int, bytes, int], None], on_emcy: Callable[[int, bytes], None],
                 cycle_step: Callable[[], None]):
        self._link = link
        self._stats = link.stats
        self._last_seen = link.last_seen_ns
        """the link's (its objects, never replaced): bound once, read every frame"""
        self._on_sdo, self._on_heartbeat, self._on_emcy = on_sdo, on_heartbeat, on_emcy
        self._cycle_step = cycle_step
        self.compiled = compiled
        """the cyclic PDOs by the compiled kernels, else by the reference path"""
        self.poll_rx = poll_rx
        """real time: the receive window after SYNC is polled (recv without blocking), not
        slept in (``ArmDriver``'s ``poll_rx``)"""
        self.rx_deadline_ns = rx_deadline_ns
        self.watchdog_s = watchdog_s
        self.max_stale_ns = int(max_stale_ms * 1e6)
        self._params: np.ndarray | None = None
        """compiled path: the torque scales, jump limits and the codec's fixed scales, typed"""
        n = self._n = len(link.joint_ids)
        self._state = np.zeros(3 * n + 6)
        """q [rad], dq [rad/s], tau [N m] of every joint, then the F/T force [N] and torque
        [N m]: one array, which the compiled decode writes (the names below are its views)"""
        self._state_fields = (slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n), slice(3 * n, 3 * n + 3),
                              slice(3 * n + 3, 3 * n + 6))
        """where q, dq, tau, force and torque are in ``_state`` (and in each ArmState's one array)"""
        self._q, self._dq, self._tau, self._force, self._torque = (self._state[f] for f in self._state_fields)
        self._sw = [0] * n
        n_nodes = len(link.node_ids)
        self._stale = [0] * n_nodes
        """consecutive cycles each node's TPDO1 was missing (in the order of ``node_ids``: the
        joints, the F/T sensor, the CAN FD arm hub; with the hub, a joint's counts the cycles
        whose hub TPDO came without that joint's sample status bit, its values not fresh)"""
        self._missing_ns = [0] * n_nodes
        """how long each node's current run of missing TPDOs has lasted up to this cycle's
        SYNC [ns, driver clock]: from the first SYNC it left unanswered, at most one period
        per SYNC, so that a stall of the master itself (no SYNC sent) is not held against it"""
        self.scales = [0.01] * n
        self.jump_limit = [float("inf")] * n  # set from the velocity limits at bring-up
        self._anomalies: dict[int, deque] = {}
        """(cycle, kind) of the last duplicate and implausible TPDOs, by COB-ID"""
        self._sync_counter = 0
        self._cycle = -1
        self._t_sync = 0
        self._t_sync_prev = 0
        self._seen: set[int] = set()
        """reference path: the slots taken since the last SYNC (the compiled path: epochs)"""
        self._fill = 0
        """compiled path: bytes of received TPDOs kept, not yet decoded (:meth:`_decode_pending`)"""
        self._send_fail_cycles = 0
        """consecutive cycles in which the link refused a frame"""
        self._build_dispatch()
        if self.compiled:
            self._build_kernels()

    # ------------------------------------------------------------------ typed parameters
    @property
    def scales(self) -> tuple[float, ...]:
        """Each joint's PDO torque scale [N m/count] (bring-up reads 0x2000); the compiled
        path's typed copy follows every assignment."""
        return self._scale_values

    @scales.setter
    def scales(self, values: Sequence[float]) -> None:
        self._scale_values = tuple(values)
        if self._params is not None:
            self._params[:self._n] = self._scale_values

    @property
    def jump_limit(self) -> tuple[float, ...]:
        """Each joint's implausible position step in one period [rad] (bring-up sets it from
        the velocity limits); the compiled path's typed copy follows every assignment."""
        return self._jump_values

    @jump_limit.setter
    def jump_limit(self, values: Sequence[float]) -> None:
        self._jump_values = tuple(values)
        if self._params is not None:
            n = self._n
            self._params[n:2 * n] = self._jump_values

    def start(self, q: Sequence[float], dq: Sequence[float]) -> None:
        """Bring-up is done: ``q`` [rad], ``dq`` [rad/s] (read over SDO) are each joint's last
        value until its first TPDO, and the next SYNC is cycle 0."""
        self._q[:] = q
        self._dq[:] = dq
        self._cycle = -1

    def note_statusword(self, joint: int, statusword: int) -> None:
        """The statusword of joint ``joint`` (its index) as read over SDO, until its next TPDO2."""
        self._sw[joint] = statusword

    # ------------------------------------------------------------------ receive
    def _build_dispatch(self) -> None:
        link = self._link
        n = self._n
        hub = link.hub_id
        # with the CAN FD arm hub every joint's feedback comes in its one TPDO, none in the joints' TPDO1
        self._tpdo1 = {tpdo_cob(1, nid): i for i, nid in enumerate(link.joint_ids)} if hub is None else {}
        self._hub_tpdo = tpdo_cob(1, hub) if hub is not None else -1
        self._rpdo_cobs = [rpdo_cob(1, nid) for nid in link.joint_ids]
        self._tpdo2 = {tpdo_cob(2, nid): i for i, nid in enumerate(link.joint_ids)}
        self._ft_tpdo1 = tpdo_cob(1, link.ft_id) if link.ft_id is not None else -1
        self._ft_tpdo2 = tpdo_cob(2, link.ft_id) if link.ft_id is not None else -1
        # the TPDOs a cycle waits for, by slot: joint i's TPDO1 is slot i, then the F/T
        # sensor's TPDO1 (its node index, n) and, every FT_TPDO2_EVERY-th SYNC, its TPDO2
        self._ft_force_slot = n
        self._ft_torque_slot = n + 1
        self._hub_slot = n + 2
        """the CAN FD arm hub's TPDO (every joint's feedback), awaited in place of the joints' TPDO1"""
        joints = frozenset(range(n)) if hub is None else frozenset({self._hub_slot})
        self._awaited = joints | ({self._ft_force_slot} if link.ft_id is not None else set())
        self._has_ft = link.ft_id is not None

    def _build_kernels(self) -> None:
        """The compiled path's typed arrays, slots and frames; loads (first ever: compiles,
        seconds, then cached on disk) the kernels, so that no cycle does."""
        from drivers.protocol import master_kernels as mk
        link = self._link
        n = self._n
        self._params = np.empty(2 * n + len(mk.FIXED_SCALES))
        self._params[:n] = self.scales
        self._params[n:2 * n] = self.jump_limit
        self._params[2 * n:] = mk.FIXED_SCALES
        self._raw = bytearray(mk.EVENTS * mk.ROW)
        self._raw_np = np.frombuffer(self._raw, np.uint8)
        self._row = mk.ROW
        self._flags = np.zeros(mk.EVENTS, np.int64)
        self._epoch = 0
        awaited = mk.awaited_slots(n)
        self._seen_epoch = np.full(awaited, -1, np.int64)
        self._sw_decoded = np.zeros(n, np.int64)
        hub = link.hub_id is not None
        cobs = ([tpdo_cob(1, nid) for nid in link.joint_ids] + [self._ft_tpdo1, self._ft_tpdo2, self._hub_tpdo]
                + [tpdo_cob(2, nid) for nid in link.joint_ids])
        decoded = [not hub] * n + [link.ft_id is not None] * 2 + [hub] + [True] * n
        nodes = (*link.joint_ids, link.ft_id, None, link.hub_id) + (None,) * n  # None: no last-seen time
        slots = enumerate(zip(cobs, decoded, mk.slot_lengths(n, hub), nodes))
        self._slot_of = {cob: (slot, size, node, slot if slot < awaited else None)
                         for slot, (cob, take, size, node) in slots if take and not (link.echoes and cob in link.own)}
        """COB-ID -> (slot, data length, the node whose last-seen time it sets, what
        :meth:`dispatch` returns) of every TPDO the compiled path decodes (the slots:
        :mod:`drivers.protocol.master_kernels`); with echoes, none of our own COB-IDs"""
        self._slot_cob = cobs
        self._sync_msgs = [None] + [to_message(c.encode_sync(k), link.fd) for k in range(1, SYNC_COUNTER_MAX + 1)]
        """the SYNC of each counter, built once (index: the counter)"""
        self._rpdo_bytes = bytearray(n * 64)
        """the encode's output, a row of 64 bytes per frame (kept as bytes: a slice of them is
        the cheapest source of a frame's data)"""
        self._rpdo_out = np.frombuffer(self._rpdo_bytes, np.uint8).reshape(n, 64)
        classic = self._rpdo_frames_built(mk.classic_layout(n), self._rpdo_cobs)
        if link.fd:
            self._profile_rpdos = self._rpdo_frames_built(mk.fd_layout(n), (link.fd_rpdo_cob_id,))
        elif link.packed_rpdo:
            self._profile_rpdos = self._rpdo_frames_built(mk.packed_layout(n), link.packed_cob_ids)
        else:
            self._profile_rpdos = classic
        self._classic_rpdos = classic
        self._tau_in = np.zeros(n)
        self._scale_arr = self._params[:n]
        self._decode, self._encode = mk.entry_point(mk.decode_tpdos), mk.entry_point(mk.encode_torques)
        self._flag_bits = (mk.DUPLICATE, mk.JUMP, mk.STATUSWORD)
        self._first_statusword = awaited
        self.dispatch = self._compiled_dispatch()

    def _rpdo_frames_built(self, layout: tuple[np.ndarray, tuple[int, ...]], cobs: Sequence[int]) -> tuple:
        """(layout, the frames' messages, each one's span of ``_rpdo_bytes``) for one layout:
        the messages are sent every cycle with their data rewritten in place."""
        table, lengths = layout
        msgs = tuple(to_message(Frame(cob, bytes(size)), self._link.fd) for cob, size in zip(cobs, lengths))
        return table, msgs, tuple((64 * f, 64 * f + size) for f, size in enumerate(lengths))

    def dispatch(self, msg: can.Message, now: int) -> int | None:
        """Handle one received frame. Returns its slot among the TPDOs a cycle waits for
        (joint i's TPDO1: i; the F/T TPDO1: ``_ft_force_slot``; the F/T TPDO2:
        ``_ft_torque_slot``; the CAN FD arm hub's TPDO: ``_hub_slot``), None for any other frame.
        The compiled path's handler is :meth:`_compiled_dispatch`'s, in front of this one."""
        link, stats = self._link, self._stats
        if link.echoes and msg.arbitration_id in link.own and not msg.is_error_frame:
            # our own frame given back by the bus (udp_multicast): already logged as sent,
            # neither a received frame nor traffic of another station
            stats.echo_ignored += 1
            return None
        if link.frame_tap is not None:
            link.frame_tap(now, msg.arbitration_id, bytes(msg.data), False)
        if msg.is_error_frame:
            stats.counters["error_frames"] += 1  # bus errors reported by the adapter
            self._on_error_frame(msg)
            return None
        if msg.is_remote_frame or msg.is_extended_id:
            stats.counters["non_data_frames"] += 1
            return None
        cob = msg.arbitration_id
        data = msg.data
        stats.frames_rx[len(data) if len(data) <= 64 else 64] += 1
        i = self._tpdo1.get(cob)
        try:
            if i is not None:
                q_new, dq, tau = c.decode_joint_tpdo1_values(data, self.scales[i])
                if i in self._seen:
                    # a second TPDO1 of one node in one cycle: a foreign frame reusing its
                    # COB-ID, or the previous cycle's answer still in flight at SYNC followed
                    # by this cycle's; counted, and the newer value is used (keeping the
                    # first would keep the stale one in the second case)
                    self._anomaly(cob, "duplicate_tpdo")
                self._seen.add(i)
                if abs(q_new - self._q[i]) > self.jump_limit[i]:
                    self._anomaly(cob, "implausible_jump")  # counted; the value is used
                self._q[i] = q_new
                self._dq[i] = dq
                self._tau[i] = tau
                self._last_seen[link.joint_ids[i]] = now
                return i
            if cob == self._hub_tpdo:
                return self._hub_feedback(data, now)
            if cob == self._ft_tpdo1:
                ft = c.decode_ft_tpdo1(data)
                self._force[:] = ft.force
                self._last_seen[link.ft_id] = now
                return self._ft_force_slot
            if cob == self._ft_tpdo2:
                self._torque[:] = c.decode_ft_tpdo2(data).torque
                return self._ft_torque_slot
            j = self._tpdo2.get(cob)
            if j is not None:
                self._sw[j] = c.decode_joint_tpdo2(data).statusword
                return None
            if cob in link.own:
                # a bus that does not echo (socketcan, virtual): another station sent on one of
                # our COB-IDs; logged as received and counted with the echoes
                stats.echo_ignored += 1
                stats.frames_rx[len(data) if len(data) <= 64 else 64] -= 1
                return None
            kind, node = classify(cob)
            if node not in link.node_ids:
                stats.foreign_ignored += 1
                return None
            if kind is FrameKind.SDO_TX:
                self._on_sdo(node, data)
            elif kind is FrameKind.HEARTBEAT:
                self._on_heartbeat(node, data, now)
            elif kind is FrameKind.EMCY:
                self._on_emcy(node, data)
            else:
                stats.counters[f"unexpected_{kind.value}"] += 1
        except ProtocolError:
            stats.malformed += 1
        return None

    def _on_error_frame(self, msg: can.Message) -> None:
        """An error frame (SocketCAN's kernel, an adapter, the in-process bus: about this
        station's own controller, or a bus error it saw): counted by what it said; error
        passive counted with the nodes'; bus-off remembered for :meth:`sync`, which stops."""
        link, stats = self._link, self._stats
        said = describe_error_frame(msg)
        stats.error_frame_kinds[said] += 1
        classes, crtl = msg.arbitration_id, msg.data[1] if len(msg.data) > 1 else 0
        if classes & CAN_ERR_CRTL and crtl & (CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE):
            stats.error_passive += 1
        if classes & CAN_ERR_BUSOFF and not link.bus_off:
            link.bus_off = f"error frame: {said}"
            link.send_failed = True  # the next SYNC's send check stops the run

    def _compiled_dispatch(self):
        """Compiled path: the handler that replaces :meth:`dispatch` on this exchange. A cyclic
        TPDO's data is kept, in order, for :meth:`_decode_pending` (run by the caller), after
        the checks :meth:`dispatch` makes of it (the frame tap, the length the codec's
        decoders take: another one is malformed); any other frame goes on to
        :meth:`dispatch`. A closure over what it reads every frame: most of a cycle's Python."""
        link = self._link
        slot_of, raw, row, last_seen = self._slot_of.get, self._raw, self._row, self._last_seen
        stats, frames_rx, full = self._stats, self._stats.frames_rx, len(self._raw)
        other = CyclicExchange.dispatch.__get__(self)

        def dispatch(msg: can.Message, now: int) -> int | None:
            kept = slot_of(msg.arbitration_id)
            if kept is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                return other(msg, now)
            slot, size, node, taken = kept
            data = msg.data
            n = len(data)
            if link.frame_tap is not None:
                link.frame_tap(now, msg.arbitration_id, bytes(data), False)
            if n != size:
                frames_rx[n if n <= 64 else 64] += 1
                stats.malformed += 1
                return None
            frames_rx[n] += 1
            off = self._fill
            if off == full:
                self._decode_pending()
                off = 0
            raw[off] = slot
            raw[off + 1:off + 1 + n] = data
            self._fill = off + row
            if node is not None:
                last_seen[node] = now
            return taken
        return dispatch

    def _decode_pending(self) -> None:
        """Compiled path: decode the TPDOs kept since the last call, in one kernel call, into
        q, dq, tau, force, torque and the statuswords; count and remember the duplicates and
        implausible jumps in the order they came."""
        fill = self._fill
        self._fill = 0
        if self._decode(self._raw_np, fill, self._epoch, self._params, self._state, self._seen_epoch,
                        self._sw_decoded, self._flags):
            dup, jump, sw = self._flag_bits
            for e in np.flatnonzero(self._flags[:fill // self._row]).tolist():
                flags, slot = int(self._flags[e]), self._raw[e * self._row]
                if flags & dup:
                    self._anomaly(self._slot_cob[slot], "duplicate_tpdo")
                if flags & jump:
                    self._anomaly(self._slot_cob[slot], "implausible_jump")
                if flags & sw:
                    j = slot - self._first_statusword
                    self._sw[j] = int(self._sw_decoded[j])

    def _hub_feedback(self, data: bytes, now: int) -> int:
        """The CAN FD arm hub's TPDO: every joint's q, dq, tau at once (the rules of a joint
        TPDO1: a second one in a cycle counted as a duplicate and the newer used; a position
        step beyond a joint's jump limit counted, once per frame, and used)."""
        qs, dqs, taus = c.decode_fd_arm_tpdo_values(data, self.scales)
        cob = self._hub_tpdo
        if self._hub_slot in self._seen:
            self._anomaly(cob, "duplicate_tpdo")
        self._seen.add(self._hub_slot)
        q, limit = self._q, self.jump_limit
        if any(abs(qn - q[i]) > limit[i] for i, qn in enumerate(qs)):
            self._anomaly(cob, "implausible_jump")
        fresh = c.fd_arm_tpdo_status(data, self._n)[0]
        self._seen.update(j for j in range(self._n) if fresh >> j & 1)  # joint j's slot: its values fresh
        q[:] = qs
        self._dq[:] = dqs
        self._tau[:] = taus
        self._last_seen[self._link.hub_id] = now
        return self._hub_slot

    def receive(self, timeout_s: float) -> None:
        """Handle every frame that arrives within ``timeout_s`` [s] and what is queued after
        it (bring-up, SDO: the profiles are never mixed, a frame of the other one is a BusError)."""
        link = self._link
        recv = link.recv
        msg = recv(timeout_s)
        try:
            while msg is not None:
                if msg.is_fd != link.fd and not msg.is_error_frame:
                    raise BusError(f"master: {profile_mismatch(msg, link.fd)}")
                self.dispatch(msg, link.clock())
                msg = recv(0.0)
        finally:
            if self._fill:  # compiled: what was kept, decoded before the caller looks
                self._decode_pending()

    # ------------------------------------------------------------------ cyclic
    def positions(self) -> np.ndarray:
        """The last joint positions received (after bring-up: read over SDO) [rad]."""
        return self._q.copy()

    def sync(self) -> int:
        """Send SYNC (counter 1..240); returns the new cycle index.

        Frames still queued from earlier cycles (a TPDO that missed its receive deadline)
        are taken first, counted as ``late_frames``, and cannot be mistaken for answers to
        this SYNC: without this, one late TPDO would shift every later cycle by one. Raises
        BusError once sends failed in consecutive cycles for longer than the stale-TPDO time."""
        link = self._link
        recv, clock, dispatch = link.recv, link.clock, self.dispatch
        msg = recv(0.0)
        try:
            while msg is not None:
                if dispatch(msg, clock()) is not None:
                    self._stats.late_frames += 1
                msg = recv(0.0)
        finally:
            if self._fill:  # compiled: the late ones belong to the cycle before, decoded in it
                self._decode_pending()
        if link.send_failed:
            if link.bus_off:
                refused = self._stats.send_failures
                raise BusError(f"cycle {self._cycle}: bus-off: the master's CAN controller is off the bus "
                               f"({link.bus_off}{f'; {refused} frames refused, last: {link.last_send_error}' if refused else ''})")
            link.send_failed = False
            self._send_fail_cycles += 1
            if self._send_fail_cycles * link.period_ns > self.max_stale_ns:
                raise BusError(f"cycle {self._cycle}: sends failed in {self._send_fail_cycles} consecutive "
                               f"cycles ({self._stats.send_failures} frames in all); last: {link.last_send_error}")
        else:
            self._send_fail_cycles = 0
        if self.compiled:
            self._epoch += 1  # the slots seen so far are the last cycle's
        else:
            self._seen.clear()
        self._sync_counter = c.next_sync_counter(self._sync_counter)
        self._cycle += 1
        self._t_sync_prev, self._t_sync = self._t_sync, clock()
        if self.compiled:
            link.send_message(self._sync_msgs[self._sync_counter], self._t_sync)
        else:
            link.send_raw(COB_SYNC, c.encode_sync(self._sync_counter).data, self._t_sync)
        return self._cycle

    def collect(self) -> ArmState:
        """Collect this cycle's TPDOs: until all arrived, or the receive deadline
        (real-time) / watchdog (lock-step) passes; on a lossy lock-step bus (``bus.loss``,
        ``Link.lossy``), from cycle 1 on, until nothing more is queued, what did not come
        taken as missing at the receive deadline (the stale rule, as real time); then the
        cycle's error control (the node monitor's step: EMCY faults, heartbeats)."""
        link = self._link
        need = set(self._awaited)
        if self._has_ft and self._sync_counter % FT_TPDO2_EVERY == 0:
            need.add(self._ft_torque_slot)
        t0 = self._t_sync
        last = t0
        if link.lossy and self._cycle > 0:
            # lock-step on a lossy bus: the arm answered within the SYNC's send, so its answers
            # are queued now; what is not there was lost on the wire (taken as real time takes
            # a TPDO that missed its receive deadline)
            limit = t0
        elif link.lockstep or self._cycle == 0:
            # lock-step: the >= 1 s watchdog; real time: the first cycle after bring-up too
            # (the nodes' first SYNC answer), the receive deadline from then on
            limit = t0 + int(self.watchdog_s * 1e9)
        else:
            limit = t0 + self.rx_deadline_ns
        recv, clock, dispatch = link.recv, link.clock, self.dispatch
        poll = self.poll_rx and self._cycle > 0  # the receive window polled (real time only)
        now = clock()
        try:
            while need:
                left = limit - now
                # at the deadline, frames already queued still count: they arrived in time and
                # waited for this process (a loaded machine), they are not missing
                msg = recv(left * 1e-9) if left > 0 and not poll else recv(0.0)
                if msg is None and left <= 0:
                    break
                now = clock()
                if msg is None:
                    continue
                slot = dispatch(msg, now)
                if slot is not None:
                    need.discard(slot)
                    last = now
        finally:
            if self._fill:  # compiled: the kept TPDOs decoded, whatever ended the wait
                self._decode_pending()
        self._stats.cycles += 1
        if link.hub_id is not None and self._hub_slot not in need:
            need |= self._not_fresh_behind_hub()
        missing: tuple[int, ...] = ()
        if need:
            missing = self._missed(need)
        else:
            self._stale = [0] * len(self._stale)
        self._cycle_step()
        st = self._state.copy()  # one array a cycle: the state's fields are views of it
        q, dq, tau, force, torque = self._state_fields
        return ArmState(self._cycle, st[q], st[dq], st[tau], st[force], st[torque], tuple(self._sw), last - t0, missing)

    def _not_fresh_behind_hub(self) -> set[int]:
        """The joints (indices) whose values the CAN FD arm hub's TPDO of this cycle did not
        mark fresh (its joint sample status 0x2204): stale, as a joint TPDO1 that did not come."""
        if self.compiled:
            seen, epoch = self._seen_epoch, self._epoch
            return {j for j in range(self._n) if seen[j] != epoch}
        return {j for j in range(self._n) if j not in self._seen}

    def _behind_hub_note(self, nodes) -> str:
        """What a NodeTimeout adds when it names joints behind the CAN FD arm hub."""
        link = self._link
        behind = [nid for nid in nodes if nid in link.joint_ids] if link.hub_id is not None else []
        if not behind:
            return ""
        return (f"; joint{'s' if len(behind) > 1 else ''} {', '.join(map(str, behind))} behind the CAN FD arm hub "
                f"(node {link.hub_id}): its TPDO came without their sample status bit (0x2204), their values "
                "not fresh")

    def _missed(self, need: set[int]) -> tuple[int, ...]:
        """Account for the TPDOs (slots) that did not arrive this cycle; raise when that is fatal."""
        link = self._link
        n = self._n
        ft_missing = self._ft_force_slot in need or self._ft_torque_slot in need
        hub_missing = self._hub_slot in need
        missing = (tuple(link.joint_ids[i] for i in sorted(need) if i < n) + ((link.ft_id,) if ft_missing else ())
                   + ((link.hub_id,) if hub_missing else ()))
        self._stats.deadline_misses += 1
        if (link.lockstep and not link.lossy) or self._cycle == 0:
            what = "lock-step watchdog" if link.lockstep else "start-up watchdog of the first cycle"
            raise NodeTimeout(
                f"cycle {self._cycle}: no TPDO from node{'s' if len(missing) > 1 else ''} "
                f"{', '.join(map(str, missing))} within the {self.watchdog_s:g} s {what}{link.hub_note(missing)}"
                f"{self._behind_hub_note(missing)}{link.bus_off_note(missing)}",
                link.lose(missing))
        if link.lossy:  # lock-step: a cycle lasts its period, the wait ended at the receive deadline
            waited, step = self.rx_deadline_ns, link.period_ns
        else:
            waited, step = link.clock() - self._t_sync, min(self._t_sync - self._t_sync_prev, link.period_ns)
        over = []
        hub_i = len(self._stale) - 1 if link.hub_id is not None else -1  # node_ids: joints, F/T, hub
        for i in range(len(self._stale)):
            if not (hub_missing if i == hub_i else ft_missing if i == n else i in need):
                self._stale[i] = 0
                continue
            if self._stale[i] == 0:
                self._missing_ns[i] = 0
            else:
                self._missing_ns[i] += step
            self._stale[i] += 1
            self._stats.stale_uses += 1
            if self._missing_ns[i] + waited > self.max_stale_ns:
                over.append(i)
        if over:
            i = over[0]
            nodes = [link.node_ids[j] for j in over]
            raise NodeTimeout(
                f"cycle {self._cycle}: node{'s' if len(nodes) > 1 else ''} {', '.join(map(str, nodes))} missed "
                f"{'their' if len(nodes) > 1 else 'its'} TPDO for {self._stale[i]} consecutive cycles, "
                f"missing for {(self._missing_ns[i] + waited) / 1e6:.1f} ms of cycles since the first "
                f"unanswered SYNC (stale-TPDO time "
                f"{self.max_stale_ns / 1e6:g} ms; receive deadline {self.rx_deadline_ns / 1e6:.2f} ms after SYNC)"
                f"{link.hub_note(nodes)}{self._behind_hub_note(nodes)}{link.bus_off_note(nodes)}", link.lose(nodes))
        return missing

    def send_torques(self, tau: Sequence[float], controlword: int = ENABLE_OPERATION) -> None:
        """Send the target torques (applied by the nodes at the next SYNC): one RPDO1
        (controlword + torque) per joint, or, with packed RPDOs and the steady "enable
        operation" controlword, one frame per 4 joints (a different controlword, e.g. quick
        stop, always goes out in every joint's RPDO1); on CAN FD one arm RPDO with every
        joint's controlword and torque. A torque that does not fit its frame: ProtocolError
        naming the joint(s), the frames before it sent. A refused frame is counted, never
        raised (:meth:`sync`'s lasting-failure rule)."""
        if self.compiled and len(tau) == self._n:
            self._send_torques_compiled(tau, controlword)
        else:  # the reference (and the compiled path's answer to a count that is not one per joint)
            send_raw = self._link.send_raw
            for cob, data in self._rpdo_frames(tau, controlword):
                send_raw(cob, data)

    def _rpdo_frames(self, tau: Sequence[float], controlword: int):
        """The reference's RPDOs of :meth:`send_torques`, (COB-ID, data) in sending order,
        each encoded by the codec when it is taken: a frame that does not fit raises its
        ProtocolError there, worded for the joint(s) it carries."""
        link = self._link
        values = tau.tolist() if isinstance(tau, np.ndarray) else list(tau)
        if link.fd:  # CAN FD: every joint's controlword and torque in one frame
            try:
                data = c.encode_fd_arm_rpdo([controlword] * len(values), values, self.scales)
            except ProtocolError as exc:
                raise ProtocolError(f"CAN FD arm RPDO: {exc}") from None
            yield link.fd_rpdo_cob_id, data
        elif link.packed_rpdo and controlword == ENABLE_OPERATION:
            for f, cob in enumerate(link.packed_cob_ids):
                sl = slice(4 * f, 4 * f + 4)
                try:
                    data = c.encode_packed_torques(values[sl], self.scales[sl])
                except ProtocolError as exc:
                    raise ProtocolError(f"joints {', '.join(map(str, link.joint_ids[sl]))}: {exc}") from None
                yield cob, data
        else:
            encode = c.encode_joint_rpdo1
            for nid, cob, scale, value in zip(link.joint_ids, self._rpdo_cobs, self.scales, values):
                try:
                    data = encode(controlword, value, scale)
                except ProtocolError as exc:
                    raise ProtocolError(f"joint {nid}: {exc} (+-{0x7FFF * scale:.1f} N m)") from None
                yield cob, data

    def _send_torques_compiled(self, tau: Sequence[float], controlword: int) -> None:
        """:meth:`send_torques` with one kernel call encoding every frame into the messages
        built at construction. A refused frame (a torque out of range or not finite, a
        controlword beyond UINT16) is re-encoded by the codec for the reference's error."""
        link = self._link
        steady = link.fd or (link.packed_rpdo and controlword == ENABLE_OPERATION)
        layout, msgs, spans = self._profile_rpdos if steady else self._classic_rpdos
        typed = tau
        if not (type(tau) is np.ndarray and tau.dtype is F64 and tau.ndim == 1):  # else read in place
            typed = self._tau_in
            typed[:] = tau
        ok = 0 <= controlword <= 0xFFFF
        bad = self._encode(typed, controlword, self._scale_arr, layout, self._rpdo_out) if ok else 0
        out, send, tap, tx = self._rpdo_bytes, link.bus.send, link.frame_tap, self._stats.frames_tx
        for msg, (a, b) in zip(msgs, spans) if bad < 0 else zip(msgs[:bad], spans[:bad]):
            msg.data[:] = out[a:b]
            try:  # the link's send_message, inline: a tenth of the cycle
                send(msg)
            except (can.CanError, OSError) as exc:
                link.send_refused(msg, exc)
                continue
            tx[b - a] += 1
            if tap is not None:
                tap(link.clock(), msg.arbitration_id, bytes(msg.data), True)
        if bad >= 0:
            for _ in self._rpdo_frames(tau, controlword):  # raises at the frame the kernel refused
                pass
            raise AssertionError(f"the compiled encode refused RPDO {bad} of torques {list(tau)}, the codec took it")

    # ------------------------------------------------------------------ anomalies
    def _anomaly(self, cob: int, kind: str) -> None:
        """Count a duplicate or implausible TPDO, and remember its cycle by COB-ID."""
        self._stats.counters[kind] += 1
        events = self._anomalies.get(cob)
        if events is None:
            events = self._anomalies[cob] = deque(maxlen=4 * ANOMALY_WINDOW)
        events.append((self._cycle, kind))

    def tpdo_anomalies(self, window: int = ANOMALY_WINDOW) -> str:
        """Duplicate and implausible TPDOs in the last ``window`` cycles, by COB-ID, as one
        sentence ("" if none): CAN frames carry no sender, so a second station sending on
        a node's COB-ID shows only as these."""
        since = self._cycle - window
        parts = []
        for cob, events in sorted(self._anomalies.items()):
            recent = [kind for k, kind in events if k > since]
            dup, jump = recent.count("duplicate_tpdo"), recent.count("implausible_jump")
            if jump or dup >= ANOMALY_MIN:
                parts.append(f"0x{cob:03X}: {dup} duplicate TPDOs, {jump} implausible jumps")
        if not parts:
            return ""
        return (f"in the last {min(window, self._cycle + 1)} cycles {'; '.join(parts)}: two stations may be "
                f"sending on {'this COB-ID' if len(parts) == 1 else 'these COB-IDs'}")
