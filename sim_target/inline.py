"""The sim target on the master's own thread: lock-step without a thread hand-over.

:class:`InlineSimBus` is a python-can bus (``can.BusABC``) whose far end is a
:class:`~sim_target.arm.SimArm`: ``send()`` hands each frame to the arm at once, in order,
and queues the frames the arm answers with; ``recv()`` takes them from that queue. Every
frame is still encoded and decoded by the codec on both sides and passes through a
python-can bus, in order, exactly as the threaded :class:`~sim_target.runner.SimRunner`
delivers it (DESIGN 3.4: at SYNC k the nodes latch the RPDOs of cycle k-1, sample and
answer, then the plant integrates one period), so a run gives the same log; what goes is
the hand-over of every frame between two threads under one GIL, which was a fifth of a
lock-step cycle (docs/BENCHMARKS.md).

Lock-step only: in real time the plant must run on its own clock between SYNCs, which
needs the runner's thread (or process). Heartbeats and the nodes' other timed duties run
at each SYNC and while the master waits with nothing queued.

The scenario's frame loss (``bus.loss``, :func:`sim_target.canfaults.frame_loss`) is drawn
here, on the wire between the two ends: a lost RPDO never reaches the arm, a lost TPDO is
never queued for the master. The nodes and the codec know nothing of it. Since the arm
answers within ``send`` (``answers_in_send``), the master knows that what is not queued
after a SYNC was lost (``drivers.bus.drops_frames_in_lockstep``) and ends the cycle's wait
there.
"""
from __future__ import annotations

import time
from collections import deque
from typing import Callable

import can

from drivers.bus import ErrorStates, UncheckedRecv, profile_mismatch, to_message
from drivers.protocol.constants import COB_SYNC
from sim_target.arm import SimArm
from sim_target.canfaults import NodeFaults, frame_loss


class InlineSimBus(ErrorStates, UncheckedRecv, can.BusABC):
    """A bus with the simulated arm on its other end, driven in the caller's thread. Its
    own station (the master's) takes CAN error states as the in-process buses do
    (:class:`~drivers.bus.ErrorStates`); the arm's nodes take the scenario's
    ``bus.faults`` after each SYNC, as the runner gives them (:class:`NodeFaults`); the
    scenario's ``bus.loss`` is drawn on the frames it carries, from cycle 1 on."""

    answers_in_send = True
    """every answer of the arm to a frame is queued when ``send`` returns (``drivers.bus.drops_frames_in_lockstep``)"""

    def __init__(self, arm: SimArm, *, channel: str = "inline", clock: Callable[[], int] = time.monotonic_ns,
                 idle_sleep_s: float = 0.001, **kwargs):
        if not arm.lockstep:
            raise ValueError("InlineSimBus drives the arm in the master's thread: lock-step only "
                             "(real time needs the sim's own clock: sim_target.runner.SimRunner)")
        self.arm = arm
        self.clock = clock
        self.idle_sleep_s = idle_sleep_s
        self.channel_info = f"inline sim target ({channel})"
        self._rx: deque[can.Message] = deque()
        self.frames_in = 0
        self.frames_out = 0
        bus_cfg = arm.scenario.bus
        self.faults = NodeFaults(arm, bus_cfg.faults, bitrate=bus_cfg.bitrate) if bus_cfg.faults else None
        """the scenario's CAN error states of the arm's nodes (``bus.faults``), stepped after each SYNC"""
        self._faults_left = self.faults if self.faults is not None and self.faults.next_cycle is not None else None
        self.frame_loss = frame_loss(arm.scenario)
        """the scenario's ``bus.loss`` (a :class:`~drivers.bus.FrameLoss`, on from cycle 1: the
        TPDOs answering SYNC 1 and the RPDOs sent after it), None without loss"""
        super().__init__(channel=channel, **kwargs)
        self._queue(arm.power_on(clock()))

    def _queue(self, frames) -> None:
        rx, fd, channel = self._rx, self.arm.fd, self.channel_info  # CAN FD profile: every frame FD, with BRS
        loss = self.frame_loss
        if loss is None:
            for f in frames:
                rx.append(to_message(f, fd, channel=channel))
            self.frames_out += len(frames)
            return
        lost = loss.lost
        for f in frames:
            if not lost(f.cob_id):  # a lost TPDO never reaches the master
                rx.append(to_message(f, fd, channel=channel))
                self.frames_out += 1

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Deliver one frame to the arm's nodes and queue their answers (never blocks)."""
        if msg.is_extended_id or msg.is_error_frame:
            for n in self.arm.nodes:
                n.counters["extended_id_ignored" if msg.is_extended_id else "other_traffic"] += 1
            return
        if msg.is_fd != self.arm.fd:  # the two profiles are never mixed on one bus
            raise can.CanOperationError(profile_mismatch(msg, self.arm.fd))
        arm = self.arm
        loss = self.frame_loss
        if loss is not None:
            if msg.arbitration_id == COB_SYNC and not loss.active and arm.cycles >= 1:
                loss.active = True  # cycle 1: the start-up's first answer is in, the cyclic phase runs
            if loss.lost(msg.arbitration_id):  # an RPDO lost on its way: the drives keep what they latched
                return
        now = self.clock()
        self.frames_in += 1
        self._queue(arm.handle(msg.arbitration_id, bytes(msg.data), now, rtr=msg.is_remote_frame))
        if msg.arbitration_id == COB_SYNC:
            arm.finish_cycle()  # the plant integrates one period after this SYNC's TPDOs
            faults = self._faults_left
            if faults is not None and arm.cycles >= faults.next_cycle:
                faults.step(now, self._rx.append)  # before the tick: a recovered node's EMCY goes with it
                if faults.next_cycle is None:
                    self._faults_left = None
            self._queue(arm.tick(now))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._rx:
            return self._rx.popleft(), False
        # nothing queued: nothing else is on this bus, so only time can make frames (the
        # nodes' heartbeats): let it pass, at most ``timeout``
        self._queue(self.arm.tick(self.clock()))
        if not self._rx and timeout:
            time.sleep(min(timeout, self.idle_sleep_s))
            self._queue(self.arm.tick(self.clock()))
        return (self._rx.popleft(), False) if self._rx else (None, False)

    def shutdown(self) -> None:
        self._rx.clear()
        super().shutdown()
