"""Whole-stack lock-step speed against the plant alone, measured in the same run.

    .venv/bin/python benchmarks/bench_lockstep.py [--scenario S ...] [--duration S] [--repeats N] [--budget]

For each scenario and repeat: (1) the plant alone, ``SimArm.advance`` one period at a time
with constant torques, for the scenario's simulated time; (2) the whole stack as ``hil run
--lockstep`` on the in-process bus runs it (the sim target driven in the daemon's thread,
every frame through the codec and a python-can bus, the recorder child writing the MCAP,
the truth writer), wall time from the first cycle to the last (start-up excluded) and from
the call to the finished log (included: bring-up, the recorder's start and close, the
merge of the truth file, not the post-run summary). Prints the real-time factors
(simulated / wall time), medians over the repeats, and the ratio of the whole stack to
the plant alone. ``--budget`` adds one more run that charges each step its own time
(exclusive of the steps it calls), per cycle, in microseconds.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from scenario import controller_view, flatten, load_scenario  # noqa: E402


def plant_alone(scen, n_cycles: int) -> float:
    """Wall time [s] of ``n_cycles`` periods of the plant (drive train, friction, world)."""
    from sim_target.arm import SimArm
    arm = SimArm(scen, lockstep=True)
    for io in arm.joint_io:
        io.brake_released = True
        io.tau_command = 0.1
    t0 = time.perf_counter()
    for _ in range(n_cycles):
        arm.advance(arm.period_ns)
    return time.perf_counter() - t0


def whole_stack(scen, tmp: Path) -> tuple[float, float, int]:
    """(wall time of the cycles [s], wall time from the call to the finished log [s], cycles)."""
    from controller.daemon import StopFlag
    from controller.launch import run
    from logformat.recorder import Recorder
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    from logformat.truth import TruthWriter
    t_call = time.perf_counter()
    view = controller_view(scen)
    arm = SimArm(scen, lockstep=True)
    arm.truth = TruthWriter(tmp / "truth.mcap", flatten(scen), n_joints=scen.robot.dof)
    bus = InlineSimBus(arm)
    urdf = Path(view.robot.urdf_path)
    rec = Recorder(tmp / "ctl.mcap", view.robot.dof, flatten(view), {urdf.name: urdf.read_bytes()}, blocking=True)
    marks: dict[str, float] = {}

    def progress(k: int, _missed: int) -> None:
        if k == 0:
            marks["first"] = time.perf_counter()
        marks["last"] = time.perf_counter()
    res = run(view, bus, rec, lockstep=True, nric=True, duration_s=scen.run.duration_s, stop=StopFlag(),
              log=lambda *a: None, progress=progress)
    bus.shutdown()
    rec.close()
    arm.truth.close()
    t_end = time.perf_counter()
    if res.exit_code:
        raise SystemExit(f"bench_lockstep: {scen.name}: the run failed: {res.reason}")
    # the cycles' wall time: from the first cycle's end to the last's, plus one cycle
    per_cycle = (marks["last"] - marks["first"]) / max(1, res.cycles - 1)
    return marks["last"] - marks["first"] + per_cycle, t_end - t_call, res.cycles


class Budget:
    """Charges wrapped functions their exclusive wall time (own minus wrapped callees)."""

    def __init__(self):
        self.own = defaultdict(int)
        self.calls = defaultdict(int)
        self._stack: list[list] = []

    def wrap(self, owner, name: str, label: str) -> None:
        fn = getattr(owner, name)
        budget = self

        def wrapped(*a, **kw):
            frame = [0]
            budget._stack.append(frame)
            t0 = time.perf_counter_ns()
            try:
                return fn(*a, **kw)
            finally:
                dt = time.perf_counter_ns() - t0
                budget._stack.pop()
                budget.own[label] += dt - frame[0]
                budget.calls[label] += 1
                if budget._stack:
                    budget._stack[-1][0] += dt
        setattr(owner, name, wrapped)


def budget_run(scen, tmp: Path) -> tuple[dict, int, float]:
    import controller.daemon as d
    import drivers.master.cyclic as cyclic_mod
    import sim_target.arm as arm_mod
    import sim_target.inline as inline_mod
    import logformat.truth as truth_mod
    import logformat.recorder as rec_mod
    b = Budget()
    b.wrap(d.ControlLoop, "_cycles", "loop (the rest)")
    b.wrap(cyclic_mod.CyclicExchange, "sync", "master: SYNC, drain")
    b.wrap(cyclic_mod.CyclicExchange, "collect", "master: collect, decode TPDOs")
    b.wrap(cyclic_mod.CyclicExchange, "send_torques", "master: encode, send RPDOs")
    b.wrap(d.ControlLoop, "update", "controller: tare, law, safety")
    b.wrap(rec_mod.Recorder, "record", "recorder hand-off (pipe)")
    b.wrap(arm_mod.SimArm, "handle", "sim: nodes' frame handling")
    b.wrap(arm_mod.SimArm, "advance", "sim: plant (drive train, friction, ABA)")
    b.wrap(truth_mod.TruthWriter, "write", "sim: truth writer")
    b.wrap(inline_mod.InlineSimBus, "send", "bus: frames both ways")
    wall, _, cycles = whole_stack(scen, tmp)
    return {k: v / cycles / 1000 for k, v in b.own.items()}, cycles, wall / cycles * 1e6


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    ap.add_argument("--scenario", action="append", help="default: planar-friction and lwa3-sinusoid")
    ap.add_argument("--duration", type=float, default=10.0, help="simulated seconds per run (default 10)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--budget", action="store_true", help="also the per-step budget (one extra run, slower)")
    args = ap.parse_args()
    import dataclasses
    t0 = time.perf_counter()
    plant_alone(load_scenario("planar-friction"), 2)  # the compiled kernels: compiled or loaded from the cache
    print(f"compiled plant kernels ready in {time.perf_counter() - t0:.2f} s (once per process; not in the figures)")
    for name in args.scenario or ["planar-friction", "lwa3-sinusoid"]:
        scen = load_scenario(name)
        scen = dataclasses.replace(scen, run=dataclasses.replace(scen.run, duration_s=args.duration))
        n = round(args.duration * 1e9 / scen.run.period_ns)
        rows = []
        for _ in range(args.repeats):  # interleaved: plant, stack, plant, stack ...
            p = plant_alone(scen, n)
            with tempfile.TemporaryDirectory() as td:
                w, w_all, cycles = whole_stack(scen, Path(td))
            rows.append((args.duration / p, args.duration / w, args.duration / w_all))
        plant_f, stack_f, all_f = (statistics.median(c) for c in zip(*rows))
        ratio = statistics.median(s / p for p, s, _ in rows)
        print(f"{name} ({scen.robot.model}, {1e9 / scen.run.period_ns:.0f} Hz, {args.duration:g} s simulated, "
              f"median of {args.repeats}):")
        print(f"  plant alone          {plant_f:6.2f}x real time  (runs: {', '.join(f'{r[0]:.2f}' for r in rows)})")
        print(f"  whole stack, cycles  {stack_f:6.2f}x real time  (runs: {', '.join(f'{r[1]:.2f}' for r in rows)}); "
              f"{ratio:.2f} of the plant alone")
        print(f"  whole stack, all     {all_f:6.2f}x real time  (start-up and log finish included)")
        if args.budget:
            with tempfile.TemporaryDirectory() as td:
                own, cycles, us = budget_run(scen, Path(td))
            print(f"  per-cycle budget ({cycles} cycles, {us:.0f} us per cycle with the timers' own cost; exclusive):")
            for k, v in sorted(own.items(), key=lambda kv: -kv[1]):
                print(f"    {k:42s} {v:7.1f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
