"""python -m realtime.stallprobe [--cpu N] [--period-us US] [--threshold-us US] [--work-us US [--slow-factor F]]

The machine's own stalls, measured beside a real-time run: one thread pinned to one CPU
at SCHED_FIFO priority 90 (above the daemon's 80 and the sim target's 70, when permitted)
wakes every period and records every wake-up later than the threshold, as (when it was
due, how late) on CLOCK_MONOTONIC, the clock every process of a run shares. Nothing of
the project runs above it, so a stall it sees is the machine's (the hypervisor, an
interrupt storm), not the stack's. On SIGTERM/SIGINT it prints one JSON line and exits 0.

With ``--work-us`` it also gauges the CPU's speed: at each wake-up it times a fixed piece of
pure-Python work (calibrated at start to about that long) and records every one that took
more than ``--slow-factor`` times its median. A CPU that runs slowly for a while (a busy
neighbour on the host, its caches, its clock) or is taken away in slices shorter than the
threshold slows everything on it without making any one wake-up late.

Real-time tests use it to tell a fault they provoked from one the machine caused: a
fault nobody provoked is the machine's only if a probe saw a stall long enough to explain
it (tests/test_daemon_processes.py, ``run_realtime``).
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time


def steal_ms(proc: str = "/proc") -> dict[str, float]:
    """Per CPU, the time the hypervisor ran something else while this guest wanted the CPU
    [ms] (/proc/stat's steal column, in USER_HZ ticks), since boot; {} where there is no
    /proc/stat. A probe sees a stolen stretch only when one lasts past its threshold; this
    counts the short ones too (coarse: 10 ms ticks), but only what the host reports: this
    VM's host reports little of what the probes see (docs/BENCHMARKS.md)."""
    hz = os.sysconf("SC_CLK_TCK")
    out = {}
    try:
        with open(f"{proc}/stat") as fh:
            for line in fh:
                f = line.split()
                if f and f[0].startswith("cpu") and f[0] != "cpu" and len(f) > 8:
                    out[f[0][3:]] = int(f[8]) * 1000 / hz
    except OSError:
        return {}
    return out


def _work(n: int) -> int:
    """A fixed piece of pure-Python work (n additions): the slow-CPU gauge's unit."""
    x = 0
    for i in range(n):
        x += i
    return x


def calibrate_work(work_ns: int, trials: int = 50) -> tuple[int, int]:
    """(iterations of :func:`_work` that take about ``work_ns``, their median time [ns] over
    ``trials`` runs right after)."""
    n = 1000
    t0 = time.perf_counter_ns()
    _work(n)
    n = max(100, int(n * work_ns / max(1, time.perf_counter_ns() - t0)))
    times = []
    for _ in range(trials):
        t0 = time.perf_counter_ns()
        _work(n)
        times.append(time.perf_counter_ns() - t0)
    return n, sorted(times)[len(times) // 2]


def probe(period_ns: int, threshold_ns: int, stop, *, work_n: int = 0, slow_ns: int = 0) -> dict:
    """Wake every ``period_ns`` until ``stop()``; relative deadlines, so a stall is one long
    wake-up, not a burst of short ones. Returns the wake count, the longest lateness and
    every wake-up later than ``threshold_ns`` as [due ns, late ns].

    With ``work_n``: at each wake-up also time :func:`_work` (``work_n`` iterations) and
    record every one that took longer than ``slow_ns`` as [start ns, took ns]: the CPU ran
    slowly (a busy neighbour of the host, its caches, its clock) or in short thefts below
    the threshold, which a wake-up's lateness cannot show."""
    stalls: list[list[int]] = []
    slow: list[list[int]] = []
    wakes = 0
    max_late = 0
    work_max = 0
    due = time.monotonic_ns() + period_ns
    while not stop():
        left = due - time.monotonic_ns()
        if left > 0:
            time.sleep(left * 1e-9)
        now = time.monotonic_ns()
        late = now - due
        wakes += 1
        max_late = max(max_late, late)
        if late > threshold_ns:
            stalls.append([due, late])
        if work_n:
            t0 = time.monotonic_ns()
            _work(work_n)
            took = time.monotonic_ns() - t0
            work_max = max(work_max, took)
            if took > slow_ns:
                slow.append([t0, took])
            now = t0 + took
        due = now + period_ns
    out = {"wakes": wakes, "max_late_ns": max_late, "stalls": stalls}
    if work_n:
        out.update({"work_n": work_n, "work_max_ns": work_max, "slow": slow})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m realtime.stallprobe", description=__doc__.split("\n\n")[1])
    ap.add_argument("--cpu", type=int, help="CPU to pin to (default: not pinned)")
    ap.add_argument("--period-us", type=int, default=1000, help="wake-up period [us] (default 1000)")
    ap.add_argument("--threshold-us", type=int, default=3000, help="record wake-ups later than this [us] (default 3000)")
    ap.add_argument("--priority", type=int, default=90, help="SCHED_FIFO priority (default 90)")
    ap.add_argument("--work-us", type=int, default=0,
                    help="also time about this much fixed work at each wake-up and record the slow ones "
                         "(the CPU running slowly; default 0: off)")
    ap.add_argument("--slow-factor", type=float, default=3.0,
                    help="with --work-us: record work that took more than this times its calibrated median (default 3)")
    args = ap.parse_args(argv)
    if args.period_us <= 0 or args.threshold_us <= 0:
        print("stallprobe: --period-us and --threshold-us must be > 0", file=sys.stderr)
        return 2
    if args.work_us < 0 or not args.slow_factor > 1 or args.work_us >= args.period_us:
        print(f"stallprobe: --work-us must be >= 0 and below --period-us ({args.period_us}), --slow-factor > 1; "
              f"got {args.work_us} and {args.slow_factor}", file=sys.stderr)
        return 2
    notes = []
    if args.cpu is not None:
        try:
            os.sched_setaffinity(0, {args.cpu})
        except (OSError, ValueError) as exc:
            print(f"stallprobe: --cpu {args.cpu}: {exc}", file=sys.stderr)
            return 2
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.priority))
        notes.append(f"SCHED_FIFO {args.priority}")
    except OSError as exc:
        notes.append(f"SCHED_OTHER (SCHED_FIFO not permitted: {exc.strerror})")
    stopped = []
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stopped.append(1))
    work_n, work_ns = calibrate_work(args.work_us * 1000) if args.work_us else (0, 0)
    print("stallprobe: ready", file=sys.stderr, flush=True)
    res = probe(args.period_us * 1000, args.threshold_us * 1000, lambda: bool(stopped), work_n=work_n,
                slow_ns=int(args.slow_factor * work_ns))
    extra = {"work_median_ns": work_ns, "slow_factor": args.slow_factor} if work_n else {}
    print(json.dumps({"cpu": args.cpu, "period_us": args.period_us, "threshold_us": args.threshold_us,
                      "scheduling": notes[0], **extra, **res}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
