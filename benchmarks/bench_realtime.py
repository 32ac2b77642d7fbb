"""Real time over udp_multicast, two processes, with the machine's stalls told apart.

    .venv/bin/python benchmarks/bench_realtime.py [--scenario lwa3-sinusoid] [--duration 300]
        [--runs 3] [--probe-threshold-us 1000] [--probe-work-us 0] [--out-dir DIR]

Each run is ``tests/netns_orchestrate.py`` in a private network namespace (``unshare -n``;
never multicast in the host's): the sim target and the controller daemon as separate
processes in real time, and beside them one stall probe per CPU (``realtime.stallprobe``,
SCHED_FIFO 90, above everything of the stack) recording every wake-up later than
``--probe-threshold-us``. A stall such a probe sees is the machine's (the hypervisor, the
kernel), not the stack's.

Per run, from the daemon's own log (``/loop/timing``, one record per cycle):
- completed or the fault; cycles; SYNC to the last TPDO (rx) p50/p99/p99.9 and as a share of
  the period; wake lateness p99;
- stale TPDO uses per 10,000 cycles (a node's TPDO missed the receive deadline and its last
  value was used: the daemon's count), and stale *cycles* (cycles with at least one);
- a fault: the longest stall the probes saw in the 300 ms before it (0: none over the threshold);
- of the stale cycles and the missed deadlines, how many a probe-seen stall explains: a stall
  on any CPU overlapping the cycle's window, from one period before its deadline to the end
  of its receive deadline (the sim's integration and the SYNC's delivery both fall in it);
  the rest are the stack's own, reported per 10,000 cycles; beside it the chance level, the
  share of all cycles whose window a stall overlaps;
- frames lost where the stack cannot see it: the sim's failed sends, the kernel's UDP drop
  counters in the namespace and its softnet drops and receive-budget squeezes (machine-wide).
- the sim's own record (``sim_target --trace``, ``SyncTrace``): each cycle's SYNC delivery (the
  daemon's wake to its arrival at the sim) and the sim's answer, with the part of it the
  sim's thread did not run (its CPU time leaves out what the host reports as stolen),
  over all cycles and over the stack's own stale cycles; the sim's loop pauses over 10 ms,
  the longest part of one that no probe-seen stall covers and the share of them the sim
  ran; the CPUs' steal time over the run (/proc/stat); at a fault, the 100 ms before it: the
  daemon's SYNCs, the sim's arrivals, its longest gap and its pauses.
With ``--probe-work-us``, the probes' slow-CPU gauge (``realtime.stallprobe --work-us``): of the
stack's own stale cycles, how many a slow piece of the probes' work overlaps, beside the chance
level, and at a fault the slow work in the 100 ms before it.
With ``--out-dir`` the logs, the sim's traces (``runK.simtrace.npz``) and what the orchestrator
said (``runK.json``, the probes' stalls among it) are kept.
At the end the medians over the runs. Take it on an idle machine; the figures say what the
run saw, nothing is assumed.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def cycle_records(path: Path) -> tuple[np.ndarray, dict]:
    """(per cycle [deadline time on CLOCK_MONOTONIC ns, rx_ns, stale_nodes, wake_late_ns,
    deadline_missed], the log's clock metadata) of a real-time run's log."""
    from mcap.reader import make_reader

    import logformat as lf
    rows = []
    with path.open("rb") as fh:
        reader = make_reader(fh)
        clock = {m.name: dict(m.metadata) for m in reader.iter_metadata()}["clock"]
        t0_mono, t0_epoch = int(clock["t0_monotonic_ns"]), int(clock["t0_epoch_ns"])
        for _, _, m in reader.iter_messages(topics=[lf.LOOP_TIMING.name]):
            d = lf.decode(m.data)
            rows.append((t0_mono + m.log_time - t0_epoch, d["rx_ns"], d["stale_nodes"], d["wake_late_ns"],
                         int(d["deadline_missed"])))
    return np.array(rows, dtype=np.int64).reshape(-1, 5), clock


def explained(t_ns: np.ndarray, stalls: list, before_ns: int, after_ns: int) -> np.ndarray:
    """For each time: does a probe-seen stall [due, due + late] overlap [t - before, t + after]?"""
    if not len(t_ns) or not stalls:
        return np.zeros(len(t_ns), dtype=bool)
    # the stalls merged into disjoint intervals (ends then increase): [lo, hi] overlaps one
    # iff the first interval ending at or after lo starts at or before hi
    merged: list[list[int]] = []
    for a, b in sorted((due, due + late) for _, due, late in stalls):
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    starts, ends = np.array(merged, dtype=np.int64).T
    lo, hi = t_ns - before_ns, t_ns + after_ns
    i = np.searchsorted(ends, lo)
    hit = i < len(ends)
    hit[hit] = starts[i[hit]] <= hi[hit]
    return hit


def _covered(lo: int, hi: int, stalls: list) -> int:
    """How much of [lo, hi] [ns] the probe-seen stalls ([cpu, due, late], any CPU) cover."""
    iv = sorted((max(lo, due), min(hi, due + late)) for _, due, late in stalls if due < hi and due + late > lo)
    total, end = 0, lo
    for a, b in iv:
        a = max(a, end)
        if b > a:
            total, end = total + b - a, b
    return total


def _slow_answers(trace) -> dict | None:
    wall = trace["answered"] - trace["arrived"]
    if not len(wall) or "answer_faults" not in trace:
        return None
    slow = wall > 4 * np.median(wall)
    cpu, faults, pre = trace["answer_cpu"], trace["answer_faults"], trace["answer_preempted"]
    out = {"count": int(slow.sum()), "all_faults_p50": float(np.median(faults)), "all_preempted_p50": float(np.median(pre))}
    if slow.any():
        out.update({"cpu_share_p50": round(float(np.median(cpu[slow] / wall[slow])), 3),
                    "faults_p50": float(np.median(faults[slow])), "faults_max": int(faults[slow].max()),
                    "preempted_p50": float(np.median(pre[slow])), "preempted_max": int(pre[slow].max())})
    return out


def trace_figures(cyc: np.ndarray, trace, period_ns: int, rx_deadline_ns: int, stale_stack: np.ndarray,
                  faulted: bool, stalls: list) -> dict:
    """The daemon's cycles against the sim's own record of them (``SyncTrace``): each cycle's
    SYNC matched to the first arrival at the sim after its deadline (within a period);
    ``delivery`` = that arrival - the daemon's wake (the SYNC goes out right after it),
    ``answer`` = the sim's TPDOs out - the arrival. For the stack's own stale cycles (no
    probe-seen stall) the same, and how many the sim never saw a SYNC for. The sim's loop
    pauses over 10 ms (held up, not waiting). At a fault: the 100 ms before the last logged
    cycle, the daemon's SYNCs and the sim's arrivals in it, and the sim's longest gap."""
    arrived, answered, answer_cpu = trace["arrived"], trace["answered"], trace["answer_cpu"]
    pauses = trace["pauses"]
    sent = cyc[:, 0] + cyc[:, 3]
    i = np.searchsorted(arrived, cyc[:, 0])
    ok = i < len(arrived)
    ok[ok] &= arrived[i[ok]] < cyc[ok, 0] + period_ns
    ok &= cyc[:, 0] >= (arrived[0] if len(arrived) else np.inf)  # the ring's oldest SYNC onwards
    delivery = (arrived[i[ok]] - sent[ok]) / 1e3
    answer = (answered[i[ok]] - arrived[i[ok]]) / 1e3
    q = lambda a: {"p50": round(float(np.percentile(a, 50)), 1), "p99": round(float(np.percentile(a, 99)), 1),  # noqa: E731
                   "max": round(float(a.max()), 1)} if len(a) else None
    st = stale_stack & (cyc[:, 0] >= (arrived[0] if len(arrived) else np.inf))
    st_ok = ok & st
    # the answer's wall time the sim's thread did not run (CPU time excludes what the host
    # reports as stolen, on a guest that accounts it, and time other tasks had the CPU)
    held = lambda j: (answered[j] - arrived[j] - answer_cpu[j]) / 1e3  # noqa: E731
    out = {"cycles_matched": int(ok.sum()), "sync_delivery_us": q(delivery), "answer_us": q(answer),
           "answer_not_running_us": q(held(i[ok])),
           # answers over 4x the median: how much of their wall time the thread ran, and
           # its page faults and involuntary switches in them (against all answers' p50)
           "slow_answers": _slow_answers(trace),
           "stale_stack": {"cycles": int(st.sum()), "sim_saw_no_sync": int((st & ~ok).sum()),
                           "delivery_us": q((arrived[i[st_ok]] - sent[st_ok]) / 1e3),
                           "answer_us": q((answered[i[st_ok]] - arrived[i[st_ok]]) / 1e3),
                           "answer_not_running_us": q(held(i[st_ok]))},
           "sim_loop_pauses": int(trace["pauses_total"]),
           "sim_loop_pause_longest_ms": round(float(pauses[:, 1].max()) / 1e6, 2) if len(pauses) else 0.0}
    # the part of each pause no probe-seen stall (any CPU) covers: the sim held up while a
    # SCHED_FIFO 90 thread ran on every CPU, or busy (a pause ends with the handling of what
    # queued up meanwhile: after a 10 ms stall a few SYNCs' answers and a catch-up, ~1-3 ms)
    uncovered = np.array([n - _covered(p0, p0 + n, stalls) for p0, n, *_ in pauses.tolist()], dtype=np.int64)
    out["sim_loop_pause_uncovered_max_ms"] = round(float(uncovered.max()) / 1e6, 2) if len(uncovered) else 0.0
    out["sim_loop_pauses_uncovered_over_5ms"] = int((uncovered > 5_000_000).sum())
    # of all the pauses' time, the share the sim's thread ran (busy) rather than not (held up)
    out["sim_loop_pauses_cpu_share"] = round(float(pauses[:, 3].sum() / pauses[:, 1].sum()), 3) if len(pauses) else None
    if faulted and len(cyc):
        t_end = int(cyc[-1, 0])
        lo, hi = t_end - 100_000_000, t_end + 2 * period_ns
        win = arrived[(arrived >= lo) & (arrived < hi)]
        gaps = np.diff(np.concatenate(([lo], win, [hi])))
        k = int(np.argmax(gaps))
        over = [p for p in pauses.tolist() if p[0] < hi and p[0] + p[1] > lo]
        out["fault"] = {
            "daemon_syncs_100ms": int(((cyc[:, 0] >= lo) & (cyc[:, 0] <= t_end)).sum()),
            "sim_syncs_100ms": int(len(win)),
            "sim_longest_sync_gap_ms": round(float(gaps[k]) / 1e6, 2),
            "gap_starts_ms_after_last_cycle": round(((lo if k == 0 else int(win[k - 1])) - t_end) / 1e6, 2),
            # [ms after the last cycle, length ms, a frame ended it, ms of it the sim's thread
            # ran, ms of it the probes saw stalled]
            "sim_loop_pauses": [[round((p[0] - t_end) / 1e6, 2), round(p[1] / 1e6, 2), p[2], round(p[3] / 1e6, 2),
                                 round(_covered(p[0], p[0] + p[1], stalls) / 1e6, 2)] for p in over],
            "daemon_wake_late_max_ms": round(float(cyc[cyc[:, 0] >= lo, 3].max()) / 1e6, 2),
        }
    return out


def one_run(scenario: str, out: Path, duration: float, threshold_us: int, work_us: int = 0) -> dict:
    env = dict(os.environ, PROBE_THRESHOLD_US=str(threshold_us), SIM_TRACE=str(out.with_suffix(".simtrace.npz")))
    if work_us:
        env["PROBE_WORK_US"] = str(work_us)
    r = subprocess.run(["unshare", "-n", sys.executable, str(ROOT / "tests" / "netns_orchestrate.py"), scenario,
                        str(out), str(duration), "realtime", "none"],
                       capture_output=True, text=True, timeout=duration + 300, env=env)
    if r.returncode != 0:
        raise SystemExit(f"bench_realtime: the orchestrator exited {r.returncode}: {r.stderr.strip()[-2000:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def figures(res: dict, log: Path, period_ns: int, rx_deadline_ns: int) -> dict:
    cyc, _ = cycle_records(log)
    n = len(cyc)
    stale = cyc[:, 2] > 0
    missed = cyc[:, 4] > 0
    ok = cyc[:, 1] > 0  # rx 0: nothing arrived before the deadline
    rx = cyc[ok, 1] / 1e3
    # each cycle's window (one period before its deadline to the end of its receive deadline)
    # overlapped by a probe-seen stall: the stale cycles so explained, and the chance level
    in_stall = explained(cyc[:, 0], res["stalls"], period_ns, rx_deadline_ns)
    ex_stale = in_stall[stale]
    stale_stack = stale & ~in_stall  # the stack's own: no probe-seen stall in the window
    ex_missed = explained(cyc[missed, 0], res["stalls"], 2 * period_ns, period_ns)
    per10k = (lambda k: round(1e4 * k / n, 1)) if n else (lambda k: float("nan"))
    fault = next((ln for ln in res["stderr"].splitlines() if "fault" in ln), None)
    p50, p99, p999 = np.percentile(rx, [50, 99, 99.9]) if len(rx) else (np.nan,) * 3
    # a fault: the longest stall the probes saw in the 300 ms before the last cycle (the
    # real-time tests' window, tests/test_daemon_processes.py STALL_WINDOW_MS)
    before_fault = None
    if fault is not None and n:
        t_end = int(cyc[-1, 0])
        before_fault = round(max((late for _, due, late in res["stalls"]
                                  if t_end - 300_000_000 <= due + late and due <= t_end + 5_000_000), default=0) / 1e6, 2)
    trace_path = log.with_suffix(".simtrace.npz")
    trace = None
    if trace_path.exists():
        with np.load(trace_path) as z:
            trace = trace_figures(cyc, z, period_ns, rx_deadline_ns, stale_stack, fault is not None, res["stalls"])
    slow = None
    if "slow_cpu" in res:  # the probes' slow-CPU gauge: slow work overlapping a stale cycle's window
        sl = res["slow_cpu"]  # [cpu, start ns, took ns], as the stalls
        in_slow = explained(cyc[:, 0], sl, period_ns, rx_deadline_ns)
        slow = {"samples": len(sl), "work_median_us": {c: round(v / 1e3, 1) for c, v in res["probe_work_median_ns"].items()},
                "stale_cycles_stack_in_slow_cpu": int((in_slow & stale_stack).sum()),
                "stale_cycles_stack": int(stale_stack.sum()),
                # the chance level: the share of all cycles whose window a slow sample overlaps
                "cycles_in_slow_windows": round(float(in_slow.mean()), 4) if n else None}
        if fault is not None and n:
            t_end = int(cyc[-1, 0])
            slow["before_fault_ms"] = round(sum(took for _, t, took in sl if t_end - 100_000_000 <= t <= t_end + 25_000_000) / 1e6, 2)
    return {
        "completed": res["rc"] == 0, "fault": fault, "cycles": n, "stall_before_fault_ms": before_fault,
        "rx_us": {"p50": round(float(p50), 1), "p99": round(float(p99), 1), "p99.9": round(float(p999), 1)},
        "rx_p99_of_period": round(float(p99) * 1e3 / period_ns, 3),
        "wake_late_p99_us": round(float(np.percentile(cyc[:, 3], 99)) / 1e3, 1) if n else None,
        "stale_uses_per_10k": per10k(int(cyc[:, 2].sum())),
        "stale_cycles_per_10k": per10k(int(stale.sum())),
        "stale_cycles_machine": int(ex_stale.sum()), "stale_cycles_stack": int((~ex_stale).sum()),
        "stale_cycles_stack_per_10k": per10k(int((~ex_stale).sum())),
        "stale_uses_stack_per_10k": per10k(int(cyc[stale, 2][~ex_stale].sum())),
        "missed_deadlines": int(missed.sum()), "missed_machine": int(ex_missed.sum()),
        "missed_stack_per_10k": per10k(int((~ex_missed).sum())),
        # the chance level: the share of all cycles whose window a stall overlaps (a stale
        # cycle explained no more often than this would say the attribution means nothing)
        "cycles_in_stall_windows": round(float(in_stall.mean()), 4) if n else None,
        # the sim target's own per-SYNC steps [us] (its summary at exit): answer = SYNC in to
        # its TPDOs sent (= its nodes' handling + the sends), advance = the plant's period after it,
        # catch_up = a gap the plant fell behind, integrated after a SYNC's answer (count: how many SYNCs)
        "sim_us": {step: {q: v[q] for q in (("count",) if step == "catch_up" else ()) + ("p50", "p99", "max")}
                   for step, v in (res.get("sim_timing") or {}).items()
                   if step in ("answer", "answer_nodes", "answer_sends", "advance", "catch_up")},
        # frames lost where no process of the stack sees it: the sim's failed sends, and
        # the kernel's UDP drops (this namespace) and softnet drops / deferrals (the machine)
        "sim_send_errors": (res.get("sim_frames") or {}).get("send_errors"),
        # time the hypervisor ran something else while this guest wanted the CPU, per CPU over
        # the run (/proc/stat, 10 ms ticks): the short thefts no probe sees among them
        "steal_ms": res.get("steal_ms"),
        "kernel_net": res.get("kernel_net"),
        "probe_stalls": len(res["stalls"]),
        "probe_longest_ms": round(max((late for _, _, late in res["stalls"]), default=0) / 1e6, 2),
        "sim_trace": trace,
        "slow_cpu": slow,
    }



def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="lwa3-sinusoid",
                    help="shipped scenario name or a YAML path (both processes read it)")
    ap.add_argument("--duration", type=float, default=300.0, help="seconds per run (default 300)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--probe-threshold-us", type=int, default=1000,
                    help="the probes record wake-ups later than this [us] (default 1000)")
    ap.add_argument("--probe-work-us", type=int, default=0,
                    help="the probes also gauge the CPU's speed with this much work per wake-up "
                         "(realtime.stallprobe --work-us; default 0: off)")
    ap.add_argument("--out-dir", help="keep the logs here (default: a temporary directory, removed)")
    a = ap.parse_args(argv)
    if a.runs < 1 or not a.duration > 0 or a.probe_threshold_us <= 0 or not 0 <= a.probe_work_us < 1000:
        ap.error("--runs >= 1, --duration > 0, --probe-threshold-us > 0 and 0 <= --probe-work-us < 1000 expected")
    from scenario import load_scenario
    scen = load_scenario(a.scenario)
    period = scen.run.period_ns
    rx_deadline = int(scen.bus.rx_deadline_fraction * period)
    out_dir = Path(a.out_dir) if a.out_dir else Path(tempfile.mkdtemp(prefix="hil-rt-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    print(f"bench_realtime: {a.scenario} at {scen.run.rate_hz:g} Hz, {a.runs} x {a.duration:g} s, receive deadline "
          f"{rx_deadline / 1e3:.0f} us, probes record stalls > {a.probe_threshold_us} us", flush=True)
    rows = []
    for k in range(a.runs):
        log = out_dir / f"run{k}.mcap"
        res = one_run(a.scenario, log, a.duration, a.probe_threshold_us, a.probe_work_us)
        if not log.exists():
            raise SystemExit(f"bench_realtime: run {k}: no log ({res['stderr'].strip()[-1000:]})")
        if a.out_dir:  # what the orchestrator said (the probes' stalls among it), for a later look
            (out_dir / f"run{k}.json").write_text(json.dumps(res))
        row = figures(res, log, period, rx_deadline)
        rows.append(row)
        print(json.dumps({"run": k, **row}), flush=True)
        if not a.out_dir:
            log.unlink()
            log.with_suffix(".simtrace.npz").unlink(missing_ok=True)
    med = lambda key: float(np.median([r[key] for r in rows]))  # noqa: E731
    print(json.dumps({"median_of": len(rows), "completed": sum(r["completed"] for r in rows),
                      "rx_p99_of_period": med("rx_p99_of_period"), "stale_uses_per_10k": med("stale_uses_per_10k"),
                      "stale_cycles_per_10k": med("stale_cycles_per_10k"),
                      "stale_cycles_stack_per_10k": med("stale_cycles_stack_per_10k"),
                      "stale_uses_stack_per_10k": med("stale_uses_stack_per_10k"),
                      "missed_stack_per_10k": med("missed_stack_per_10k")}))
    if not a.out_dir:
        out_dir.rmdir()
    return 0


if __name__ == "__main__":
    sys.exit(main())
