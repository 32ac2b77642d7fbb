"""One joint node's share of a lock-step cycle, sans I/O: an RPDO1, a SYNC (apply, sample,
TPDO1) and a tick, as the sim target runs them, with TPDO2 as our master configures it
(transmission type 0). Best of 5 x 200,000 cycles.

Then the whole arm's SYNC answer (``SimArm.handle``: every node samples the plant and
encodes its TPDOs; no bus) and the latching of one cycle's RPDOs as our master sends them
(``SimArm.handle`` per RPDO, back to back), the nodes brought up by our master as in a run: back to back
(hot caches), and with one period of ``--gap-ms`` asleep before each SYNC, as in real time,
where the CPU halts and other work runs between SYNCs. The second is what a real-time sim
target pays (its ``answer_nodes`` step); the ratio says how much of it is cold caches and
wake-up rather than the nodes' own work. Both for the compiled SYNC answer (one kernel
call for all nodes, ``SimArm(compiled=True)``) and the pure-Python reference path
(``compiled=False``), in the same run, and the ratio of the two.

    .venv/bin/python benchmarks/bench_slave_node.py [--scenario lwa3-sinusoid] [--gap-ms 3] [--syncs 2000]
"""
from __future__ import annotations

import argparse
import struct
import sys
import time
import timeit
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from drivers.protocol.od import JointParams
from sim_target.devices import JointIO, JointNode


def arm_answer(scenario: str, gap_ms: float, syncs: int, compiled: bool) -> tuple[np.ndarray, np.ndarray]:
    """SimArm.handle(SYNC) [us] over ``syncs``, hot and with ``gap_ms`` asleep before each
    (printed as p50/p99); returns the two samples."""
    from drivers.bus import open_bus
    from drivers.master.driver import ArmDriver
    from drivers.protocol.constants import COB_SYNC
    from scenario import load_scenario
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner
    scen = load_scenario(scenario, ())
    arm = SimArm(scen, lockstep=True, compiled=compiled)
    sim_bus, bus = open_bus("virtual:bench-node"), open_bus("virtual:bench-node")
    runner = SimRunner(sim_bus, arm).start()
    drv = ArmDriver(bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns, lockstep=True)
    rpdos = []
    try:
        drv.bring_up()  # the PDO mapping and transmission types our master sets
        for _ in range(5):
            drv.sync(); drv.collect(); drv.send_torques(np.full(len(drv.joint_ids), 0.5))  # noqa: E702
        send = bus.send
        bus.send = lambda m, timeout=None: (rpdos.append((m.arbitration_id, bytes(m.data))), send(m, timeout))
        drv.send_torques(np.full(len(drv.joint_ids), 0.5))  # one cycle's RPDOs, as the master sends them
        bus.send = send
    finally:
        runner.stop()
        bus.shutdown()
        sim_bus.shutdown()
    counter = [0]

    def dispatch() -> int:
        """The cycle's RPDOs handed to the arm (latched for the next SYNC), then that SYNC."""
        now = time.monotonic_ns()
        t0 = time.perf_counter_ns()
        for cob, data in rpdos:
            arm.handle(cob, data, now)
        dt = time.perf_counter_ns() - t0
        answer()
        return dt

    def answer() -> int:
        counter[0] = counter[0] % 240 + 1
        t0 = time.perf_counter_ns()
        arm.handle(COB_SYNC, bytes([counter[0]]), time.monotonic_ns())
        dt = time.perf_counter_ns() - t0
        arm.advance_pending, arm._sync_state = False, None  # no plant step: the nodes alone
        return dt
    for _ in range(200):
        answer()  # warm-up
    hot = np.array([answer() for _ in range(syncs)]) / 1e3
    rx = np.array([dispatch() for _ in range(syncs)]) / 1e3
    cold = []
    for _ in range(syncs):
        time.sleep(gap_ms * 1e-3)
        cold.append(answer())
    cold = np.array(cold) / 1e3
    n = len(arm.nodes)
    path = "compiled" if compiled else "reference"
    if compiled and arm.group.kernel_calls < 2 * syncs:
        raise SystemExit(f"{scenario}: the compiled path answered only {arm.group.kernel_calls} of the SYNCs")
    for name, a in (("back to back", hot), (f"{gap_ms:g} ms asleep before each", cold)):
        print(f"{scenario} [{path}]: SYNC answer of {n} nodes, {name}: p50 {np.median(a):.1f} us "
              f"({np.median(a) / n:.1f} us per node), p99 {np.percentile(a, 99):.1f} us")
    print(f"{scenario} [{path}]: ratio asleep / back to back (p50): {np.median(cold) / np.median(hot):.2f}x")
    print(f"{scenario} [{path}]: the {len(rpdos)} RPDOs of a cycle latched, back to back: p50 {np.median(rx):.1f} us "
          f"({np.median(rx) / max(len(rpdos), 1):.1f} us per RPDO), p99 {np.percentile(rx, 99):.1f} us")
    return hot, cold


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenario", default="lwa3-sinusoid")
    ap.add_argument("--gap-ms", type=float, default=3.0, help="asleep before each SYNC [ms] (default 3: 333 Hz)")
    ap.add_argument("--syncs", type=int, default=2000)
    a = ap.parse_args()
    if a.gap_ms < 0 or a.syncs < 1:
        ap.error("--gap-ms >= 0 and --syncs >= 1 expected")
    j = JointNode(3, JointParams(), JointIO(), period_ns=1_000_000, compiled=False)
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
    print(f"RPDO1 + SYNC + tick, one joint node (reference path): {best * 1e6:.2f} us per cycle")
    runs = {compiled: arm_answer(a.scenario, a.gap_ms, a.syncs, compiled) for compiled in (True, False)}
    for k, name in enumerate(("back to back", f"{a.gap_ms:g} ms asleep before each")):
        ratio = np.median(runs[True][k]) / np.median(runs[False][k])
        print(f"{a.scenario}: compiled / reference (p50), {name}: {ratio:.3f} (1/{1 / ratio:.1f})")


if __name__ == "__main__":
    main()
