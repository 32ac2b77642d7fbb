"""python -m realtime.stallprobe [--cpu N] [--period-us US] [--threshold-us US]

The machine's own stalls, measured beside a real-time run: one thread pinned to one CPU
at SCHED_FIFO priority 90 (above the daemon's 80 and the sim target's 70, when permitted)
wakes every period and records every wake-up later than the threshold, as (when it was
due, how late) on CLOCK_MONOTONIC, the clock every process of a run shares. Nothing of
the project runs above it, so a stall it sees is the machine's (the hypervisor, an
interrupt storm), not the stack's. On SIGTERM/SIGINT it prints one JSON line and exits 0.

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
    counts the short ones too (coarse: 10 ms ticks)."""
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


def probe(period_ns: int, threshold_ns: int, stop) -> dict:
    """Wake every ``period_ns`` until ``stop()``; relative deadlines, so a stall is one long
    wake-up, not a burst of short ones. Returns the wake count, the longest lateness and
    every wake-up later than ``threshold_ns`` as [due ns, late ns]."""
    stalls: list[list[int]] = []
    wakes = 0
    max_late = 0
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
        due = now + period_ns
    return {"wakes": wakes, "max_late_ns": max_late, "stalls": stalls}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m realtime.stallprobe", description=__doc__.split("\n\n")[1])
    ap.add_argument("--cpu", type=int, help="CPU to pin to (default: not pinned)")
    ap.add_argument("--period-us", type=int, default=1000, help="wake-up period [us] (default 1000)")
    ap.add_argument("--threshold-us", type=int, default=3000, help="record wake-ups later than this [us] (default 3000)")
    ap.add_argument("--priority", type=int, default=90, help="SCHED_FIFO priority (default 90)")
    args = ap.parse_args(argv)
    if args.period_us <= 0 or args.threshold_us <= 0:
        print("stallprobe: --period-us and --threshold-us must be > 0", file=sys.stderr)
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
    print("stallprobe: ready", file=sys.stderr, flush=True)
    res = probe(args.period_us * 1000, args.threshold_us * 1000, lambda: bool(stopped))
    print(json.dumps({"cpu": args.cpu, "period_us": args.period_us, "threshold_us": args.threshold_us,
                      "scheduling": notes[0], **res}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
