"""Make this machine as slow as a slow one of our kind, for a run of the suite or a benchmark.

One process per CPU, pinned to it, SCHED_FIFO above every priority of the stack (99: the
loop runs at 80, the stall probes at 90), spins ``--busy-us`` of every ``--period-us`` and
sleeps the rest: everything else on that CPU gets the remaining share of it, so Python
runs ``period / (period - busy)`` times slower (200 of 300 us: 3x), in slices short enough
(the busy part is below the probes' 1 ms stall threshold) that a real-time loop sees a slow
CPU rather than stalls. The kernel's real-time throttling is switched off for the run
(``/proc/sys/kernel/sched_rt_runtime_us`` = -1, restored after): the spinners' 67% plus the
stack's own SCHED_FIFO threads exceed its 95% budget, and the kernel then stops every
real-time task on that CPU for the rest of its 1 s period ("sched: RT throttling
activated"), 20 ms stalls a slow machine does not have. The spinners sleep a third of
every period, so the CPU is never taken for good.

    .venv/bin/python benchmarks/slow_machine.py [--busy-us 200] [--period-us 300] -- COMMAND ...

runs COMMAND while the spinners run and exits with its exit code; without a command it
spins until interrupted. It prints the speed gauge of issue 30 before and under the load:
``for i in range(10**7): x += i`` (2.6-3.8 s on the slow machine that issue measured).
"""
from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def gauge_s() -> float:
    """Seconds for ``x += i`` over 10**7 (the issue's speed gauge)."""
    t = time.perf_counter()
    exec("x=0\nfor i in range(10**7): x+=i")  # noqa: S102 (the gauge's exact text)
    return time.perf_counter() - t


def spin(cpu: int, busy_ns: int, period_ns: int) -> None:
    """Pinned to ``cpu`` at SCHED_FIFO 99: busy ``busy_ns`` of every ``period_ns``, forever."""
    os.sched_setaffinity(0, {cpu})
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(99))
    clock = time.monotonic_ns
    nxt = clock()
    while True:
        end = nxt + busy_ns
        while clock() < end:
            pass
        nxt += period_ns
        left = nxt - clock()
        if left > 0:
            time.sleep(left * 1e-9)
        else:
            nxt = clock()  # overran (the throttle or a stall): start afresh, never catch up


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--busy-us", type=int, default=200, help="spun per period on each CPU [us] (default 200)")
    ap.add_argument("--period-us", type=int, default=300, help="the period [us] (default 300: 3x slower)")
    ap.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND ...: run it under the load")
    a = ap.parse_args()
    if not 0 < a.busy_us < a.period_us:
        ap.error(f"--busy-us {a.busy_us} must be > 0 and below --period-us {a.period_us}")
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    print(f"slow_machine: gauge before {gauge_s():.2f} s", file=sys.stderr, flush=True)
    rt_runtime = Path("/proc/sys/kernel/sched_rt_runtime_us")
    rt_before = rt_runtime.read_text().strip()
    try:
        rt_runtime.write_text("-1")
    except OSError as exc:
        print(f"slow_machine: cannot switch off RT throttling ({rt_runtime}: {exc}); the stack's real-time "
              "threads may be throttled beside the spinners", file=sys.stderr)
    kids = []
    for cpu in sorted(os.sched_getaffinity(0)):
        pid = os.fork()
        if pid == 0:
            try:
                spin(cpu, a.busy_us * 1000, a.period_us * 1000)
            except PermissionError as exc:
                print(f"slow_machine: CPU {cpu}: SCHED_FIFO refused ({exc}); run as root", file=sys.stderr)
            os._exit(1)
        kids.append(pid)
    try:
        time.sleep(0.2)
        print(f"slow_machine: gauge under load {gauge_s():.2f} s ({len(kids)} CPUs, {a.busy_us} of every "
              f"{a.period_us} us taken)", file=sys.stderr, flush=True)
        if not cmd:
            signal.pause()
            return 0
        return subprocess.call(cmd)
    except KeyboardInterrupt:
        return 130
    finally:
        for pid in kids:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        try:
            rt_runtime.write_text(rt_before)
        except OSError:
            pass


if __name__ == "__main__":
    sys.exit(main())
