"""Real-time process setup shared by the controller daemon and the sim target, each step
used when permitted and reported when not: SCHED_FIFO, CPU affinity, mlockall, a PM QoS
wake-up latency request that keeps deep C-states off but lets CPUs halt, timer slack, and
the garbage collector kept out of the cycle (frozen after start-up).

On a 2-core machine the daemon takes the last CPU at priority 80 and the sim target (and
the daemon's recorder child, SCHED_IDLE) the first at priority 70: each process then waits
only for the kernel, not for the other. ``HIL_LOOP_CPU=N`` gives the loop CPU N instead
(e.g. the CPU that serves no device interrupts: :func:`irq_report` says which do)."""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os

PR_SET_TIMERSLACK = 29
_PM_QOS_FD = None  # held open for the life of the process: closing it drops the request
MCL_CURRENT, MCL_FUTURE = 1, 2


LOOP_CPU_ENV = "HIL_LOOP_CPU"


def loop_cpu() -> int:
    """The control loop's CPU: $HIL_LOOP_CPU if set (must be one this process may use),
    else the last allowed CPU."""
    cpus = sorted(os.sched_getaffinity(0))
    env = os.environ.get(LOOP_CPU_ENV)
    if env is None or env == "":
        return cpus[-1]
    try:
        n = int(env)
    except ValueError:
        raise ValueError(f"${LOOP_CPU_ENV}={env!r}: expected a CPU number out of {cpus}") from None
    if n not in cpus:
        raise ValueError(f"${LOOP_CPU_ENV}={n}: not a CPU this process may use ({cpus})")
    return n


def check_env() -> None:
    """Raise ValueError (what, and what was expected) for a bad $HIL_LOOP_CPU or
    $HIL_CPU_DMA_LATENCY_US: an input error, said before any real-time set-up."""
    loop_cpu()
    cpu_dma_latency_request_us()


def background_cpu() -> int | None:
    """The CPU for everything else in real time (sim target, recorder child): the first
    allowed CPU that is not the loop's; None on a single CPU."""
    cpus = sorted(os.sched_getaffinity(0))
    loop = loop_cpu()
    rest = [c for c in cpus if c != loop]
    return rest[0] if rest else None


def irq_report(cpu: int, proc: str = "/proc") -> str:
    """Which device interrupts this CPU has served (from /proc/interrupts and each IRQ's
    effective affinity): each can delay the loop's wake-up by its handler's run time, and
    on a kernel without full preemption a softirq or kworker it raises by more."""
    try:
        lines = open(f"{proc}/interrupts").read().splitlines()
    except OSError as exc:
        return f"device IRQs on CPU {cpu}: unknown ({exc.strerror})"
    ncpu = len(lines[0].split()) if lines else 0
    hits = []
    for ln in lines[1:]:
        parts = ln.split()
        if not parts or not parts[0].rstrip(":").isdigit() or len(parts) < ncpu + 1:
            continue
        irq = parts[0].rstrip(":")
        try:
            eff = open(f"{proc}/irq/{irq}/effective_affinity_list").read().strip()
            counts = [int(x) for x in parts[1:1 + ncpu]]
        except (OSError, ValueError):
            continue
        served = counts[cpu] if cpu < len(counts) else 0
        if served and _in_list(cpu, eff):
            hits.append((served, f"{parts[-1]} (IRQ {irq}, {served} so far)"))
    if not hits:
        return f"device IRQs on CPU {cpu}: none"
    hits.sort(reverse=True)
    return (f"device IRQs on CPU {cpu}: " + ", ".join(h for _, h in hits[:4])
            + ("" if len(hits) <= 4 else f" and {len(hits) - 4} more")
            + f" (move them off the loop's CPU, or set ${LOOP_CPU_ENV})")


def _in_list(cpu: int, spec: str) -> bool:
    for part in spec.split(","):
        a, _, b = part.partition("-")
        if a.isdigit() and (int(a) <= cpu <= int(b or a)):
            return True
    return False


def setup_realtime(priority: int = 80, cpu: int | None = None, *, disable_gc: bool = True) -> list[str]:
    """Apply what the OS allows; returns one line per step saying what happened.

    ``cpu`` None pins to :func:`loop_cpu`, a negative value counts from the end (-1 = last).
    ``disable_gc`` False keeps the collector running (a process that allocates cycles)."""
    report = []
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        report.append(f"SCHED_FIFO priority {priority}: on")
    except (PermissionError, OSError) as exc:
        report.append(f"SCHED_FIFO: not permitted ({exc.strerror}); running SCHED_OTHER")
    try:
        cpus = sorted(os.sched_getaffinity(0))
        target = loop_cpu() if cpu is None else cpus[cpu] if cpu < 0 else cpu
        os.sched_setaffinity(0, {target})
        report.append(f"CPU affinity: pinned to CPU {target} of {cpus}")
        report.append(irq_report(target))
    except OSError as exc:
        report.append(f"CPU affinity: not set ({exc.strerror})")
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) == 0:
        report.append("mlockall: memory locked")
    else:
        report.append(f"mlockall: not permitted ({os.strerror(ctypes.get_errno())})")
    report.append(_hold_cpu_dma_latency())
    if libc.prctl(PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
        report.append("timer slack: 1 ns")
    else:
        report.append(f"timer slack: not set ({os.strerror(ctypes.get_errno())})")
    gc.collect()
    gc.freeze()
    if disable_gc:
        gc.disable()
        report.append("garbage collector: frozen and disabled in the loop")
    else:
        report.append("garbage collector: start-up objects frozen")
    return report


LATENCY_ENV = "HIL_CPU_DMA_LATENCY_US"


def halting_idle_latency_us(sysfs: str = "/sys/devices/system/cpu") -> int | None:
    """The exit latency [us] of the shallowest idle state that halts the CPU (every state the
    cpuidle driver lists but POLL, over all CPUs the lowest), None when no driver lists one."""
    from pathlib import Path
    lat = []
    for d in Path(sysfs).glob("cpu[0-9]*/cpuidle/state[0-9]*"):
        try:
            name = (d / "name").read_text().strip()
            value = int((d / "latency").read_text().strip())
        except (OSError, ValueError):
            continue
        if name != "POLL":
            lat.append(value)
    return min(lat) if lat else None


def cpu_dma_latency_request_us(sysfs: str = "/sys/devices/system/cpu") -> tuple[int, str]:
    """The PM QoS wake-up latency to request [us] and why: $HIL_CPU_DMA_LATENCY_US if set,
    else the shallowest halting idle state's exit latency (deeper C-states off, halting on),
    else 0 (no cpuidle driver: nothing to choose between)."""
    env = os.environ.get(LATENCY_ENV)
    if env not in (None, ""):
        try:
            v = int(env)
        except ValueError:
            raise ValueError(f"${LATENCY_ENV}={env!r}: expected a whole number of microseconds >= 0") from None
        if v < 0:
            raise ValueError(f"${LATENCY_ENV}={v}: expected a whole number of microseconds >= 0")
        return v, f"${LATENCY_ENV}"
    lat = halting_idle_latency_us(sysfs)
    if lat is None:
        return 0, "no cpuidle states listed"
    return lat, "the shallowest halting idle state"


def _hold_cpu_dma_latency() -> str:
    """PM QoS wake-up latency request (/dev/cpu_dma_latency), held for the process's life.

    Keeps idle CPUs out of deep C-states, whose exit costs the loop its wake-up: measured
    here, a control-law cycle that followed 0.5 ms of idling took 400 us (median) instead of
    125 us back-to-back. The request is the shallowest *halting* state's latency, not 0 as
    cyclictest asks: 0 allows only polling idle, and on a VM a vCPU that polls is never idle
    to the hypervisor. Measured on this KVM guest (cpuidle driver haltpoll: states POLL 0 us,
    haltpoll 1 us), probes at SCHED_FIFO 90 on both CPUs for 15 s with the VM otherwise idle:
    with 0 us held, 23 wake-ups 100-102 ms late (the host took each polling vCPU away for a
    100 ms slice, ~1 per second); with 1 us held (the haltpoll state, which halts at once here:
    guest_halt_poll_ns is 0), none over 5.4 ms. On bare metal the shallowest halting state is C1 (1-2 us).
    $HIL_CPU_DMA_LATENCY_US sets the request (0: poll, where no hypervisor shares the CPU)."""
    global _PM_QOS_FD
    if _PM_QOS_FD is not None:
        return "cpu_dma_latency: held"
    us, why = cpu_dma_latency_request_us()
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
        os.write(fd, us.to_bytes(4, "little", signed=True))
    except OSError as exc:
        return f"cpu_dma_latency: not set ({exc.strerror})"
    _PM_QOS_FD = fd
    return f"cpu_dma_latency: {us} us ({why}; held while the process runs)"
