"""Real-time sanity on the host (marker ``timing``; never inside the UML guest, whose
syscalls are slow). Sanity only: the asked rate is kept on average, every cycle has a
timing record, and missed deadlines are counted, never hidden. Absolute figures belong
in the benchmarks (docs/BENCHMARKS.md), not in assertions."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from test_daemon_processes import needs_netns, orchestrate, run_realtime

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.timing
PERIOD_NS = 1_000_000


def _rate_hz(wakes: np.ndarray) -> float:
    """The loop's rate [Hz] from its wake times against their deadline indices: the slope
    between the medians of the two halves (a few stalled wake-ups, which a skip-and-count
    scheduler leaves behind it, cannot move a median; a loop whose deadlines drift, e.g.
    one that sleeps a period after each wake, moves every point)."""
    k, t_ns = wakes[:, 0].astype(float), wakes[:, 1].astype(float)
    h = len(k) // 2
    slope_ns = (np.median(t_ns[h:]) - np.median(t_ns[:h])) / (np.median(k[h:]) - np.median(k[:h]))
    return 1e9 / slope_ns


def test_rate_fit_is_blind_to_a_stall_and_sees_drift():
    k = np.arange(2000)
    ideal = np.stack([k, k * PERIOD_NS + 30_000], axis=1)
    stalled = ideal.copy()
    stalled[-1, 1] += 44_000_000  # the CI run's last wake-up, 44 ms late after a host stall
    drifting = np.stack([k, k * (PERIOD_NS + 20_000)], axis=1)  # +20 us per cycle: 980 Hz
    assert _rate_hz(ideal) == pytest.approx(1000.0, rel=1e-9)
    assert _rate_hz(stalled) == pytest.approx(1000.0, rel=1e-9)
    assert _rate_hz(drifting) == pytest.approx(980.4, rel=1e-3)


def test_empty_loop_keeps_1khz_on_average_and_counts_every_skipped_deadline(tmp_path):
    out, wakes_out = tmp_path / "late.npy", tmp_path / "wakes.npy"
    r = subprocess.run([sys.executable, "-m", "controller.floor", "--period-ns", str(PERIOD_NS), "--duration", "2",
                        "--out", str(out), "--wakes-out", str(wakes_out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0, r.stderr
    info = json.loads(r.stdout.strip().splitlines()[-1])
    late, wakes = np.load(out), np.load(wakes_out)
    assert late.size == info["cycles"] == len(wakes)
    assert info["cycles"] + info["missed"] in (2000, 2001)  # every deadline: run or counted as skipped
    assert np.all(np.diff(wakes[:, 0]) >= 1)  # deadline indices only go forward (skips jump)
    assert np.all(wakes[:, 1] >= wakes[:, 0] * PERIOD_NS)  # never woken before its deadline t0 + k T
    # the asked rate on average: a fit of the wake times against k, which a host stall (this
    # machine's host takes both CPUs for ~100 ms at times) cannot move, where the wall-clock
    # span to the last wake-up includes that stall
    assert _rate_hz(wakes) == pytest.approx(1000.0, rel=0.01)
    assert np.all(late >= 0)


def _daemon_run(tmp_path, k: int) -> tuple[dict, Path]:
    out = tmp_path / f"rt{k}.mcap"
    # impedance control alone: this test is about the loop's timing, and an overrun 1 kHz loop
    # (late answers taken as stale values: a delay the nominal plant does not model) can
    # drive NRIC at the shipped gains to a velocity-limit stop (docs/BENCHMARKS.md)
    return orchestrate("planar-ideal", out, 2.0, "realtime", "none", "--no-nric"), out


@needs_netns
def test_daemon_at_1khz_real_time_keeps_the_rate_and_logs_every_cycle(tmp_path):
    """Separate processes on udp_multicast in a private network namespace, planar-ideal at
    1 kHz for 2 s. A fault is allowed only as one the machine caused (``run_realtime``:
    a stall probe saw it), and then the run is made again."""
    res, out, _ = run_realtime(lambda k: _daemon_run(tmp_path, k), expect_fault=False)
    summary = [ln for ln in res["stdout"].splitlines() if " cycles, " in ln][-1]
    cycles = int(summary.split("controller: ")[-1].split(": ")[-1].split(" cycles")[0])
    missed = int(summary.split(" cycles, ")[1].split(" missed")[0])
    t = json.loads([ln for ln in res["stdout"].splitlines() if ln.startswith("controller: timing ")][-1][19:])
    assert t["cycles"] == cycles == 2000 and t["missed"] == missed
    with open(out, "rb") as fh:
        reader = make_reader(fh)
        t0 = int({m.name: m.metadata for m in reader.iter_metadata()}["clock"]["t0_epoch_ns"])  # wall-clock log times
        idx = [(m.log_time - t0) // PERIOD_NS for _, _, m in reader.iter_messages(topics=["/loop/timing"])]
    # a timing record for every cycle run, at the index of its deadline
    assert len(idx) == cycles
    assert idx == sorted(set(idx))
    # skipped deadlines appear as gaps in the indices: all of them counted
    assert idx[-1] + 1 - len(idx) == missed
    # every deadline, run or skipped, over the wall time from the first deadline
    assert (cycles + missed) / t["elapsed_s"] == pytest.approx(1000.0, rel=0.01)
    assert t["wake_late"]["max"] >= t["wake_late"]["p99"] >= t["wake_late"]["p50"] >= 0


@needs_netns
def test_hil_jitter_reports_ours_against_the_floors_and_keeps_the_figures_in_the_mcap(tmp_path):
    out, png = tmp_path / "jitter.mcap", tmp_path / "jitter.png"
    r = subprocess.run(["unshare", "-n", sys.executable, "-m", "hil", "jitter", "--scenario", "lwa3-sinusoid",
                        "--duration", "1.5", "--bus", "udp_multicast:239.74.163.7", "--json", "--out", str(out),
                        "--plot", str(png)], cwd=ROOT, capture_output=True, text=True, timeout=240)
    assert r.returncode in (0, 1), r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    names = set(res["series"])
    assert {"empty loop idle", "empty loop with sim"} <= names
    if res["cyclictest"]:
        assert {"cyclictest idle", "cyclictest with sim"} <= names
    for name in ("empty loop idle", "empty loop with sim"):
        s = res["series"][name]
        assert s["cycles"] + s["misses"] == pytest.approx(1.5 * 333, abs=2)
    sb = res["sim_budget_us"]  # the sim side's per-cycle budget, from python -m sim_target
    # one SYNC answer per cycle the daemon ran (all of them, or those before a fault: the
    # run may end in one the machine caused, which this test does not judge)
    ran = 1.5 * 333 if r.returncode == 0 else (res["controller"].get("timing") or {}).get("cycles", 0)
    assert {"answer", "advance"} <= set(sb) and sb["answer"]["count"] >= max(1, 0.9 * ran), (sb, ran)
    assert 0 < sb["answer"]["p50"] <= sb["answer"]["p99"] <= sb["answer"]["max"]
    # split into the nodes' handling and the sends, one of each per answer, each within it
    assert sb["answer_nodes"]["count"] == sb["answer_sends"]["count"] == sb["answer"]["count"]
    assert max(sb["answer_nodes"]["max"], sb["answer_sends"]["max"]) <= sb["answer"]["max"]
    if r.returncode == 0:
        ours = res["series"]["controller loop"]
        assert ours["cycles"] == res["controller"]["timing"]["cycles"]
        assert set(res["p99_ratio_vs_floor"]) == {n for n in names if "with sim" in n}
        assert res["bus_load_measured"]["load_worst"] == pytest.approx(res["bus_load_model"]["worst_case"], abs=0.03)
    else:
        assert res["controller"]["fault"]
    assert png.stat().st_size > 10_000
    with open(out, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert meta["jitter"]["rate_hz"] == "333.0" and "series.empty loop idle.wake_late_us.p99" in meta["jitter"]


@needs_netns
def test_foreign_traffic_in_real_time_keeps_the_rate_and_is_counted(tmp_path):
    """Issue 9 on the host: ~1 kHz of foreign frames from a third process on
    udp_multicast during a real-time lwa3 run at 333 Hz. Expected: no crash, the deadline
    rate kept within 1%, every injected frame that reached the master counted. A fault is
    allowed only as one the machine caused (``run_realtime``), and then the run is made again."""
    res, out, _ = run_realtime(lambda k: (orchestrate("lwa3-sinusoid", tmp_path / f"foreign{k}.mcap", 6.0, "realtime",
                                                      "inject", "--no-nric"), tmp_path / f"foreign{k}.mcap"),
                               expect_fault=False)
    t = json.loads([ln for ln in res["stdout"].splitlines() if ln.startswith("controller: timing ")][-1][19:])
    assert (t["cycles"] + t["missed"]) / t["elapsed_s"] == pytest.approx(1e9 / 3_003_003, rel=0.01)
    with open(out, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    sent = res["injected"]
    assert int(meta["bus_load"]["foreign_ignored"]) > 0.5 * sent["foreign"] > 1000
    assert int(meta["bus_load"]["malformed"]) > 0.5 * sent["bad_length"] > 100
    print(f"injected {sent}; counted {meta['bus_load']['foreign_ignored']} foreign, "
          f"{meta['bus_load']['malformed']} malformed; timing {t['wake_late']}, misses {t['missed']}")
