"""Soak: resident memory of the daemon and of its recorder child over a long lock-step run.

    nice -n 19 .venv/bin/python benchmarks/bench_soak.py [--scenario planar-friction] [--minutes 10]
        [--split-duration 60 | --no-split] [--out-dir DIR]

The daemon's loop in lock-step on the in-process bus with the sim target inline (as ``hil
run --lockstep`` runs it: this process is the daemon and the sim; the recorder and the
sim's truth writer are its forked children), the logs rotated every ``--split-duration``
simulated seconds. VmRSS of the three processes is read from /proc after every simulated
minute; the figures after
1 and after ``--minutes`` minutes are compared (the issue asks for within 5%). At the end
every log file is checked to be a complete MCAP (its own summary) and the message counts
of the parts add up to the cycles run.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def rss_kib(pid: int | str = "self") -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for {pid}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="planar-friction")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--split-duration", type=float, default=60.0)
    ap.add_argument("--no-split", action="store_true", help="one file (the mcap writer's chunk index grows with it)")
    ap.add_argument("--out-dir", help="keep the logs here (default: a temporary directory, removed)")
    a = ap.parse_args(argv)
    if not a.minutes >= 1:
        ap.error("--minutes must be >= 1")

    from mcap.reader import make_reader

    from controller.daemon import StopFlag
    from controller.launch import run
    from logformat.recorder import Recorder
    from scenario import controller_view, flatten, load_scenario
    from logformat.split import Split, run_files
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    from logformat.truth import TruthWriter

    scen = load_scenario(a.scenario)
    view = controller_view(scen)
    rate = scen.run.rate_hz
    tmp = Path(a.out_dir) if a.out_dir else Path(tempfile.mkdtemp(prefix="hil-soak-"))
    tmp.mkdir(parents=True, exist_ok=True)
    split = None if a.no_split else Split.from_cli(None, a.split_duration)
    arm = SimArm(scen, lockstep=True)
    arm.truth = TruthWriter(tmp / "soak.truth.mcap", flatten(scen), split=split, run_id="soak")
    bus = InlineSimBus(arm)
    urdf = Path(view.robot.urdf_path)
    rec = Recorder(tmp / "soak.mcap", view.robot.dof, flatten(view), {urdf.name: urdf.read_bytes()}, blocking=True,
                   split=split, run_id="soak")
    per_min = round(60 * rate)
    n_total = round(a.minutes * per_min)
    stop = StopFlag()
    samples: list[dict] = []
    t0 = time.monotonic()

    def progress(k: int, _missed: int) -> None:
        if (k + 1) % per_min == 0:
            samples.append({"minute": (k + 1) // per_min, "daemon_kib": rss_kib(), "recorder_kib": rss_kib(rec.child_pid),
                            "truth_kib": rss_kib(arm.truth.child_pid), "wall_s": round(time.monotonic() - t0, 1)})
            s = samples[-1]
            print(f"soak: {s['minute']:3d} min simulated: daemon {s['daemon_kib'] / 1024:7.1f} MiB, "
                  f"recorder {s['recorder_kib'] / 1024:6.1f} MiB, truth writer {s['truth_kib'] / 1024:6.1f} MiB "
                  f"({s['wall_s']:.0f} s wall)", flush=True)
        if k + 1 >= n_total:
            stop.set_by = "soak end"
    res = run(view, bus, rec, lockstep=True, duration_s=float("inf"), stop=stop, log=lambda *x: None,
              progress=progress)
    bus.shutdown()
    ok = rec.close()
    arm.truth.close()
    if res.exit_code or not ok:
        print(f"soak: the run failed: {res.reason} (log finished: {ok})", file=sys.stderr)
        return 1
    files = (run_files(tmp / "soak.mcap") + run_files(tmp / "soak.truth.mcap"))
    counts: dict[str, int] = {}
    for f in files:
        with f.open("rb") as fh:
            summary = make_reader(fh).get_summary()
            if summary is None:
                print(f"soak: {f} has no summary", file=sys.stderr)
                return 1
            for cid, ch in summary.channels.items():
                counts[ch.topic] = counts.get(ch.topic, 0) + summary.statistics.channel_message_counts.get(cid, 0)
    first, last = samples[0], samples[-1]
    out = {"scenario": a.scenario, "rate_hz": rate, "cycles": res.cycles, "split_s": None if split is None else a.split_duration,
           "files": len(files), "bytes": sum(f.stat().st_size for f in files),
           "loop_timing_messages": counts.get("/loop/timing", 0), "sim_truth_messages": counts.get("/sim/truth", 0),
           "daemon_mib": [round(first["daemon_kib"] / 1024, 1), round(last["daemon_kib"] / 1024, 1)],
           "recorder_mib": [round(first["recorder_kib"] / 1024, 1), round(last["recorder_kib"] / 1024, 1)],
           "daemon_growth": round(last["daemon_kib"] / first["daemon_kib"] - 1, 4),
           "recorder_growth": round(last["recorder_kib"] / first["recorder_kib"] - 1, 4),
           "truth_writer_mib": [round(first["truth_kib"] / 1024, 1), round(last["truth_kib"] / 1024, 1)],
           "truth_writer_growth": round(last["truth_kib"] / first["truth_kib"] - 1, 4),
           "wall_s": last["wall_s"], "timing": res.timing}
    print(json.dumps(out))
    within = all(abs(out[f"{p}_growth"]) <= 0.05 for p in ("daemon", "recorder", "truth_writer"))
    complete = out["loop_timing_messages"] == res.cycles
    print(f"soak: {res.cycles} cycles in {len(files)} complete files; RSS after {first['minute']} and {last['minute']} "
          f"min: daemon {out['daemon_mib'][0]} -> {out['daemon_mib'][1]} MiB ({100 * out['daemon_growth']:+.1f}%), "
          f"recorder {out['recorder_mib'][0]} -> {out['recorder_mib'][1]} MiB ({100 * out['recorder_growth']:+.1f}%), "
          f"truth writer {out['truth_writer_mib'][0]} -> {out['truth_writer_mib'][1]} MiB "
          f"({100 * out['truth_writer_growth']:+.1f}%): "
          + ("within 5%" if within else "NOT within 5%") + ("" if complete else "; /loop/timing count differs from the cycles"))
    if not a.out_dir:
        shutil.rmtree(tmp)
    return 0 if within and complete else 1


if __name__ == "__main__":
    sys.exit(main())
