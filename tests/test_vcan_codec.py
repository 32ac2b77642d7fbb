"""Real SocketCAN: two processes exchange codec-encoded frames on vcan0 (marker ``vcan``)."""
from __future__ import annotations

import subprocess
import textwrap

import pytest

from drivers.protocol import codec as c
from drivers.bus import open_bus

pytestmark = pytest.mark.vcan

PEER = textwrap.dedent("""
    import can, sys
    sys.path.insert(0, %(root)r)
    from drivers.protocol import codec as c
    bus = can.Bus(interface="socketcan", channel="vcan0")
    print("ready", flush=True)
    for _ in range(5):
        m = bus.recv(20.0)
        while m is not None and m.arbitration_id != 0x080:
            m = bus.recv(20.0)
        if m is None:
            sys.exit(3)
        k = c.decode_sync(bytes(m.data))
        data = c.encode_joint_tpdo1(0.001 * k, -0.5, 1.25, 0.01)
        bus.send(can.Message(arbitration_id=0x183, data=data, is_extended_id=False))
    bus.shutdown()
""")


def test_two_processes_exchange_encoded_frames(python_exe):
    import can
    from pathlib import Path
    root = str(Path(__file__).resolve().parent.parent)
    peer = subprocess.Popen([python_exe, "-c", PEER % {"root": root}], stdout=subprocess.PIPE, text=True)
    bus = open_bus("socketcan:vcan0")
    try:
        assert peer.stdout.readline().strip() == "ready"
        for k in range(1, 6):
            sync = c.encode_sync(k)
            bus.send(can.Message(arbitration_id=sync.cob_id, data=sync.data, is_extended_id=False))
            m = bus.recv(20.0)
            while m is not None and m.arbitration_id != 0x183:
                m = bus.recv(20.0)
            assert m is not None, "no TPDO1 from the peer process"
            fb = c.decode_joint_tpdo1(bytes(m.data), 0.01)
            assert fb.position == pytest.approx(0.001 * k)
            assert fb.velocity == pytest.approx(-0.5) and fb.torque == pytest.approx(1.25)
        assert peer.wait(60) == 0
    finally:
        bus.shutdown()
        if peer.poll() is None:
            peer.kill()
