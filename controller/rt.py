"""Real-time process setup, each step used when permitted and reported when not:
SCHED_FIFO, CPU affinity, mlockall, timer slack, and the garbage collector kept out of the
cycle (frozen after start-up, collected only between runs)."""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os

PR_SET_TIMERSLACK = 29
MCL_CURRENT, MCL_FUTURE = 1, 2


def setup_realtime(priority: int = 80, cpu: int | None = None) -> list[str]:
    """Apply what the OS allows; returns one line per step saying what happened."""
    report = []
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        report.append(f"SCHED_FIFO priority {priority}: on")
    except (PermissionError, OSError) as exc:
        report.append(f"SCHED_FIFO: not permitted ({exc.strerror}); running SCHED_OTHER")
    try:
        cpus = sorted(os.sched_getaffinity(0))
        target = cpu if cpu is not None else cpus[-1]
        os.sched_setaffinity(0, {target})
        report.append(f"CPU affinity: pinned to CPU {target} of {cpus}")
    except OSError as exc:
        report.append(f"CPU affinity: not set ({exc.strerror})")
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        report.append("mlockall: memory locked")
    else:
        report.append(f"mlockall: not permitted ({os.strerror(ctypes.get_errno())})")
    if libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
        report.append("timer slack: 1 ns")
    else:
        report.append(f"timer slack: not set ({os.strerror(ctypes.get_errno())})")
    gc.collect()
    gc.freeze()
    gc.disable()
    report.append("garbage collector: frozen and disabled in the loop")
    return report
