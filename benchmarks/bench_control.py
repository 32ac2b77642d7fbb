"""Control-law compute time per cycle: nominal step (18) + impedance law + NRIC (24) +
a saturation clip (the safety chain's arithmetic), p50/p99 over N cycles, per robot.

    .venv/bin/python benchmarks/bench_control.py [--cycles N]
"""
from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.law import ImpedanceController, Measured  # noqa: E402
from controller.model import NominalModel  # noqa: E402
from hil.config import load_scenario  # noqa: E402


def bench(scenario: str, n: int) -> np.ndarray:
    s = load_scenario(scenario)
    arm = [d.gear_ratio ** 2 * d.rotor_inertia for d in s.plant.drives]
    model = NominalModel(s.robot.urdf_path, s.robot.task_dim, gravity=s.robot.gravity, armature=arm)
    ctl = ImpedanceController.from_config(s.controller, model)
    period = s.run.period_ns * 1e-9
    limit = np.array([d.rated_torque for d in s.plant.drives])
    q0 = np.array(s.robot.home)
    rng = np.random.default_rng(0)
    out = np.empty(n)
    gc.disable()
    try:
        for k in range(n):
            meas = Measured(q0 + 1e-3 * rng.standard_normal(q0.size), 1e-2 * rng.standard_normal(q0.size),
                            np.array([1.0, -2.0, 0.5]))
            t0 = time.perf_counter_ns()
            cmd, _ = ctl.compute(meas, period)
            tau = np.clip(cmd.tau, -limit, limit)
            ok = bool(np.all(np.isfinite(tau)))
            ctl.commit(tau)
            out[k] = time.perf_counter_ns() - t0
            assert ok
    finally:
        gc.enable()
    return out / 1000


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=5000)
    args = ap.parse_args()
    print(f"control-law compute per cycle (NRIC on), {args.cycles} cycles")
    for scen in ("planar-friction", "lwa3-sinusoid"):
        v = bench(scen, args.cycles)
        print(f"  {scen:16s} p50 {np.percentile(v, 50):7.1f} us   p99 {np.percentile(v, 99):7.1f} us   "
              f"max {v.max():8.1f} us")


if __name__ == "__main__":
    main()
