"""Per-cycle cost of the daemon's timing statistics: the fixed-size ``controller.stats.TimingStats``
against the per-run numpy arrays it replaced (three int64 stores per cycle into arrays sized
by the run's length, as ``TimingTrace.add`` did).

    nice -n 19 .venv/bin/python benchmarks/bench_stats.py [--cycles 200000] [--repeats 7]

Prints the median over repeats of the mean cost per cycle [ns] of each, and the median cost
of the one ``add`` in BATCH that bins the batch (compiled, numba) [us].
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from controller.stats import BATCH, TimingStats  # noqa: E402


class PerRunArrays:
    """What the daemon did before: three arrays of the run's length, one store each per cycle."""

    def __init__(self, n: int):
        self.wake, self.compute, self.rx = (np.zeros(n, dtype=np.int64) for _ in range(3))
        self.done = 0

    def add(self, k: int, wake_late_ns: int, compute_ns: int, rx_ns: int) -> None:
        self.wake[k], self.compute[k], self.rx[k] = wake_late_ns, compute_ns, rx_ns
        self.done = k + 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=200_000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    vals = list(zip(rng.integers(0, 200_000, a.cycles).tolist(), rng.integers(20_000, 400_000, a.cycles).tolist(),
                    rng.integers(50_000, 600_000, a.cycles).tolist()))
    old_ns, new_ns, worst_us = [], [], []
    clock = time.perf_counter_ns
    for _ in range(a.repeats):
        old = PerRunArrays(a.cycles)
        t0 = clock()
        for k, (w, c, r) in enumerate(vals):
            old.add(k, w, c, r)
        old_ns.append((clock() - t0) / a.cycles)
        new = TimingStats()
        new.warm()
        t0 = clock()
        for w, c, r in vals:
            new.add(w, c, r)
        new_ns.append((clock() - t0) / a.cycles)
        # the add that bins a batch, timed alone, 20 times
        new.reset()
        for j in range(20):
            for w, c, r in vals[j * BATCH:(j + 1) * BATCH - 1]:
                new.add(w, c, r)
            w, c, r = vals[(j + 1) * BATCH - 1]
            t = clock()
            new.add(w, c, r)
            worst_us.append((clock() - t) / 1000)
    print(f"per-run arrays (before): {np.median(old_ns):6.0f} ns per cycle (median of {a.repeats})")
    print(f"TimingStats (fixed):     {np.median(new_ns):6.0f} ns per cycle, the binning included; "
          f"the add that bins a batch (one in {BATCH}) {np.median(worst_us):.1f} us (median), "
          f"{np.max(worst_us):.1f} us (max)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
