"""/sim/truth MCAP read back with the mcap package's reader; sim_target CLI refusals."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from drivers.bus import open_bus
from drivers.master.driver import ArmDriver
from scenario import flatten, load_scenario
from sim_target.arm import SimArm
from sim_target.runner import SimRunner
from logformat.truth import TruthWriter

ROOT = Path(__file__).resolve().parent.parent


def test_truth_file_has_one_message_per_cycle(tmp_path):
    s = load_scenario("planar-friction")
    arm = SimArm(s)
    out = tmp_path / "truth.mcap"
    arm.truth = TruthWriter(out, flatten(s))
    sb, mb = open_bus("virtual:truth"), open_bus("virtual:truth")
    runner = SimRunner(sb, arm).start()
    drv = ArmDriver(mb, s.robot.joint_ids, 16, period_ns=s.run.period_ns)
    drv.bring_up()
    for _ in range(700):  # past the 0.5 s tare window: forces act
        drv.sync(); drv.collect(); drv.send_torques([0.0, 0.0, 0.0])
    drv.shutdown()
    runner.stop(); sb.shutdown(); mb.shutdown()
    arm.truth.close()
    with out.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        assert [c.topic for c in summary.channels.values()] == ["/sim/truth"]
        schema = next(iter(summary.schemas.values()))
        assert schema.encoding == "jsonschema" and json.loads(schema.data)["required"][0] == "cycle"
        msgs = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/sim/truth"])]
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    assert [m["cycle"] for m in msgs] == list(range(700))
    assert meta["sim_config"]["robot.model"] == "planar3"
    f = np.array([m["f_ext"] for m in msgs])
    assert np.all(f[:400] == 0) and np.abs(f[600:, :2]).max() > 1.0  # tare window, then forces
    assert len(msgs[0]["tau_friction"]) == 3 and len(msgs[0]["q"]) == 3


def test_standalone_sim_refuses_a_virtual_bus():
    r = subprocess.run([sys.executable, "-m", "sim_target", "--robot", "planar3", "--bus", "virtual:x"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "virtual bus exists only inside one process" in r.stderr


def test_sim_refuses_a_scenario_of_another_robot():
    r = subprocess.run([sys.executable, "-m", "sim_target", "--robot", "lwa3", "--bus", "socketcan:vcan0",
                        "--scenario", "planar-ideal"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "scenario is for robot 'planar3'" in r.stderr


def test_truth_writer_child_keeps_order_refuses_a_bad_record_and_holds_no_other_pipe(tmp_path):
    """The truth child writes every record in order; a record of the wrong size is refused
    in the caller with what was expected; the child holds no other pipe's write end (a
    recorder started before it still sees end-of-file and finishes at once)."""
    import time

    import pytest

    from logformat.recorder import Recorder
    from logformat.reader import read_log
    rec = Recorder(tmp_path / "ctl.mcap", 3, {"name": "t"}, blocking=True)
    tw = TruthWriter(tmp_path / "truth.mcap")
    for k in range(2000):  # several batches
        tw.write(k, k * 1_000_000, [1.0, 2.0, 3.0], [0.1 * k] * 3, [float(k)] * 3, [-float(k)] * 3)
    with pytest.raises(ValueError, match=r"expected f_ext of 3 values and tau_friction, q, dq of 3 each"):
        tw.write(2000, 0, [1.0, 2.0], [0.0] * 3, [0.0] * 3, [0.0] * 3)
    t0 = time.monotonic()
    assert rec.close(timeout_s=10)
    assert time.monotonic() - t0 < 5  # not held open by the truth child
    assert tw.close() and tw.close()  # a second close is a no-op
    msgs = read_log(tmp_path / "truth.mcap").messages["/sim/truth"]
    assert [m["cycle"] for _, m in msgs] == list(range(2000))
    assert msgs[1999][1]["q"] == [1999.0] * 3 and msgs[1999][1]["dq"] == [-1999.0] * 3
    assert msgs[5][1]["tau_friction"] == [0.1 * 5] * 3 and msgs[5][1]["f_ext"] == [1.0, 2.0, 3.0]


def test_sim_step_times_keep_a_fixed_window_and_summarise_it():
    import numpy as np

    from sim_target.runner import StepTimes
    t = StepTimes(size=1000)
    for k in range(5000):  # the first 4000 fall out of the window
        t.add("answer", 1_000_000 if k < 4000 else (k - 4000 + 1) * 1000)
    s = t.summary()
    assert set(s) == {"answer"} and s["answer"]["count"] == 5000
    a = np.arange(1, 1001, dtype=float)  # the kept samples [us]
    assert s["answer"]["p50"] == round(float(np.percentile(a, 50)), 1)
    assert s["answer"]["max"] == 1000.0


def test_truth_writer_starts_its_child_at_once_when_told_the_joints_and_refuses_an_earlier_runs_parts(tmp_path):
    """With ``n_joints`` the child is forked in the constructor (in real time before the
    real-time set-up and the first SYNC, not on a cycle); split parts of an earlier run
    under the same name are refused, as the controller's recorder refuses them."""
    import pytest

    from logformat.split import Split
    tw = TruthWriter(tmp_path / "t.mcap", n_joints=3)
    assert tw.child_pid is not None
    tw.write(0, 0, [0.0] * 3, [0.0] * 3, [0.0] * 3, [0.0] * 3)
    assert tw.close()
    split = Split(max_bytes=10_000)
    first = TruthWriter(tmp_path / "run.mcap", split=split, run_id="a", n_joints=3)
    for k in range(200):
        first.write(k, k * 1_000_000, [0.0] * 3, [0.1] * 3, [0.2] * 3, [0.3] * 3)
    assert first.close() and len(first.paths) >= 1
    with pytest.raises(FileExistsError, match=r"parts of an earlier run exist"):
        TruthWriter(tmp_path / "run.mcap", split=split, run_id="b", n_joints=3)


def test_a_real_time_truth_writer_never_waits_for_a_stopped_child_and_the_file_says_what_it_dropped(tmp_path):
    """blocking=False (real time): with the child stopped (SIGSTOP: a writer starved of
    CPU) the sim's writes go on without waiting once the pipe is full; the batches that
    found it full are counted, and the file, finished after the child runs again, has
    every record that went in and the count as its truth_writer metadata."""
    import signal

    tw = TruthWriter(tmp_path / "rt.mcap", n_joints=7, blocking=False)
    os.kill(tw.child_pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        n = 12_000  # 2.5 MB of records: more than the 1 MiB pipe holds
        for k in range(n):
            tw.write(k, k * 3_000_000, [0.0] * 3, [0.1] * 7, [0.2] * 7, [0.3] * 7)
        wrote_s = time.monotonic() - t0
    finally:
        os.kill(tw.child_pid, signal.SIGCONT)
    assert tw.dropped > 0 and wrote_s < 5.0  # nothing blocked on the stopped child
    assert tw.close()
    with open(tmp_path / "rt.mcap", "rb") as f:
        r = make_reader(f)
        kept = sum(1 for _ in r.iter_messages(topics=["/sim/truth"]))
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    assert kept == n - tw.dropped
    assert meta["truth_writer"] == {"records_dropped": str(tw.dropped)}


def test_sync_trace_keeps_the_last_syncs_oldest_first_and_every_long_pause(tmp_path):
    from sim_target.runner import SyncTrace
    t = SyncTrace(size=4, pause_ns=10_000_000, max_pauses=2)
    for k in range(6):  # the first two fall out of the ring
        t.sync(1000 * k, 1000 * k + 300, 100 + k, k % 2, k // 3)
    # the loop's wait returned at 0, 5, 20 (a 15 ms pause, a frame), 30 (10 ms: not over),
    # 45 (15 ms, a timeout) and 60 ms (kept in the total only: max_pauses); the thread's
    # CPU time then: 1 ms more at each return but the pause from 30 to 45 ms (7 ms)
    for now_ms, frame, cpu_ms in ((0, False, 0), (5, False, 1), (20, True, 2), (30, False, 3), (45, False, 10),
                                  (60, True, 11)):
        t.loop_return(now_ms * 1_000_000, frame, cpu_ms * 1_000_000)
    t.save(tmp_path / "t.npz")
    with np.load(tmp_path / "t.npz") as z:
        assert z["arrived"].tolist() == [2000, 3000, 4000, 5000]
        assert (z["answered"] - z["arrived"]).tolist() == [300] * 4
        assert z["answer_cpu"].tolist() == [102, 103, 104, 105]
        assert z["answer_faults"].tolist() == [0, 1, 0, 1] and z["answer_preempted"].tolist() == [0, 1, 1, 1]
        assert z["pauses"].tolist() == [[5_000_000, 15_000_000, 1, 1_000_000], [30_000_000, 15_000_000, 0, 7_000_000]]
        assert int(z["syncs_total"]) == 6 and int(z["pauses_total"]) == 3 and int(z["pause_ns"]) == 10_000_000


def test_a_real_time_runner_traces_each_sync_when_it_arrived_and_when_it_was_answered():
    """The trace's arrival is the sim's clock when the SYNC came out of the bus, its answer
    the clock once the TPDOs were sent (a fake clock: one microsecond per reading)."""
    import itertools

    import can

    from sim_target.runner import SyncTrace
    scen = load_scenario("planar-ideal", ())
    arm = SimArm(scen, lockstep=False)
    sim_bus, master = open_bus("virtual:trace"), open_bus("virtual:trace")
    clock = itertools.count(0, 1000).__next__
    runner = SimRunner(sim_bus, arm, clock=clock)
    runner.trace = SyncTrace()
    sent_at = []
    real_send = runner._send

    def send(frames, *, answer=False):
        real_send(frames, answer=answer)
        sent_at.append(clock())
    runner._send = send
    try:
        master.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 0]), is_extended_id=False))
        for _ in range(3):
            master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        runner.run(until=lambda: arm.cycles >= 3)
        while (m := master.recv(0.0)) is not None:
            assert m.arbitration_id != 0x080
    finally:
        sim_bus.shutdown()
        master.shutdown()
    tr = runner.trace
    assert tr.n == 3
    arrived, answered = tr.arrived[:3], tr.answered[:3]
    assert np.all(np.diff(arrived) > 0) and np.all(answered > arrived)
    assert np.all(tr.answer_cpu[:3] > 0)  # the thread's own CPU time (the real clock)
    assert np.all(tr.answer_faults[:3] >= 0) and np.all(tr.answer_preempted[:3] >= 0)
    # each answer is read after its TPDOs' send returned, and before the next frame's handling
    assert all(any(a < s <= b for s in sent_at) for a, b in zip(arrived, answered))
    assert tr.pauses == []  # a fake microsecond clock never pauses 10 ms


def test_sim_refuses_a_trace_it_cannot_write_before_it_starts_and_leaves_none_when_it_cannot(tmp_path):
    r = subprocess.run([sys.executable, "-m", "sim_target", "--robot", "planar3", "--bus", "socketcan:vcan0",
                        "--realtime", "--no-rt", "--trace", str(tmp_path / "no-dir" / "t.npz")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert f"cannot write --trace {tmp_path / 'no-dir' / 't.npz'}: No such file or directory" in r.stderr
    # a bus that cannot open: exit 2 and no empty trace file left behind
    r = subprocess.run([sys.executable, "-m", "sim_target", "--robot", "planar3", "--bus", "socketcan:hilnosuch0",
                        "--realtime", "--no-rt", "--trace", str(tmp_path / "t.npz")],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "hilnosuch0" in r.stderr, r.stderr
    assert not (tmp_path / "t.npz").exists()
