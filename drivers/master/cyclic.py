"""The cyclic exchange of the master (DESIGN 2): SYNC, collect the TPDOs into one
:class:`~drivers.master.state.ArmState`, send the torque RPDOs; the master's heartbeat,
the heartbeat consumer and the stale-TPDO rule.

:class:`CyclicExchange` is one half of :class:`~drivers.master.driver.ArmDriver` (the
state it works on is set up in ``ArmDriver.__init__``). Its receive side, :meth:`_dispatch`,
handles every frame the master gets, in bring-up too.

Two paths, one behaviour (``ArmDriver(compiled=...)``): the compiled one keeps each cyclic
TPDO's data for one call of :func:`drivers.protocol.master_kernels.decode_tpdos` once the
cycle's frames are in (:meth:`_decode_pending`) and encodes the torque RPDOs with one call
of :func:`~drivers.protocol.master_kernels.encode_torques` into frames built once; the
reference decodes and encodes every PDO in interpreted Python through the codec.
"""
from __future__ import annotations

from collections import deque
from typing import Sequence

import can
import numpy as np

from drivers.bus import profile_mismatch, send_frame, to_message
from drivers.errors import BusError, NodeFault, NodeTimeout, ProtocolError
from drivers.master.state import ArmState
from drivers.protocol import codec as c
from drivers.protocol.codec import Frame
from drivers.protocol.constants import (
    COB_NMT, COB_SYNC, MASTER_NODE_ID, SYNC_COUNTER_MAX, FrameKind, HeartbeatState, classify, emcy_meaning, rpdo_cob,
    sdo_rx_cob, heartbeat_cob, tpdo_cob,
)
from drivers.protocol.ds402 import CONTROLWORD, Command

FT_TPDO2_EVERY = 4
"""The F/T TPDO2 (torque) is configured as transmission type 4: it is sent at the SYNCs
whose counter is a multiple of 4, and the master waits for it in those cycles."""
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
    """SYNC -> TPDO -> RPDO on the bus, and every received frame's dispatch."""

    # ------------------------------------------------------------------ typed parameters
    @property
    def _scales(self) -> tuple[float, ...]:
        """Each joint's PDO torque scale [N m/count] (bring-up reads 0x2000); the compiled
        path's typed copy follows every assignment."""
        return self._scale_values

    @_scales.setter
    def _scales(self, values: Sequence[float]) -> None:
        self._scale_values = tuple(values)
        if self._params is not None:
            self._params[:len(self.joint_ids)] = self._scale_values

    @property
    def _jump_limit(self) -> tuple[float, ...]:
        """Each joint's implausible position step in one period [rad] (bring-up sets it from
        the velocity limits); the compiled path's typed copy follows every assignment."""
        return self._jump_values

    @_jump_limit.setter
    def _jump_limit(self, values: Sequence[float]) -> None:
        self._jump_values = tuple(values)
        if self._params is not None:
            n = len(self.joint_ids)
            self._params[n:2 * n] = self._jump_values

    # ------------------------------------------------------------------ receive
    def _build_dispatch(self) -> None:
        n = len(self.joint_ids)
        hub = self.hub_id
        # with the CAN FD arm hub every joint's feedback comes in its one TPDO, none in the joints' TPDO1
        self._tpdo1 = {tpdo_cob(1, nid): i for i, nid in enumerate(self.joint_ids)} if hub is None else {}
        self._hub_tpdo = tpdo_cob(1, hub) if hub is not None else -1
        self._rpdo_cobs = [rpdo_cob(1, nid) for nid in self.joint_ids]
        self._tpdo2 = {tpdo_cob(2, nid): i for i, nid in enumerate(self.joint_ids)}
        self._ft_tpdo1 = tpdo_cob(1, self.ft_id) if self.ft_id is not None else -1
        self._ft_tpdo2 = tpdo_cob(2, self.ft_id) if self.ft_id is not None else -1
        # the TPDOs a cycle waits for, by slot: joint i's TPDO1 is slot i, then the F/T
        # sensor's TPDO1 (its node index, n) and, every FT_TPDO2_EVERY-th SYNC, its TPDO2
        self._ft_force_slot = n
        self._ft_torque_slot = n + 1
        self._hub_slot = n + 2
        """the CAN FD arm hub's TPDO (every joint's feedback), awaited in place of the joints' TPDO1"""
        joints = frozenset(range(n)) if hub is None else frozenset({self._hub_slot})
        self._awaited = joints | ({self._ft_force_slot} if self.ft_id is not None else set())
        own = {COB_NMT, COB_SYNC, heartbeat_cob(MASTER_NODE_ID)}
        own |= {sdo_rx_cob(nid) for nid in self.node_ids}
        own |= set(self._rpdo_cobs)
        own |= set(self.packed_cob_ids)
        if self.fd_rpdo_cob_id is not None:
            own.add(self.fd_rpdo_cob_id)
        self._own = own

    def _build_kernels(self) -> None:
        """The compiled path's typed arrays, slots and frames; loads (first ever: compiles,
        seconds, then cached on disk) the kernels, so that no cycle does."""
        from drivers.protocol import master_kernels as mk
        n = len(self.joint_ids)
        self._params = np.empty(2 * n + len(mk.FIXED_SCALES))
        self._params[:n] = self._scales
        self._params[n:2 * n] = self._jump_limit
        self._params[2 * n:] = mk.FIXED_SCALES
        self._raw = bytearray(mk.EVENTS * mk.ROW)
        self._raw_np = np.frombuffer(self._raw, np.uint8)
        self._row = mk.ROW
        self._flags = np.zeros(mk.EVENTS, np.int64)
        self._epoch = 0
        awaited = mk.awaited_slots(n)
        self._seen_epoch = np.full(awaited, -1, np.int64)
        self._sw_decoded = np.zeros(n, np.int64)
        hub = self.hub_id is not None
        cobs = ([tpdo_cob(1, nid) for nid in self.joint_ids] + [self._ft_tpdo1, self._ft_tpdo2, self._hub_tpdo]
                + [tpdo_cob(2, nid) for nid in self.joint_ids])
        decoded = [not hub] * n + [self.ft_id is not None] * 2 + [hub] + [True] * n
        nodes = (*self.joint_ids, self.ft_id, None, self.hub_id) + (None,) * n  # None: no last-seen time
        slots = enumerate(zip(cobs, decoded, mk.slot_lengths(n, hub), nodes))
        self._slot_of = {cob: (slot, size, node, slot if slot < awaited else None)
                         for slot, (cob, take, size, node) in slots if take and not (self._echoes and cob in self._own)}
        """COB-ID -> (slot, data length, the node whose last-seen time it sets, what
        :meth:`_dispatch` returns) of every TPDO the compiled path decodes (the slots:
        :mod:`drivers.protocol.master_kernels`); with echoes, none of our own COB-IDs"""
        self._slot_cob = cobs
        self._sync_msgs = [None] + [to_message(c.encode_sync(k), self.fd) for k in range(1, SYNC_COUNTER_MAX + 1)]
        """the SYNC of each counter, built once (index: the counter)"""
        self._rpdo_bytes = bytearray(n * 64)
        """the encode's output, a row of 64 bytes per frame (kept as bytes: a slice of them is
        the cheapest source of a frame's data)"""
        self._rpdo_out = np.frombuffer(self._rpdo_bytes, np.uint8).reshape(n, 64)
        classic = self._rpdo_frames_built(mk.classic_layout(n), self._rpdo_cobs)
        if self.fd:
            self._profile_rpdos = self._rpdo_frames_built(mk.fd_layout(n), (self.fd_rpdo_cob_id,))
        elif self.packed_rpdo:
            self._profile_rpdos = self._rpdo_frames_built(mk.packed_layout(n), self.packed_cob_ids)
        else:
            self._profile_rpdos = classic
        self._classic_rpdos = classic
        self._tau_in = np.zeros(n)
        self._scale_arr = self._params[:n]
        self._decode, self._encode = mk.entry_point(mk.decode_tpdos), mk.entry_point(mk.encode_torques)
        self._flag_bits = (mk.DUPLICATE, mk.JUMP, mk.STATUSWORD)
        self._first_statusword = awaited
        self._dispatch = self._compiled_dispatch()

    def _rpdo_frames_built(self, layout: tuple[np.ndarray, tuple[int, ...]], cobs: Sequence[int]) -> tuple:
        """(layout, the frames' messages, each one's span of ``_rpdo_bytes``) for one layout:
        the messages are sent every cycle with their data rewritten in place."""
        table, lengths = layout
        msgs = tuple(to_message(Frame(cob, bytes(size)), self.fd) for cob, size in zip(cobs, lengths))
        return table, msgs, tuple((64 * f, 64 * f + size) for f, size in enumerate(lengths))

    def _dispatch(self, msg: can.Message, now: int) -> int | None:
        """Handle one received frame. Returns its slot among the TPDOs a cycle waits for
        (joint i's TPDO1: i; the F/T TPDO1: ``_ft_force_slot``; the F/T TPDO2:
        ``_ft_torque_slot``; the CAN FD arm hub's TPDO: ``_hub_slot``), None for any other frame.
        The compiled path's handler is :meth:`_compiled_dispatch`'s, in front of this one."""
        if self._echoes and msg.arbitration_id in self._own and not msg.is_error_frame:
            # our own frame given back by the bus (udp_multicast): already logged as sent,
            # neither a received frame nor traffic of another station
            self.stats.echo_ignored += 1
            return None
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
        self.stats.frames_rx[len(data) if len(data) <= 64 else 64] += 1
        i = self._tpdo1.get(cob)
        try:
            if i is not None:
                q_new, dq, tau = c.decode_joint_tpdo1_values(data, self._scales[i])
                if i in self._seen:
                    # a second TPDO1 of one node in one cycle: a foreign frame reusing its
                    # COB-ID, or the previous cycle's answer still in flight at SYNC followed
                    # by this cycle's; counted, and the newer value is used (keeping the
                    # first would keep the stale one in the second case)
                    self._anomaly(cob, "duplicate_tpdo")
                self._seen.add(i)
                if abs(q_new - self._q[i]) > self._jump_limit[i]:
                    self._anomaly(cob, "implausible_jump")  # counted; the value is used
                self._q[i] = q_new
                self._dq[i] = dq
                self._tau[i] = tau
                self._last_seen_ns[self.joint_ids[i]] = now
                return i
            if cob == self._hub_tpdo:
                return self._hub_feedback(data, now)
            if cob == self._ft_tpdo1:
                ft = c.decode_ft_tpdo1(data)
                self._force[:] = ft.force
                self._last_seen_ns[self.ft_id] = now
                return self._ft_force_slot
            if cob == self._ft_tpdo2:
                self._torque[:] = c.decode_ft_tpdo2(data).torque
                return self._ft_torque_slot
            j = self._tpdo2.get(cob)
            if j is not None:
                self._sw[j] = c.decode_joint_tpdo2(data).statusword
                return None
            if cob in self._own:
                # a bus that does not echo (socketcan, virtual): another station sent on one of
                # our COB-IDs; logged as received and counted with the echoes
                self.stats.echo_ignored += 1
                self.stats.frames_rx[len(data) if len(data) <= 64 else 64] -= 1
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

    def _compiled_dispatch(self):
        """Compiled path: the handler that replaces :meth:`_dispatch` on this driver. A cyclic
        TPDO's data is kept, in order, for :meth:`_decode_pending` (run by the caller), after
        the checks :meth:`_dispatch` makes of it (the frame tap, the length the codec's
        decoders take: another one is malformed); any other frame goes on to
        :meth:`_dispatch`. A closure over what it reads every frame: most of a cycle's Python."""
        slot_of, raw, row, last_seen = self._slot_of.get, self._raw, self._row, self._last_seen_ns
        stats, frames_rx, full = self.stats, self.stats.frames_rx, len(self._raw)
        other = CyclicExchange._dispatch.__get__(self)

        def dispatch(msg: can.Message, now: int) -> int | None:
            kept = slot_of(msg.arbitration_id)
            if kept is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                return other(msg, now)
            slot, size, node, taken = kept
            data = msg.data
            n = len(data)
            if self.frame_tap is not None:
                self.frame_tap(now, msg.arbitration_id, bytes(data), False)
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
        qs, dqs, taus = c.decode_fd_arm_tpdo_values(data, self._scales)
        cob = self._hub_tpdo
        if self._hub_slot in self._seen:
            self._anomaly(cob, "duplicate_tpdo")
        self._seen.add(self._hub_slot)
        q, limit = self._q, self._jump_limit
        if any(abs(qn - q[i]) > limit[i] for i, qn in enumerate(qs)):
            self._anomaly(cob, "implausible_jump")
        q[:] = qs
        self._dq[:] = dqs
        self._tau[:] = taus
        self._last_seen_ns[self.hub_id] = now
        return self._hub_slot

    def _hub_note(self, nodes) -> str:
        """What a NodeTimeout adds when it names the CAN FD arm hub: whose values it carries."""
        if self.hub_id is None or self.hub_id not in nodes:
            return ""
        return (f"; node {self.hub_id} is the CAN FD arm hub, whose one TPDO (0x{self._hub_tpdo:03X}) carries "
                f"the q, dq and tau of joints {', '.join(map(str, self.joint_ids))}")

    def _pump(self, timeout_s: float) -> None:
        self._produce_heartbeat(self.clock())  # also while waiting (bring-up, SDO)
        msg = self._recv(timeout_s)
        try:
            while msg is not None:
                if msg.is_fd != self.fd and not msg.is_error_frame:  # bring-up: the profiles are never mixed
                    raise BusError(f"controller: {profile_mismatch(msg, self.fd)}")
                self._dispatch(msg, self.clock())
                msg = self._recv(0.0)
        finally:
            if self._fill:  # compiled: what was kept, decoded before the caller looks
                self._decode_pending()

    # ------------------------------------------------------------------ send
    def _send(self, frame: Frame) -> None:
        """Send that raises BusError (bring-up, SDO, NMT: a refusal there ends the step)."""
        send_frame(self.bus, frame, self.fd)
        self._sent(frame.cob_id, frame.data, None)

    def _sent(self, cob: int, data: bytes | bytearray, t_ns: int | None) -> None:
        """Account for a frame the interface took: count it, show it to the frame tap (as
        bytes: the compiled path's frames are rewritten every cycle)."""
        self.stats.frames_tx[len(data)] += 1
        if self.frame_tap is not None:
            self.frame_tap(self.clock() if t_ns is None else t_ns, cob, bytes(data), True)

    def _send_raw(self, cob: int, data: bytes, t_ns: int | None = None) -> bool:
        """Cyclic send that never raises on the first failures: a refused frame (e.g.
        ENOBUFS, "No buffer space available", from a full socketcan tx queue, or a bus-off
        adapter) is counted and dropped; the nodes then miss one RPDO/SYNC, which their
        own watchdogs and the stale rule cover. :meth:`sync` gives up (BusError) once
        sends failed in consecutive cycles for longer than the stale-TPDO time ``max_stale_ms``."""
        if self.fd:  # the CAN FD profile: every frame an FD frame with bit-rate switch
            msg = can.Message(arbitration_id=cob, is_extended_id=False, data=data, is_fd=True, bitrate_switch=True)
        else:
            msg = can.Message(arbitration_id=cob, is_extended_id=False, data=data)
        return self._send_message(msg, t_ns)

    def _send_message(self, msg: can.Message, t_ns: int | None = None) -> bool:
        """:meth:`_send_raw` of a built message (the compiled path's are built once)."""
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self._send_refused(msg, exc)
            return False
        self._sent(msg.arbitration_id, msg.data, t_ns)
        return True

    def _send_refused(self, msg: can.Message, exc: Exception) -> None:
        """Count a cyclic frame the interface refused, for :meth:`sync`'s lasting-failure rule."""
        self.stats.send_failures += 1
        self._send_failed_this_cycle = True
        self._last_send_error = f"send of 0x{msg.arbitration_id:03X} failed: {exc}"

    # ------------------------------------------------------------------ cyclic
    def positions(self) -> np.ndarray:
        """The last joint positions received (after bring-up: read over SDO) [rad]."""
        return self._q.copy()

    def sync(self) -> int:
        """Send SYNC (counter 1..240); returns the new cycle index.

        Frames still queued from earlier cycles (a TPDO that missed its receive deadline)
        are taken first, counted as ``late_frames``, and cannot be mistaken for answers to
        this SYNC: without this, one late TPDO would shift every later cycle by one."""
        recv, dispatch = self._recv, self._dispatch
        msg = recv(0.0)
        try:
            while msg is not None:
                if dispatch(msg, self.clock()) is not None:
                    self.stats.late_frames += 1
                msg = recv(0.0)
        finally:
            if self._fill:  # compiled: the late ones belong to the cycle before, decoded in it
                self._decode_pending()
        if self._send_failed_this_cycle:
            self._send_failed_this_cycle = False
            self._send_fail_cycles += 1
            if self._send_fail_cycles * self.period_ns > self.max_stale_ns:
                raise BusError(f"cycle {self._cycle}: sends failed in {self._send_fail_cycles} consecutive "
                               f"cycles ({self.stats.send_failures} frames in all); last: {self._last_send_error}")
        else:
            self._send_fail_cycles = 0
        if self.compiled:
            self._epoch += 1  # the slots seen so far are the last cycle's
        else:
            self._seen.clear()
        self._sync_counter = c.next_sync_counter(self._sync_counter)
        self._cycle += 1
        self._t_sync_prev, self._t_sync = self._t_sync, self.clock()
        if self.compiled:
            self._send_message(self._sync_msgs[self._sync_counter], self._t_sync)
        else:
            self._send_raw(COB_SYNC, c.encode_sync(self._sync_counter).data, self._t_sync)
        return self._cycle

    def collect(self) -> ArmState:
        """Collect this cycle's TPDOs: until all arrived, or the receive deadline
        (real-time) / watchdog (lock-step) passes."""
        need = set(self._awaited)
        if self.ft_id is not None and self._sync_counter % FT_TPDO2_EVERY == 0:
            need.add(self._ft_torque_slot)
        t0 = self._t_sync
        last = t0
        if self.lockstep or self._cycle == 0:
            # lock-step: the >= 1 s watchdog; real time: the first cycle after bring-up too
            # (the nodes' first SYNC answer), the receive deadline from then on
            limit = t0 + int(self.watchdog_s * 1e9)
        else:
            limit = t0 + self.rx_deadline_ns
        recv, clock, dispatch = self._recv, self.clock, self._dispatch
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
        self.stats.cycles += 1
        missing: tuple[int, ...] = ()
        if need:
            missing = self._missed(need)
        else:
            self._stale = [0] * len(self._stale)
        if self.emcy_events:
            self._raise_emcy_faults()
        st = self._state.copy()  # one array a cycle: the state's fields are views of it
        q, dq, tau, force, torque = self._state_fields
        return ArmState(self._cycle, st[q], st[dq], st[tau], st[force], st[torque], tuple(self._sw), last - t0, missing)

    def _raise_emcy_faults(self) -> None:
        """The EMCYs received since the last cycle: NodeFault naming every node whose latest
        EMCY is a fault (not 0x0000, error reset), grouped by code, e.g. all joints' SYNC
        watchdogs at once after a stall. ``node_id``/``code``: the last such EMCY. Error
        resets alone clear the list."""
        latest = {}
        for node, code, reg in self.emcy_events:
            latest[node] = (code, reg)  # a node's later EMCY replaces its earlier one
        faults = [(node, code, reg) for node, (code, reg) in latest.items() if code != 0x0000]
        if not faults:
            self.emcy_events.clear()
            return
        by_code: dict[tuple[int, int], list[int]] = {}
        for node, code, reg in faults:
            by_code.setdefault((code, reg), []).append(node)
        said = "; ".join(f"node{'s' if len(nodes) > 1 else ''} {', '.join(map(str, sorted(nodes)))}: EMCY "
                         f"0x{code:04X} ({emcy_meaning(code)}), error register 0x{reg:02X}"
                         for (code, reg), nodes in by_code.items())
        # the last EMCY of a node whose latest is a fault (reversed: a node's first is its latest)
        node = next(n for n, _, _ in reversed(self.emcy_events) if latest[n][0] != 0x0000)
        raise NodeFault(said, node_id=node, code=latest[node][0])

    def _missed(self, need: set[int]) -> tuple[int, ...]:
        """Account for the TPDOs (slots) that did not arrive this cycle; raise when that is fatal."""
        n = len(self.joint_ids)
        ft_missing = self._ft_force_slot in need or self._ft_torque_slot in need
        hub_missing = self._hub_slot in need
        missing = (tuple(self.joint_ids[i] for i in sorted(need) if i < n) + ((self.ft_id,) if ft_missing else ())
                   + ((self.hub_id,) if hub_missing else ()))
        self.stats.deadline_misses += 1
        if self.lockstep or self._cycle == 0:
            what = "lock-step watchdog" if self.lockstep else "start-up watchdog of the first cycle"
            raise NodeTimeout(
                f"cycle {self._cycle}: no TPDO from node{'s' if len(missing) > 1 else ''} "
                f"{', '.join(map(str, missing))} within the {self.watchdog_s:g} s {what}{self._hub_note(missing)}",
                self._lose(missing))
        now = self.clock()
        over = []
        hub_i = len(self._stale) - 1 if self.hub_id is not None else -1  # node_ids: joints, F/T, hub
        for i in range(len(self._stale)):
            if not (hub_missing if i == hub_i else ft_missing if i == n else i in need):
                self._stale[i] = 0
                continue
            if self._stale[i] == 0:
                self._missing_ns[i] = 0
            else:
                self._missing_ns[i] += min(self._t_sync - self._t_sync_prev, self.period_ns)
            self._stale[i] += 1
            self.stats.stale_uses += 1
            if self._missing_ns[i] + now - self._t_sync > self.max_stale_ns:
                over.append(i)
        if over:
            i = over[0]
            nodes = [self.node_ids[j] for j in over]
            raise NodeTimeout(
                f"cycle {self._cycle}: node{'s' if len(nodes) > 1 else ''} {', '.join(map(str, nodes))} missed "
                f"{'their' if len(nodes) > 1 else 'its'} TPDO for {self._stale[i]} consecutive cycles, "
                f"missing for {(self._missing_ns[i] + now - self._t_sync) / 1e6:.1f} ms of cycles since the first "
                f"unanswered SYNC (stale-TPDO time "
                f"{self.max_stale_ns / 1e6:g} ms; receive deadline {self.rx_deadline_ns / 1e6:.2f} ms after SYNC)"
                f"{self._hub_note(nodes)}", self._lose(nodes))
        return missing

    def send_torques(self, tau: Sequence[float], controlword: int = ENABLE_OPERATION) -> None:
        """Send the target torques (applied by the nodes at the next SYNC): one RPDO1
        (controlword + torque) per joint, or, with packed RPDOs and the steady "enable
        operation" controlword, one frame per 4 joints (a different controlword, e.g. quick
        stop, always goes out in every joint's RPDO1); on CAN FD one arm RPDO with every
        joint's controlword and torque. A torque that does not fit its frame: ProtocolError
        naming the joint(s), the frames before it sent."""
        if self.compiled and len(tau) == len(self.joint_ids):
            self._send_torques_compiled(tau, controlword)
        else:  # the reference (and the compiled path's answer to a count that is not one per joint)
            for cob, data in self._rpdo_frames(tau, controlword):
                self._send_raw(cob, data)
        self.service()

    def _rpdo_frames(self, tau: Sequence[float], controlword: int):
        """The reference's RPDOs of :meth:`send_torques`, (COB-ID, data) in sending order,
        each encoded by the codec when it is taken: a frame that does not fit raises its
        ProtocolError there, worded for the joint(s) it carries."""
        values = tau.tolist() if isinstance(tau, np.ndarray) else list(tau)
        if self.fd:  # CAN FD: every joint's controlword and torque in one frame
            try:
                data = c.encode_fd_arm_rpdo([controlword] * len(values), values, self._scales)
            except ProtocolError as exc:
                raise ProtocolError(f"CAN FD arm RPDO: {exc}") from None
            yield self.fd_rpdo_cob_id, data
        elif self.packed_rpdo and controlword == ENABLE_OPERATION:
            for f, cob in enumerate(self.packed_cob_ids):
                sl = slice(4 * f, 4 * f + 4)
                try:
                    data = c.encode_packed_torques(values[sl], self._scales[sl])
                except ProtocolError as exc:
                    raise ProtocolError(f"joints {', '.join(map(str, self.joint_ids[sl]))}: {exc}") from None
                yield cob, data
        else:
            encode = c.encode_joint_rpdo1
            for nid, cob, scale, value in zip(self.joint_ids, self._rpdo_cobs, self._scales, values):
                try:
                    data = encode(controlword, value, scale)
                except ProtocolError as exc:
                    raise ProtocolError(f"joint {nid}: {exc} (+-{0x7FFF * scale:.1f} N m)") from None
                yield cob, data

    def _send_torques_compiled(self, tau: Sequence[float], controlword: int) -> None:
        """:meth:`send_torques` with one kernel call encoding every frame into the messages
        built at construction. A refused frame (a torque out of range or not finite, a
        controlword beyond UINT16) is re-encoded by the codec for the reference's error."""
        steady = self.fd or (self.packed_rpdo and controlword == ENABLE_OPERATION)
        layout, msgs, spans = self._profile_rpdos if steady else self._classic_rpdos
        typed = tau
        if not (type(tau) is np.ndarray and tau.dtype is F64 and tau.ndim == 1):  # else read in place
            typed = self._tau_in
            typed[:] = tau
        ok = 0 <= controlword <= 0xFFFF
        bad = self._encode(typed, controlword, self._scale_arr, layout, self._rpdo_out) if ok else 0
        out, send, tap, tx = self._rpdo_bytes, self.bus.send, self.frame_tap, self.stats.frames_tx
        for msg, (a, b) in zip(msgs, spans) if bad < 0 else zip(msgs[:bad], spans[:bad]):
            msg.data[:] = out[a:b]
            try:  # _send_message's, inline: a tenth of the cycle
                send(msg)
            except (can.CanError, OSError) as exc:
                self._send_refused(msg, exc)
                continue
            tx[b - a] += 1
            if tap is not None:
                tap(self.clock(), msg.arbitration_id, bytes(msg.data), True)
        if bad >= 0:
            for _ in self._rpdo_frames(tau, controlword):  # raises at the frame the kernel refused
                pass
            raise AssertionError(f"the compiled encode refused RPDO {bad} of torques {list(tau)}, the codec took it")

    # ------------------------------------------------------------------ anomalies
    def _anomaly(self, cob: int, kind: str) -> None:
        """Count a duplicate or implausible TPDO, and remember its cycle by COB-ID."""
        self.stats.counters[kind] += 1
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

    # ------------------------------------------------------------------ lost nodes
    def _lose(self, nodes) -> tuple[int, ...]:
        """Mark ``nodes`` lost now (a NodeTimeout names them); returns them as a tuple."""
        now = self.clock()
        for n in nodes:
            self._lost[n] = now
        return tuple(nodes)

    def _still_heard(self, node: int) -> bool:
        """False for a node marked lost and not heard from (TPDO, heartbeat) since."""
        lost_at = self._lost.get(node)
        return lost_at is None or self._last_seen_ns.get(node, lost_at) > lost_at

    # ------------------------------------------------------------------ heartbeats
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
                              f"producer time {self.heartbeat_ms} ms){self._hub_note(silent)}", self._lose(silent))
