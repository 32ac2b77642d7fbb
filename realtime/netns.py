"""Private network namespaces (``unshare -n``): the one place udp_multicast may be used on
a shared machine (DESIGN 3.1), since it leaves the namespace otherwise. Used by ``hil
jitter``, the benchmarks and the process tests that run inside one; and the kernel's
counters of the UDP datagrams and received frames it dropped, which tell a frame the kernel
lost from one a process of the stack sent late (read by the real-time benchmark)."""
from __future__ import annotations

import socket
import subprocess


def in_private_netns() -> bool:
    """Only a loopback interface exists: a private network namespace (``unshare -n``), the
    one place udp_multicast may be used on a shared machine."""
    return [name for _, name in socket.if_nameindex()] == ["lo"]


def prepare_private_netns() -> None:
    """A fresh private namespace has lo down and no multicast route: bring both up (root).
    OSError if lo cannot be brought up; an existing route is fine."""
    r = subprocess.run(["ip", "link", "set", "lo", "up"], capture_output=True, text=True)
    if r.returncode != 0:
        raise OSError(f"ip link set lo up failed: {r.stderr.strip()}")
    r = subprocess.run(["ip", "route", "add", "224.0.0.0/4", "dev", "lo"], capture_output=True, text=True)
    if r.returncode != 0 and "File exists" not in r.stderr:
        raise OSError(f"ip route add 224.0.0.0/4 dev lo failed: {r.stderr.strip()}")


UDP_DROP_COUNTERS = ("InErrors", "RcvbufErrors", "SndbufErrors", "MemErrors")
"""/proc/net/snmp's UDP counters of datagrams the kernel dropped (this namespace's)"""


def udp_counters(snmp_text: str) -> dict[str, int]:
    """The ``Udp:`` counters of a /proc/net/snmp text (per network namespace), by name.
    ValueError if the text has no such header and value line."""
    rows = [ln.split()[1:] for ln in snmp_text.splitlines() if ln.startswith("Udp:")]
    if len(rows) != 2 or len(rows[0]) != len(rows[1]):
        raise ValueError("/proc/net/snmp: expected one 'Udp:' header and one value line of the same length, "
                         f"found {len(rows)} 'Udp:' lines")
    return dict(zip(rows[0], map(int, rows[1])))


def softnet_counters(softnet_text: str) -> dict[str, int]:
    """/proc/net/softnet_stat (hexadecimal, one line per CPU; not per namespace) summed over
    the CPUs: ``dropped`` = frames dropped because a CPU's input backlog was full,
    ``time_squeeze`` = times the receive softirq ran out of budget with work left (the rest
    deferred to ksoftirqd, which a spinning SCHED_FIFO task on that CPU holds off)."""
    out = {"dropped": 0, "time_squeeze": 0}
    for k, ln in enumerate(softnet_text.splitlines(), 1):
        cols = ln.split()
        if not cols:
            continue
        try:
            out["dropped"] += int(cols[1], 16)
            out["time_squeeze"] += int(cols[2], 16)
        except (IndexError, ValueError):
            raise ValueError(f"/proc/net/softnet_stat line {k}: expected at least 3 hexadecimal columns, "
                             f"got {ln!r}") from None
    return out


def kernel_net_counters() -> dict[str, int]:
    """This namespace's UDP drop counters and the machine's softnet drops and squeezes, now;
    the difference of two readings (:func:`kernel_net_delta`) tells whether the kernel lost
    or deferred frames during a run (udp_multicast), which no process of the stack can see."""
    with open("/proc/net/snmp") as f:
        udp = udp_counters(f.read())
    with open("/proc/net/softnet_stat") as f:
        soft = softnet_counters(f.read())
    return {**{f"udp_{k}": udp.get(k, 0) for k in UDP_DROP_COUNTERS}, **{f"softnet_{k}": v for k, v in soft.items()}}


def kernel_net_delta(before: dict[str, int], after: dict[str, int]) -> dict[str, int]:
    """after - before, per counter of :func:`kernel_net_counters`."""
    return {k: after[k] - before.get(k, 0) for k in after}
