"""One joint node's share of a lock-step cycle, sans I/O: an RPDO1, a SYNC (apply, sample,
TPDO1) and a tick, as the sim target runs them, with TPDO2 as our master configures it
(transmission type 0). Best of 5 x 200,000 cycles.

    .venv/bin/python benchmarks/bench_slave_node.py
"""
from __future__ import annotations

import struct
import timeit

from drivers.protocol.od import JointParams
from sim_target.node import JointIO, JointNode


def main() -> None:
    j = JointNode(3, JointParams(), JointIO(), period_ns=1_000_000)
    j.power_on(0)

    def sdo(index: int, sub: int, data: bytes) -> None:
        j.handle(0x603, bytes([0x23 | ((4 - len(data)) << 2), index & 0xFF, index >> 8, sub]) + data.ljust(4, b"\0"), 0)
    sdo(0x1801, 1, struct.pack("<I", 0x8000_0283))
    sdo(0x1801, 2, b"\x00")
    sdo(0x1801, 1, struct.pack("<I", 0x283))
    j.handle(0x000, bytes([0x01, 3]), 0)
    rpdo = bytes([0x0F, 0, 0, 0])
    t = [0]

    def cycle() -> None:
        t[0] += 1_000_000
        j.handle(0x203, rpdo, t[0])
        j.handle(0x080, b"\x01", t[0])
        j.tick(t[0])
    n = 200_000
    best = min(timeit.repeat(cycle, number=n, repeat=5)) / n
    print(f"RPDO1 + SYNC + tick, one joint node: {best * 1e6:.2f} us per cycle")


if __name__ == "__main__":
    main()
