"""A sweep on a process pool against the same runs one after another, and Ray's overhead
per point against the local engine's, all in one run.

    .venv/bin/python benchmarks/bench_sweep.py [--points 16] [--duration 5] [--jobs 2] [--no-ray]

The points: planar-friction, ``--duration`` s each, seeds 0..points-1 (the sensor noise
differs, the work does not). Three ways, in this order, each into its own temporary
directory, logs deleted as the sweep's ``--no-logs`` does:

1. serial: ``hil.sweep.run_point`` for every point in this process, one after another (the
   same code a worker runs: ``hil run``'s lock-step run, then the analysis of the row);
2. local: the local engine with ``--jobs`` processes (a process forked per point);
3. ray: a local Ray cluster with ``--jobs`` CPUs started here (its start timed apart), one
   task per point.

Prints the wall time of each, the ratio local / serial (the target on the 2-core machine:
<= 0.6 with --jobs 2), and per engine the overhead per point: wall x jobs / points minus
the mean time the workers spent in their points (start of a process or task, passing the
row and files, the driver's writing), i.e. the share of a CPU slot not spent running.
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from hil.sweep import LocalEngine, RayEngine, load_sweep, run_point  # noqa: E402


def engine_run(eng, tasks, d: Path) -> tuple[float, list[dict]]:
    runs = d / "runs"
    runs.mkdir(parents=True)
    t0 = time.perf_counter()
    parts = [part for _, part in eng.run(tasks, runs, keep_log=False)]
    return time.perf_counter() - t0, parts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=16)
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds per point")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-ray", action="store_true", help="skip the Ray engine")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-sweep-") as tmp:
        tmp = Path(tmp)
        f = tmp / "sweep.yaml"
        f.write_text(f"scenario: planar-friction\nduration_s: {a.duration}\nseeds: {list(range(a.points))}\n")
        tasks = [p.task() for p in load_sweep(f).points]
        print(f"{a.points} points of planar-friction, {a.duration:g} s simulated each, {os.cpu_count()} CPUs, "
              f"--jobs {a.jobs}", flush=True)

        serial_dir = tmp / "serial"
        serial_dir.mkdir()
        t0 = time.perf_counter()
        walls = []
        for t in tasks:
            part = run_point(t, serial_dir)
            assert part["status"] == "ok", part
            walls.append(part["wall_s"])
            for p in serial_dir.iterdir():
                p.unlink()
        serial = time.perf_counter() - t0
        print(f"serial: {serial:7.1f} s wall, {serial / a.points:.2f} s per point "
              f"(in the point {statistics.mean(walls):.2f} s)", flush=True)

        results = {}
        local, parts = engine_run(LocalEngine(a.jobs), tasks, tmp / "local")
        assert all(p["status"] == "ok" for p in parts), parts
        results["local"] = (local, parts, 0.0)
        if not a.no_ray:
            t0 = time.perf_counter()
            eng = RayEngine(None, a.jobs)
            start = time.perf_counter() - t0
            wall, parts = engine_run(eng, tasks, tmp / "ray")
            assert all(p["status"] == "ok" for p in parts), parts
            results["ray"] = (wall, parts, start)
        print(f"local: {local:7.1f} s wall with {a.jobs} processes: {local / serial:.2f}x the serial time "
              f"(target <= 0.6)", flush=True)
        for name, (wall, parts, start) in results.items():
            inside = statistics.mean(p["wall_s"] for p in parts)
            over = wall * a.jobs / a.points - inside
            extra = f", cluster start {start:.1f} s not included" if start else ""
            print(f"{name}: {wall:7.1f} s wall, {inside:.2f} s in each point, overhead {over:+.2f} s "
                  f"per point and CPU slot{extra}", flush=True)
        if "ray" in results:
            o = {n: results[n][0] * a.jobs / a.points - statistics.mean(p["wall_s"] for p in results[n][1])
                 for n in results}
            print(f"ray - local: {o['ray'] - o['local']:+.2f} s per point", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
