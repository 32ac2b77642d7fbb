"""The controller daemon's loop: the robot's lifecycle, the fixed-period cycles, clean stop or safe fault.

The loop owns time (ros2_control's read / update / write, DESIGN 2); its caller hands it
the robot (a ``controller.robot.RobotInterface``: configure, activate, read, write,
deactivate, fault_stop) and the controller (a factory of ``controller.api.Controller``);
``controller.launch`` composes the two for a scenario:

- read: wait for the deadline (real time; lock-step does not wait), ``robot.read()``
  (SYNC, the TPDOs into one ``ArmState``);
- update: the F/T tare step, the controller (``Controller.compute``, told the time and the
  samples' ages), the safety chain;
- write: ``robot.write(tau)`` (the RPDOs), then one record to the recorder child.

A controller may end the motion (``Command.finished``, libfranka's MotionFinished): that
cycle's command is sent, and the run stops cleanly after it.

A run lasts ``duration_s`` (``math.inf``: until stopped). SIGTERM and SIGINT end the run
cleanly: hold gravity, close the brakes, disable, stop the nodes, finish the MCAP, exit 0. A
fault (node lost, EMCY, limit breach, non-finite value) stops the arm safely (quick stop,
brakes), records and prints a one-line reason, exits 1. The timing statistics are
fixed-size (``controller.stats``): nothing the loop holds grows with the run's length.
"""
from __future__ import annotations

import dataclasses
import itertools
import math
import signal
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from controller.api import Command, Controller, Internals, LoopTiming, Measured, Wrench
from controller.nominal_model import NominalModel
from controller.robot import RobotInterface
from controller.log_records import cycle_record, internals_record
from controller.safety import JointLimits, SafetyChain, warm_kernels as warm_safety
from controller.scheduler import LockstepClock, PeriodicScheduler, Tick
from controller.stats import TimingStats
from controller.tare import FtTare
from drivers.errors import BusBusyError, DriverError
from drivers.master.state import ArmState
from logformat.recorder import Recorder

ControllerFactory = Callable[[NominalModel], Controller]
"""builds the controller once the arm is up, from the nominal model of the scenario's robot"""


@dataclass
class RunResult:
    exit_code: int
    reason: str
    cycles: int = 0
    missed: int = 0
    stale: int = 0
    saturated: int = 0
    rate_limited: int = 0
    dropped_records: int = 0
    rt_report: list[str] = field(default_factory=list)
    bus_load: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)
    """wake lateness / compute / rx percentiles [us] and misses per 10,000 cycles"""
    timing_hist: dict = field(default_factory=dict)
    """the histograms behind ``timing``: series -> [[bucket lower bound us, width us, count], ...]"""


class StopFlag:
    def __init__(self):
        self.set_by: str | None = None

    def __call__(self, signum, _frame) -> None:
        self.set_by = signal.Signals(signum).name


def run_loop(view, robot: RobotInterface, recorder: Recorder | None, controller: ControllerFactory, label: str, *,
             lockstep: bool, duration_s: float, stop: StopFlag, realtime_setup=None, log=print,
             progress=None) -> RunResult:
    """One run of ``controller`` (a factory from the nominal model) on ``robot``, for the
    scenario ``view`` (``scenario.controller_view``: the period, the safety limits, the
    tare time); ``label`` names the controller in the log. ``duration_s``: the run's
    length [s]; ``math.inf`` runs until ``stop`` is set (SIGTERM/SIGINT).
    ``progress(k, missed)`` is called after every cycle, ``log(line)`` for what to tell the user."""
    return ControlLoop(view, robot, recorder, lockstep=lockstep, log=log, progress=progress).run(
        controller, label, duration_s, stop, realtime_setup)


class ControlLoop:
    """The loop around one :class:`RobotInterface`: warm-up, configure, activate, the
    cycles (read, update, write), the clean stop (deactivate), or the safe stop on a fault."""

    def __init__(self, view, robot: RobotInterface, recorder: Recorder | None, *, lockstep: bool, log=print,
                 progress=None):
        self.view, self.robot, self.recorder = view, robot, recorder
        self.lockstep, self.log, self.progress = lockstep, log, progress
        self.period_ns = view.run.period_ns
        self.period_s = self.period_ns * 1e-9
        self.res = RunResult(1, "")
        self.k = -1
        """index of the current cycle (-1 before the first)"""
        self.t_start = time.monotonic_ns()
        """log time 0 on the monotonic clock: the first deadline once the cycles start"""
        self.stats = TimingStats()
        """the timing statistics, fixed size (``controller.stats``), allocated and warmed before bring-up"""
        self.clock: PeriodicScheduler | LockstepClock | None = None
        self.state: ArmState | None = None
        """the last measured state"""
        self.model: NominalModel | None = None
        self.ctl: Controller | None = None
        self.safety: SafetyChain | None = None
        self.tare: FtTare | None = None
        self._log_failed_said = False
        self._early_frames: list[tuple[int, int, bytes, bool]] = []
        self.tick: Tick | None = None
        """the current cycle's wake-up (the scheduler's), set before read/update"""
        self.finished_at: int | None = None
        """the cycle whose command said the motion is finished (``Command.finished``), if any"""
        self.sample_clock: SampleClock | None = None
        """what each cycle hands the controller besides the values: the time since the last
        SYNC and the age of every joint's sample (made by the first update)"""
        self._master_faults = None
        """``bus.faults`` of the master's own controller (``CanArm.master_faults``), made at the start"""
        if recorder is not None and view.bus.record_frames:
            robot.frame_tap = self._tap

    def _tap(self, t_ns: int, cob: int, data: bytes, tx: bool) -> None:
        """/can/frames on the log's clock: in lock-step the cycle's time (cycle x period,
        like every other topic), in real time the time since the first deadline. Frames
        before cycle 0 (bring-up, warm-up) wait here until that clock starts and then go
        out with their real (negative) times."""
        k = self.k
        if k < 0:
            self._early_frames.append((t_ns, cob, bytes(data), tx))
        elif self.lockstep:
            self.recorder.frame(k, k * self.period_ns, cob, data, tx)
        else:
            self.recorder.frame(k, t_ns - self.t_start, cob, data, tx)

    def _flush_early_frames(self) -> None:
        """Send the frames held before cycle 0, timed from ``t_start`` (the first deadline
        once the cycles started; the loop's creation if they never did)."""
        for t_ns, cob, data, tx in self._early_frames:
            self.recorder.frame(-1, t_ns - self.t_start, cob, data, tx)
        self._early_frames = []

    def event(self, level: str, text: str) -> None:
        if self.recorder is not None:
            t = self.k * self.period_ns if self.lockstep else time.monotonic_ns() - self.t_start
            self.recorder.event(max(self.k, 0), max(t, 0), level, text)

    # ------------------------------------------------------------------ the run
    def run(self, make_controller: ControllerFactory, label: str, duration_s: float, stop: StopFlag,
            realtime_setup=None) -> RunResult:
        res, robot = self.res, self.robot
        try:
            if not duration_s > 0:
                raise ValueError(f"duration must be > 0 s (math.inf: until stopped), got {duration_s}")
            self._start(make_controller, label, realtime_setup)
            self._cycles(None if math.isinf(duration_s) else max(1, round(duration_s / self.period_s)), stop)
            why = (f"the controller finished the motion at cycle {self.finished_at}" if self.finished_at is not None
                   else f"stopped by {stop.set_by}" if stop.set_by else f"duration {duration_s:g} s reached")
            self._clean_stop(why)
        except BusBusyError as exc:  # another master owns the bus: touch nothing, send nothing
            res.exit_code, res.reason = 1, f"{type(exc).__name__}: {exc}"
            self.event("fault", res.reason)
            self._flush_early_frames()
            return res
        except (_Fault, DriverError) as exc:
            self._fault(str(exc) if isinstance(exc, _Fault) else f"{type(exc).__name__}: {exc}")
        self._flush_early_frames()  # a run that ended before cycle 0 still logs its bring-up frames
        res.stale = robot.stats.stale_uses
        self._log_watchdogs()
        if self.safety is not None:
            res.saturated, res.rate_limited = self.safety.counters.saturated, self.safety.counters.rate_limited
        return res

    def _log_watchdogs(self) -> None:
        """What the watchdogs allowed and what they saw, as metadata (also after a fault)."""
        if self.recorder is None:
            return
        b, st = self.view.bus, self.robot.stats
        self.recorder.metadata("watchdogs", {
            "max_stale_ms": str(self.view.controller.safety.max_stale_ms), "rpdo_timeout_ms": str(b.rpdo_timeout_ms),
            "sync_watchdog_ms": str(b.sync_watchdog_ms), "heartbeat_consumer_ms": str(b.heartbeat_consumer_ms),
            "mode": "lock-step (>= 1 s watchdog, the times unused)" if self.lockstep else "real time",
            "stale_uses": str(st.stale_uses), "late_frames": str(st.late_frames)})
        can_errors = getattr(self.robot, "can_errors", None)
        if can_errors is not None:
            self.recorder.metadata("can_errors", can_errors())
        frame_loss = getattr(self.robot, "frame_loss", None)  # bus.loss: what the wire took, beside the stale uses
        lost = frame_loss() if frame_loss is not None else None
        if lost is not None:
            self.recorder.metadata("frame_loss", lost)

    def _start(self, make_controller: ControllerFactory, label: str, realtime_setup) -> None:
        """The real-time set-up, the controller and its warm-up, then bring-up (the drives enabled last)."""
        r, c, robot = self.view.robot, self.view.controller, self.robot
        master_faults = getattr(robot, "master_faults", None)
        if master_faults is not None:  # refused before anything moves if the bus cannot take them
            self._master_faults = master_faults(self.view)
        if not self.lockstep and realtime_setup is not None:
            # before bring-up: mlockall and the rest take long enough (hundreds of ms) to
            # reach the nodes' heartbeat consumer time once the master's heartbeat is armed
            self.res.rt_report = realtime_setup()
            for line in self.res.rt_report:
                self.log(f"controller: {line}")
        # the loop's own structures are fixed-size whatever the duration (nothing to
        # populate or lock in proportion to the run); the statistics' binning kernel is
        # compiled or loaded here, before bring-up arms the heartbeats and the first SYNC
        self.stats.warm()
        self.model = model = NominalModel(r.urdf_path, r.task_dim, gravity=r.gravity,
                                          mass_scale=c.nominal.mass_scale, armature=c.nominal.armature)
        self.ctl = make_controller(model)
        # warm-up, before bring-up: the first calls into the model and the law cost up to
        # hundreds of ms (numba's cached kernels load, Pinocchio's and numpy's lazy set-up).
        # Paid here, with the brakes still closed and no watchdog armed, at the robot's home
        # pose: after bring-up the drives are enabled (brakes open) and the first SYNC
        # follows at once. The law then starts afresh from the measured state.
        warm = Measured(np.array(r.home, dtype=float), np.zeros(r.dof), np.zeros(3))
        for _ in range(3):
            model.ee_rotation(warm.q)
            self.ctl.compute(warm, self.period_s)
        self.ctl.restart()
        warm_safety(r.dof)
        joints = robot.configure()
        for j in joints:  # a fault left from the last run, reset by the bring-up: said, logged
            if j.fault_at_start is not None:
                said = (f"joint {j.node_id} was in fault 0x{j.fault_at_start:04X} at start (left from the last "
                        "run or its stop); bring-up reset it")
                self.log(f"controller: warning: {said}")
                self.event("warning", said)
        robot.activate()  # the drives' enable: the brakes open just before the first SYNC
        self.log(f"controller: {len(joints)} joints + F/T {r.ft_node_id} in operation enabled "
                 f"({'lock-step' if self.lockstep else 'real-time'}, {1e9 / self.period_ns:.1f} Hz, {label})")
        self.safety = SafetyChain(JointLimits.from_joints(joints, c.safety.torque_limit_fraction),
                                  c.safety.torque_rate_limit)
        self.tare = FtTare(max(1, round(self.view.run.tare_s / self.period_s)))

    def _cycles(self, n_cycles: int | None, stop: StopFlag) -> None:
        """``n_cycles`` cycles, or (None) until ``stop`` is set."""
        res, stats, counts = self.res, self.stats, self.robot.stats
        # the measured bus load covers the cyclic run (heartbeats included), not bring-up
        counts.frames_tx[:] = [0] * len(counts.frames_tx)
        counts.frames_rx[:] = [0] * len(counts.frames_rx)
        self.clock = LockstepClock(self.period_ns) if self.lockstep else PeriodicScheduler(self.period_ns)
        self.t_start = self.clock.t0
        if self.recorder is not None:  # log time 0 on the system-wide monotonic clock (other processes)
            self.recorder.metadata("clock", {"t0_monotonic_ns": str(self.t_start), "log_time": "lockstep: cycle x period"
                                             if self.lockstep else "real time: deadline index x period since t0"})
            self._flush_early_frames()
        self.sample_clock = None  # the cycles start afresh: the first interval is one period
        faults = self._master_faults
        for k in range(n_cycles) if n_cycles is not None else itertools.count():
            self.k = k
            if stop.set_by:
                break
            if faults is not None and k >= faults.next_cycle:  # bus.faults of the master's own controller
                said = faults.step(k)
                self.event("warning", said)
                if faults.next_cycle is None:
                    faults = None
            self.tick = tick = self.clock.wait()
            res.missed += tick.missed
            state, stale_nodes, late_frames = self.read()
            t0 = time.perf_counter_ns()
            command, internals, wrench = self.update(state)
            self.write(command)
            compute_ns = time.perf_counter_ns() - t0
            stats.add(tick.wake_late_ns, compute_ns, state.rx_ns)
            if self.progress is not None:
                self.progress(k, res.missed)
            self.record(tick, state, wrench, command, internals,
                        LoopTiming(tick.wake_late_ns, compute_ns, state.rx_ns, tick.missed > 0, stale_nodes, late_frames))
            if command.finished:  # its command is sent: the run ends cleanly after this cycle
                self.finished_at = k
                break
        res.cycles = stats.done

    def read(self) -> tuple[ArmState, int, int]:
        """``robot.read()``: (the measured state, nodes whose TPDO was missing at the receive
        deadline, TPDOs of earlier cycles taken late at this SYNC)."""
        self.state, stale_nodes, late_frames = self.robot.read()
        return self.state, stale_nodes, late_frames

    def update(self, st: ArmState) -> tuple[Command, Internals | None, Wrench]:
        """Tare -> controller -> safety chain: (the command as it will be sent, the
        controller's internals, the tared base-frame wrench). The controller is told the
        real time since the last SYNC (from ``self.tick``, this cycle's wake-up; one period
        without it) and which joints' values are stale (``st.missing``): ``SampleClock``."""
        wrench, said = self.tare.apply(st.force, st.torque, self.model.ee_rotation(st.q))
        if said:
            self.event("info", said)
        if self.sample_clock is None:
            self.sample_clock = SampleClock(self.period_ns, self.view.robot.joint_ids, self.view.bus.hub_node_id)
        tick = self.tick if self.tick is not None else Tick(self.k, self.k * self.period_ns, 0, 0)
        elapsed_s, age_s = self.sample_clock.step(tick, st.missing)
        try:
            cmd, internals = self.ctl.compute(Measured(st.q, st.dq, wrench.force, age_s, self.sample_clock.t_s),
                                              elapsed_s)
        except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            raise _Fault(f"control law failed at q = {np.round(st.q, 4).tolist()} rad: {exc} "
                         "(singular configuration?)") from None
        sres = self.safety.apply(st.q, st.dq, cmd.tau, self.period_s)
        if sres.stop:
            raise _Fault(f"limit: {sres.stop}")
        self.ctl.commit(sres.tau)
        if type(cmd) is Command:  # dataclasses.replace's field walk costs ~10 us a cycle
            return Command(sres.tau, cmd.tau_c, cmd.tau_a, cmd.finished), internals, wrench
        return dataclasses.replace(cmd, tau=sres.tau), internals, wrench

    def write(self, command: Command) -> None:
        self.robot.write(command.tau)

    def record(self, tick: Tick, state: ArmState, wrench: Wrench, command: Command, internals: Internals | None,
               timing: LoopTiming) -> None:
        rec = self.recorder
        if rec is None:
            return
        rec.record(self.k, tick.index * self.period_ns, cycle_record(state, wrench, command, timing),
                   internals_record(internals))
        if rec.failed and not self._log_failed_said:
            self._log_failed_said = True  # said once; the loop goes on without a log
            self.log(f"controller: logging failed at cycle {self.k} (see the recorder's message); "
                     "control continues, the log ends at its last complete chunk")

    # ------------------------------------------------------------------ the end
    def _elapsed_ns(self, t_end_ns: int) -> int | None:
        """Real time: from the first deadline to ``t_end_ns``; lock-step: None."""
        return None if self.lockstep else t_end_ns - self.clock.t0

    def _log_bus_load(self, t_cyclic_ns: int) -> None:
        """The measured bus load and the frame counters of the cycles run, into the result and the log."""
        res = self.res
        bus = self.view.bus
        try:
            res.bus_load = measured_bus_load(self.robot.stats, t_cyclic_ns, bus.bitrate, cycles=res.cycles,
                                             data_bitrate_bps=bus.data_bitrate if bus.fd else None)
        except Exception as exc:  # noqa: BLE001 - a statistic never stands between the arm and its stop
            self.log(f"controller: bus load of the run not computed: {type(exc).__name__}: {exc}")
            self.event("warning", f"bus load of the run not computed: {type(exc).__name__}: {exc}")
            return
        if self.recorder is not None:
            self.recorder.metadata("bus_load", {k: str(v) for k, v in res.bus_load.items()})

    def _timing(self, elapsed_ns: int | None) -> None:
        """The run's timing summary and its histograms, from the fixed-size statistics."""
        full = self.stats.summary(self.res.missed, elapsed_ns, histograms=True)
        self.res.timing = {k: v for k, v in full.items() if not k.endswith("_hist")}
        self.res.timing_hist = {k[:-5]: v for k, v in full.items() if k.endswith("_hist")}

    def _clean_stop(self, why: str) -> None:
        """Bus load and timing of the run, then hold gravity for one cycle, brakes, disable, NMT stop."""
        res = self.res
        self._log_bus_load(res.cycles * self.period_ns if self.lockstep else time.monotonic_ns() - self.t_start)
        self._timing(self._elapsed_ns(time.monotonic_ns()))
        hold = None
        if res.cycles:  # a signal before the first cycle: nothing to hold yet
            lim = self.safety.limits.tau_max
            hold = np.clip(self.model.compute(self.state.q, np.zeros(self.view.robot.dof)).g, -lim, lim)
        problems = self.robot.deactivate(hold_torque=hold)
        self.event("info", f"clean stop: {why}" + (f" ({'; '.join(problems)})" if problems else ""))
        res.exit_code, res.reason = 0, why

    def _fault(self, reason: str) -> None:
        """Quick stop and shut down what is still heard; the timing of the cycles that ran."""
        res = self.res
        seen = self.robot.anomalies()
        if seen:  # e.g. a limit breach from a second station's frames on a node's COB-ID
            reason = f"{reason}; {seen}"
        res.exit_code, res.reason = 1, reason
        t_fault = time.monotonic_ns()
        res.cycles = max(self.k, 0)
        self.event("fault", reason)
        if self.clock is not None:  # the bus load and counters of the cycles that ran
            self._log_bus_load(res.cycles * self.period_ns if self.lockstep else t_fault - self.t_start)
        try:
            problems = self.robot.fault_stop()
        except DriverError as exc:
            problems = [str(exc)]
        if problems:
            self.event("fault", f"fault stop: {'; '.join(problems)}")  # part of the fault's handling
        if self.clock is not None:  # the cycles that ran before the fault
            self._timing(self._elapsed_ns(t_fault))


class _Fault(Exception):
    pass


class SampleClock:
    """What the loop tells the controller about time, from the scheduler's ticks and the
    master's stale-TPDO report, clock-free itself (the ticks carry the times).

    - ``elapsed_s``: the time from the last SYNC to this one [s], wake-up to wake-up
      (deadline + lateness). The drives hold the command latched at the last SYNC for all
      of it, and the arm moves for all of it: after a late cycle (a late wake-up, skipped
      deadlines) it is longer than the period, and a controller integrating a model of the
      arm (NRIC's nominal plant (18)) must integrate that, not one period, or its model
      falls behind the arm by the lost time at every late cycle.
    - ``age_s`` per joint: 0 when its TPDO of this cycle came in; while its values are the
      last ones re-used (``ArmState.missing``; the CAN FD arm hub's id: every joint), the
      time since the SYNC they were sampled at. None when every joint is fresh.
    - ``t_s`` (after :meth:`step`): this cycle's time since the first cycle's [s], wake-up to
      wake-up (lock-step: cycle x period), ``Measured.t_s``.
    """

    def __init__(self, period_ns: int, joint_ids, hub_id: int | None = None) -> None:
        self.period_ns = int(period_ns)
        self.joint_ids = tuple(joint_ids)
        self.hub_id = hub_id
        self._index = {nid: i for i, nid in enumerate(self.joint_ids)}
        self._prev_ns: int | None = None
        self._first_ns: int | None = None
        self._age_ns = np.zeros(len(self.joint_ids), dtype=np.int64)
        self._aged = False
        """some joint's age is not zero (its stale stretch not yet ended by a fresh sample)"""
        self.t_s = 0.0
        """the last stepped cycle's time since the first one's [s]"""

    def step(self, tick: Tick, missing: tuple[int, ...] = ()) -> tuple[float, np.ndarray | None]:
        """(elapsed_s, age_s) of the cycle woken at ``tick`` with the nodes ``missing``
        (the F/T sensor's id is not a joint's: its force is held, as sampled)."""
        now = tick.deadline_ns + tick.wake_late_ns
        elapsed = self.period_ns if self._prev_ns is None else max(now - self._prev_ns, 1)
        self._prev_ns = now
        if self._first_ns is None:
            self._first_ns = now
        self.t_s = (now - self._first_ns) * 1e-9
        if not missing:  # the common cycle: every joint fresh (its ages zeroed once, after a stale stretch)
            if self._aged:
                self._age_ns[:] = 0
                self._aged = False
            return elapsed * 1e-9, None
        stale = np.zeros(len(self.joint_ids), dtype=bool)
        for nid in missing:
            if nid == self.hub_id:  # the hub carries every joint's values
                stale[:] = True
            elif nid in self._index:
                stale[self._index[nid]] = True
        self._age_ns[~stale] = 0
        self._age_ns[stale] += elapsed
        self._aged = bool(stale.any())
        return elapsed * 1e-9, (self._age_ns * 1e-9 if self._aged else None)


def measured_bus_load(stats, duration_ns: int, bitrate_bps: int, *, cycles: int,
                      data_bitrate_bps: int | None = None) -> dict:
    """DESIGN 3.3 from the frames this master actually sent and received in the cyclic
    phase (heartbeats included, bring-up and own echoes excluded): bits per second at nominal
    and worst-case stuffing, as a fraction of the bit rate (CAN FD, ``data_bitrate_bps``:
    in bit times of the nominal rate)."""
    from drivers.budget import bits_for_counts, load_fraction
    counts = [a + b for a, b in zip(stats.frames_tx, stats.frames_rx)]
    kw = {"bitrate_bps": bitrate_bps, "data_bitrate_bps": data_bitrate_bps}
    bits_w, bits_n = bits_for_counts(counts, True, **kw), bits_for_counts(counts, False, **kw)
    duration_ns = max(duration_ns, 1)
    secs = duration_ns * 1e-9
    out = {"frames": sum(counts), "frames_tx": sum(stats.frames_tx), "frames_rx": sum(stats.frames_rx),
           "duration_s": round(secs, 3), "cycles": cycles, "bitrate_bps": bitrate_bps,
           "bits_per_s_worst": round(bits_w / secs), "bits_per_s_nominal": round(bits_n / secs),
           "load_worst": round(load_fraction(bits_w, duration_ns, bitrate_bps), 4),
           "load_nominal": round(load_fraction(bits_n, duration_ns, bitrate_bps), 4),
           "late_frames": stats.late_frames, "send_failures": stats.send_failures,
           "error_frames": stats.counters.get("error_frames", 0), "foreign_ignored": stats.foreign_ignored,
           "malformed": stats.malformed, "error_passive": stats.error_passive,
           "duplicate_tpdo": stats.counters.get("duplicate_tpdo", 0),
           "implausible_jump": stats.counters.get("implausible_jump", 0)}
    if data_bitrate_bps is not None:  # the CAN FD profile (classic results keep their keys)
        out["data_bitrate_bps"] = data_bitrate_bps
    return out


def describe_bus_load(b: dict) -> str:
    """One line for a :func:`measured_bus_load` result."""
    return (f"bus load measured {100 * b['load_worst']:.1f}% worst-case stuffing "
            f"({100 * b['load_nominal']:.1f}% nominal), {b['frames']} frames in {b['duration_s']:g} s at "
            f"{b['bitrate_bps'] / 1e6:g} Mbit/s"
            + (f" nominal, CAN FD data phase at {b['data_bitrate_bps'] / 1e6:g} Mbit/s" if "data_bitrate_bps" in b else "")
            + f"; {b['late_frames']} late, {b['send_failures']} send failures, "
            f"{b['error_frames']} error frames, {b['foreign_ignored']} foreign, {b['malformed']} malformed"
            + (f", {b['error_passive']} error passive" if b.get("error_passive") else ""))


def warm_percentiles(a_us: np.ndarray) -> dict | None:
    """p50, p99, p99.9 and max of per-cycle times [us, 1 decimal], the first tenth (at most
    1000 cycles, a second at 1 kHz) skipped as warm-up; None without samples. The one rule
    for the daemon's summary and for ``hil jitter``'s floors."""
    a = np.asarray(a_us, dtype=float)[min(len(a_us) // 10, 1000):]
    if not a.size:
        return None
    p50, p99, p999 = np.percentile(a, [50, 99, 99.9])
    return {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "p99.9": round(float(p999), 1),
            "max": round(float(a.max()), 1)}


def timing_summary(wake, comp, rx, missed: int, cycles: int) -> dict:
    """Percentiles in microseconds (the first second is skipped as warm-up when longer)."""
    out = {"cycles": int(cycles), "missed": int(missed),
           "misses_per_10k": round(1e4 * missed / max(1, cycles + missed), 2)}
    for name, a in (("wake_late", wake), ("compute", comp), ("rx", rx)):
        pct = warm_percentiles(np.asarray(a) / 1000.0)
        if pct is not None:
            out[name] = pct
    return out


def install_signal_handlers() -> StopFlag:
    flag = StopFlag()
    signal.signal(signal.SIGTERM, flag)
    signal.signal(signal.SIGINT, flag)
    return flag
