"""The recorder child: records larger than the pipe's atomic write size arrive whole, and
a failure of the child of any kind cuts the log at its last chunk while control goes on."""
from __future__ import annotations

import itertools
import json
import select

import logformat as lf
from logformat.recorder import REC_EVENT, Recorder
from scenario import controller_view, flatten, load_scenario
from logformat.reader import read_log

_ids = itertools.count()


def test_an_event_of_10_kB_reaches_the_log_intact(tmp_path):
    text = "".join(f"{i:05d} " for i in range(1700))  # 10,200 characters, > PIPE_BUF
    assert len(text) > 2 * select.PIPE_BUF
    out = tmp_path / "ev.mcap"
    rec = Recorder(out, 3, {"name": "t"})
    assert rec.event(4, 4_000_000, "warning", text)
    assert rec.event(5, 5_000_000, "info", "after it")
    assert rec.metadata("big", {f"key{i}": "v" * 20 for i in range(300)})  # > PIPE_BUF too
    assert rec.close()
    log = read_log(out)
    assert log.complete
    msgs = [m for _, m in log.messages["/loop/events"]]  # foxglove.Log, + the cycle
    assert [(m["cycle"], m["level"], m["message"], m["name"]) for m in msgs] == [
        (4, 3, text, "controller"), (5, 2, "after it", "controller")]  # WARNING, INFO
    assert log.metadata["big"]["key299"] == "v" * 20


def test_a_child_failure_of_any_kind_cuts_the_log_with_one_line_and_control_continues(tmp_path, capfd):
    """A record the child cannot decode (not an OSError) at cycle 1000 of a 2000-cycle
    lock-step run: every cycle still runs, the daemon says once that logging failed, the
    child says why in one line, and the file reads up to its last complete chunk."""
    from controller.daemon import StopFlag
    from controller.launch import run
    from drivers.bus import open_bus
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner

    scen = load_scenario("planar-ideal")
    view = controller_view(scen)
    ch = f"virtual:rec-{next(_ids)}"
    sim_bus, bus = open_bus(ch), open_bus(ch)
    runner = SimRunner(sim_bus, SimArm(scen, lockstep=True)).start()
    out = tmp_path / "cut.mcap"
    rec = Recorder(out, view.robot.dof, flatten(view), blocking=True)
    lines: list[str] = []

    def progress(k, _missed):
        if k == 1000:
            rec._send(REC_EVENT, k, 0, b"{not json")  # what a cut event used to be

    try:
        res = run(view, bus, rec, lockstep=True, nric=True, duration_s=2.0, stop=StopFlag(), progress=progress,
                  log=lines.append)
    finally:
        finished = rec.close()
        runner.stop()
        sim_bus.shutdown()
        bus.shutdown()
    assert res.exit_code == 0, res.reason
    assert res.cycles == 2000
    assert rec.failed and not finished
    assert len([ln for ln in lines if "logging failed at cycle" in ln]) == 1
    said = [ln for ln in capfd.readouterr().err.splitlines() if "recorder:" in ln]
    assert len(said) == 1 and "JSONDecodeError" in said[0] and "last complete chunk" in said[0], said
    log = read_log(out)
    assert not log.complete
    n = len(log.messages.get("/loop/timing", []))
    assert 0 < n <= 1001
    json.dumps(log.messages["/loop/timing"][-1][1])  # the last message read is whole


def _record_cycles(rec: Recorder, n_joints: int, cycles: range) -> None:
    import numpy as np

    from types import SimpleNamespace

    from controller.api import Command, LoopTiming, Wrench
    from controller.log_records import cycle_record
    for k in cycles:
        v = np.full(n_joints, float(k))
        st = SimpleNamespace(q=v, dq=v + 0.5, tau=v + 0.25)  # the ArmState fields the recorder reads
        rec.record(k, k * 1_000_000, cycle_record(st, Wrench(np.zeros(3), np.zeros(3)), Command(v, v, v),
                                                  LoopTiming(0, 0, 0, False, 0, 0)))


def test_a_real_time_recorder_never_waits_for_a_stopped_child_and_the_log_says_what_it_dropped(tmp_path):
    """Real time (non-blocking): with the child stopped (SIGSTOP: a writer starved of CPU)
    the loop's records go on without waiting once the pipe is full; the dropped ones are
    counted, and the log, finished after the child runs again, has the count as its
    ``recorder`` metadata beside every record that went in."""
    import os
    import signal
    import time

    from mcap.reader import make_reader
    out = tmp_path / "rt.mcap"
    rec = Recorder(out, 7, {"name": "t"}, blocking=False)
    os.kill(rec.child_pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        _record_cycles(rec, 7, range(20_000))  # far more than the pipe holds
        took = time.monotonic() - t0
    finally:
        os.kill(rec.child_pid, signal.SIGCONT)
    assert rec.dropped > 0 and took < 10.0
    assert rec.close()
    with open(out, "rb") as f:
        r = make_reader(f)
        kept = sum(1 for _ in r.iter_messages(topics=["/loop/timing"]))
        meta = {m.name: m.metadata for m in r.iter_metadata()}
    assert kept == 20_000 - rec.dropped
    assert meta["recorder"] == {"records_dropped": str(rec.dropped)}


def test_lock_step_batches_lose_nothing_and_keep_the_order(tmp_path):
    """Blocking (lock-step) mode hands the records over in batches: every cycle arrives, in
    order, with events and metadata where they were recorded."""
    out = tmp_path / "batch.mcap"
    rec = Recorder(out, 3, {"name": "t"}, blocking=True)
    _record_cycles(rec, 3, range(0, 500))
    assert rec.event(500, 500_000_000, "info", "between")
    _record_cycles(rec, 3, range(500, 1000))
    assert rec.close()
    assert rec.sent == 1001 and rec.dropped == 0
    log = read_log(out)
    cycles = [m["cycle"] for _, m in log.messages["/arm/measured"]]
    assert cycles == list(range(1000))
    assert [m["q"][0] for _, m in log.messages["/arm/measured"]] == [float(k) for k in range(1000)]
    assert [m["cycle"] for _, m in log.messages["/loop/events"]] == [500]


def test_an_event_reaches_the_child_at_once_in_lock_step(tmp_path):
    """A SIGKILL of the daemon right after it logged a fault keeps the fault: events are not
    held back in the lock-step batch (the cycles after the last batch are what is lost)."""
    import os
    import signal
    import subprocess
    import sys
    import textwrap
    out = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(__import__('pathlib').Path(__file__).resolve().parent)!r})
        from test_recorder import _record_cycles
        from logformat.recorder import Recorder
        rec = Recorder({str(out)!r}, 3, {{"name": "t"}}, blocking=True)
        _record_cycles(rec, 3, range(10))
        rec.event(10, 10_000_000, "fault", "the reason")
        _record_cycles(rec, 3, range(11, 15))  # still in the batch when the daemon dies
        os.kill(os.getpid(), signal.SIGKILL)
    """)
    root = __import__("pathlib").Path(__file__).resolve().parent.parent
    p = subprocess.run([sys.executable, "-c", script], cwd=root, capture_output=True, text=True, timeout=60)
    assert p.returncode == -signal.SIGKILL, p.stderr
    # the child sees end-of-file and finishes the file
    import time
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        log = read_log(out)
        if log.complete:
            break
        time.sleep(0.1)
    assert log.complete
    assert [lf.event_of(m) for _, m in log.messages["/loop/events"]] == [("fault", "the reason")]
    assert [m["cycle"] for _, m in log.messages["/arm/measured"]] == list(range(10))
    assert os.path.getsize(out) > 0
