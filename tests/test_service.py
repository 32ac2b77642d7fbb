"""The daemon as a service (issue 23): fixed-size timing statistics that agree with the exact
percentiles, runs until stopped, a start that does not depend on the run's length, and
log rotation into complete MCAP files read back as one run. All lock-step on the
in-process bus, or real processes of ``hil run`` on it (no real-time timing here)."""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Message

from controller.daemon import StopFlag, timing_summary, warm_percentiles
from controller.launch import run as run_daemon
from logformat.recorder import CHUNK_SIZE, Recorder
from controller.stats import BATCH, WARM_MAX, TimingStats
from scenario import controller_view, flatten, load_scenario, scenario_names
from logformat.reader import read_log, read_logs
from logformat.split import SPLIT_META, Split, SplitWriter, part_path, run_files
import logformat as lf

ROOT = Path(__file__).resolve().parent.parent
SERIES = ("wake_late", "compute", "rx")


def assert_close(got: dict, exact: dict, what: str) -> None:
    """Within 1% of the exact figure (plus the 0.05 us of rounding both to 0.1 us)."""
    for name in SERIES:
        if name not in exact:
            assert name not in got, (what, name)
            continue
        for key, e in exact[name].items():
            g = got[name][key]
            assert abs(g - e) <= 0.01 * abs(e) + 0.1, (what, name, key, g, e)


# ---------------------------------------------------------------------- the statistics
@pytest.mark.parametrize("n", [1, 9, 10, 11, 999, WARM_MAX, WARM_MAX + 1, BATCH - 1, BATCH, BATCH + 1,
                               2 * BATCH + 7, 10_000, 10_001, 54_321])
def test_fixed_size_percentiles_agree_with_the_exact_ones_whatever_the_count(n):
    rng = np.random.default_rng(n)
    # a lateness with a heavy tail (rare ms stalls), a log-normal compute, a bimodal rx
    wake = np.where(rng.random(n) < 0.002, rng.integers(1_000_000, 30_000_000, n), rng.integers(0, 80_000, n))
    comp = rng.lognormal(11, 0.6, n).astype(np.int64)
    rx = np.where(rng.random(n) < 0.3, rng.integers(200_000, 400_000, n), rng.integers(90_000, 120_000, n))
    st = TimingStats()
    st.warm()
    for a, b, c in zip(wake.tolist(), comp.tolist(), rx.tolist()):
        st.add(a, b, c)
    got = st.summary(7)
    exact = timing_summary(wake, comp, rx, 7, n)
    assert got["cycles"] == n and got["missed"] == 7 and got["misses_per_10k"] == exact["misses_per_10k"]
    assert_close(got, exact, f"n={n}")
    for name in SERIES:  # the max is exact
        assert got[name]["max"] == exact[name]["max"]


def test_the_statistics_allocate_nothing_per_cycle_and_their_size_does_not_depend_on_the_count():
    st = TimingStats()
    st.warm()
    rng = np.random.default_rng(3)
    vals = rng.integers(0, 10**9, (3, 50 * BATCH)).T.tolist()
    tracemalloc.start()
    try:
        for a, b, c in vals[:5 * BATCH]:  # past the warm-up buffer and a few batches
            st.add(a, b, c)
        before, _ = tracemalloc.get_traced_memory()
        for a, b, c in vals[5 * BATCH:]:
            st.add(a, b, c)
        after, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert st.done == 50 * BATCH
    assert after - before < 2048, f"{after - before} bytes more after {45 * BATCH} cycles"


def _lockstep_run(scen, tmp: Path, *, duration_s: float, stop_after: int | None = None, on_first_sync=None):
    """The daemon in lock-step on the in-process bus with the sim inline; (result, log path)."""
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    view = controller_view(scen)
    arm = SimArm(scen, lockstep=True)
    bus = InlineSimBus(arm)
    out = tmp / f"{scen.name}-{duration_s:g}.mcap"
    rec = Recorder(out, view.robot.dof, flatten(view), blocking=True)
    stop = StopFlag()

    def progress(k: int, _missed: int) -> None:
        if stop_after is not None and k + 1 >= stop_after:
            stop.set_by = "SIGTERM"
    if on_first_sync is not None:
        orig = bus.send

        def send(msg, timeout=None):
            if msg.arbitration_id == 0x80 and not getattr(send, "seen", False):
                send.seen = True
                on_first_sync(arm)
            return orig(msg, timeout)
        bus.send = send
    try:
        res = run_daemon(view, bus, rec, lockstep=True, duration_s=duration_s, stop=stop, log=lambda *a: None,
                         progress=progress)
    finally:
        bus.shutdown()
        assert rec.close()
    return res, out


@pytest.mark.parametrize("name", scenario_names())
def test_the_daemons_summary_agrees_with_the_exact_percentiles_of_its_log_on_every_shipped_scenario(tmp_path, name):
    scen = load_scenario(name)
    n = WARM_MAX + 3 * BATCH + 77  # past the warm-up buffer, binned batches and a partial one
    res, out = _lockstep_run(scen, tmp_path, duration_s=n / scen.run.rate_hz)
    assert res.exit_code == 0, res.reason
    assert res.cycles == n
    t = [m for _, m in read_log(out).messages[lf.LOOP_TIMING.name]]
    assert len(t) == n
    exact = timing_summary(*(np.array([m[f"{s}_ns"] for m in t]) for s in SERIES), res.missed, n)
    assert_close(res.timing, exact, name)
    assert exact["compute"]["p50"] > 10  # a real loop's figures, not zeros [us]
    counts = {s: sum(c for *_, c in res.timing_hist[s]) for s in SERIES}
    assert counts == dict.fromkeys(SERIES, n - min(n // 10, WARM_MAX))  # the warm-up skipped exactly
    assert warm_percentiles(np.zeros(5)) == {"p50": 0.0, "p99": 0.0, "p99.9": 0.0, "max": 0.0}


def test_a_long_run_starts_like_a_short_one(tmp_path):
    """Duration 1 s and 1 day: the same memory at the first SYNC (nothing allocated for the
    run's length), the same nodes' state, the same first cycles."""
    scen = load_scenario("planar-friction")
    seen: dict[float, dict] = {}
    # once untraced first: what a process loads once (numba's cached kernels, Pinocchio's
    # set-up) is not the run's, and this test must not depend on which tests ran before it
    _lockstep_run(scen, tmp_path / "first", duration_s=1.0, stop_after=10)
    for duration in (1.0, 86_400.0):
        tracemalloc.start()
        t0 = time.monotonic()

        def first_sync(arm, d=duration, t0=t0):
            seen[d] = {"traced": tracemalloc.get_traced_memory()[0], "s": time.monotonic() - t0,
                       "states": [io.brake_released for io in arm.joint_io], "q": arm.plant.q.tolist()}
        try:
            res, out = _lockstep_run(scen, tmp_path, duration_s=duration, stop_after=300, on_first_sync=first_sync)
        finally:
            tracemalloc.stop()
        assert res.exit_code == 0 and res.cycles == 300, res.reason
        assert res.reason == "stopped by SIGTERM"
        seen[duration]["q0"] = read_log(out).messages[lf.ARM_MEASURED.name][0][1]["q"]
    short, day = seen[1.0], seen[86_400.0]
    assert abs(day["traced"] - short["traced"]) < 512 * 1024, (short["traced"], day["traced"])
    assert day["q0"] == short["q0"] and day["states"] == short["states"] and day["q"] == short["q"]
    # lock-step's watchdog is >= 1 s; the start itself takes about as long either way
    assert day["s"] < short["s"] + 1.0, (short["s"], day["s"])


def test_the_warm_up_runs_with_the_brakes_closed_and_the_enable_comes_last(tmp_path):
    """Issue 23 point 4: the controller's warm-up (the slow first calls) happens before
    bring-up, while every brake is closed; the drives are enabled at the end of bring-up,
    so that nothing long falls between the brakes opening and the first SYNC (in real time
    an arm with open brakes and no torque sags until the loop starts)."""
    from controller.nric import ImpedanceController
    scen = load_scenario("planar-friction")
    seen = {"warm": [], "first_sync": None}
    arm_ref = {}

    def factory(model):
        ctl = ImpedanceController.from_config(controller_view(scen).controller, model)
        compute = ctl.compute

        def watched(meas, period_s):
            if seen["first_sync"] is None:  # the warm-up calls
                seen["warm"].append([io.brake_released for io in arm_ref["arm"].joint_io])
            return compute(meas, period_s)
        ctl.compute = watched
        return ctl

    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    view = controller_view(scen)
    arm = arm_ref["arm"] = SimArm(scen, lockstep=True)
    bus = InlineSimBus(arm)
    orig = bus.send

    def send(msg, timeout=None):
        if msg.arbitration_id == 0x80 and seen["first_sync"] is None:
            seen["first_sync"] = [io.brake_released for io in arm.joint_io]
        return orig(msg, timeout)
    bus.send = send
    stop = StopFlag()
    try:
        res = run_daemon(view, bus, None, lockstep=True, duration_s=0.05, stop=stop, log=lambda *a: None,
                         controller=factory)
    finally:
        bus.shutdown()
    assert res.exit_code == 0, res.reason
    assert len(seen["warm"]) == 3 and all(not any(b) for b in seen["warm"])  # brakes closed throughout
    assert seen["first_sync"] == [True] * 3  # enabled by the first SYNC


def test_duration_inf_runs_until_stopped_and_bad_durations_are_refused(tmp_path):
    scen = load_scenario("planar-ideal")
    res, out = _lockstep_run(scen, tmp_path, duration_s=math.inf, stop_after=1500)
    assert res.exit_code == 0 and res.reason == "stopped by SIGTERM" and res.cycles == 1500
    log = read_log(out)
    assert log.complete and len(log.messages[lf.LOOP_TIMING.name]) == 1500
    assert lf.event_of(log.messages[lf.LOOP_EVENTS.name][-1][1])[1] == "clean stop: stopped by SIGTERM"
    r = subprocess.run([sys.executable, "-m", "hil", "run", "planar-ideal", "--duration", "0", "--bus", "virtual:d0"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(ROOT)))
    assert r.returncode == 2 and "--duration must be > 0 s (inf: until SIGTERM/SIGINT), got 0.0" in r.stderr
    for flag, v in (("--split-size", "0"), ("--split-duration", "-1"), ("--split-size", "inf")):
        r = subprocess.run([sys.executable, "-m", "hil", "run", "planar-ideal", "--bus", "virtual:d0", flag, v],
                           cwd=ROOT, capture_output=True, text=True, timeout=60,
                           env=dict(os.environ, PYTHONPATH=str(ROOT)))
        assert r.returncode == 2 and f"{flag} must be a finite number > 0" in r.stderr, r.stderr


# ---------------------------------------------------------------------- rotation
def _parts_are_complete(paths: list[Path]) -> None:
    for p in paths:
        with p.open("rb") as fh:
            reader = make_reader(fh)
            s = reader.get_summary()
            assert s is not None and s.statistics.message_count > 0, p


def test_split_writer_files_are_each_complete_with_schemas_metadata_and_attachments(tmp_path):
    path = tmp_path / "x.mcap"
    w = SplitWriter(path, Split(max_ns=1_000_000_000), chunk_size=4096, role="controller", run_id="r1")
    w.start(library="test")
    ch = lf.LOOP_EVENTS.register(w)
    w.add_metadata("config", {"a": "1"})
    w.add_attachment(0, 0, "arm.urdf", "application/xml", b"<robot/>")
    for k in range(35):  # 0.1 s apart: 3.5 s -> 4 files
        w.add_message(ch, log_time=k * 100_000_000, publish_time=k * 100_000_000, sequence=k,
                      data=lf.encode_log(k, k * 100_000_000, "info", f"m{k}"))
        if k == 12:
            w.add_metadata("clock", {"t0": "5"})  # mid-run metadata: in this file and the later ones
    w.finish()
    assert w.paths == [part_path(path, i) for i in range(4)] == run_files(path)
    assert not path.exists()
    _parts_are_complete(w.paths)
    seen = []
    for i, p in enumerate(w.paths):
        with p.open("rb") as fh:
            r = make_reader(fh)
            meta = {m.name: m.metadata for m in r.iter_metadata()}
            assert meta["config"] == {"a": "1"} and meta[SPLIT_META] == {"run_id": "r1", "index": str(i),
                                                                        "role": "controller"}
            assert ("clock" in meta) == (i >= 1)
            assert [a.name for a in r.iter_attachments()] == ["arm.urdf"]
            assert [s.name for s in r.get_summary().schemas.values()] == [lf.LOOP_EVENTS.title]
            times = [m.log_time for _, _, m in r.iter_messages()]
            assert times[-1] - times[0] < 1_000_000_000
            seen += [lf.event_of(json.loads(m.data))[1] for _, _, m in r.iter_messages()]
    assert seen == [f"m{k}" for k in range(35)]  # in order, none lost at a boundary
    log = read_logs(w.paths)
    assert len(log) == 1 and log[0].complete and len(log[0].messages[lf.LOOP_EVENTS.name]) == 35


def test_hil_run_split_parts_read_as_one_run_by_inspect_and_plot(tmp_path):
    out = tmp_path / "day.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "hil", "run", "planar-friction", "--lockstep", "--bus", "virtual:sp",
                        "--duration", "3", "--split-duration", "1", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stderr
    ctl, truth = run_files(out), run_files(tmp_path / "day.truth.mcap")
    # at most 1 s of log time each: the controller's log starts at the recorder's start (the
    # URDF on /robot_description, bring-up) on the wall clock, before cycle 0, so its 3 s of
    # cycles take 3 files and as many more as that lead's length (the machine's speed) needs;
    # the sim's log is on its own clock and samples once more at the clean stop (t = 3.0 s)
    assert len(ctl) >= 3 and len(truth) in (3, 4), (ctl, truth)
    _parts_are_complete(ctl + truth)
    for p in ctl + truth:
        with p.open("rb") as fh:
            st = make_reader(fh).get_summary().statistics
        assert st.message_end_time - st.message_start_time < 1_000_000_000, p
    files = sorted(str(p) for p in tmp_path.glob("day*.mcap"))
    j = subprocess.run([sys.executable, "-m", "hil", "inspect", *files, "--json", "--plot", str(tmp_path / "p.png")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert j.returncode == 0, j.stderr
    res = json.loads(j.stdout.splitlines()[0])
    assert isinstance(res, list) and len(res) == 1, "one run, not one entry per file"
    res = res[0]
    assert res["cycles"] == 3000 and res["topics"]["/sim/truth"]["count"] >= 3000
    assert len(res["files"]) == len(ctl) + len(truth) and res["impedance"]["axes"]["y"]["k_error"] is not None
    assert (tmp_path / "p.png").stat().st_size > 0
    # a second run under the same name is refused rather than mixed into the parts
    r = subprocess.run([sys.executable, "-m", "hil", "run", "planar-friction", "--lockstep", "--bus", "virtual:sp",
                        "--duration", "1", "--split-duration", "1", "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 2 and "exists" in r.stderr


def _hil_run(args: list[str], tmp: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "hil", "run", "planar-friction", "--lockstep",
                             "--bus", f"virtual:{tmp.name[-12:]}", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def _wait_for(p: subprocess.Popen, text: str) -> None:
    """Wait for a progress line (hil run's progress is on stderr)."""
    for line in p.stderr:
        if text in line:
            return
    raise AssertionError(f"never printed {text!r}: {p.stdout.read()[-500:]}")


def test_hil_run_duration_inf_stops_on_sigterm_with_a_complete_log(tmp_path):
    out = tmp_path / "inf.mcap"
    p = _hil_run(["--duration", "inf", "--out", str(out)], tmp_path)
    try:
        _wait_for(p, "t =    2.0 s simulated")
        p.send_signal(signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    assert p.returncode == 0, stderr
    assert "done (stopped by SIGTERM)" in stderr and f"wrote {out}" in stdout  # diagnostics / results
    log = read_log(out)
    assert log.complete
    n = len(log.messages[lf.LOOP_TIMING.name])
    assert n >= 2000 and len(log.messages[lf.ARM_MEASURED.name]) == n and len(log.messages["/sim/truth"]) >= n
    assert lf.event_of(log.messages[lf.LOOP_EVENTS.name][-1][1])[1] == "clean stop: stopped by SIGTERM"
    assert log.metadata["config"]["run.duration_s"] == "inf"


def test_sigkill_of_a_split_writer_loses_at_most_the_chunk_in_memory(tmp_path):
    """A writer process killed at a known message count: every earlier file complete, the
    current one readable, and what is lost fits in one chunk."""
    path, data = tmp_path / "w.mcap", b"x" * 200
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the writer
        os.close(r)
        from mcap.writer import CompressionType
        sw = SplitWriter(path, Split(max_bytes=20_000), chunk_size=4096, compression=CompressionType.NONE, run_id="k")
        sw.start()
        ch = sw.register_channel("/t", "json", 0)
        for k in range(1234):
            sw.add_message(ch, log_time=k, publish_time=k, sequence=k, data=data)
        os.write(w, b"1")
        time.sleep(60)
        os._exit(0)
    os.close(w)
    try:
        assert os.read(r, 1) == b"1"
    finally:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        os.close(r)
    parts = run_files(path)
    assert len(parts) >= 10
    _parts_are_complete(parts[:-1])
    seqs = []
    for p in parts:
        with p.open("rb") as fh:
            try:
                for rec in StreamReader(fh, skip_magic=False).records:
                    if isinstance(rec, Message):
                        seqs.append(rec.sequence)
            except Exception:  # noqa: BLE001 - the killed file ends without a footer
                assert p == parts[-1]
    assert seqs == list(range(len(seqs)))
    lost = 1234 - len(seqs)
    assert 0 < lost and lost * len(data) <= 4096 + len(data), lost  # at most the chunk being built


def test_sigkill_of_a_split_hil_run_keeps_every_finished_file_and_the_current_one_readable(tmp_path):
    out = tmp_path / "k.mcap"
    p = _hil_run(["--duration", "inf", "--split-size", "0.4", "--out", str(out)], tmp_path)
    try:
        _wait_for(p, "t =    4.0 s simulated")
        os.killpg(p.pid, signal.SIGKILL)  # the whole group: the recorder child too
        p.wait(30)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    parts = run_files(out)
    assert len(parts) >= 3, parts
    _parts_are_complete(parts[:-1])  # every finished file is complete ...
    for f in parts[:-1]:  # ... and at most about one chunk past the split size
        assert f.stat().st_size < 400_000 + CHUNK_SIZE + 64 * 1024, (f, f.stat().st_size)
    log = read_logs(parts)[0]
    assert not log.complete and len(log.files) == len(parts)
    # the cycles are contiguous across the files: nothing lost at a rotation
    ks = [m["cycle"] for _, m in log.messages[lf.LOOP_TIMING.name]]
    assert ks == list(range(len(ks))) and len(ks) >= 3000


@pytest.mark.parametrize("name", ["planar-friction", "lwa3-sinusoid"])
def test_a_cycle_leaves_no_cyclic_garbage_for_the_disabled_collector_of_a_real_time_run(tmp_path, name):
    """Real time freezes and disables the garbage collector for the whole run
    (``realtime.setup_realtime``): a cycle that left reference cycles behind would grow the
    memory of an indefinite run without bound. 2000 cycles with the collector off leave
    nothing for it to collect."""
    import gc
    found: dict[str, int] = {}
    scen = load_scenario(name)
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    view = controller_view(scen)
    arm = SimArm(scen, lockstep=True)
    bus = InlineSimBus(arm)
    rec = Recorder(tmp_path / "gc.mcap", view.robot.dof, flatten(view), blocking=True)
    stop = StopFlag()

    def progress(k: int, _missed: int) -> None:
        if k == 1500:  # past the tare and the warm-up
            gc.collect()
            gc.disable()
        elif k == 3500:
            found["unreachable"] = gc.collect()
            gc.enable()
            stop.set_by = "SIGTERM"
    try:
        res = run_daemon(view, bus, rec, lockstep=True, duration_s=math.inf, stop=stop, log=lambda *a: None,
                         progress=progress)
    finally:
        gc.enable()
        bus.shutdown()
        assert rec.close()
    assert res.exit_code == 0, res.reason
    assert found == {"unreachable": 0}


def test_hil_jitter_takes_the_daemons_figures_and_histogram_from_its_summary():
    from hil.jitter import series_from_summary
    rng = np.random.default_rng(5)
    n = 5000
    wake = rng.integers(0, 400_000, n)
    st = TimingStats()
    for v in wake.tolist():
        st.add(v, 1000, 1000)
    full = st.summary(3, histograms=True)
    result = {"timing": {k: v for k, v in full.items() if not k.endswith("_hist")},
              "timing_hist": {k[:-5]: v for k, v in full.items() if k.endswith("_hist")}}
    result = json.loads(json.dumps(result))  # as the daemon's --summary file holds it
    s = series_from_summary("controller loop", result)
    exact = warm_percentiles(wake / 1000.0)
    assert s.cycles == n and s.misses == 3 and s.max == exact["max"]
    assert abs(s.p99 - exact["p99"]) <= 0.01 * exact["p99"] + 0.1
    mid, counts = s.hist
    assert counts.sum() == n - min(n // 10, WARM_MAX)
    # the bucket middles hold the samples: the same histogram on coarse bins, +-1 sample per edge
    edges = np.linspace(0, 400, 9)
    h_exact, _ = np.histogram(wake[min(n // 10, WARM_MAX):] / 1000.0, bins=edges)
    h_ours, _ = np.histogram(mid, bins=edges, weights=counts)
    assert np.abs(h_ours - h_exact).max() <= 30, (h_ours, h_exact)
    assert series_from_summary("x", {"timing": {}, "timing_hist": {}}) is None
