"""The daemon and the sim target as separate processes on udp_multicast inside a private
network namespace (unshare -n; skipped where that is not permitted), and the daemon
in-process on the virtual bus for its fault paths."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parent.parent
TOPICS = {"/arm/measured", "/arm/command", "/arm/nominal", "/ee/wrench", "/ee/pose", "/ee/pose_nominal", "/ee/task",
          "/tf", "/robot_description", "/loop/timing", "/loop/events"}


def netns_available() -> bool:
    if not shutil.which("unshare") or not shutil.which("ip"):
        return False
    r = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    return r.returncode == 0


needs_netns = pytest.mark.skipif(not netns_available(), reason="unshare -n not permitted here")


def orchestrate(scenario, out, duration, mode, action="none", *extra, env=None):
    r = subprocess.run(["unshare", "-n", sys.executable, str(ROOT / "tests" / "netns_orchestrate.py"),
                        scenario, str(out), str(duration), mode, action, *extra],
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout.strip().splitlines()[-1])


STALL_EXPLAINS_MS = 10.0
"""A fault nobody provoked is the machine's only if a stall probe saw a stall at least this
long (half the 20 ms default watchdogs) shortly before it; any other is the stack's."""
STALL_WINDOW_MS = 300.0
"""how far before a fault a machine stall is looked for [ms]: longer than the longest
watchdog that can fire (the nodes' heartbeat consumer time, 250 ms by default), whose
fault reflects that whole time"""


def fault_time_ns(path) -> int | None:
    """CLOCK_MONOTONIC time of a real-time run's first fault event, or None without one. Log
    times are wall-clock (the run's epoch start t0_epoch_ns + the time since the start), the
    clock metadata says where the start is on CLOCK_MONOTONIC (t0_monotonic_ns)."""
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        clock = {m.name: m.metadata for m in reader.iter_metadata()}["clock"]
        t0_mono, t0_epoch = int(clock["t0_monotonic_ns"]), int(clock.get("t0_epoch_ns", 0))
        for _, _, m in reader.iter_messages(topics=["/loop/events"]):
            if json.loads(m.data)["level"] == 4:  # foxglove.Log ERROR: a fault
                return t0_mono + m.log_time - t0_epoch
    return None


def machine_stall_ms(res: dict, t_ns: int) -> float:
    """The longest stall the probes saw in the STALL_WINDOW_MS before ``t_ns`` (and up to
    5 ms after it, a stall still going on) [ms]."""
    lo, hi = t_ns - int(STALL_WINDOW_MS * 1e6), t_ns + 5_000_000
    return max((late for _, due, late in res["stalls"] if lo <= due + late and due <= hi), default=0) / 1e6


def run_realtime(attempt, *, expect_fault: bool, tries: int = 3):
    """A real-time test's runs, never passing or failing by the machine's luck.

    ``attempt(k)`` makes run k and returns (orchestrate result, log path). A run that ends
    as expected is returned with the list of earlier attempts' reasons. A fault the test did
    not provoke (any fault when ``expect_fault`` is False; one before ``t_provoke_ns``
    otherwise) is the machine's only if the stall probes saw a stall of at least
    STALL_EXPLAINS_MS just before it: that attempt is reported, with the stall, and the run
    is made again, at most ``tries`` times in all. Any other such fault fails the test at
    once: the stack faulted on its own. When every attempt's fault was the machine's, the
    test is skipped with the reasons (it cannot judge the stack here), or fails under
    REQUIRE_REALTIME=1."""
    reasons: list[str] = []
    for k in range(tries):
        res, out = attempt(k)
        assert "Traceback" not in res["stderr"], res["stderr"]
        if res["rc"] == 0 and not expect_fault:
            return res, out, reasons
        assert res["rc"] == 1 and "controller: fault:" in res["stderr"], (res["rc"], res["stderr"])
        t_fault = fault_time_ns(out)
        assert t_fault is not None, f"exit 1 without a fault event in the log: {res['stderr']}"
        t_prov = res.get("t_provoke_ns")
        if expect_fault and t_prov is not None and t_fault >= t_prov:
            return res, out, reasons
        stall = machine_stall_ms(res, t_fault)
        when = "" if t_prov is None else f" {(t_prov - t_fault) / 1e6:.0f} ms before the provocation"
        reason = (f"attempt {k + 1}: a fault nobody provoked{when}: {res['stderr'].strip().splitlines()[0]}; "
                  f"the machine's longest stall in the {STALL_WINDOW_MS:g} ms before it: {stall:.1f} ms")
        assert stall >= STALL_EXPLAINS_MS, reason + f" (under {STALL_EXPLAINS_MS:g} ms: the stack's fault, not the machine's)"
        print(reason)
        reasons.append(reason)
    # every attempt was the machine's: on this machine, now, real time cannot be judged (a
    # host that takes the VM's CPUs away for 100 ms at a time; see docs/BENCHMARKS.md). Not
    # a pass and not the stack's failure: a skip that says so with the evidence, and a
    # failure where real time is required (REQUIRE_REALTIME=1, like REQUIRE_VCAN=1)
    msg = f"all {tries} attempts ended in faults the machine caused: {reasons}"
    if os.environ.get("REQUIRE_REALTIME") == "1":
        pytest.fail(msg + " (REQUIRE_REALTIME=1)")
    pytest.skip(msg + "; real time cannot be judged on this machine now (REQUIRE_REALTIME=1: fail instead)")


def read_log(path):
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                  for cid, ch in summary.channels.items()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        atts = [a.name for a in reader.iter_attachments()]
        events = [json.loads(m.data) for _, _, m in reader.iter_messages(topics=["/loop/events"])]
    return counts, meta, atts, events


@needs_netns
def test_lockstep_run_as_two_processes(tmp_path):
    out = tmp_path / "run.mcap"
    res = orchestrate("planar-ideal", out, 1.0, "lockstep")
    assert res["rc"] == 0, res["stderr"]
    assert "done (duration 1 s reached)" in res["stdout"]
    counts, meta, atts, events = read_log(out)
    assert set(counts) == TOPICS
    assert counts["/arm/measured"] == 1000 and counts["/loop/timing"] == 1000
    assert meta["config"]["robot.model"] == "planar3" and "plant.ideal" not in meta["config"]
    assert atts == ["planar3.urdf"]
    assert events[-1]["message"].startswith("clean stop")


@needs_netns
def test_sigterm_stops_cleanly_with_a_complete_log(tmp_path):
    out = tmp_path / "run.mcap"
    # lock-step: the clean stop does not depend on timing (real-time runs on this shared
    # VM can trip the joints' 3-period watchdogs, see docs/BENCHMARKS.md)
    res = orchestrate("lwa3-sinusoid", out, 600.0, "lockstep", "sigterm", "--no-nric")
    assert res["rc"] == 0, res["stderr"]
    assert "stopped by SIGTERM" in res["stdout"]
    counts, _, _, events = read_log(out)  # a summary section exists: the file was finished
    assert set(counts) == TOPICS and counts["/loop/timing"] > 100
    assert counts["/loop/timing"] == counts["/arm/measured"] == counts["/ee/pose"]
    assert "clean stop: stopped by SIGTERM" in events[-1]["message"]


@needs_netns
def test_sim_killed_mid_run_is_a_fault_naming_the_nodes(tmp_path):
    out = tmp_path / "run.mcap"
    res = orchestrate("lwa3-sinusoid", out, 600.0, "lockstep", "kill-sim", "--no-nric")
    assert res["rc"] == 1
    # the kill may fall between two TPDOs of one cycle: the nodes that did not answer are named
    m = re.match(r"controller: fault: NodeTimeout: cycle \d+: no TPDO from nodes? ([\d, ]+) within the 2 s "
                 r"lock-step watchdog", res["stderr"])
    assert m, res["stderr"]
    assert set(map(int, m.group(1).split(", "))) <= {1, 2, 3, 4, 5, 6, 7, 16}
    # the 2 s watchdog + a fault stop that does not wait on lost nodes (issue 21: within 1.5 s)
    assert res["t_exit"] < 2.0 + 1.5, res["t_exit"]
    counts, _, _, events = read_log(out)
    assert events[-1]["level"] == 4  # foxglove.Log ERROR: a fault


def test_bad_inputs_exit_2_with_one_clear_line(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cases = [
        (["--scenario", "nope", "--bus", "socketcan:vcan0", "--out", str(tmp_path / "a.mcap")], "unknown scenario 'nope'"),
        (["--scenario", "planar-ideal", "--bus", "virtual:x", "--out", str(tmp_path / "a.mcap")], "virtual bus exists only"),
        (["--scenario", "planar-ideal", "--bus", "nosuch:x", "--out", str(tmp_path / "a.mcap")], "unknown python-can interface"),
        (["--scenario", "planar-ideal", "--bus", "socketcan:vcan0", "--out", "/proc/nope/x.mcap"], "cannot write the log"),
    ]
    for args, msg in cases:
        r = subprocess.run([sys.executable, "-m", "controller", *args], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and msg in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
        assert not (tmp_path / "a.mcap").exists()


def test_budget_refusal_and_force(tmp_path):
    import yaml
    data = yaml.safe_load((ROOT / "scenario/scenarios/lwa3-sinusoid.yaml").read_text())
    data["run"]["rate_hz"] = 1000
    p = tmp_path / "fast.yaml"
    p.write_text(yaml.safe_dump(data))
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "controller", "--scenario", str(p), "--bus", "socketcan:vcan0",
                        "--out", str(tmp_path / "b.mcap")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "refused: bus load 184.4%" in r.stderr and "--force" in r.stderr
    assert not (tmp_path / "b.mcap").exists()


def test_signal_before_the_first_cycle_still_stops_cleanly(tmp_path):
    """In-process: a stop request that arrives during bring-up ends with zero cycles,
    brakes closed, nodes stopped, a finished log, exit 0 (no hold torque to compute)."""
    from controller.daemon import StopFlag
    from controller.launch import run
    from logformat.recorder import Recorder
    from drivers.bus import open_bus
    from drivers.protocol.ds402 import Ds402State
    from scenario import controller_view, flatten, load_scenario
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner

    s = load_scenario("planar-ideal")
    v = controller_view(s)
    arm = SimArm(s)
    sb, mb = open_bus("virtual:early-stop"), open_bus("virtual:early-stop")
    runner = SimRunner(sb, arm).start()
    rec = Recorder(tmp_path / "early.mcap", 3, flatten(v), blocking=True)
    stop = StopFlag()
    stop.set_by = "SIGTERM"
    try:
        res = run(v, mb, rec, lockstep=True, nric=True, duration_s=5.0, stop=stop, log=lambda *a: None)
    finally:
        mb.shutdown()
        assert rec.close()
        runner.stop()
        sb.shutdown()
    assert res.exit_code == 0 and res.cycles == 0 and res.reason == "stopped by SIGTERM"
    assert all(n.state is Ds402State.SWITCH_ON_DISABLED for n in arm.joints)
    counts, _, _, events = read_log(tmp_path / "early.mcap")
    assert events[-1]["message"] == "clean stop: stopped by SIGTERM" and counts.get("/arm/measured", 0) == 0


@needs_netns
def test_indefinite_realtime_run_stops_cleanly_on_sigterm_with_complete_rotated_logs(tmp_path):
    """Issue 23, for an idle machine: ``--duration inf --split-duration 1`` in real time,
    SIGTERM after 4 s: exit 0, every part a complete MCAP, the cycles contiguous across them."""
    from logformat.reader import read_logs
    from logformat.split import run_files
    env = dict(os.environ, RUN_BEFORE_SIGNAL_S="4")

    def attempt(k):
        out = tmp_path / f"svc{k}.mcap"
        return orchestrate("planar-friction", out, "inf", "realtime", "sigterm", "--split-duration", "1",
                           env=env), out

    def attempt_parts(k):
        res, out = attempt(k)
        parts = run_files(out)
        return res, (parts[-1] if parts else out)
    res, last, _ = run_realtime(attempt_parts, expect_fault=False)
    assert "done (stopped by SIGTERM)" in res["stdout"]
    parts = run_files(last.with_name(last.name.rsplit("_", 1)[0] + ".mcap"))
    assert len(parts) >= 3
    for p in parts:
        counts, meta, atts, _ = read_log(p)  # a summary in every part: each finished
        assert meta["config"]["robot.model"] == "planar3" and atts == ["planar3.urdf"]
    log = read_logs(parts)[0]
    ks = [m["cycle"] for _, m in log.messages["/loop/timing"]]
    assert log.complete and ks == list(range(len(ks))) and len(ks) > 3000
    assert log.messages["/loop/events"][-1][1]["message"] == "clean stop: stopped by SIGTERM"


@needs_netns
def test_a_one_day_realtime_run_starts_like_a_short_one(tmp_path):
    """Issue 23, for an idle machine: ``--duration 86400`` in real time used to preallocate
    and lock GBs before the first SYNC and trip the nodes' watchdogs; now it runs as a 1 s run
    does: SIGTERM after 2 s, exit 0, no fault."""
    env = dict(os.environ, RUN_BEFORE_SIGNAL_S="2")
    res, out, _ = run_realtime(lambda k: (orchestrate("planar-friction", tmp_path / f"day{k}.mcap", 86400.0,
                                                      "realtime", "sigterm", env=env), tmp_path / f"day{k}.mcap"),
                               expect_fault=False)
    assert "done (stopped by SIGTERM)" in res["stdout"]
    counts, _, _, events = read_log(out)
    assert counts["/loop/timing"] > 1000 and events[-1]["message"] == "clean stop: stopped by SIGTERM"


@needs_netns
def test_lwa3_at_333hz_real_time_completes_beside_two_cpu_bound_processes(tmp_path):
    """Issue 30: two CPU-bound processes at normal priority beside the run (a build, a
    test suite): the loop and the sim preempt them, and their children (the recorder, the
    sim's truth writer), which do not, may fall behind but never hold a loop: 10 s of
    lwa3 at 333 Hz over udp_multicast end without a fault the stack caused; what the
    children dropped is counted in the summary."""
    env = dict(os.environ, HOGS="2")

    def attempt(k):
        out = tmp_path / f"hogs{k}.mcap"
        return orchestrate("lwa3-sinusoid", out, 10.0, "realtime", "none", env=env), out
    res, out, _ = run_realtime(attempt, expect_fault=False)
    assert "done (duration 10 s reached)" in res["stdout"], res["stdout"]
    import re
    cycles, dropped = map(int, re.search(r"(\d+) cycles, .* (\d+) log records dropped", res["stdout"]).groups())
    counts, _, _, _ = read_log(out)
    assert cycles >= 3300 and cycles - dropped <= counts["/loop/timing"] <= cycles  # logged or counted
