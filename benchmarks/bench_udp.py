"""udp_multicast per cycle: python-can's ``UdpMulticastBus`` against ours
(``drivers.bus.EchoFreeUdpMulticastBus``), in a private network namespace.

One "cycle" is what a sim target or a master reads per SYNC on udp_multicast: its own 9
frames back (every member of the group gets each datagram, the sender too) and 9 frames
of the other side; both buses read them all through ``fast_recv`` (the cyclic paths'
reader). Also the 9 sends alone: python-can's ``bus.send(can.Message)`` against ours,
the sim's way (``drivers.bus.send_frame``: its ``send_data_frame``, no ``can.Message``)
and the master's (``bus.send`` of its prebuilt messages), both from the datagram
templates. p50/p99 over ``--cycles``, alternating the buses cycle by cycle so that all
see the same machine. Last, the system calls alone (issue 30, "several frames per system
call"): the same 9 datagrams by 9 ``sendto`` against one ``sendmmsg`` (libc, ctypes).

    unshare -n .venv/bin/python benchmarks/bench_udp.py [--cycles 2000]

(re-runs itself under ``unshare -n`` when not in a namespace of its own: never multicast
in the host's)
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

GROUP = "239.74.163.5"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--in-netns", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if not a.in_netns:
        return subprocess.call(["unshare", "-n", sys.executable, __file__, "--cycles", str(a.cycles), "--in-netns"])
    from realtime.netns import prepare_private_netns
    prepare_private_netns()
    import can

    from can.interfaces.udp_multicast.utils import pack_message

    from drivers.bus import fast_recv, open_bus, send_frame
    from drivers.protocol.codec import Frame
    other = open_bus(f"udp_multicast:{GROUP}")
    ours = open_bus(f"udp_multicast:{GROUP}")
    plain = can.Bus(interface="udp_multicast", channel=GROUP)
    own = [can.Message(arbitration_id=0x181 + i, data=bytes([i]) * 8, is_extended_id=False) for i in range(9)]
    own_frames = [Frame(m.arbitration_id, bytes(m.data)) for m in own]
    theirs = [can.Message(arbitration_id=0x201 + i, data=bytes([i]) * 6, is_extended_id=False) for i in range(9)]
    readers = {"python-can": (plain, fast_recv(plain)), "echo-free": (ours, fast_recv(ours))}
    for bus, recv in readers.values():  # both start empty
        while recv(0.0) is not None:
            pass
    times = {k: {"send": [], "read": []} for k in readers}
    times["echo-free"]["send, messages"] = []

    def cycle(name: str, k: int) -> int:
        bus, recv = readers[name]
        t0 = time.perf_counter_ns()
        as_messages = name == "python-can" or k & 1  # ours: every other cycle the master's way
        if as_messages:
            for m in own:
                bus.send(m)
        else:  # as the sim sends: send_frame, no can.Message
            for f in own_frames:
                send_frame(bus, f)
        t1 = time.perf_counter_ns()
        for m in theirs:
            other.send(m)
        time.sleep(0.0005)
        t2 = time.perf_counter_ns()
        n = 0
        while recv(0.0) is not None:
            n += 1
        t3 = time.perf_counter_ns()
        times[name]["send, messages" if as_messages and name == "echo-free" else "send"].append(t1 - t0)
        times[name]["read"].append(t3 - t2)
        return n
    got = {}
    for k in range(a.cycles + 200):
        for name in readers:
            got[name] = cycle(name, k)
        if k == 199:  # warm-up
            for t in times.values():
                for v in t.values():
                    v.clear()
    for name in readers:
        print(f"{name:10s}: frames returned per cycle {got[name]} (9 own + 9 others' + the other "
              f"reader's 9 own)", flush=True)
    for what in ("read", "send", "send, messages"):
        for name in readers:
            if what not in times[name]:
                continue
            v = np.array(times[name][what]) / 1e3
            print(f"{name:10s} {what:14s} of a cycle: p50 {np.median(v):7.1f} us  p99 {np.percentile(v, 99):7.1f} us")
        ratio = np.median(times["python-can"]["send" if what != "read" else what]) / np.median(times["echo-free"][what])
        print(f"python-can / echo-free ({what}, p50): {ratio:.2f}x")
    print(f"echo-free bus: {ours.echoes_dropped} own datagrams dropped undecoded")
    syscalls(ours, [pack_message(m) for m in own], a.cycles, readers)
    for b in (other, ours, plain):
        b.shutdown()
    return 0


def syscalls(bus, datagrams: list[bytes], cycles: int, readers) -> None:
    """9 ``sendto`` against one ``sendmmsg`` of the same datagrams on the bus's socket
    (what batching could save at most, before any packing), alternating, p50/p99."""
    import ctypes
    import socket
    libc = ctypes.CDLL(None, use_errno=True)

    class IoVec(ctypes.Structure):
        _fields_ = [("base", ctypes.c_void_p), ("len", ctypes.c_size_t)]

    class SockaddrIn(ctypes.Structure):
        _fields_ = [("family", ctypes.c_ushort), ("port", ctypes.c_uint16), ("addr", ctypes.c_uint32),
                    ("zero", ctypes.c_char * 8)]

    class MsgHdr(ctypes.Structure):
        _fields_ = [("name", ctypes.c_void_p), ("namelen", ctypes.c_uint32), ("iov", ctypes.POINTER(IoVec)),
                    ("iovlen", ctypes.c_size_t), ("control", ctypes.c_void_p), ("controllen", ctypes.c_size_t),
                    ("flags", ctypes.c_int)]

    class MMsgHdr(ctypes.Structure):
        _fields_ = [("hdr", MsgHdr), ("len", ctypes.c_uint)]
    sock, dest = bus._sock, bus._dest
    sa = SockaddrIn(socket.AF_INET, socket.htons(dest[1]), int.from_bytes(socket.inet_aton(dest[0]), "little"), b"")
    n = len(datagrams)
    bufs = [ctypes.create_string_buffer(d, len(d)) for d in datagrams]
    iovs = (IoVec * n)(*[IoVec(ctypes.cast(b, ctypes.c_void_p), len(d)) for b, d in zip(bufs, datagrams)])
    mm = (MMsgHdr * n)()
    for i in range(n):
        mm[i].hdr.name, mm[i].hdr.namelen = ctypes.cast(ctypes.pointer(sa), ctypes.c_void_p), ctypes.sizeof(sa)
        mm[i].hdr.iov, mm[i].hdr.iovlen = ctypes.pointer(iovs[i]), 1
    sendmmsg = libc.sendmmsg
    sendmmsg.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_uint, ctypes.c_int]
    sendmmsg.restype = ctypes.c_int
    fd, mmp = sock.fileno(), ctypes.addressof(mm)
    times = {"9 sendto": [], "1 sendmmsg": []}
    for k in range(cycles + 200):
        t0 = time.perf_counter_ns()
        for d in datagrams:
            sock.sendto(d, dest)
        t1 = time.perf_counter_ns()
        sent = sendmmsg(fd, mmp, n, 0)
        t2 = time.perf_counter_ns()
        if sent != n:
            raise OSError(ctypes.get_errno(), f"sendmmsg sent {sent} of {n}")
        if k >= 200:
            times["9 sendto"].append(t1 - t0)
            times["1 sendmmsg"].append(t2 - t1)
        if k % 10 == 0:
            for _, recv in readers.values():  # keep the receive buffers from filling
                while recv(0.0) is not None:
                    pass
    for name, v in times.items():
        v = np.array(v) / 1e3
        print(f"system calls, {name:10s}: p50 {np.median(v):7.1f} us  p99 {np.percentile(v, 99):7.1f} us")
    print(f"9 sendto / 1 sendmmsg (p50): {np.median(times['9 sendto']) / np.median(times['1 sendmmsg']):.2f}x")


if __name__ == "__main__":
    sys.exit(main())
