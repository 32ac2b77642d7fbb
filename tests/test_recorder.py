"""The recorder child: records larger than the pipe's atomic write size arrive whole, and
a failure of the child of any kind cuts the log at its last chunk while control goes on."""
from __future__ import annotations

import itertools
import json
import select

from controller.recorder import REC_EVENT, Recorder
from hil.config import controller_view, flatten, load_scenario
from hil.mcaplog import read_log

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
    from controller.daemon import StopFlag, run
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
