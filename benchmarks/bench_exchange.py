"""Master-side Python time per cycle for 7 joints, ArmDriver (its compiled path and its
reference path, ``ArmDriver(compiled=...)``) against canopen's PDO API.

One cycle = SYNC sent, 7 joint TPDO1s (+ F/T) received and decoded, 7 RPDOs encoded and
sent, the TPDOs answering the SYNC the master sent. Two paths, each with the three masters
alternating ``--repeats`` times (figures: the medians over the repeats, and the spread of
each ratio between repeats):

- the master's own path: the node side answers inside ``send()`` in the caller's thread
  (:class:`ScriptedNodes`, pre-encoded TPDOs, like ``sim_target.inline.InlineSimBus``
  drives the sim); canopen's frames are handed to ``Network.notify`` in the same thread;
- with the thread hand-over: the simulated nodes run in their own thread
  (``SimRunner`` on the in-process bus); only the CPU time of the master-side threads is
  counted (per-thread CPU clocks): the calling thread for ArmDriver, the calling thread
  plus the python-can notifier thread for canopen, which decodes PDOs there.

    .venv/bin/python benchmarks/bench_exchange.py [--cycles N] [--repeats R] [--no-pin]

The process pins itself to one CPU: master and nodes share one GIL, so they never run in
parallel anyway, and on this VM a cross-core wake-up per frame was measured to cost more
than the whole cycle (p50 150-350 us unpinned against ~45 us pinned).
"""
from __future__ import annotations

import argparse
import functools
import gc
import os
import threading
import sys
import time
from collections import deque
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.bus import open_bus  # noqa: E402
from drivers.protocol.od import FT_TPDO2_EVERY  # noqa: E402
from drivers.master.driver import ArmDriver  # noqa: E402
from drivers.protocol.constants import COB_SYNC  # noqa: E402
from drivers.protocol.eds import EDS_DIR  # noqa: E402
from scenario import load_scenario  # noqa: E402
from sim_target.arm import SimArm  # noqa: E402
from sim_target.runner import SimRunner  # noqa: E402


def start_sim(channel: str):
    arm = SimArm(load_scenario("lwa3-sinusoid"))
    bus = open_bus(channel)
    runner = SimRunner(bus, arm).start()
    return runner, bus


WARMUP_CYCLES = 200


def driver_cycle(drv: ArmDriver):
    """One ArmDriver cycle: SYNC, collect, damping torques out."""
    tau = np.zeros(7)

    def cycle(k):
        drv.sync()
        st = drv.collect()
        tau[:] = -0.01 * st.dq
        drv.send_torques(tau)
    return cycle


def measure(cycle, master_threads, n: int) -> np.ndarray:
    """CPU ns of the master-side threads for each of ``n`` cycles, after ``WARMUP_CYCLES``
    cycles untimed."""
    for k in range(WARMUP_CYCLES):
        cycle(k)
    out = np.empty(n)
    clocks = [time.pthread_getcpuclockid(t.ident) for t in master_threads]
    if len(clocks) == 1:  # the common case without the sum's generator (~0.5 us a reading, timed)
        cpu = functools.partial(time.clock_gettime_ns, clocks[0])
    else:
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


def bench_ours(n: int, compiled: bool) -> np.ndarray:
    runner, sim_bus = start_sim("virtual:bench-ours")
    bus = open_bus("virtual:bench-ours")
    drv = ArmDriver(bus, range(1, 8), 16, period_ns=3_003_003, lockstep=True, compiled=compiled)
    drv.bring_up()
    res = measure(driver_cycle(drv), [threading.main_thread()], n)
    drv.shutdown()
    runner.stop(); sim_bus.shutdown(); bus.shutdown()
    return res


class ScriptedNodes(can.BusABC):
    """The node side answered inside ``send()``, in the caller's thread (as
    ``sim_target.inline.InlineSimBus`` drives the sim): a SYNC queues the cycle's
    pre-encoded TPDOs (7 joint TPDO1s, the F/T TPDO1, and the F/T TPDO2 at every SYNC
    whose counter is a multiple of 4), every other frame is taken and dropped. What is
    timed on it is the master's own path: no node model, no thread hand-over."""

    def __init__(self):
        from drivers.protocol import codec as c
        from drivers.protocol.constants import tpdo_cob
        msg = lambda cob, data: can.Message(arbitration_id=cob, data=data, is_extended_id=False, is_rx=True)
        self.tpdo = [msg(tpdo_cob(1, nid), c.encode_joint_tpdo1(0.1 * nid, 0.2, 1.0, 0.01)) for nid in range(1, 8)]
        self.tpdo.append(msg(tpdo_cob(1, 16), c.encode_ft_tpdo1((1.0, 2.0, 3.0), 0)))
        self.tpdo2 = msg(tpdo_cob(2, 16), c.encode_ft_tpdo2((0.1, 0.2, 0.3), 1))
        self.rx: deque[can.Message] = deque()
        self.channel_info = "scripted nodes"
        super().__init__(channel="scripted")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id == COB_SYNC:
            self.rx.extend(self.tpdo)
            if msg.data and msg.data[0] % FT_TPDO2_EVERY == 0:
                self.rx.append(self.tpdo2)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return (self.rx.popleft() if self.rx else None), False


def bench_ours_own_path(n: int, compiled: bool) -> np.ndarray:
    """ArmDriver's cycle on :class:`ScriptedNodes`: the TPDOs answer the SYNC it sent."""
    bus = ScriptedNodes()
    drv = ArmDriver(bus, range(1, 8), 16, period_ns=3_003_003, lockstep=True, compiled=compiled)
    drv.exchange.scales = [0.01] * 7  # what bring-up reads from the nodes
    res = measure(driver_cycle(drv), [threading.main_thread()], n)
    bus.shutdown()
    return res


def canopen_nodes(net):
    import canopen
    nodes = []
    for nid in range(1, 8):
        node = canopen.RemoteNode(nid, str(EDS_DIR / "lwa3_joint.eds"))
        net.add_node(node)
        nodes.append(node)
    return nodes


def canopen_cycle(net, nodes, wait_all):
    """One cycle through canopen's PDO API: SYNC, the 7 joint TPDO1s decoded into their
    maps (``wait_all`` returns once they arrived), the values read, the RPDOs sent."""
    q = np.zeros(7)
    dq = np.zeros(7)

    def cycle(k):
        net.sync.transmit(k % 240 + 1)
        wait_all()
        for i, node in enumerate(nodes):
            t = node.tpdo[1]
            q[i] = t["Position actual value"].raw * 1e-6
            dq[i] = t["Velocity actual value (PDO)"].raw * 1e-3
        for i, node in enumerate(nodes):
            r = node.rpdo[1]
            r["Controlword"].raw = 0x0F
            r["Target torque (PDO)"].raw = int(round(-0.01 * dq[i] / 0.01))
            r.transmit()
    return cycle


def bench_canopen_own_path(n: int) -> np.ndarray:
    """canopen's PDO API on :class:`ScriptedNodes`, its frames handed to ``Network.notify``
    in the calling thread (no notifier thread): canopen's own path."""
    import canopen
    bus = ScriptedNodes()
    net = canopen.Network(bus)  # not connect(): no notifier thread; the PDO maps from the EDS
    nodes = canopen_nodes(net)
    for node in nodes:
        node.tpdo.read(from_od=True)
        node.rpdo.read(from_od=True)

    def wait_all():
        while (msg := bus.recv(0.0)) is not None:
            net.notify(msg.arbitration_id, msg.data, msg.timestamp)
    cycle = canopen_cycle(net, nodes, wait_all)
    res = measure(cycle, [threading.main_thread()], n)
    bus.shutdown()
    return res


def bench_canopen(n: int) -> np.ndarray:
    import canopen
    runner, sim_bus = start_sim("virtual:bench-canopen")
    # the same in-process bus object type as ours, so only the master-side code differs
    net = canopen.Network(open_bus("virtual:bench-canopen"))
    net.connect()
    nodes = canopen_nodes(net)
    for node in nodes:
        node.sdo["Modes of operation"].raw = 10
        for cw in (0x06, 0x07, 0x0F):
            node.sdo["Controlword"].raw = cw
        node.tpdo.read()
        node.rpdo.read()
    net.nmt.send_command(0x01)
    time.sleep(0.05)
    got = {"n": 0}
    all_in = threading.Event()

    def on_tpdo(_map):
        got["n"] += 1
        if got["n"] == len(nodes):
            all_in.set()

    for node in nodes:
        node.tpdo[1].add_callback(on_tpdo)

    def wait_all():
        if not all_in.wait(2.0):
            raise RuntimeError("canopen: TPDOs did not arrive within 2 s of the SYNC")
        got["n"] = 0
        all_in.clear()
    cycle = canopen_cycle(net, nodes, wait_all)
    notifier = [t for t in threading.enumerate() if t.name.startswith("can.notifier")]
    res = measure(cycle, [threading.main_thread(), *notifier], n)
    net.disconnect()
    runner.stop(); sim_bus.shutdown()
    return res


PATHS = {
    "own path (scripted node side, no thread)": (bench_ours_own_path, bench_canopen_own_path),
    "with the thread hand-over (sim in its own thread)": (bench_ours, bench_canopen),
}
COMPILED, REFERENCE, CANOPEN = "ArmDriver compiled", "ArmDriver reference", "canopen PDO API"
RATIOS = ((CANOPEN, COMPILED), (CANOPEN, REFERENCE), (REFERENCE, COMPILED))
"""the ratios printed, slower / faster at p50"""


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-pin", action="store_true", help="do not pin the process to one CPU")
    args = ap.parse_args()
    if not args.no_pin:
        cpu = max(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpu})
    print(f"master-side CPU per cycle, 7 joints + F/T, {args.cycles} cycles x {args.repeats} repeats, "
          f"{'unpinned' if args.no_pin else 'pinned to one CPU'}")
    for path, (ours, theirs) in PATHS.items():
        print(f" {path}:")
        runs = {COMPILED: lambda n: ours(n, True), REFERENCE: lambda n: ours(n, False), CANOPEN: theirs}
        rows: dict[str, list] = {name: [] for name in runs}
        for r in range(args.repeats):
            for name, fn in runs.items():
                v = fn(args.cycles) / 1000
                rows[name].append((np.percentile(v, 50), np.percentile(v, 99), v.max()))
                print(f"  repeat {r + 1}: {name:20s} p50 {rows[name][-1][0]:7.1f} us   "
                      f"p99 {rows[name][-1][1]:7.1f} us   max {rows[name][-1][2]:8.1f} us")
        for name, v in rows.items():
            p50, p99, mx = np.median(np.array(v), axis=0)
            print(f"  median {name:20s} p50 {p50:7.1f} us   p99 {p99:7.1f} us   max {mx:8.1f} us")
        for slow, fast in RATIOS:
            ratios = [s[0] / f[0] for s, f in zip(rows[slow], rows[fast])]
            print(f"  ratio {slow} / {fast} at p50, per repeat: {', '.join(f'{x:.2f}x' for x in ratios)}; "
                  f"median {np.median(ratios):.2f}x, spread {min(ratios):.2f}-{max(ratios):.2f}x "
                  f"({100 * (max(ratios) - min(ratios)) / np.median(ratios):.0f}% of the median)")
        p99 = [np.median([x[1] for x in rows[CANOPEN]]) / np.median([x[1] for x in rows[name]])
               for name in (COMPILED, REFERENCE)]
        print(f"  ratio canopen PDO API at p99 (medians): / compiled {p99[0]:.2f}x, / reference {p99[1]:.2f}x")


if __name__ == "__main__":
    main()
