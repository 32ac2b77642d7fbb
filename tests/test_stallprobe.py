"""The machine-side gauges beside a real-time run: the stall probe's slow-CPU gauge, the
steal counter, and bench_realtime's attribution of cycles to stalls."""
from __future__ import annotations

import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

from realtime.stallprobe import calibrate_work, probe, steal_ms

ROOT = Path(__file__).resolve().parent.parent


def test_the_slow_cpu_gauge_records_work_slower_than_its_bound_and_only_that():
    n, median = calibrate_work(20_000)
    assert n >= 100 and median > 0
    stops = itertools.chain([False] * 5, itertools.repeat(True))
    res = probe(100_000, 10**9, lambda: next(stops), work_n=n, slow_ns=0)  # every piece is "slow"
    assert res["wakes"] == 5 and len(res["slow"]) == 5 and res["work_n"] == n
    assert all(took > 0 for _, took in res["slow"]) and res["work_max_ns"] == max(t for _, t in res["slow"])
    stops = itertools.chain([False] * 5, itertools.repeat(True))
    res = probe(100_000, 10**9, lambda: next(stops), work_n=n, slow_ns=10**9)
    assert res["slow"] == [] and res["stalls"] == []
    stops = itertools.chain([False] * 3, itertools.repeat(True))
    assert "slow" not in probe(100_000, 10**9, lambda: next(stops))  # off by default


def test_steal_is_read_per_cpu_in_ms_and_an_absent_proc_gives_nothing(tmp_path):
    import os
    hz = os.sysconf("SC_CLK_TCK")
    (tmp_path / "stat").write_text(
        "cpu  10 0 5 100 0 0 0 7 0 0\n"
        f"cpu0 5 0 2 50 0 0 0 {hz} 0 0\n"
        "cpu1 5 0 3 50 0 0 0 0 0 0\n"
        "intr 12345\n")
    assert steal_ms(str(tmp_path)) == {"0": 1000.0, "1": 0.0}
    assert steal_ms(str(tmp_path / "none")) == {}


@pytest.fixture
def bench():
    sys.path.insert(0, str(ROOT))
    from benchmarks import bench_realtime
    yield bench_realtime
    sys.path.remove(str(ROOT))


def test_a_cycle_is_explained_exactly_when_a_stall_overlaps_its_window(bench):
    rng = np.random.default_rng(7)
    for _ in range(300):  # against the plain all-pairs definition
        stalls = [[int(c), int(d), int(w)] for c, d, w in
                  zip(rng.integers(0, 2, 30), rng.integers(0, 10**6, rng.integers(0, 30)), rng.integers(0, 5 * 10**4, 30))]
        t = rng.integers(0, 10**6, 200)
        got = bench.explained(t, stalls, 3000, 1500)
        s = np.array([[d, d + w] for _, d, w in stalls], dtype=np.int64).reshape(-1, 2)
        want = ((s[None, :, 0] <= (t + 1500)[:, None]) & (s[None, :, 1] >= (t - 3000)[:, None])).any(axis=1)
        assert got.tolist() == want.tolist()


def test_covered_counts_overlapping_stalls_once(bench):
    stalls = [[0, 100, 50], [1, 120, 60], [0, 300, 10], [1, 500, 1000]]  # 100-150 and 120-180 overlap
    assert bench._covered(0, 400, stalls) == 80 + 10
    assert bench._covered(140, 160, stalls) == 20
    assert bench._covered(600, 700, stalls) == 100
    assert bench._covered(0, 50, stalls) == 0
