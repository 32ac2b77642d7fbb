"""Start-up to the first SYNC of ``hil run``, as a user starts it: a fresh process each time.

For each run: the monotonic clock just before the process is spawned, and the loop's time 0
on the same clock, which the log's ``clock`` metadata holds (``t0_monotonic_ns``: taken when
the loop's clock is made, right before its first SYNC). Start-up is the difference: the
imports, the scenario, the compiled kernels' loads from the cache, the plant and the
controller built and warmed, the nodes brought up. Figures: the median and the spread over
``--runs``; the whole command's wall time beside it. Run after ``scripts/setup.sh`` (the
kernels are compiled and cached there, as on a user's machine after set-up).

    .venv/bin/python benchmarks/bench_startup.py [--scenario lwa3-sinusoid] [--runs 5] [--mode lockstep|realtime]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from logformat.reader import read_log  # noqa: E402
from logformat.runinfo import RunInfo  # noqa: E402


def one(scenario: str, mode: str, out: Path) -> tuple[float, float]:
    """(start-up to the first SYNC [s], the command's wall time [s])."""
    cmd = [sys.executable, "-m", "hil", "run", scenario, f"--{mode}", "--duration", "0.1", "--out", str(out), "--force"]
    t_spawn = time.monotonic_ns()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    wall = (time.monotonic_ns() - t_spawn) * 1e-9
    if res.returncode != 0:
        raise SystemExit(f"bench_startup: {' '.join(cmd)} exited {res.returncode}:\n{res.stderr[-2000:]}")
    t0 = RunInfo.from_metadata(read_log(out).metadata).t0_monotonic_ns
    if not t0:
        raise SystemExit(f"bench_startup: {out} has no clock metadata (t0_monotonic_ns)")
    return (t0 - t_spawn) * 1e-9, wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="lwa3-sinusoid")
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--mode", choices=("lockstep", "realtime"), default="lockstep")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for k in range(a.runs):
            rows.append(one(a.scenario, a.mode, Path(d) / f"run{k}.mcap"))
    s, w = np.array(rows).T
    print(f"hil run {a.scenario} --{a.mode} --duration 0.1, {a.runs} fresh processes:")
    print(f"  start-up to the first SYNC  median {np.median(s):.2f} s  (runs: {', '.join(f'{x:.2f}' for x in s)})")
    print(f"  the whole command           median {np.median(w):.2f} s")


if __name__ == "__main__":
    main()
