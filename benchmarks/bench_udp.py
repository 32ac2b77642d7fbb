"""udp_multicast per cycle: python-can's ``UdpMulticastBus`` against ours
(``drivers.bus.EchoFreeUdpMulticastBus``), in a private network namespace.

One "cycle" is what a sim target or a master reads per SYNC on udp_multicast: its own 9
frames back (every member of the group gets each datagram, the sender too) and 9 frames
of the other side; both buses read them all through ``fast_recv`` (the cyclic paths'
reader). Also the 9 sends alone: python-can's ``bus.send(can.Message)`` against
``drivers.bus.send_frame`` on ours (its ``send_data_frame``: no ``can.Message``). p50/p99 over ``--cycles``, alternating the two buses
cycle by cycle so that both see the same machine.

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

    def cycle(name: str) -> int:
        bus, recv = readers[name]
        t0 = time.perf_counter_ns()
        if name == "echo-free":  # as the stack sends: send_frame, no can.Message
            for f in own_frames:
                send_frame(bus, f)
        else:
            for m in own:
                bus.send(m)
        t1 = time.perf_counter_ns()
        for m in theirs:
            other.send(m)
        time.sleep(0.0005)
        t2 = time.perf_counter_ns()
        n = 0
        while recv(0.0) is not None:
            n += 1
        t3 = time.perf_counter_ns()
        times[name]["send"].append(t1 - t0)
        times[name]["read"].append(t3 - t2)
        return n
    got = {}
    for k in range(a.cycles + 200):
        for name in readers:
            got[name] = cycle(name)
        if k == 199:  # warm-up
            for t in times.values():
                t["send"].clear()
                t["read"].clear()
    for name in readers:
        print(f"{name:10s}: frames returned per cycle {got[name]} (9 own + 9 others' + the other "
              f"reader's 9 own)", flush=True)
    for what in ("read", "send"):
        for name in readers:
            v = np.array(times[name][what]) / 1e3
            print(f"{name:10s} {what} of a cycle: p50 {np.median(v):7.1f} us  p99 {np.percentile(v, 99):7.1f} us")
        ratio = np.median(times["python-can"][what]) / np.median(times["echo-free"][what])
        print(f"python-can / echo-free ({what}, p50): {ratio:.2f}x")
    print(f"echo-free bus: {ours.echoes_dropped} own datagrams dropped undecoded")
    for b in (other, ours, plain):
        b.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
