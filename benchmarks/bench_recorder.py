"""Cost of writing the run log, as the lock-step loop sees it.

* recorder child: N cycle records (every topic, with the controller's internals) fed
  through ``logformat.recorder.Recorder`` with ``blocking=True`` (lock-step); the child's
  throughput in us per cycle = wall time from the first record to the finished file / N.
  The pipe holds ~1 MiB, far less than N records, so the time is the child's, not the
  parent's. The parent's own cost per ``record()`` call is printed beside it.
  The child's CPU time per cycle is printed too: on a loaded machine (another process
  at real-time priority) the wall time is mostly waiting for a CPU, the CPU time is not.
* truth writer: ``logformat.truth.TruthWriter``: the sim's own CPU per ``write`` call (it
  runs in the loop's thread in lock-step; it packs a record, its child encodes and writes)
  and the child's throughput (wall time from the first record to the finished file / N).

Values are random full-precision floats (the longest JSON numbers, as in a real run).
Median of ``--runs`` runs, for a planar (3 joints) and an LWA3 (7 joints) sized record.
Prints figures, asserts nothing.

    .venv/bin/python benchmarks/bench_recorder.py [--cycles 20000] [--runs 3]
"""
from __future__ import annotations

import argparse
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from controller.api import Command, EePose, Internals, JointState, LoopTiming, Wrench  # noqa: E402
from controller.log_records import cycle_record, internals_record  # noqa: E402
from logformat.recorder import Recorder  # noqa: E402
from logformat.truth import TruthWriter  # noqa: E402


class _State:
    def __init__(self, q, dq, tau):
        self.q, self.dq, self.tau = q, dq, tau


def _cycles(n: int, count: int, seed: int = 1):
    """``count`` cycles' worth of record() arguments with random values (a few distinct
    ones reused, so that making them does not count)."""
    rng = np.random.default_rng(seed)

    def v(k):
        return rng.standard_normal(k)

    out = []
    for i in range(min(count, 64)):
        out.append((_State(v(n), v(n), v(n)), Wrench(v(3), v(3)), Command(v(n), v(n), v(n)),
                    Internals(JointState(v(n), v(n)), EePose(v(3), v(3), v(3)), EePose(v(3), v(3), v(3)), v(n), 0),
                    LoopTiming(int(rng.integers(0, 50_000)), int(rng.integers(0, 200_000)),
                               int(rng.integers(0, 900_000)), bool(i % 7 == 0), 0, 0)))
    return out


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def child_us_per_cycle(n: int, cycles: int, tmp: Path) -> tuple[float, float, float]:
    """(child wall us per cycle, child CPU us per cycle, parent us per record() call)"""
    cpu0 = _children_cpu_s()
    args = _cycles(n, cycles)
    rec = Recorder(tmp / f"bench_{n}.mcap", n, {"bench": "1"}, blocking=True)
    st, wr, cmd, it, tm = args[0]
    rec.record(0, 0, cycle_record(st, wr, cmd, tm), internals_record(it))
    time.sleep(0.5)  # the child is up, imported and has written its header: not counted
    parent = 0.0
    t0 = time.perf_counter()
    period = 1_000_000
    for c in range(1, cycles + 1):
        st, wr, cmd, it, tm = args[c % len(args)]
        p0 = time.perf_counter()
        rec.record(c, c * period, cycle_record(st, wr, cmd, tm), internals_record(it))
        parent += time.perf_counter() - p0
    ok = rec.close()
    t1 = time.perf_counter()
    if not ok:
        raise SystemExit("the recorder child failed")
    # the child's CPU time includes its start (well under 1 us per cycle at 20000 cycles)
    return (t1 - t0) / cycles * 1e6, (_children_cpu_s() - cpu0) / cycles * 1e6, parent / cycles * 1e6


def truth_us_per_call(n: int, cycles: int, tmp: Path) -> tuple[float, float]:
    """(the child's throughput: wall us per record to the finished file, the caller's CPU us
    per write call)"""
    rng = np.random.default_rng(2)
    vals = [(rng.standard_normal(3), rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(n))
            for _ in range(64)]
    tw = TruthWriter(tmp / f"truth_{n}.mcap", {"bench": "1"})
    t0, u0 = time.perf_counter(), time.process_time()
    for c in range(cycles):
        f, fr, q, dq = vals[c % 64]
        tw.write(c, c * 1_000_000, f, fr, q, dq)
    u1 = time.process_time()
    tw.close()
    t1 = time.perf_counter()
    return (t1 - t0) / cycles * 1e6, (u1 - u0) / cycles * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=20000)
    ap.add_argument("--runs", type=int, default=3)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for name, n in (("planar", 3), ("lwa3", 7)):
            ch, cpu, pa, tr, trc = [], [], [], [], []
            for _ in range(a.runs):
                c, u, p = child_us_per_cycle(n, a.cycles, tmp)
                ch.append(c)
                cpu.append(u)
                pa.append(p)
                t, u = truth_us_per_call(n, a.cycles, tmp)
                tr.append(t)
                trc.append(u)
            print(f"{name:6s} ({n} joints): recorder child {statistics.median(ch):6.1f} us/cycle "
                  f"(runs {', '.join(f'{x:.1f}' for x in ch)}; CPU {statistics.median(cpu):.1f}), parent record() {statistics.median(pa):5.1f} us, "
                  f"truth writer: child {statistics.median(tr):5.1f} us/record, write() CPU {statistics.median(trc):.1f} us")


if __name__ == "__main__":
    main()
