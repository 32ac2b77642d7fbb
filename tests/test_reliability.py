"""Reliability (issue 9): faults injected on the in-process bus and over udp_multicast in
a private network namespace; each test names the fault, the expected behaviour, and what
it measures. docs/RELIABILITY.md lists these tests (checked by the last test here)."""
from __future__ import annotations

import itertools
import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from drivers.protocol import codec as c
from drivers.bus import open_bus
from drivers.master.driver import ArmDriver
from drivers.errors import BusBusyError, BusError, NodeTimeout, ProtocolError
from helpers import driver_pair, send_tpdo
from test_daemon_processes import STALL_EXPLAINS_MS, fault_time_ns, needs_netns, orchestrate, run_realtime

ROOT = Path(__file__).resolve().parent.parent
_ids = itertools.count()


# ---------------------------------------------------------------- lossy bus
@pytest.mark.parametrize("loss", [0.01, 0.05])
def test_tpdo_loss_reuses_the_last_value_at_most_2_cycles_counts_every_stale_use_then_stops(loss):
    """Fault: a fraction of the TPDOs lost (seeded). Expected: every lost TPDO is one stale
    use (the last value reused), and a loss past the stale-TPDO time (15 ms at a 10 ms
    period from the first unanswered SYNC: the third consecutive loss of one node) stops the run with NodeTimeout naming
    it. Measured: stale uses against losses injected, exactly."""
    drv, master, node = driver_pair()
    rng = np.random.default_rng(int(loss * 1000))
    injected, run_of, stopped = 0, [0, 0], None
    try:
        for k in range(3000):
            drv.clock.next_cycle()
            drv.sync()
            for j, nid in enumerate((1, 2)):
                if rng.random() < loss:
                    injected += 1
                    run_of[j] += 1
                else:
                    run_of[j] = 0
                    send_tpdo(node, nid, 1e-3 * k)
            if max(run_of) > 2:
                with pytest.raises(NodeTimeout, match=r"missed its TPDO for 3 consecutive cycles") as ei:
                    drv.collect()
                stopped = (k, ei.value.node_ids)
                break
            st_ = drv.collect()
            assert set(st_.missing) == {nid for j, nid in enumerate((1, 2)) if run_of[j]}
        assert drv.stats.stale_uses == injected
        if stopped:
            assert stopped[1] == (1 + run_of.index(3),)
    finally:
        master.shutdown()
        node.shutdown()


def test_a_node_counts_lost_syncs_by_the_counter():
    from scenario import load_scenario
    from sim_target.arm import SimArm
    arm = SimArm(load_scenario("planar-ideal"), lockstep=True)
    j = arm.joints[0]
    j.power_on(0)
    for k, counter in enumerate([1, 2, 3, 6, 7, 9]):  # 4, 5 and 8 lost
        j.handle(0x080, bytes([counter]), k * 1_000_000)
    assert j.counters["sync_lost"] == 3


# ---------------------------------------------------------------- hostile bus
def test_duplicates_and_implausible_jumps_of_our_cob_ids_are_detected_and_counted():
    drv, master, node = driver_pair()
    try:
        from drivers.master.state import JointInfo
        drv.joints = [JointInfo(n, 100.0, 0.01, 10.0, -3, 3, 2.0) for n in (1, 2)]
        drv.exchange.jump_limit = [2.0 * 2.0 * 0.01 + 1e-3] * 2  # as bring-up sets it
        drv.sync()
        send_tpdo(node, 1, 0.01); send_tpdo(node, 1, 0.9); send_tpdo(node, 2, 0.0)  # noqa: E702
        st_ = drv.collect()
        assert st_.q[0] == pytest.approx(0.9, abs=1e-6)  # the newer of the cycle is used
        drv.sync()
        send_tpdo(node, 1, 0.9); send_tpdo(node, 2, 1.5)  # noqa: E702  # 1.5 rad in 10 ms at 2 rad/s: impossible
        drv.collect()
        drv.sync()
        send_tpdo(node, 1, 0.1, data=b"\x00\x01\x02"); send_tpdo(node, 1, 0.9); send_tpdo(node, 2, 1.5)  # noqa: E702
        drv.collect()
        drv.sync()
        assert drv.stats.counters["duplicate_tpdo"] == 1
        # node 1's duplicate (0.01 -> 0.9 rad) and node 2 (0 -> 1.5 rad), each in one period
        assert drv.stats.counters["implausible_jump"] == 2
        assert drv.stats.malformed == 1
    finally:
        master.shutdown()
        node.shutdown()


def test_foreign_traffic_during_a_run_is_ignored_and_counted_and_the_run_completes(tmp_path):
    """Fault: ~5 kHz of random frames (random foreign IDs, random lengths; plus frames on
    our TPDO COB-IDs with wrong lengths) injected on the in-process bus for the whole
    cyclic phase of a lock-step run. Expected: no exception, every cycle run, anomalies
    counted in the run's bus_load metadata. (Frames with valid EMCY/NMT on our IDs would
    stop the run safely: CAN frames carry no sender, see docs/RELIABILITY.md.)"""
    from controller.daemon import StopFlag
    from controller.launch import run
    from logformat.recorder import Recorder
    from scenario import controller_view, flatten, load_scenario
    from logformat.reader import read_log as read_any
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner
    scen = load_scenario("planar-ideal")
    ch = f"virtual:rel-{next(_ids)}"
    sim_bus, ctl_bus, inj_bus = open_bus(ch), open_bus(ch), open_bus(ch)
    runner = SimRunner(sim_bus, SimArm(scen, lockstep=True)).start()
    ours = {0x000, 0x080} | {base + n for n in (1, 2, 3, 16) for base in (0x080, 0x180, 0x200, 0x280, 0x580, 0x600, 0x700)}
    foreign = np.array([i for i in range(0x800) if i not in ours and i not in (0x77F,)])
    stop_inj = threading.Event()
    sent = {"foreign": 0, "bad_length": 0}

    def inject():
        rng = np.random.default_rng(7)
        while not stop_inj.is_set():
            if rng.random() < 0.1:  # our joint TPDO1 COB-ID, wrong length
                inj_bus.send(can.Message(arbitration_id=0x181 + int(rng.integers(0, 3)), is_extended_id=False,
                                         data=bytes(rng.integers(0, 256, int(rng.integers(0, 8))).tolist())))
                sent["bad_length"] += 1
            else:
                inj_bus.send(can.Message(arbitration_id=int(rng.choice(foreign)), is_extended_id=False,
                                         data=bytes(rng.integers(0, 256, int(rng.integers(0, 9))).tolist())))
                sent["foreign"] += 1
            time.sleep(0.0002)
    view = controller_view(scen)
    out = tmp_path / "foreign.mcap"
    rec = Recorder(out, view.robot.dof, flatten(view), blocking=True)
    inj = threading.Thread(target=inject, daemon=True)
    started = []

    def progress(k, missed):
        if k == 0 and not started:
            started.append(1)
            inj.start()  # after bring-up: the cyclic phase is what is tested
    try:
        res = run(view, ctl_bus, rec, lockstep=True, nric=True, duration_s=2.0, stop=StopFlag(), progress=progress)
    finally:
        stop_inj.set()
        rec.close()
        runner.stop()
        for b in (sim_bus, ctl_bus, inj_bus):
            b.shutdown()
    assert res.exit_code == 0, res.reason
    assert res.cycles == 2000
    bl = read_any(out).metadata["bus_load"]
    print(f"injected {sent}; counted foreign {bl['foreign_ignored']}, malformed {bl['malformed']}")
    assert int(bl["foreign_ignored"]) > 0.9 * sent["foreign"] > 1000
    assert int(bl["malformed"]) > 0.5 * sent["bad_length"]


# ---------------------------------------------------------------- send failures
class _FailingBus(can.BusABC):
    """Wraps a bus; refuses sends while ``fail`` is set (like ENOBUFS on a full tx queue)."""

    def __init__(self, inner):
        self.inner, self.fail, self.channel_info = inner, False, "failing"
        super().__init__(channel="failing")

    def send(self, msg, timeout=None):
        if self.fail:
            raise can.CanOperationError("Failed to transmit: [Errno 105] No buffer space available")
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.inner._recv_internal(timeout)

    def shutdown(self):
        self.inner.shutdown()
        super().shutdown()


def test_send_failures_are_counted_and_only_a_lasting_failure_stops():
    ch = f"virtual:rel-{next(_ids)}"
    fb, node = _FailingBus(open_bus(ch)), open_bus(ch)
    drv = ArmDriver(fb, [1], ft_id=None, period_ns=10_000_000, lockstep=False, rx_deadline_ns=1_000_000)
    drv.exchange._cycle = 5
    try:
        fb.fail = True
        drv.sync()  # the SYNC is refused: counted, no exception
        drv.collect()
        drv.send_torques([0.0])
        assert drv.stats.send_failures == 3  # the SYNC, the RPDO1 and the master heartbeat
        fb.fail = False
        drv.sync(); send_tpdo(node, 1, 0.0); drv.collect(); drv.send_torques([0.0])  # noqa: E702
        fb.fail = True
        with pytest.raises(BusError, match=r"sends failed in 3 consecutive cycles .*No buffer space available"):
            for _ in range(4):
                drv.sync()
                send_tpdo(node, 1, 0.0)  # the node still answers: only the send-failure rule is tested
                drv.collect()
                drv.send_torques([0.0])
    finally:
        fb.shutdown()
        node.shutdown()


def test_the_sim_target_counts_its_refused_sends_and_keeps_the_first_reason():
    """A refused send (ENOBUFS) does not stop the sim; it is counted, the first reason kept
    (``python -m sim_target`` prints both at exit, the real-time benchmark reports them)."""
    from scenario import load_scenario
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner
    ch = f"virtual:rel-{next(_ids)}"
    fb, master = _FailingBus(open_bus(ch)), open_bus(ch)
    runner = SimRunner(fb, SimArm(load_scenario("planar-ideal", ()), lockstep=True))
    try:
        frames = runner.arm.power_on(0)  # the boot-up heartbeats of the 3 joints and the F/T
        runner._send(frames)
        assert (runner.frames_out, runner.send_errors, runner.first_send_error) == (len(frames), 0, None)
        fb.fail = True
        runner._send(frames)
        assert runner.frames_out == len(frames) and runner.send_errors == len(frames) == 4
        assert runner.first_send_error == "BusError: send of 0x701 [00] failed: Failed to transmit: [Errno 105] " \
                                          "No buffer space available"
    finally:
        fb.shutdown()
        master.shutdown()


def test_error_frames_are_counted_never_raised():
    drv, master, node = driver_pair()
    try:
        node.send(can.Message(is_error_frame=True, arbitration_id=0x20000004, is_extended_id=True, data=bytes(8)))
        drv.sync()
        assert drv.stats.counters["error_frames"] == 1
    finally:
        master.shutdown()
        node.shutdown()


# ---------------------------------------------------------------- one master per bus
def test_a_second_master_on_the_bus_is_refused_before_it_sends_anything():
    ch = f"virtual:rel-{next(_ids)}"
    other, mine = open_bus(ch), open_bus(ch)
    stop = threading.Event()

    def other_master():
        while not stop.is_set():
            other.send(can.Message(arbitration_id=0x080, is_extended_id=False, data=b"\x01"))
            time.sleep(0.003)
    t = threading.Thread(target=other_master, daemon=True)
    t.start()
    seen = []
    drv = ArmDriver(mine, [1], ft_id=None)
    drv.frame_tap = lambda *a: seen.append(a) if a[3] else None
    try:
        with pytest.raises(BusBusyError, match=r"another master is active on this bus: a SYNC \(0x080\)"):
            drv.bring_up()
        assert seen == []  # nothing sent
    finally:
        stop.set()
        t.join()
        other.shutdown()
        mine.shutdown()


def test_the_in_process_lockstep_bus_is_not_listened_on_for_another_master():
    """Its far end is the simulated arm alone (it answers within send): no other master can
    be on it, so bring-up does not spend the 0.3 s listen; any other bus is listened on."""
    from drivers.bus import sole_master
    from scenario import load_scenario
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    inline = InlineSimBus(SimArm(load_scenario("planar-ideal")))
    virtual = open_bus(f"virtual:rel-{next(_ids)}")
    try:
        assert sole_master(inline) and not sole_master(virtual)

        def no_recv(*_a, **_k):
            raise AssertionError("listened on a bus that cannot carry another master")
        for bus in (inline, virtual):  # the master reads through whichever of the two it binds
            bus.recv = bus.recv_unchecked = no_recv
        ArmDriver(inline, [1, 2, 3], ft_id=None).check_no_other_master()
        with pytest.raises(AssertionError, match="listened"):
            ArmDriver(virtual, [1, 2, 3], ft_id=None).check_no_other_master()
    finally:
        inline.shutdown()
        virtual.shutdown()


@needs_netns
def test_a_second_daemon_on_the_same_channel_refuses_to_start(tmp_path):
    res = orchestrate("planar-ideal", tmp_path / "a.mcap", 600.0, "lockstep", "second-daemon", "--no-nric")
    assert res["second_rc"] == 1, res["second_stderr"]
    assert "another master is active on this bus" in res["second_stderr"]
    assert not (tmp_path / "a.mcap.second").exists() or (tmp_path / "a.mcap.second").stat().st_size < 70_000
    assert res["rc"] == 0  # the first one was not disturbed and stopped cleanly on SIGTERM


# ---------------------------------------------------------------- node and master loss
ALL_LWA3_NODES = {1, 2, 3, 4, 5, 6, 7, 16}


_STALE_FAULT = re.compile(r"fault: NodeTimeout: cycle \d+: nodes? ([\d, ]+) missed (?:its|their) TPDO for \d+ "
                          r"consecutive cycles, missing for ([\d.]+) ms of cycles since the first unanswered SYNC "
                          r"\(stale-TPDO time 20 ms")


def _stale_fault_nodes(stderr: str) -> set[int]:
    m = _STALE_FAULT.search(stderr)
    assert m, stderr
    assert float(m.group(2)) > 20.0
    return {int(n) for n in m.group(1).split(", ")}


def _provoked_stale_fault(make_run, tries: int = 3):
    """A provoked loss of the sim whose fault must be the master's stale-TPDO rule. If the
    fault came otherwise (e.g. a node's own SYNC watchdog fired first because the master
    was held up), that is the machine's only if the stall probes saw a stall of at least
    STALL_EXPLAINS_MS between the provocation and the fault: then the run is made again;
    any other such outcome fails at once. All ``tries`` explained by the machine: a skip
    with the reasons (a failure under REQUIRE_REALTIME=1), as in ``run_realtime``."""
    notes = []
    for k in range(tries):
        res, out, _ = make_run(k)
        if _STALE_FAULT.search(res["stderr"]):
            return res, out
        t_prov, t_fault = res["t_provoke_ns"], fault_time_ns(out)
        stall = _stalls_between(res, t_prov, t_fault)
        note = (f"attempt {k + 1}: {res['stderr'].strip().splitlines()[0]}; the machine's longest stall between "
                f"the provocation and the fault: {stall:.1f} ms")
        assert stall >= STALL_EXPLAINS_MS, note + " (not the stale-TPDO fault, and no machine stall to explain it)"
        print(note)
        notes.append(note)
    msg = f"every attempt's fault was shaped by the machine's stalls: {notes}"
    if os.environ.get("REQUIRE_REALTIME") == "1":
        pytest.fail(msg + " (REQUIRE_REALTIME=1)")
    pytest.skip(msg)


KILL_EXIT_BOUND_MS = 100 + 20
"""issue 21: the daemon exits within 100 ms plus the 20 ms stale-TPDO watchdog of the kill"""


def _stalls_between(res: dict, t0_ns: int, t1_ns: int) -> float:
    """The longest stall the probes saw overlapping [t0, t1] [ms]."""
    return max((late for _, due, late in res["stalls"] if t0_ns <= due + late and due <= t1_ns), default=0) / 1e6


@needs_netns
def test_killing_the_sim_at_333hz_real_time_stops_the_arm_within_100ms(tmp_path):
    """Fault: SIGKILL of the sim target process mid-run (real time, lwa3 at 333 Hz).
    Expected: the master sees the TPDOs missing for the 20 ms stale-TPDO time, stops (quick
    stop, brake), names the nodes, exits 1 within KILL_EXIT_BOUND_MS of the kill. Measured:
    kill -> fault event in the log, kill -> exit. A fault before the kill is not taken for
    the provoked one (``run_realtime``); an exit later than the bound counts against the
    stack unless the stall probes saw the machine stall for STALL_EXPLAINS_MS or more
    between the kill and the exit (then the run is made again, at most 3 times)."""
    notes = []
    for k in range(3):
        res, out, _ = run_realtime(lambda j: (orchestrate("lwa3-sinusoid", tmp_path / f"kill{k}{j}.mcap", 600.0,
                                                          "realtime", "kill-sim", "--no-nric"),
                                              tmp_path / f"kill{k}{j}.mcap"), expect_fault=True)
        assert _stale_fault_nodes(res["stderr"]) <= ALL_LWA3_NODES
        t_stop_ms = (fault_time_ns(out) - res["t_kill_ns"]) / 1e6
        t_exit_ms = 1000 * res["t_exit"]
        print(f"kill -> fault event: {t_stop_ms:.1f} ms, kill -> exit {t_exit_ms:.0f} ms")
        # 20 ms from the first unanswered SYNC: after the kill, or up to a receive deadline
        # (1.5 ms) before it if the kill caught the sim answering
        assert 20 - 1.5 < t_stop_ms < 100, t_stop_ms
        if t_exit_ms <= KILL_EXIT_BOUND_MS:
            return
        stall = _stalls_between(res, res["t_kill_ns"], res["t_kill_ns"] + int(t_exit_ms * 1e6))
        note = f"attempt {k + 1}: kill -> exit {t_exit_ms:.0f} ms, the machine's longest stall meanwhile {stall:.1f} ms"
        assert stall >= STALL_EXPLAINS_MS, note + f" (over {KILL_EXIT_BOUND_MS} ms without a machine stall)"
        print(note)
        notes.append(note)
    pytest.fail(f"every attempt's exit was held up by the machine: {notes}")


def _stop_sim(tmp_path, stop_ms: float, *, expect_fault: bool, tag: str = ""):
    return run_realtime(lambda k: (orchestrate("lwa3-sinusoid", tmp_path / f"stop{tag}{k}.mcap", 3.0, "realtime",
                                               f"stop-sim:{stop_ms:g}", "--no-nric"), tmp_path / f"stop{tag}{k}.mcap"),
                        expect_fault=expect_fault)


@needs_netns
def test_a_10ms_stall_of_the_sim_in_real_time_is_ridden_through_and_counted(tmp_path):
    """Fault: the sim target stopped (SIGSTOP) for 10 ms mid-run, lwa3 at 333 Hz, real time:
    at least two SYNCs go unanswered in time. Expected: shorter than every 20 ms watchdog,
    so the run completes; the missing TPDOs are stale uses and their late arrival late
    frames, both counted in the summary and in the log's metadata."""
    res, out, _ = _stop_sim(tmp_path, 10, expect_fault=False)
    assert 10 <= res["stop_ms"] < 15, res["stop_ms"]
    m = re.search(r"(\d+) stale TPDO uses", res["stdout"])
    assert m and int(m.group(1)) >= len(ALL_LWA3_NODES), res["stdout"]  # at least one whole cycle
    from logformat.reader import read_log as read_any
    meta = read_any(out).metadata
    assert int(meta["watchdogs"]["stale_uses"]) == int(m.group(1))
    assert int(meta["watchdogs"]["late_frames"]) >= 1 and int(meta["bus_load"]["late_frames"]) >= 1
    assert meta["watchdogs"]["max_stale_ms"] == "20.0" and meta["watchdogs"]["rpdo_timeout_ms"] == "20"
    print(f"stopped {res['stop_ms']:.1f} ms: {m.group(1)} stale uses, {meta['watchdogs']['late_frames']} late frames")


@needs_netns
def test_a_60ms_stall_of_the_sim_in_real_time_is_a_fault_naming_the_nodes(tmp_path):
    """Fault: the sim target stopped (SIGSTOP) for 60 ms mid-run, lwa3 at 333 Hz. Expected:
    past the 20 ms stale-TPDO time the master stops the arm, naming the nodes it lost,
    within the stop (20 ms after the first SYNC it left unanswered; before its end + 10 ms)."""
    res, out = _provoked_stale_fault(lambda k: _stop_sim(tmp_path, 60, expect_fault=True, tag=f"try{k}-"))
    assert 60 <= res["stop_ms"] < 70, res["stop_ms"]
    assert _stale_fault_nodes(res["stderr"]) <= ALL_LWA3_NODES
    dt_ms = (fault_time_ns(out) - res["t_provoke_ns"]) / 1e6
    print(f"stop -> fault event: {dt_ms:.1f} ms")
    assert 20 - 1.5 < dt_ms < res["stop_ms"] + 10, dt_ms  # as in the kill test


@needs_netns
def test_sigkill_of_the_daemon_leaves_a_log_that_reads_to_the_last_second(tmp_path):
    out = tmp_path / "killed.mcap"
    # long enough for well over a second of log time on a machine 3-5x slower than this one
    # (lock-step runs at the machine's speed; the loss is bounded in log time, a chunk)
    env = dict(os.environ, RUN_BEFORE_SIGNAL_S="6.0")
    res = orchestrate("planar-ideal", out, 600.0, "lockstep", "sigkill-group", "--no-nric", env=env)
    assert res["rc"] == -9
    r = subprocess.run([sys.executable, "-m", "hil", "inspect", str(out), "--json"], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    [info] = json.loads(r.stdout)  # inspect --json: a list, one object per file
    ran_s = res["sim_syncs"] / 1000.0  # cycles the daemon ran (1 kHz log time)
    assert ran_s > 1.0
    print(f"ran {ran_s:.3f} s, log reads {info['duration_s']:.3f} s")
    assert ran_s - 1.0 < info["duration_s"] <= ran_s  # at most about the last second lost


# ---------------------------------------------------------------- logging
@needs_netns
def test_disk_full_mid_run_is_reported_and_control_continues(tmp_path):
    """Fault: the log's file system fills up mid-run (RLIMIT_FSIZE on the daemon: writes
    past 600 kB fail). Expected: the recorder says so, the loop goes on to the end, the
    run ends with exit 1 naming the log; the file reads up to its last chunk."""
    out = tmp_path / "full.mcap"
    env = dict(os.environ, CTL_FSIZE_LIMIT=str(600_000))
    res = orchestrate("planar-ideal", out, 4.0, "lockstep", "none", env=env)
    assert res["rc"] == 1
    assert "recorder: writing" in res["stderr"] and "failed" in res["stderr"]
    assert "control continued to the end" in res["stderr"]
    assert "logging failed at cycle" in res["stdout"]
    assert "4000 cycles" in res["stdout"]  # every cycle ran
    from logformat.reader import read_log as read_any
    log = read_any(out)
    print(f"log cut at {len(log.messages['/loop/timing'])} of 4000 cycles")
    assert 0 < len(log.messages["/loop/timing"]) < 4000


def test_a_full_disk_at_start_is_refused_with_exit_2_and_nothing_started(tmp_path):
    r = subprocess.run([sys.executable, "-m", "controller", "--scenario", "planar-ideal", "--bus", "socketcan:vcan0",
                        "--out", "/dev/full"], cwd=ROOT, capture_output=True, text=True, timeout=60,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 2
    assert r.stderr.strip() == "controller: cannot write the log /dev/full: No space left on device"


# ---------------------------------------------------------------- fuzzing
@settings(max_examples=400, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans())
def test_fuzz_a_joint_node_takes_any_frame_without_exception(cob, data, rtr):
    from scenario import load_scenario
    from sim_target.arm import SimArm
    global _ARM
    if "_ARM" not in globals():
        _ARM = SimArm(load_scenario("planar-ideal"), lockstep=True)
        _ARM.power_on(0)
    for n in _ARM.nodes:
        n.handle(cob, data, 1_000_000, rtr=rtr)  # only frames back, never an exception
        assert n.nmt is not None


@pytest.fixture(scope="module")
def fuzz_driver():
    """One master for all fuzz examples (module scope: hypothesis reruns the test body),
    its bus shut down at the end."""
    bus = open_bus(f"virtual:rel-fuzz-{next(_ids)}")
    yield ArmDriver(bus, [1, 2, 3], ft_id=16)
    bus.shutdown()


@settings(max_examples=400, deadline=None)
@given(st.integers(0, 0x7FF), st.binary(max_size=8))
def test_fuzz_the_master_dispatch_takes_any_frame_without_exception(fuzz_driver, cob, data):
    fuzz_driver.exchange.dispatch(can.Message(arbitration_id=cob, is_extended_id=False, data=data), 0)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["cw", "nmt", "sync"]), st.integers(0, 0xFFFF)), max_size=30))
def test_fuzz_both_state_machines_with_command_sequences(seq):
    """Random controlwords (CiA 402) and NMT commands in any order: the joint stays in a
    defined state and the brake is released only in operation enabled."""
    from drivers.protocol.ds402 import Ds402State
    from scenario import load_scenario
    from sim_target.arm import SimArm
    arm = SimArm(load_scenario("planar-ideal"), lockstep=True)
    arm.power_on(0)
    j = arm.joints[0]
    for kind, v in seq:
        if kind == "cw":
            j.handle(0x601, bytes([0x2B, 0x40, 0x60, 0x00, v & 0xFF, v >> 8, 0, 0]), 0)
        elif kind == "nmt":
            j.handle(0x000, bytes([v & 0xFF, (v >> 8) % 2]), 0)
        else:
            j.handle(0x080, bytes([1 + v % 240]), 0)
        assert isinstance(j.state, Ds402State)
        assert arm.joint_io[0].brake_released == (j.state is Ds402State.OPERATION_ENABLED)


def test_decoders_raise_only_the_protocols_own_error():
    rng = np.random.default_rng(3)
    decoders = [c.decode_nmt, c.decode_sync, c.decode_emcy, c.decode_heartbeat, c.decode_sdo_request,
                c.decode_sdo_response, lambda d: c.decode_joint_tpdo1_values(d, 0.01), c.decode_joint_tpdo2, c.decode_ft_tpdo1,
                c.decode_ft_tpdo2, lambda d: c.decode_packed_torques(d, [0.01] * 4)]
    for _ in range(3000):
        data = bytes(rng.integers(0, 256, int(rng.integers(0, 9))).tolist())
        for dec in decoders:
            try:
                dec(data)
            except ProtocolError:
                pass


# ---------------------------------------------------------------- the report
def test_reliability_doc_lists_only_tests_that_exist():
    doc = (ROOT / "docs" / "RELIABILITY.md").read_text()
    named = set(re.findall(r"`(test_[a-z0-9_]+)`", doc))
    have = set()
    for f in (ROOT / "tests").glob("test_*.py"):
        have |= set(re.findall(r"^def (test_[a-z0-9_]+)", f.read_text(), re.M))
    assert named, "docs/RELIABILITY.md names no tests"
    assert named <= have, sorted(named - have)
    mine = set(re.findall(r"^def (test_[a-z0-9_]+)", Path(__file__).read_text(), re.M))
    assert mine - {"test_reliability_doc_lists_only_tests_that_exist"} <= named, sorted(mine - named)


def test_emcy_stops_the_run_with_the_decoded_code_but_error_reset_does_not():
    from drivers.errors import NodeFault
    drv, master, node = driver_pair()
    try:
        node.send(can.Message(arbitration_id=0x081, is_extended_id=False, data=bytes(8)))  # 0x0000 error reset
        drv.sync(); send_tpdo(node, 1, 0.0); send_tpdo(node, 2, 0.0)  # noqa: E702
        drv.collect()  # no fault
        node.send(can.Message(arbitration_id=0x082, is_extended_id=False,
                              data=bytes([0x50, 0x82, 0x11, 0, 0, 0, 0, 0])))  # 0x8250 RPDO timeout
        drv.sync(); send_tpdo(node, 1, 0.0); send_tpdo(node, 2, 0.0)  # noqa: E702
        with pytest.raises(NodeFault, match=r"node 2: EMCY 0x8250 \(RPDO timeout\), error register 0x11") as ei:
            drv.collect()
        assert ei.value.node_id == 2 and ei.value.code == 0x8250
    finally:
        master.shutdown()
        node.shutdown()


@pytest.mark.parametrize("value", ["!!python/name:os.system ''", "!!python/object/apply:os.system ['touch {flag}']"])
def test_no_config_value_is_ever_executed(tmp_path, value):
    """YAML tags that would construct Python objects are refused with the file, line and
    key; nothing runs (the scenario is composed with yaml.SafeLoader)."""
    from scenario import ConfigError, load_scenario
    flag = tmp_path / "executed"
    text = (ROOT / "scenario/scenarios/planar-ideal.yaml").read_text()
    bad = tmp_path / "evil.yaml"
    bad.write_text(text.replace("  rate_hz: 1000", "  rate_hz: " + value.format(flag=flag)))
    with pytest.raises(ConfigError, match=r"evil\.yaml:\d+: run\.rate_hz: "):
        load_scenario(str(bad))
    assert not flag.exists()


# ---------------------------------------------------------------- a dead arm
class _DyingArmBus:
    """An InlineSimBus whose nodes can all go silent at once (``dead``): from then on they
    hear nothing and send nothing, as a powered-off arm."""

    @staticmethod
    def make(scenario: str):
        from scenario import load_scenario
        from sim_target.arm import SimArm
        from sim_target.inline import InlineSimBus

        class Bus(InlineSimBus):
            dead = False

            def send(self, msg, timeout=None):
                if not self.dead:
                    super().send(msg, timeout)

            def _recv_internal(self, timeout):
                if self.dead:
                    time.sleep(min(timeout or 0.0, 0.001))
                    return None, False
                return super()._recv_internal(timeout)
        return Bus(SimArm(load_scenario(scenario), lockstep=True))


def test_after_a_node_timeout_the_stop_sends_no_sdo_to_the_lost_nodes_and_returns_at_once():
    """Fault: every node of the arm goes silent mid-run (lock-step). Expected: NodeTimeout
    naming them; the quick stop (one RPDO per joint + SYNC) and the NMT stop go out once,
    to all; no SDO to a lost node; the stop returns well within one SDO timeout."""
    bus = _DyingArmBus.make("lwa3-sinusoid")
    drv = ArmDriver(bus, range(1, 8), 16, period_ns=3_003_003, lockstep=True, watchdog_s=1.0, sdo_timeout_s=0.5)
    drv.bring_up()
    for _ in range(20):
        drv.sync()
        drv.collect()
        drv.send_torques(np.zeros(7))
    bus.dead = True
    drv.sync()
    with pytest.raises(NodeTimeout) as err:
        drv.collect()
    assert set(err.value.node_ids) == {1, 2, 3, 4, 5, 6, 7, 16}
    sent = []
    drv.frame_tap = lambda t, cob, data, tx: sent.append(cob) if tx else None
    t0 = time.monotonic()
    drv.quick_stop()
    problems = drv.shutdown(sdo_timeout_s=0.5)
    took = time.monotonic() - t0
    print(f"stop after the fault: {took * 1e3:.1f} ms, frames sent {[hex(c) for c in sent]}")
    assert not [cob for cob in sent if 0x600 < cob <= 0x67F], "an SDO request went to a lost node"
    assert sorted(cob for cob in sent if 0x200 < cob <= 0x27F) == [0x200 + n for n in range(1, 8)]
    assert sent.count(0x080) == 1 and sent.count(0x000) == 1  # one SYNC (quick stop), one NMT stop
    assert any("not heard since" in p and "1, 2, 3, 4, 5, 6, 7" in p for p in problems), problems
    assert took < 0.25


def test_a_stop_waits_on_the_nodes_still_heard_at_once_not_in_turn():
    """Fault: the nodes stop answering without a NodeTimeout naming them first (e.g. a
    fault of another kind, then the arm loses power). Expected: the controlword SDOs go to
    all joints at once: the stop takes about two SDO timeouts (shutdown, then disable
    voltage is skipped for the nodes that did not answer), not one per joint."""
    bus = _DyingArmBus.make("lwa3-sinusoid")
    drv = ArmDriver(bus, range(1, 8), 16, period_ns=3_003_003, lockstep=True, sdo_timeout_s=0.5)
    drv.bring_up()
    bus.dead = True
    t0 = time.monotonic()
    problems = drv.shutdown(sdo_timeout_s=0.2)
    took = time.monotonic() - t0
    print(f"stop with 7 silent joints, SDO timeout 0.2 s: {took * 1e3:.0f} ms; {problems}")
    assert len([p for p in problems if "shutdown: NodeTimeout" in p or "no SDO answer" in p]) == 7
    assert took < 0.5  # one timeout of 0.2 s for all, not 7 x 0.2 s


def test_a_dead_arm_in_lock_step_ends_the_daemon_within_1_5_s_of_the_fault():
    """Fault: the arm's nodes all go silent mid-run of the daemon (lock-step, in-process).
    Expected: the fault names the nodes, and ``controller.launch.run`` returns within
    1.5 s of the fault (not one SDO timeout per dead node)."""
    from controller.daemon import StopFlag
    from controller.launch import run
    from scenario import controller_view, load_scenario
    bus = _DyingArmBus.make("lwa3-sinusoid")
    view = controller_view(load_scenario("lwa3-sinusoid"))
    faults = []

    class Events:  # the recorder's event hook: when the fault was taken
        failed = False

        def event(self, k, t, level, text):
            if level == "fault":
                faults.append(time.monotonic())

        def metadata(self, *a):
            pass

        def record(self, *a):
            pass

        def frame(self, *a):
            pass

    def progress(k, missed):
        if k == 100:
            bus.dead = True
    res = run(view, bus, Events(), lockstep=True, nric=False, duration_s=60.0, stop=StopFlag(), progress=progress,
              log=lambda line: None)
    t_return = time.monotonic()
    assert res.exit_code == 1 and res.cycles == 101, res
    assert re.match(r"NodeTimeout: cycle 101: no TPDO from nodes 1, 2, 3, 4, 5, 6, 7, 16 within", res.reason), res.reason
    print(f"fault to the return of run: {(t_return - faults[0]) * 1e3:.1f} ms")
    assert t_return - faults[0] < 1.5


def test_a_second_sender_on_a_nodes_tpdo_cob_id_is_named_in_the_fault_and_counted_in_the_log(tmp_path):
    """Fault: a rogue station answers every SYNC with random data on joint 1's TPDO1 COB-ID
    (0x181), after the joint's own, during a lock-step run (the sim on InlineSimBus, so the
    order is fixed). Expected: the
    run stops safely (exit 1), the reason names the duplicates on 0x181, and the log's
    ``bus_load`` metadata holds the counts, which ``hil inspect`` shows."""
    from controller.daemon import StopFlag
    from controller.launch import run
    from logformat.recorder import Recorder
    from drivers.protocol.codec import Frame
    from scenario import controller_view, flatten, load_scenario
    from hil.inspect import inspect_files
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    scen = load_scenario("planar-ideal")
    arm = SimArm(scen, lockstep=True)
    rng = np.random.default_rng(21)
    sent = []
    handle = arm.handle

    def with_rogue(cob_id, data, now_ns, *, rtr=False):
        """From cycle 50 on, a second station answers every SYNC on 0x181 too, right after
        joint 1's own TPDO1 (deterministic: the order is the list's)."""
        out = handle(cob_id, data, now_ns, rtr=rtr)
        if cob_id == 0x080 and arm.cycles > 50:
            i = next(k for k, f in enumerate(out) if f.cob_id == 0x181)
            out.insert(i + 1, Frame(0x181, bytes(rng.integers(0, 256, 8).tolist())))
            sent.append(1)
        return out
    arm.handle = with_rogue
    bus = InlineSimBus(arm)
    view = controller_view(scen)
    out = tmp_path / "rogue.mcap"
    rec = Recorder(out, view.robot.dof, flatten(view), blocking=True)
    try:
        res = run(view, bus, rec, lockstep=True, nric=True, duration_s=20.0, stop=StopFlag(), log=lambda line: None)
    finally:
        rec.close()
        bus.shutdown()
    print(f"{len(sent)} rogue frames; {res.cycles} cycles; reason: {res.reason}")
    assert res.exit_code == 1 and res.cycles < 20_000
    m = re.search(r"in the last \d+ cycles 0x181: (\d+) duplicate TPDOs, (\d+) implausible jumps: two stations may be "
                  r"sending on this COB-ID", res.reason)
    assert m and int(m.group(1)) > 0, res.reason
    assert res.bus_load["duplicate_tpdo"] >= int(m.group(1))
    text, _ = inspect_files([str(out)], as_json=False)
    m2 = re.search(r"TPDOs on our COB-IDs: (\d+) duplicates in a cycle, (\d+) implausible jumps", text)
    assert m2 and int(m2.group(1)) == res.bus_load["duplicate_tpdo"], text
    assert int(m2.group(2)) == res.bus_load["implausible_jump"]
