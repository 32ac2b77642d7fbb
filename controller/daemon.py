"""The controller daemon: bring-up, tare, the fixed-period loop, clean stop or safe fault.

Per cycle (DESIGN 2): wait for the deadline (real time) -> SYNC -> collect TPDOs -> the
control law -> the safety chain -> RPDOs -> one record to the recorder child. SIGTERM and
SIGINT end the run cleanly: hold gravity, close the brakes, disable, stop the nodes,
finish the MCAP, exit 0. A fault (node lost, EMCY, limit breach, non-finite value) stops
the arm safely (quick stop, brakes), records and prints a one-line reason, exits 1.
"""
from __future__ import annotations

import signal
import time
from dataclasses import dataclass, field

import numpy as np

from controller.nric import ImpedanceController, Measured
from controller.nominal_model import NominalModel
from controller.recorder import Recorder
from controller.safety import JointLimits, SafetyChain
from controller.scheduler import PeriodicScheduler
from drivers.driver import ArmDriver
from drivers.errors import BusBusyError, DriverError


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


class StopFlag:
    def __init__(self):
        self.set_by: str | None = None

    def __call__(self, signum, _frame) -> None:
        self.set_by = signal.Signals(signum).name


def run(view, bus, recorder: Recorder | None, *, lockstep: bool, nric: bool, duration_s: float,
        stop: StopFlag, realtime_setup=None, log=print, progress=None) -> RunResult:
    r, c = view.robot, view.controller
    period_ns = view.run.period_ns
    period_s = period_ns * 1e-9
    drv = ArmDriver(bus, r.joint_ids, r.ft_node_id, period_ns=period_ns, lockstep=lockstep,
                    heartbeat_ms=view.bus.heartbeat_ms,
                    rx_deadline_ns=int(view.bus.rx_deadline_fraction * period_ns),
                    max_stale_cycles=c.safety.max_stale_cycles, boot_timeout_s=60.0, sdo_timeout_s=2.0,
                    packed_rpdo=view.bus.packed_rpdo)
    res = RunResult(1, "")
    k = -1
    tau_sent = np.zeros(r.dof)
    t_start = time.monotonic_ns()

    def event(level: str, text: str) -> None:
        if recorder is not None:
            t = k * period_ns if lockstep else time.monotonic_ns() - t_start
            recorder.event(max(k, 0), max(t, 0), level, text)

    if recorder is not None and view.bus.record_frames:
        def tap(t_ns: int, cob: int, data: bytes, tx: bool) -> None:
            recorder.frame(max(k, 0), max(0, t_ns - t_start), cob, data, tx)
        drv.frame_tap = tap
    try:
        joints = drv.bring_up()
        log(f"controller: {len(joints)} joints + F/T {r.ft_node_id} in operation enabled "
            f"({'lock-step' if lockstep else 'real-time'}, {1e9 / period_ns:.1f} Hz, NRIC {'on' if nric else 'off'})")
        model = NominalModel(r.urdf_path, r.task_dim, gravity=r.gravity, mass_scale=c.nominal.mass_scale,
                             armature=c.nominal.armature)
        ctl = ImpedanceController.from_config(c, model, nric=nric)
        safety = SafetyChain(JointLimits.from_joints(joints, c.safety.torque_limit_fraction),
                             c.safety.torque_rate_limit)
        # warm-up: the first calls into the model and the law cost milliseconds (lazy
        # set-up in numpy/Pinocchio); in real time that first cycle would reach the nodes'
        # 3-period watchdogs, so pay it before the first SYNC and start the law afresh
        warm = Measured(drv.positions(), np.zeros(r.dof), np.zeros(3))
        for _ in range(3):
            model.ee_rotation(warm.q)
            ctl.compute(warm, period_s)
            drv.service()
        ctl.restart()  # the first real cycle resets the nominal plant to the measured state
        if not lockstep and realtime_setup is not None:
            res.rt_report = realtime_setup()
            for line in res.rt_report:
                log(f"controller: {line}")
        n_cycles = max(1, round(duration_s / period_s))
        n_tare = max(1, round(view.run.tare_s / period_s))
        tare_sum, offset_f, offset_t = np.zeros(6), np.zeros(3), np.zeros(3)
        wake_arr, comp_arr, rx_arr = (np.zeros(n_cycles, dtype=np.int64) for _ in range(3))
        # the measured bus load covers the cyclic run (heartbeats included), not bring-up
        drv.stats.frames_tx[:] = [0] * 9
        drv.stats.frames_rx[:] = [0] * 9
        sched = None if lockstep else PeriodicScheduler(period_ns)

        def summarize(t_end_ns: int) -> dict:
            out = timing_summary(wake_arr[:done], comp_arr[:done], rx_arr[:done], res.missed, done)
            if sched is not None:  # wall time from the first deadline to the end of the last cycle
                out["elapsed_s"] = round((t_end_ns - sched.t0) * 1e-9, 6)
            return out
        t_start = time.monotonic_ns() if sched is None else sched.t0
        if recorder is not None:  # log time 0 on the system-wide monotonic clock (other processes)
            recorder.metadata("clock", {"t0_monotonic_ns": str(t_start), "log_time": "lockstep: cycle x period"
                                        if lockstep else "real time: deadline index x period since t0"})
        wake_late = missed = 0
        done = 0
        log_failed_said = False
        for k in range(n_cycles):
            if stop.set_by:
                break
            if sched is not None:
                tick = sched.wait()
                wake_late, missed = tick.wake_late_ns, tick.missed
                res.missed += missed
            drv.sync()
            st = drv.collect()
            t0 = time.perf_counter_ns()
            R = model.ee_rotation(st.q)
            if k < n_tare:  # zero-force window: estimate the sensor offset
                tare_sum[:3] += st.force
                tare_sum[3:] += st.torque
                f_base = t_base = np.zeros(3)
                if k == n_tare - 1:
                    offset_f, offset_t = tare_sum[:3] / n_tare, tare_sum[3:] / n_tare
                    event("info", f"F/T tared over {n_tare} cycles: force offset {np.round(offset_f, 3).tolist()} N")
            else:
                f_base = R @ (st.force - offset_f)
                t_base = R @ (st.torque - offset_t)
            try:
                cmd, it = ctl.compute(Measured(st.q, st.dq, f_base), period_s)
            except (np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
                raise _Fault(f"control law failed at q = {np.round(st.q, 4).tolist()} rad: {exc} "
                             "(singular configuration?)") from None
            sres = safety.apply(st.q, st.dq, cmd.tau, period_s)
            if sres.stop:
                raise _Fault(f"limit: {sres.stop}")
            ctl.commit(sres.tau)
            drv.send_torques(sres.tau)
            tau_sent = sres.tau
            compute_ns = time.perf_counter_ns() - t0
            wake_arr[k], comp_arr[k], rx_arr[k] = wake_late, compute_ns, st.rx_ns
            done = k + 1
            if progress is not None:
                progress(k, res.missed)
            if recorder is not None:
                log_t = k * period_ns if lockstep else (sched.t0 + tick.index * period_ns - t_start)
                recorder.record(k, log_t, q=st.q, dq=st.dq, tau_meas=st.tau, tau=sres.tau, tau_c=cmd.tau_c,
                                tau_a=cmd.tau_a, q_n=it.q_n, dq_n=it.dq_n, force=f_base, torque=t_base,
                                p=it.p, p_d=it.p_desired, v=it.pdot, p_n=it.p_n, v_n=it.pdot_n,
                                wake_late=wake_late, compute=compute_ns, rx=st.rx_ns, missed=missed)
                if recorder.failed and not log_failed_said:
                    log_failed_said = True  # said once; the loop goes on without a log
                    log(f"controller: logging failed at cycle {k} (see the recorder's message); "
                        "control continues, the log ends at its last complete chunk")
        res.cycles = done
        t_cyclic_ns = (time.monotonic_ns() - t_start) if not lockstep else done * period_ns
        res.bus_load = measured_bus_load(drv.stats, t_cyclic_ns, view.bus.bitrate, cycles=done)
        if recorder is not None:
            recorder.metadata("bus_load", {k: str(v) for k, v in res.bus_load.items()})
        res.timing = summarize(time.monotonic_ns())
        why = f"stopped by {stop.set_by}" if stop.set_by else f"duration {duration_s:g} s reached"
        # clean stop: hold gravity for one cycle, then brakes, disable, NMT stop
        hold = None
        if res.cycles:  # a signal before the first cycle: nothing to hold yet
            hold = np.clip(model.compute(st.q, np.zeros(r.dof)).g, -safety.limits.tau_max, safety.limits.tau_max)
        problems = drv.shutdown(hold_torque=hold)
        event("info", f"clean stop: {why}" + (f" ({'; '.join(problems)})" if problems else ""))
        res.exit_code, res.reason = 0, why
    except BusBusyError as exc:  # another master owns the bus: touch nothing, send nothing
        res.exit_code, res.reason = 1, f"{type(exc).__name__}: {exc}"
        event("fault", res.reason)
        return res
    except (_Fault, DriverError) as exc:
        reason = str(exc) if isinstance(exc, _Fault) else f"{type(exc).__name__}: {exc}"
        res.exit_code, res.reason = 1, reason
        t_fault = time.monotonic_ns()
        res.cycles = max(k, 0)
        event("fault", reason)
        try:
            drv.quick_stop()
            drv.shutdown(sdo_timeout_s=0.1)
        except DriverError:
            pass
        if "wake_arr" in locals():  # the cycles that ran before the fault
            res.timing = summarize(t_fault)
    res.stale = drv.stats.stale_uses
    if "safety" in locals():
        res.saturated, res.rate_limited = safety.counters.saturated, safety.counters.rate_limited
    return res


class _Fault(Exception):
    pass


def measured_bus_load(stats, duration_ns: int, bitrate_bps: int, *, cycles: int) -> dict:
    """DESIGN 3.3 from the frames this master actually sent and received in the cyclic
    phase (heartbeats included, bring-up and own echoes excluded): bits per second at nominal
    and worst-case stuffing, as a fraction of the bit rate."""
    from drivers.budget import bits_for_counts
    counts = [a + b for a, b in zip(stats.frames_tx, stats.frames_rx)]
    bits_w, bits_n = bits_for_counts(counts, True), bits_for_counts(counts, False)
    secs = max(duration_ns, 1) * 1e-9
    return {"frames": sum(counts), "frames_tx": sum(stats.frames_tx), "frames_rx": sum(stats.frames_rx),
            "duration_s": round(secs, 3), "cycles": cycles, "bitrate_bps": bitrate_bps,
            "bits_per_s_worst": round(bits_w / secs), "bits_per_s_nominal": round(bits_n / secs),
            "load_worst": round(bits_w / secs / bitrate_bps, 4), "load_nominal": round(bits_n / secs / bitrate_bps, 4),
            "late_frames": stats.late_frames, "send_failures": stats.send_failures,
            "error_frames": stats.counters.get("error_frames", 0), "foreign_ignored": stats.foreign_ignored,
            "malformed": stats.malformed}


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
