"""The daemon's timing statistics in fixed-size structures: memory independent of the run's length.

Per cycle the loop records three integer times [ns] (wake lateness, compute, SYNC to last
TPDO). They are binned into log-linear histograms (HDR-style): exact counts below
2**(SUB_BITS + 1) ns and, above, 2**SUB_BITS buckets per power of two, so that a bucket's
width is at most 2**-SUB_BITS = 0.39% of its value. Percentiles are taken as
``np.percentile`` takes them (linear interpolation between the order statistics at rank
(n - 1) q), each order statistic read as its bucket's middle (clamped to the exact max):
within 0.2% of the exact percentile of the same samples, whatever the run's length.

Per cycle, ``add`` only writes the three values into preallocated int64 slots (memoryviews)
(cheaper than the three numpy stores of the per-run arrays it replaces: measured in
``benchmarks/bench_stats.py``); every ``BATCH`` cycles a compiled kernel
(numba, a few microseconds) bins the batch. Nothing is allocated per cycle or sized by the
run: about 230 KiB in all, allocated in the constructor; :meth:`TimingStats.warm` compiles
(or loads from numba's cache) the kernel and runs the whole path once before the first SYNC.

The warm-up rule of :func:`controller.daemon.warm_percentiles` (the first tenth of the
cycles, at most ``WARM_MAX``, skipped) is kept exactly: the first ``WARM_MAX`` cycles are
held in a fixed buffer and binned, from the right index, only when the summary is taken.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit

SUB_BITS = 8
"""2**SUB_BITS buckets per power of two (relative bucket width <= 2**-SUB_BITS = 0.39%)"""
MAX_BITS = 40
"""values from 2**MAX_BITS ns (18 min) up count in the last bucket (the exact max is kept)"""
WARM_MAX = 1000
"""the warm-up skip's upper bound in cycles (a second at 1 kHz), as in ``warm_percentiles``"""
BATCH = 256
"""cycles per binning of the raw values (that one add costs 4-7 us here: small against any period)"""
SERIES = ("wake_late", "compute", "rx")

_SUB = 1 << SUB_BITS
N_BUCKETS = _SUB + (MAX_BITS - SUB_BITS) * _SUB


@njit(cache=True)
def _bin_rows(raw, k, n, counts, maxes):
    """Add raw[row, k:n] to counts[row] and maxes[row] for every row (one call per batch)."""
    for row in range(raw.shape[0]):
        _bin(raw[row, k:n], n - k, counts, maxes, row)


@njit(cache=True)
def _bin(values, n, counts, maxes, row):
    """Add values[:n] (int64 ns) to counts[row] and maxes[row]."""
    c = counts[row]
    mx = maxes[row]
    for i in range(n):
        v = values[i]
        if v < 0:
            v = 0
        if v > mx:
            mx = v
        if v < 2 * _SUB:
            c[v] += 1
            continue
        e = math.frexp(float(v))[1] - SUB_BITS - 1  # v's bit length - 9: v >> e in [2**8, 2**9)
        if v >> e >= 2 * _SUB:  # float rounding near a power of two (above 2**53 only)
            e += 1
        elif v >> e < _SUB:
            e -= 1
        b = (e << SUB_BITS) + (v >> e)
        c[b if b < N_BUCKETS else N_BUCKETS - 1] += 1
    maxes[row] = mx


def bucket_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(lower bound, width) of every bucket [ns], float64."""
    i = np.arange(N_BUCKETS)
    e = np.maximum(i // _SUB - 1, 0)
    lo = np.where(i < 2 * _SUB, i, (i - (e << SUB_BITS)) << e).astype(float)
    return lo, np.where(i < 2 * _SUB, 1.0, 2.0 ** e)


_LO, _WIDTH = bucket_bounds()
_MID = _LO + np.where(_WIDTH > 1, _WIDTH / 2, 0.0)  # exact where a bucket holds one value


def percentiles(counts: np.ndarray, vmax: int, qs) -> list[float]:
    """``np.percentile(samples, 100 q)`` (linear interpolation) for each q in [0, 1], from a
    histogram's ``counts`` and its exact max [ns]."""
    n = int(counts.sum())
    if n == 0:
        raise ValueError("no samples")
    cum = np.cumsum(counts)

    def order_stat(r: int) -> float:  # the r-th smallest (0-based), as its bucket's middle
        return min(float(_MID[int(np.searchsorted(cum, r + 1))]), float(vmax))
    out = []
    for q in qs:
        h = (n - 1) * q
        r = int(np.floor(h))
        a, b = order_stat(r), order_stat(min(r + 1, n - 1))
        out.append(a + (h - r) * (b - a))
    return out


class TimingStats:
    """Wake lateness, compute and rx times [ns] of every cycle, in fixed memory."""

    def __init__(self):
        self.counts = np.zeros((len(SERIES), N_BUCKETS), dtype=np.int64)
        self.maxes = np.zeros(len(SERIES), dtype=np.int64)
        # one buffer: written per cycle through three int64 memoryviews, binned as one 2-D array
        self._buf = bytearray(8 * BATCH * len(SERIES))
        self._raw2d = np.frombuffer(self._buf, dtype=np.int64).reshape(len(SERIES), BATCH)
        self._views = tuple(self._raw2d)
        mv = memoryview(self._buf)
        self._w, self._c, self._r = (mv[8 * BATCH * i:8 * BATCH * (i + 1)].cast("q") for i in range(len(SERIES)))
        self._warm = np.zeros((len(SERIES), WARM_MAX), dtype=np.int64)
        self._i = 0
        """values in the current batch"""
        self._batches = 0

    @property
    def done(self) -> int:
        """cycles recorded"""
        return self._batches * BATCH + self._i

    def add(self, wake_late_ns: int, compute_ns: int, rx_ns: int) -> None:
        i = self._i
        self._w[i] = wake_late_ns
        self._c[i] = compute_ns
        self._r[i] = rx_ns
        i += 1
        if i == BATCH:
            self._flush(i)
            i = 0
        self._i = i

    def _flush(self, n: int) -> None:
        """Bin the batch's first ``n`` values; cycles below WARM_MAX go to the warm-up buffer."""
        start = self._batches * BATCH
        k = max(0, min(n, WARM_MAX - start))  # of this batch, still in the warm-up buffer
        if k:
            self._warm[:, start:start + k] = self._raw2d[:, :k]
        if n > k:
            _bin_rows(self._raw2d, k, n, self.counts, self.maxes)
        self._batches += 1

    def warm(self) -> None:
        """Compile (or load) the binning kernel and run every path once, then forget it all."""
        for _ in range(BATCH):
            self.add(1, 1000, 100_000)
        self._flush(0)
        _bin_rows(self._raw2d, 0, BATCH, np.zeros_like(self.counts), np.zeros_like(self.maxes))
        self.summary(0)
        self.reset()

    def reset(self) -> None:
        """Forget every sample; nothing is reallocated."""
        self.counts[:] = 0
        self.maxes[:] = 0
        self._warm[:] = 0
        self._i = self._batches = 0

    def histogram(self, row: int) -> tuple[np.ndarray, int]:
        """(counts, max) of series ``row`` so far, the warm-up skipped as ``warm_percentiles``
        skips it (the first tenth, at most WARM_MAX cycles)."""
        n = self.done
        skip = min(n // 10, WARM_MAX)
        counts, maxes = self.counts[row:row + 1].copy(), self.maxes[row:row + 1].copy()  # cycles >= WARM_MAX
        start = self._batches * BATCH  # global index of the current batch's first value
        k = max(0, min(self._i, WARM_MAX - start))  # of the current batch, cycles < WARM_MAX
        for part in (self._warm[row, skip:min(start, WARM_MAX)],  # warm-up cycles of earlier batches
                     self._views[row][max(0, skip - start):k],  # ... and of the current one
                     self._views[row][k:self._i]):  # the current batch past the warm-up
            part = np.ascontiguousarray(part)
            _bin(part, part.size, counts, maxes, 0)
        return counts[0], int(maxes[0])

    def summary(self, missed: int, elapsed_ns: int | None = None, *, histograms: bool = False) -> dict:
        """As :func:`controller.daemon.timing_summary` (p50, p99, p99.9, max [us, 1 decimal]),
        plus the wall time [s] from the first deadline to the end (real time) and, with
        ``histograms``, each series' non-empty buckets (``<name>_hist``: [lower bound us,
        width us, count])."""
        n = self.done
        out = {"cycles": int(n), "missed": int(missed), "misses_per_10k": round(1e4 * missed / max(1, n + missed), 2)}
        for row, name in enumerate(SERIES):
            counts, vmax = self.histogram(row)
            if not counts.any():
                continue
            p50, p99, p999 = percentiles(counts, vmax, (0.5, 0.99, 0.999))
            out[name] = {"p50": round(p50 / 1000, 1), "p99": round(p99 / 1000, 1), "p99.9": round(p999 / 1000, 1),
                         "max": round(vmax / 1000, 1)}
            if histograms:
                nz = np.flatnonzero(counts)
                out[f"{name}_hist"] = [[round(_LO[i] / 1000, 4), round(_WIDTH[i] / 1000, 4), int(counts[i])]
                                       for i in nz]
        if elapsed_ns is not None:
            out["elapsed_s"] = round(elapsed_ns * 1e-9, 6)
        return out
