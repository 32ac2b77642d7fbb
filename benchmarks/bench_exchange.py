"""Master-side Python time per cycle for 7 joints on the in-process bus.

One cycle = SYNC sent, 7 joint TPDO1s (+ F/T) received and decoded, 7 RPDOs encoded and
sent. The simulated nodes run in another thread; only the CPU time of the master-side
threads is counted (per-thread CPU clocks): the calling thread for ArmDriver, the calling
thread plus the python-can notifier thread for canopen, which decodes PDOs there.
The same exchange through the canopen package's PDO API is measured in the same run.

    .venv/bin/python benchmarks/bench_exchange.py [--cycles N] [--repeats R] [--no-pin]

The process pins itself to one CPU: master and nodes share one GIL, so they never run in
parallel anyway, and on this VM a cross-core wake-up per frame was measured to cost more
than the whole cycle (p50 150-350 us unpinned against ~45 us pinned). Ours and canopen
alternate ``--repeats`` times; the figures are the medians over the repeats.
"""
from __future__ import annotations

import argparse
import os
import gc
import threading
import sys
import time
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.bus import open_bus  # noqa: E402
from drivers.master.driver import ArmDriver  # noqa: E402
from drivers.protocol.eds import EDS_DIR  # noqa: E402
from hil.config import load_scenario  # noqa: E402
from sim_target.arm import SimArm  # noqa: E402
from sim_target.runner import SimRunner  # noqa: E402


def start_sim(channel: str):
    arm = SimArm(load_scenario("lwa3-sinusoid"))
    bus = open_bus(channel)
    runner = SimRunner(bus, arm).start()
    return runner, bus


def measure(cycle, master_threads, n: int) -> np.ndarray:
    """CPU ns of the master-side threads for each of ``n`` cycles."""
    out = np.empty(n)
    clocks = [time.pthread_getcpuclockid(t.ident) for t in master_threads]

    def cpu() -> int:
        return sum(time.clock_gettime_ns(c) for c in clocks)

    gc.disable()
    try:
        for k in range(n):
            t0 = cpu()
            cycle(k)
            out[k] = cpu() - t0
    finally:
        gc.enable()
    return out


def bench_ours(n: int) -> np.ndarray:
    runner, sim_bus = start_sim("virtual:bench-ours")
    bus = open_bus("virtual:bench-ours")
    drv = ArmDriver(bus, range(1, 8), 16, period_ns=3_003_003, lockstep=True)
    drv.bring_up()
    tau = np.zeros(7)

    def cycle(k):
        drv.sync()
        st = drv.collect()
        tau[:] = -0.01 * st.dq
        drv.send_torques(tau)

    for k in range(200):
        cycle(k)
    res = measure(cycle, [threading.main_thread()], n)
    drv.shutdown()
    runner.stop(); sim_bus.shutdown(); bus.shutdown()
    return res


def bench_pure(n: int) -> np.ndarray:
    """The master path alone: the cycle's TPDOs are already queued, no node thread."""
    from drivers.protocol import codec as c
    from drivers.protocol.constants import tpdo_cob
    bus = open_bus("virtual:bench-pure")
    peer = open_bus("virtual:bench-pure")
    drv = ArmDriver(bus, range(1, 8), 16, period_ns=3_003_003, lockstep=True)
    drv._scales = [0.01] * 7  # what bring-up reads from the nodes
    tpdo = [(tpdo_cob(1, nid), c.encode_joint_tpdo1(0.1 * nid, 0.2, 1.0, 0.01)) for nid in range(1, 8)]
    tpdo.append((tpdo_cob(1, 16), c.encode_ft_tpdo1((1.0, 2.0, 3.0), 0)))
    tpdo2 = (tpdo_cob(2, 16), c.encode_ft_tpdo2((0.1, 0.2, 0.3), 1))
    tau = np.zeros(7)
    out = np.empty(n)
    gc.disable()
    try:
        for k in range(n):
            for cob, data in tpdo + ([tpdo2] if (k + 1) % 4 == 0 else []):
                peer.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
            t0 = time.thread_time_ns()
            drv.sync()
            st = drv.collect()
            tau[:] = -0.01 * st.dq
            drv.send_torques(tau)
            out[k] = time.thread_time_ns() - t0
            while peer.recv(0.0) is not None:
                pass
    finally:
        gc.enable()
    bus.shutdown(); peer.shutdown()
    return out


def bench_canopen(n: int) -> np.ndarray:
    import canopen
    runner, sim_bus = start_sim("virtual:bench-canopen")
    # the same in-process bus object type as ours, so only the master-side code differs
    net = canopen.Network(open_bus("virtual:bench-canopen"))
    net.connect()
    nodes = []
    for nid in range(1, 8):
        node = canopen.RemoteNode(nid, str(EDS_DIR / "lwa3_joint.eds"))
        net.add_node(node)
        node.sdo["Modes of operation"].raw = 10
        for cw in (0x06, 0x07, 0x0F):
            node.sdo["Controlword"].raw = cw
        node.tpdo.read()
        node.rpdo.read()
        nodes.append(node)
    net.nmt.send_command(0x01)
    time.sleep(0.05)
    q = np.zeros(7)
    dq = np.zeros(7)
    got = {"n": 0}
    all_in = threading.Event()

    def on_tpdo(_map):
        got["n"] += 1
        if got["n"] == len(nodes):
            all_in.set()

    for node in nodes:
        node.tpdo[1].add_callback(on_tpdo)

    def cycle(k):
        got["n"] = 0
        all_in.clear()
        net.sync.transmit(k % 240 + 1)
        if not all_in.wait(2.0):
            raise RuntimeError("canopen: TPDOs did not arrive")
        for i, node in enumerate(nodes):
            t = node.tpdo[1]
            q[i] = t["Position actual value"].raw * 1e-6
            dq[i] = t["Velocity actual value (PDO)"].raw * 1e-3
        for i, node in enumerate(nodes):
            r = node.rpdo[1]
            r["Controlword"].raw = 0x0F
            r["Target torque (PDO)"].raw = int(round(-0.01 * dq[i] / 0.01))
            r.transmit()

    for k in range(200):
        cycle(k)
    notifier = [t for t in threading.enumerate() if t.name.startswith("can.notifier")]
    res = measure(cycle, [threading.main_thread(), *notifier], n)
    net.disconnect()
    runner.stop(); sim_bus.shutdown()
    return res


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args()
    if not args.no_pin:
        cpu = max(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
    print(f"master-side CPU per cycle, 7 joints + F/T, in-process bus, {args.cycles} cycles x "
          f"{args.repeats} repeats, {'unpinned' if args.no_pin else 'pinned to one CPU'}")
    rows = {"lwa3-hil ArmDriver": [], "canopen PDO API": []}
    for r in range(args.repeats):
        for name, fn in (("lwa3-hil ArmDriver", bench_ours), ("canopen PDO API", bench_canopen)):
            v = fn(args.cycles) / 1000
            rows[name].append((np.percentile(v, 50), np.percentile(v, 99), v.max()))
            print(f"  repeat {r + 1}: {name:20s} p50 {rows[name][-1][0]:7.1f} us   "
                  f"p99 {rows[name][-1][1]:7.1f} us   max {rows[name][-1][2]:8.1f} us")
    med = {k: np.median(np.array(v), axis=0) for k, v in rows.items()}
    for name, (p50, p99, mx) in med.items():
        print(f"  median {name:20s} p50 {p50:7.1f} us   p99 {p99:7.1f} us   max {mx:8.1f} us")
    pure = bench_pure(args.cycles) / 1000
    print(f"  master path alone (TPDOs pre-queued, no node thread): p50 {np.percentile(pure, 50):.1f} us"
          f"   p99 {np.percentile(pure, 99):.1f} us")
    ratios = [t[0] / o[0] for o, t in zip(rows["lwa3-hil ArmDriver"], rows["canopen PDO API"])]
    print(f"  ratio canopen / ours at p50, per repeat: {', '.join(f'{x:.2f}x' for x in ratios)}"
          f"; median {np.median(ratios):.2f}x")


if __name__ == "__main__":
    main()
