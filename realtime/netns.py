"""Private network namespaces (``unshare -n``): the one place udp_multicast may be used on
a shared machine (DESIGN 3.1), since it leaves the namespace otherwise. Used by ``hil
jitter``, the benchmarks and the process tests that run inside one."""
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
