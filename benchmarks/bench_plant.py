"""Real-time factor of the plant alone in lock-step, full drive train and friction:
simulated seconds per wall second, p50 over 10 runs of 2 simulated seconds each.

The plant is stepped one control period at a time exactly as in lock-step (SimArm.advance:
external force evaluated, drive train, LuGre friction, the scenario's substep), with drives
enabled and a gravity-hold plus sinusoid torque command.

    .venv/bin/python benchmarks/bench_plant.py [--runs 10] [--seconds 2]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from scenario import load_scenario  # noqa: E402
from sim_target.arm import SimArm  # noqa: E402


def rtf(scenario: str, seconds: float) -> float:
    arm = SimArm(load_scenario(scenario))
    for io in arm.joint_io:
        io.brake_released = True
    n = round(seconds * 1e9 / arm.period_ns)
    g = arm.plant.gravity_torque()
    t0 = time.perf_counter()
    for k in range(n):
        for i, io in enumerate(arm.joint_io):
            io.tau_command = g[i] + 2.0 * np.sin(0.01 * k + i)
        arm.advance(arm.period_ns)
    return n * arm.period_ns * 1e-9 / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--seconds", type=float, default=2.0)
    a = ap.parse_args()
    print(f"plant real-time factor (lock-step, drive train + LuGre, the scenario substep), p50 of {a.runs} runs")
    for scen in ("lwa3-sinusoid", "planar-friction"):
        v = [rtf(scen, a.seconds) for _ in range(a.runs)]
        print(f"  {scen:16s} p50 {np.median(v):5.2f}x   min {min(v):5.2f}x   max {max(v):5.2f}x")


if __name__ == "__main__":
    main()
