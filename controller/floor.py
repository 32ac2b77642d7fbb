"""The machine's own timing floor for ``hil jitter``: the controller's loop with no work.

    python -m controller.floor --period-ns N --duration S --out LATE.npy [--wakes-out WAKES.npy] [--no-rt]

The same :class:`controller.scheduler.PeriodicScheduler` (absolute deadlines, sleep then
spin, skip-and-count) and the same real-time set-up as the daemon (SCHED_FIFO 80 on the
last CPU, mlockall, timer slack, cpu_dma_latency), but nothing between the wake-ups: what
is left is the machine's and Python's lateness. Writes the wake lateness of every cycle
[ns] (int64 .npy) and prints one JSON line with the count of skipped deadlines. With
``--wakes-out`` also every run cycle's deadline index k and its wake time [ns after t0],
read from the clock after the wait (not from the scheduler's arithmetic): a check that the
deadlines are absolute, t0 + k T, can then fit the wake times against k.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def run(period_ns: int, duration_s: float, rt: bool) -> tuple[np.ndarray, int, list[str], int, np.ndarray]:
    from controller.scheduler import PeriodicScheduler
    report = []
    if rt:
        from realtime import setup_realtime
        report = setup_realtime()
    n = max(1, round(duration_s * 1e9 / period_ns))
    late = np.zeros(n, dtype=np.int64)
    wakes = np.zeros((n, 2), dtype=np.int64)  # k, wake [ns after t0]
    sched = PeriodicScheduler(period_ns)
    clock = sched.clock
    done = 0
    while done < n:
        tick = sched.wait()
        wakes[done, 1] = clock() - sched.t0
        wakes[done, 0] = tick.index
        late[done] = tick.wake_late_ns
        done += 1
        if sched.k >= n:  # skipped deadlines count against the same wall-clock duration
            break
    elapsed_ns = sched.clock() - sched.t0
    # the deadlines of the phase (0..n-1) not run; a stall at the end that skips past n
    # skips deadlines after the phase, which are not its misses
    return late[:done], min(sched.missed_total, n - done), report, elapsed_ns, wakes[:done]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m controller.floor", description=__doc__.split("\n\n")[0])
    ap.add_argument("--period-ns", type=int, required=True)
    ap.add_argument("--duration", type=float, required=True)
    ap.add_argument("--out", required=True, help="where the per-cycle wake lateness [ns] goes (.npy)")
    ap.add_argument("--wakes-out", help="where each run cycle's deadline index and wake time [ns after t0] go (.npy, n x 2)")
    ap.add_argument("--no-rt", action="store_true")
    a = ap.parse_args(argv)
    if a.period_ns <= 0 or a.duration <= 0:
        print("controller.floor: --period-ns and --duration must be > 0", file=sys.stderr)
        return 2
    late, missed, report, elapsed_ns, wakes = run(a.period_ns, a.duration, not a.no_rt)
    np.save(a.out, late)
    if a.wakes_out:
        np.save(a.wakes_out, wakes)
    print(json.dumps({"cycles": int(late.size), "missed": int(missed), "elapsed_ns": int(elapsed_ns),
                      "rt": report}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
