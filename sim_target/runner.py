"""The sim target's I/O loop: a python-can bus in, the arm's frames out.

Lock-step: frames are processed strictly in order and the plant advances one period per
SYNC. Real-time: the same order (latch, sample, answer, integrate the coming period right
after the TPDOs went out), but paced by the wall clock: a late SYNC or a pause in the SYNCs
first integrates the gap, so the plant follows the sim's own monotonic clock.
"""
from __future__ import annotations

import functools
import sys
import threading
import time
from typing import Callable

import can
import numpy as np

from drivers.budget import frame_time_ns
from drivers.bus import fast_recv, profile_mismatch, send_frame
from drivers.protocol.constants import COB_SYNC
from sim_target.arm import SimArm
from sim_target.canfaults import NodeFaults


class StepTimes:
    """The sim side's per-cycle budget: how long each step took [ns], the last ``size``
    samples of each (fixed memory, however long the run): ``answer`` = a SYNC received to
    its TPDOs sent (the nodes' handling, encoding and the sends), split into
    ``answer_nodes`` (the nodes: sample the plant's state, encode the TPDOs) and
    ``answer_sends`` (handing the frames to the bus: python-can and the kernel), ``advance``
    = the plant integrating one period and the truth record (only the SYNCs after which it
    integrated), ``frame`` = any other frame handled (RPDOs, SDO, NMT), ``catch_up`` = the
    plant integrating a gap after a SYNC's answer (real time: the SYNC came more than a
    quarter period after the plant's time)."""

    STEPS = ("answer", "answer_nodes", "answer_sends", "advance", "frame", "catch_up")

    def __init__(self, size: int = 1 << 16):
        self.size = size
        self._a = {k: np.zeros(size, dtype=np.int64) for k in self.STEPS}
        self._n = dict.fromkeys(self.STEPS, 0)

    def add(self, step: str, ns: int) -> None:
        n = self._n[step]
        self._a[step][n % self.size] = ns
        self._n[step] = n + 1

    def summary(self) -> dict:
        """Per step: count and p50/p99/p99.9/max [us] over the samples kept."""
        out = {}
        for k in self.STEPS:
            n = self._n[k]
            if not n:
                continue
            a = self._a[k][:min(n, self.size)] / 1e3
            p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
            out[k] = {"count": n, "p50": round(float(p50), 1), "p99": round(float(p99), 1),
                      "p99.9": round(float(p999), 1), "max": round(float(a.max()), 1)}
        return out


class SyncTrace:
    """Real time: where the sim's time went around a fault, for an after-the-fact look
    (``python -m sim_target --trace FILE``, ``benchmarks/bench_realtime.py``). Fixed memory:
    - the last ``size`` SYNCs: when each arrived (the sim's clock, CLOCK_MONOTONIC [ns], the
      clock every process of a run shares), when its TPDOs were out, and the CPU time the
      sim's thread got in between (CLOCK_THREAD_CPUTIME_ID [ns]: on a guest kernel with
      paravirt steal accounting, time the host reports as stolen is not counted, so a slow
      answer with little CPU time was held up; one with all of it ran slowly or was taken
      without the host saying so, which the probes' CPU gauge tells apart), and
      the thread's page faults and involuntary context switches in between (getrusage);
    - every pause of the sim's loop longer than ``pause_ns`` (the first ``max_pauses``): the
      loop's wait (``recv`` with a timeout) returned, a frame or its timeout, later than
      ``pause_ns`` after it last returned (the frames' handling in between included), as
      [last return, pause ns, a frame came, the thread's CPU time in it ns]. The wait never
      blocks longer than the poll interval (<= 5 ms), so a longer pause is the process held
      up (not scheduled, blocked in a call) or busy that long, not a quiet bus; the CPU
      time tells the two apart.
    Told apart at a fault: SYNCs that stopped arriving while the loop ran (the master's or
    the delivery's), a loop that stopped running (the sim's), answers that left late."""

    def __init__(self, size: int = 1 << 18, pause_ns: int = 10_000_000, max_pauses: int = 10_000):
        self.size = size
        self.pause_ns = pause_ns
        self.max_pauses = max_pauses
        self.arrived = np.zeros(size, dtype=np.int64)
        self.answered = np.zeros(size, dtype=np.int64)
        self.answer_cpu = np.zeros(size, dtype=np.int64)
        self.answer_faults = np.zeros(size, dtype=np.int64)
        self.answer_preempted = np.zeros(size, dtype=np.int64)
        self.n = 0
        self.pauses: list[list[int]] = []
        self.pauses_total = 0
        self.last_return_ns: int | None = None
        self.last_return_cpu_ns = 0

    def loop_return(self, now_ns: int, frame: bool, cpu_ns: int) -> None:
        """The loop's wait returned at ``now_ns`` (the thread's CPU time then: ``cpu_ns``)."""
        last, self.last_return_ns = self.last_return_ns, now_ns
        last_cpu, self.last_return_cpu_ns = self.last_return_cpu_ns, cpu_ns
        if last is not None and now_ns - last > self.pause_ns:
            self.pauses_total += 1
            if len(self.pauses) < self.max_pauses:
                self.pauses.append([last, now_ns - last, int(frame), cpu_ns - last_cpu])

    def sync(self, arrived_ns: int, answered_ns: int, cpu_ns: int, faults: int = 0, preempted: int = 0) -> None:
        """A SYNC that arrived at ``arrived_ns`` was answered at ``answered_ns`` with
        ``cpu_ns`` of the thread's CPU time, ``faults`` page faults (minor and major) and
        ``preempted`` involuntary context switches in between."""
        i = self.n % self.size
        self.arrived[i] = arrived_ns
        self.answered[i] = answered_ns
        self.answer_cpu[i] = cpu_ns
        self.answer_faults[i] = faults
        self.answer_preempted[i] = preempted
        self.n += 1

    def save(self, file) -> None:
        """To ``file`` (a path or a binary file), numpy's ``.npz``: ``arrived``/``answered``/
        ``answer_cpu`` [ns], ``answer_faults``, ``answer_preempted`` oldest first, ``pauses``
        (k x 4), ``syncs_total``, ``pauses_total``, ``pause_ns``."""
        k = min(self.n, self.size)
        order = (np.arange(k) + (self.n - k)) % self.size
        np.savez(file, arrived=self.arrived[order], answered=self.answered[order], answer_cpu=self.answer_cpu[order],
                 answer_faults=self.answer_faults[order], answer_preempted=self.answer_preempted[order],
                 pauses=np.array(self.pauses, dtype=np.int64).reshape(-1, 4),
                 syncs_total=self.n, pauses_total=self.pauses_total, pause_ns=self.pause_ns)


class SimRunner:
    SYNC_SPIN_NS = 300_000
    """real time, a target in its own process (``python -m sim_target`` passes it as
    ``sync_spin_ns``): from this long before the next SYNC is due (the last one's arrival
    plus a period) the target polls for it instead of blocking, so that its CPU is awake
    when the SYNC lands; it blocks again if none came within three times this past the due
    time. A halted CPU's wake-up (on this KVM guest ~90 us) otherwise delays every SYNC
    answer: lwa3 at 333 Hz, SYNC-to-last-TPDO p50 416-445 us with it, 477-518 us without
    (docs/BENCHMARKS.md). The same idea as the daemon's sleep-then-spin before a deadline.
    Off by default: in a thread beside an in-process master a poll would hold the GIL
    the master needs."""

    def __init__(self, bus: can.BusABC, arm: SimArm, *, clock: Callable[[], int] = time.monotonic_ns,
                 poll_s: float | None = None, wire_time: bool | None = None, sync_spin_ns: int | None = None):
        bus_cfg = arm.scenario.bus
        if bus_cfg.loss.any:
            raise ValueError("bus.loss: frame loss is drawn on the in-process lock-step bus of 'hil run' "
                             "(sim_target.inline.InlineSimBus), not by the runner (a sim thread or process): "
                             "expected no bus.loss here, or 'hil run' in lock-step")
        self.bus = bus
        self.arm = arm
        self.clock = clock
        self.wire_time = bus_cfg.wire_time if wire_time is None else wire_time
        self.ns_per_bit = 1e9 / bus_cfg.bitrate
        data_bps = bus_cfg.data_bitrate if bus_cfg.fd else None
        self._frame_ns = lambda n_bytes: frame_time_ns(n_bytes, bus_cfg.bitrate, data_bps)
        """worst-case-stuffed time of a frame with n data bytes on this bus profile [ns]"""
        self.bus_free_ns = 0
        """emulated wire: when the bus falls idle [ns, this process's clock]"""
        # how long one recv may block: in real time the plant advances between frames, so
        # short; in lock-step only heartbeats (>= 10 ms) need the wake-ups, and every
        # needless wake-up competes for the GIL with an in-process master
        self.poll_s = poll_s if poll_s is not None else (0.005 if arm.lockstep else min(0.005, arm.period_ns * 0.5e-9))
        self.sync_spin_ns = 0 if arm.lockstep or sync_spin_ns is None else int(sync_spin_ns)
        self.last_sync_ns: int | None = None
        """when the last SYNC arrived [ns, this process's clock]; real time only"""
        self.stop_event = threading.Event()
        self.frames_in = 0
        self.frames_out = 0
        self.send_errors = 0
        self.first_send_error: str | None = None
        """what the first failed send said (a full tx queue, a refused frame); counted, not fatal"""
        self.echo_ignored = 0
        self.profile_refused = 0
        """frames of the other bus profile (classic on CAN FD or FD on classic), ignored"""
        self.profile_error: str | None = None
        """what the first such frame was, and what this target expected (also on stderr)"""
        self.fd = arm.fd
        self.times = StepTimes()
        """the sim side's per-cycle budget (``python -m sim_target`` prints its summary)"""
        self.trace: SyncTrace | None = None
        """real time, when set: the SYNCs' arrivals and answers and the loop's pauses"""
        self.faults = NodeFaults(arm, bus_cfg.faults, bitrate=bus_cfg.bitrate) if bus_cfg.faults else None
        """the scenario's CAN error states of the arm's nodes (``bus.faults``), stepped between frames"""
        self.error_frames_sent = 0
        self._thread: threading.Thread | None = None

    def _send(self, frames, *, answer: bool = False) -> None:
        if self.wire_time and len(frames) > 1:
            frames = sorted(frames, key=lambda f: f.cob_id)  # arbitration: the lowest COB-ID wins
        for f in frames:
            if self.wire_time:
                # delivered once its last bit is on the wire; the nodes' answers queue for the
                # wire from the end of the frame they answer (real nodes answer in parallel,
                # within microseconds), not from when this one process got round to them
                self._wait_for_wire(len(f.data), answer=answer)
            try:
                send_frame(self.bus, f, self.fd)
                self.frames_out += 1
            except Exception as exc:  # a full tx queue must not kill the sim; counted
                self.send_errors += 1
                if self.first_send_error is None:
                    self.first_send_error = f"{type(exc).__name__}: {exc}"

    def _send_error_frame(self, msg: can.Message) -> None:
        """A bus error signalled (``bus.faults``' error_frame): an error frame to every
        other station; a refusal is counted as any refused send."""
        try:
            self.bus.send(msg)
            self.error_frames_sent += 1
        except (can.CanError, OSError) as exc:
            self.send_errors += 1
            if self.first_send_error is None:
                self.first_send_error = f"{type(exc).__name__}: {exc}"

    def _wait_for_wire(self, n_bytes: int, *, answer: bool = False) -> None:
        """Emulated wire time: a frame occupies the bus for its worst-case-stuffed bits
        (DESIGN 3.3) at the bit rate, starting when the bus falls idle; block until then.
        Frames the master sends are charged the same on arrival (see :meth:`run`), so the
        SYNC-to-last-TPDO latency matches a real bus. Arbitration between the master's and
        the sim's frames is approximated: whatever this process sees first goes first.
        ``answer``: queue from when the wire falls idle even if that is already past."""
        now = self.clock()
        start = self.bus_free_ns if answer else max(now, self.bus_free_ns)
        done = start + int(self._frame_ns(n_bytes))
        self.bus_free_ns = done
        left = done - now
        if left > 300_000:
            time.sleep((left - 200_000) * 1e-9)
        while self.clock() < done:
            pass

    def run(self, until: Callable[[], bool] | None = None) -> None:
        arm = self.arm
        now = self.clock()
        self._send(arm.power_on(now))
        own = arm.transmitted_cob_ids()
        period = arm.period_ns
        self.plant_wall_ns = now
        """wall time [ns] the plant's state describes (real time; see :meth:`_catch_up`)"""
        if not arm.lockstep:  # keep the collector's pauses out of the node timing
            import gc
            gc.collect()
            gc.freeze()
        recv = fast_recv(self.bus)  # the backend hook: no filter check or debug log per frame
        times, perf = self.times, time.perf_counter_ns
        spin = self.sync_spin_ns
        trace = self.trace if not arm.lockstep else None
        cpu = time.thread_time_ns
        cpu0 = 0
        can_faults = self.faults if self.faults is not None and self.faults.next_cycle is not None else None
        if trace is not None:
            import resource
            usage = functools.partial(resource.getrusage, resource.RUSAGE_THREAD)
        while not self.stop_event.is_set() and not (until and until()):
            msg = recv(self._recv_timeout(period, spin) if spin else self.poll_s)
            if trace is not None:
                trace.loop_return(self.clock(), msg is not None, cpu())
            # drain everything that is queued before any watchdog looks at the time: frames
            # that arrived in time but waited for this process are not "missing"
            while msg is not None:
                now = self.clock()
                if msg.is_extended_id:
                    for n in arm.nodes:
                        n.counters["extended_id_ignored"] += 1
                elif msg.arbitration_id in own and not msg.is_remote_frame:
                    self.echo_ignored += 1  # our own frame echoed back (udp_multicast)
                elif msg.is_fd != self.fd and not msg.is_error_frame:
                    self._refuse_profile(msg)
                elif not msg.is_error_frame:
                    if self.wire_time:  # the master's frame reaches us after its own wire time
                        self._wait_for_wire(len(msg.data))
                        now = self.clock()
                    is_sync = msg.arbitration_id == COB_SYNC and not msg.is_remote_frame
                    gap_commands = None
                    if is_sync and not arm.lockstep:
                        self.last_sync_ns = now
                        if now - self.plant_wall_ns > period // 4:
                            # the plant is more than a quarter period behind this SYNC (the sim
                            # was held up, or the SYNC is late): the gap is integrated after the
                            # answer, which never waits for it, with the commands that acted in
                            # it (the last cycle's); the TPDOs then describe the plant up to the
                            # gap earlier, fresher than the last cycle's values that a late
                            # answer would leave the master with
                            gap_commands = arm.commands()
                    self.frames_in += 1
                    if trace is not None and is_sync:
                        ru0 = usage()
                        cpu0 = cpu()
                    t0 = perf()
                    out = arm.handle(msg.arbitration_id, bytes(msg.data), now, rtr=msg.is_remote_frame)
                    tn = perf()
                    self._send(out, answer=True)
                    t1 = perf()
                    if is_sync:
                        if trace is not None:
                            cpu1, ru1 = cpu(), usage()
                            faults = ru1.ru_minflt + ru1.ru_majflt - ru0.ru_minflt - ru0.ru_majflt
                            trace.sync(now, self.clock(), cpu1 - cpu0, faults, ru1.ru_nivcsw - ru0.ru_nivcsw)
                        times.add("answer", t1 - t0)
                        times.add("answer_nodes", tn - t0)
                        times.add("answer_sends", t1 - tn)
                    else:
                        times.add("frame", t1 - t0)
                    if gap_commands is not None:
                        self._catch_up(now, period, gap_commands)
                        t2 = perf()
                        times.add("catch_up", t2 - t1)
                        t1 = t2
                    advanced = False
                    if is_sync and not arm.lockstep and self.plant_wall_ns - now < 2 * period:
                        # integrate the coming period now, right after the TPDOs went out,
                        # with the torques just latched (the same order as lock-step)
                        arm.advance(period)
                        self.plant_wall_ns += period
                        advanced = True
                    advanced |= arm.advance_pending  # lock-step: finish_cycle integrates the period
                    arm.finish_cycle()  # lock-step: the master computes while we integrate
                    if advanced:  # only the SYNCs after which the plant integrated a period
                        times.add("advance", perf() - t1)
                msg = recv(0.0)
            now = self.clock()
            if not arm.lockstep and now - self.plant_wall_ns > 2 * period:
                # no SYNC for two periods (bring-up, a skipped cycle, a stopped master):
                # the plant keeps running on the sim's own clock
                self._catch_up(now, period)
            if can_faults is not None and arm.cycles >= can_faults.next_cycle:
                can_faults.step(now, self._send_error_frame)  # before the tick: a recovered node's EMCY goes with it
                if can_faults.next_cycle is None:
                    can_faults = None
            self._send(arm.tick(now))

    def _recv_timeout(self, period: int, spin: int) -> float:
        """How long the next recv may block [s] (real time, :attr:`SYNC_SPIN_NS`): 0 (poll)
        from ``spin`` before the next SYNC is due until 3 ``spin`` after it, else up to the
        poll interval and never into that window."""
        if self.last_sync_ns is None:
            return self.poll_s
        to_spin = self.last_sync_ns + period - spin - self.clock()
        if to_spin > 0:
            return min(self.poll_s, to_spin * 1e-9)
        return 0.0 if -to_spin < 4 * spin else self.poll_s

    def _refuse_profile(self, msg: can.Message) -> None:
        """A frame of the other bus profile: ignored (a node of the other profile would not
        decode it), counted, and the first one said on stderr with what was expected."""
        self.profile_refused += 1
        if self.profile_error is None:
            self.profile_error = f"sim target: refused {profile_mismatch(msg, self.fd)}"
            print(self.profile_error, file=sys.stderr, flush=True)

    def _catch_up(self, now: int, period: int, commands=None) -> None:
        """Real time: advance the plant to ``now`` if it is more than a quarter period behind
        (with ``commands``, from ``SimArm.commands``, if given).

        The plant is integrated one period ahead after each SYNC (so the answer to the next
        SYNC costs no integration); a late SYNC or a pause integrates the gap: after the
        SYNC's answer, or while no SYNC comes."""
        gap = now - self.plant_wall_ns
        if gap > period // 4:
            self.arm.advance(gap, commands)
            self.plant_wall_ns = now

    def start(self) -> "SimRunner":
        self._thread = threading.Thread(target=self.run, name="sim-target", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self.stop_event.set()
        if self._thread is not None:
            self._thread.join(timeout)
