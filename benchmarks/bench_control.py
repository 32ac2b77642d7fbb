"""Control-law compute time per cycle: nominal step (18) + impedance law + NRIC (24) +
a saturation clip (the safety chain's arithmetic), p50/p99 over N cycles, per robot.

Each cycle is followed by the same cycle on the reference path (``NominalModel(compiled=
False)``: Pinocchio's passes called from Python and the controller's Python step, fed the
same measurement), and by one of a baseline: a fixed chain of small numpy matrix products
calibrated to the compiled path's median, so all three see the same machine noise. Its p99
is what this machine's tail alone does to a workload of that size; the ratio of ours to it
is the part of our tail that is ours.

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

from controller.nric import ImpedanceController, Measured  # noqa: E402
from controller.nominal_model import NominalModel  # noqa: E402
from scenario import load_scenario  # noqa: E402


def _baseline(reps: int, A: np.ndarray, x: np.ndarray) -> None:
    for _ in range(reps):
        x = A @ x


def bench(scenario: str, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, int]:
    """(ours [us], the reference path [us], baseline [us], baseline matrix products per
    call, dof), interleaved."""
    s = load_scenario(scenario)
    arm = [d.gear_ratio ** 2 * d.rotor_inertia for d in s.plant.drives]
    ctls = [ImpedanceController.from_config(s.controller, NominalModel(
        s.robot.urdf_path, s.robot.task_dim, gravity=s.robot.gravity, armature=arm, compiled=c)) for c in (True, False)]
    assert ctls[0].model.compiled, ctls[0].model.chain_refused
    period = s.run.period_ns * 1e-9
    limit = np.array([d.rated_torque for d in s.plant.drives])
    q0 = np.array(s.robot.home)
    rng = np.random.default_rng(0)
    A, x = np.eye(q0.size) * 0.999, np.ones(q0.size)
    ours, ref, base = np.empty(n), np.empty(n), np.empty(n)
    clock = time.perf_counter_ns

    def measurement() -> Measured:
        return Measured(q0 + 1e-3 * rng.standard_normal(q0.size), 1e-2 * rng.standard_normal(q0.size),
                        np.array([1.0, -2.0, 0.5]))

    def cycle(meas: Measured, ctl: ImpedanceController = ctls[0]) -> int:
        t0 = clock()
        cmd, _ = ctl.compute(meas, period)
        tau = np.clip(cmd.tau, -limit, limit)
        ok = bool(np.all(np.isfinite(tau)))
        ctl.commit(tau)
        dt = clock() - t0
        assert ok
        return dt

    def base_call(reps: int) -> int:
        t0 = clock()
        _baseline(reps, A, x)
        return clock() - t0

    gc.disable()
    try:
        warm = []
        for _ in range(500):
            meas = measurement()
            warm.append(cycle(meas))
            cycle(meas, ctls[1])
        per = np.median([base_call(100) for _ in range(200)]) / 100
        reps = max(1, round(np.median(warm) / per))
        for k in range(n):
            meas = measurement()
            ours[k] = cycle(meas)
            ref[k] = cycle(meas, ctls[1])
            base[k] = base_call(reps)
    finally:
        gc.enable()
    return ours / 1000, ref / 1000, base / 1000, reps, q0.size


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=20000)
    args = ap.parse_args()
    print(f"control-law compute per cycle (NRIC on), {args.cycles} cycles, each followed by the reference "
          "path's and a baseline call")
    for scen in ("planar-friction", "lwa3-sinusoid"):
        v, r, b, reps, dof = bench(scen, args.cycles)
        p = lambda a, q: np.percentile(a, q)  # noqa: E731
        print(f"  {scen:16s} p50 {p(v, 50):7.1f} us   p99 {p(v, 99):7.1f} us   max {v.max():8.1f} us")
        print(f"  {'reference path':16s} p50 {p(r, 50):7.1f} us   p99 {p(r, 99):7.1f} us   max {r.max():8.1f} us"
              f"   (compiled: 1/{p(r, 50) / p(v, 50):.2f} of it at p50)")
        print(f"  {'baseline':16s} p50 {p(b, 50):7.1f} us   p99 {p(b, 99):7.1f} us   max {b.max():8.1f} us"
              f"   ({reps} products of {dof}x{dof} matrices)")
        print(f"  {'ours / baseline':16s} p50 {p(v, 50) / p(b, 50):7.2f}x     p99 {p(v, 99) / p(b, 99):7.2f}x")


if __name__ == "__main__":
    main()
