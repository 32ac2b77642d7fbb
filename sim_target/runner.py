"""The sim target's I/O loop: a python-can bus in, the arm's frames out.

Lock-step: frames are processed strictly in order and the plant advances one period per
SYNC. Real-time: the same order (latch, sample, answer, integrate the coming period right
after the TPDOs went out), but paced by the wall clock: a late SYNC or a pause in the SYNCs
first integrates the gap, so the plant follows the sim's own monotonic clock.
"""
from __future__ import annotations

import threading
import time
from typing import Callable

import can

from drivers.bus import send_frame
from sim_target.arm import SimArm


class SimRunner:
    def __init__(self, bus: can.BusABC, arm: SimArm, *, clock: Callable[[], int] = time.monotonic_ns,
                 poll_s: float | None = None):
        self.bus = bus
        self.arm = arm
        self.clock = clock
        # how long one recv may block: in real time the plant advances between frames, so
        # short; in lock-step only heartbeats (>= 10 ms) need the wake-ups, and every
        # needless wake-up competes for the GIL with an in-process master
        self.poll_s = poll_s if poll_s is not None else (0.005 if arm.lockstep else min(0.005, arm.period_ns * 0.5e-9))
        self.stop_event = threading.Event()
        self.frames_in = 0
        self.frames_out = 0
        self.send_errors = 0
        self.echo_ignored = 0
        self._thread: threading.Thread | None = None

    def _send(self, frames) -> None:
        for f in frames:
            try:
                send_frame(self.bus, f)
                self.frames_out += 1
            except Exception:  # a full tx queue must not kill the sim; counted
                self.send_errors += 1

    def run(self, until: Callable[[], bool] | None = None) -> None:
        arm = self.arm
        now = self.clock()
        self._send(arm.power_on(now))
        own = arm.transmitted_cob_ids()
        period = arm.period_ns
        self.plant_wall_ns = now
        """wall time [ns] the plant's state describes (real time; see :meth:`_realtime_sync`)"""
        if not arm.lockstep:  # keep the collector's pauses out of the node timing
            import gc
            gc.collect()
            gc.freeze()
        recv = self.bus.recv
        while not self.stop_event.is_set() and not (until and until()):
            msg = recv(self.poll_s)
            # drain everything that is queued before any watchdog looks at the time: frames
            # that arrived in time but waited for this process are not "missing"
            while msg is not None:
                now = self.clock()
                if msg.is_extended_id:
                    for n in arm.nodes:
                        n.counters["extended_id_ignored"] += 1
                elif msg.arbitration_id in own and not msg.is_remote_frame:
                    self.echo_ignored += 1  # our own frame echoed back (udp_multicast)
                elif not msg.is_error_frame:
                    is_sync = msg.arbitration_id == 0x080 and not msg.is_remote_frame
                    if is_sync and not arm.lockstep:
                        self._catch_up(now, period)
                    self.frames_in += 1
                    self._send(arm.handle(msg.arbitration_id, bytes(msg.data), now, rtr=msg.is_remote_frame))
                    if is_sync and not arm.lockstep and self.plant_wall_ns - now < 2 * period:
                        # integrate the coming period now, right after the TPDOs went out,
                        # with the torques just latched (the same order as lock-step)
                        arm.advance(period)
                        self.plant_wall_ns += period
                    arm.finish_cycle()  # lock-step: the master computes while we integrate
                msg = recv(0.0)
            now = self.clock()
            if not arm.lockstep and now - self.plant_wall_ns > 2 * period:
                # no SYNC for two periods (bring-up, a skipped cycle, a stopped master):
                # the plant keeps running on the sim's own clock
                self._catch_up(now, period)
            self._send(arm.tick(now))

    def _catch_up(self, now: int, period: int) -> None:
        """Real time: advance the plant to ``now`` if it is more than a quarter period behind.

        The plant is integrated one period ahead after each SYNC (so the answer to the next
        SYNC costs no integration); a late SYNC or a pause first integrates the gap."""
        gap = now - self.plant_wall_ns
        if gap > period // 4:
            self.arm.advance(gap)
            self.plant_wall_ns = now

    def start(self) -> "SimRunner":
        self._thread = threading.Thread(target=self.run, name="sim-target", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout)
