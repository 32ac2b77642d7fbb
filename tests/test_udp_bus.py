"""``drivers.bus.EchoFreeUdpMulticastBus``: python-can's udp_multicast wire format, the
bus's own frames dropped on their way back before any decoding.

Each case runs in its own network namespace (``unshare -n``, never multicast in the host's):
the checks run in a child process that prints one JSON line.
"""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

from test_daemon_processes import needs_netns

ROOT = Path(__file__).resolve().parent.parent

CHILD = textwrap.dedent("""
    import json, sys, time
    sys.path.insert(0, %(root)r)
    from realtime.netns import prepare_private_netns
    prepare_private_netns()
    import can
    from drivers.bus import fast_recv, open_bus  # udp_multicast: EchoFreeUdpMulticastBus
    G = "239.74.163.9"
    out = {}
    for fd in (False, True):
        ours, peer = open_bus("udp_multicast:" + G, fd=fd), open_bus("udp_multicast:" + G, fd=fd)
        plain = can.Bus(interface="udp_multicast", channel=G, fd=fd)  # python-can's own
        n = 12 if fd else 8
        msgs = [can.Message(arbitration_id=0x181 + i, data=bytes([i]) * n, is_extended_id=False, is_fd=fd,
                            bitrate_switch=fd) for i in range(9)]
        from can.interfaces.udp_multicast.utils import pack_message
        from drivers.bus import send_frame, to_message
        from drivers.protocol.codec import Frame
        frames = [Frame(m.arbitration_id, bytes(m.data)) for m in msgs]
        class Tap:  # the bus's socket, keeping what it sends
            def __init__(self, sock):
                self.sock, self.sent = sock, []
            def sendto(self, data, dest):
                self.sent.append(bytes(data))
                return self.sock.sendto(data, dest)
            def recv(self, *a):
                return self.sock.recv(*a)
        tap = ours._sock = Tap(ours._sock)
        for i, (m, f) in enumerate(zip(msgs, frames)):
            if i & 1:
                ours.send(m)
            else:
                send_frame(ours, f, fd)  # EchoFreeUdpMulticastBus.send_data_frame
        plain.send(can.Message(arbitration_id=0x201, data=b"\\x0f\\x00\\x10\\x27", is_extended_id=False, is_fd=fd))
        time.sleep(0.05)
        def drain(bus):
            r, got = fast_recv(bus), []
            while (m := r(0.0)) is not None:
                got.append([m.arbitration_id, bytes(m.data).hex(), m.is_fd])
            return got
        case = {"ours": drain(ours), "peer": drain(peer), "plain": drain(plain),
                "dropped": ours.echoes_dropped, "peer_dropped": peer.echoes_dropped}
        t0 = time.monotonic()
        case["empty"] = fast_recv(ours)(0.05) is None
        case["waited_s"] = time.monotonic() - t0
        case["sent"] = [[m.arbitration_id, bytes(m.data).hex(), fd] for m in msgs]
        # without a can.Message (even frames): python-can's own datagram, byte for byte
        case["same_datagram"] = [sent == pack_message(to_message(f, fd)) for sent, f in zip(tap.sent, frames[::2])]
        out[str(fd)] = case
        for b in (ours, peer, plain):
            b.shutdown()
    from drivers.bus import EchoFreeUdpMulticastBus
    named = can.Bus(interface="lwa3_udp_multicast", channel=G)  # the registered python-can interface
    out["registered"] = type(named) is EchoFreeUdpMulticastBus
    named.shutdown()
    # every datagram sent, by either path, the first of its kind and the later ones (the
    # datagram templates), against python-can's pack_message of the same message
    for fd in (False, True):
        bus = open_bus("udp_multicast:" + G, fd=fd)
        sent = []
        class Tap:
            def __init__(self, sock):
                self.sock = sock
            def settimeout(self, t):
                self.sock.settimeout(t)
            def sendto(self, data, dest):
                sent.append(bytes(data))
                return self.sock.sendto(data, dest)
        bus._sock = bus._multicast._socket = Tap(bus._multicast._socket)
        want = []
        for rnd in range(3):
            for i, n in enumerate((0, 1, 8) + ((12, 64) if fd else ())):
                n = rnd if i == 0 else n  # one COB-ID with another length each round
                m = can.Message(arbitration_id=0x180 + i, data=bytes([rnd * 16 + i]) * n, is_extended_id=False,
                                is_fd=fd, bitrate_switch=fd)
                if rnd == 2 and i == 1:
                    m.timestamp = 1234.5  # a stamped (forwarded) message: packed as it is
                if rnd == 2 and i == 2:
                    m.is_extended_id, m.arbitration_id = True, 0x1ABCDE0  # other fields, another template
                want.append(pack_message(m))
                if (rnd + i) & 1 or m.is_extended_id or m.timestamp:
                    bus.send(m)
                else:
                    f = Frame(m.arbitration_id, bytes(m.data))
                    send_frame(bus, f, fd)
                    want[-1] = pack_message(to_message(f, fd))
        out["templates " + str(fd)] = {"same": [a == b for a, b in zip(sent, want)], "n": len(sent),
                                       "want": len(want)}
        bus._multicast._socket = bus._multicast._socket.sock
        bus.shutdown()
    print(json.dumps(out))
""")


@needs_netns
def test_own_frames_are_dropped_and_everything_else_is_python_cans():
    r = subprocess.run(["unshare", "-n", sys.executable, "-c", CHILD % {"root": str(ROOT)}],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res.pop("registered")
    for fd in ("False", "True"):  # the datagram templates: python-can's datagram, byte for byte, every time
        t = res.pop("templates " + fd)
        assert t["n"] == t["want"] and t["same"] == [True] * t["want"], t
    for fd, case in res.items():
        plain_frame = [0x201, "0f001027", fd == "True"]
        # our bus: its 9 frames back are dropped uncounted as input; python-can's frame received
        assert case["ours"] == [plain_frame], case
        assert case["dropped"] == 9 and case["same_datagram"] == [True] * 5
        # another of ours too; python-can's own bus receives our frames as sent, in order (and its own back, as it does)
        assert case["plain"] == case["sent"] + [plain_frame]
        assert case["peer"] == case["sent"] + [plain_frame] and case["peer_dropped"] == 0
        # a receive with a timeout waits for it and returns nothing
        assert case["empty"] and 0.04 <= case["waited_s"] < 0.5

