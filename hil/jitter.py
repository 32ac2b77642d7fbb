"""``hil jitter``: the real loop's timing against the machine's own floor, in one run.

Phases, each ``duration`` seconds, one after the other so that they never compete:

1. floor, idle: ``cyclictest`` (rt-tests; said so when it is not installed) at the loop's
   period, same policy, priority and CPU as the daemon; then the controller's own loop with
   no work (``python -m controller.floor``: the same scheduler and real-time set-up);
2. the sim target is started (real time) on the bus;
3. the same two floors again, with the sim target running;
4. the controller daemon against the sim target (real time, the scenario's law).

For each: wake lateness p50/p99/p99.9/max, deadline misses per 10,000 cycles; for the
daemon also compute time and SYNC-to-last-TPDO, and the ratio of its p99 to each floor's
p99 under the same load (phase 3). The daemon's MCAP is kept with the figures added as
``jitter`` metadata. Timing figures are only meaningful on the host, never inside the UML
guest (its syscalls are slow); udp_multicast only inside a private network namespace.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.bus import resolve_bus_spec
from drivers.errors import BusSpecError
from scenario import ConfigError, load_scenario, period_ns_of, scenario_path
from realtime.netns import in_private_netns, prepare_private_netns

ROOT = Path(__file__).resolve().parent.parent
HIST_MAX_US = 20_000


@dataclass
class Series:
    """Wake-lateness figures of one phase [us]; ``misses`` per the phase's cycles."""

    name: str
    cycles: int
    misses: int
    p50: float
    p99: float
    p999: float
    max: float
    samples_us: np.ndarray | None = None
    hist: tuple[np.ndarray, np.ndarray] | None = None  # (bucket us, counts) from cyclictest
    note: str = ""

    @property
    def misses_per_10k(self) -> float:
        return round(1e4 * self.misses / max(1, self.cycles + self.misses), 2)

    def as_dict(self) -> dict:
        return {"cycles": self.cycles, "misses": self.misses, "misses_per_10k": self.misses_per_10k,
                "wake_late_us": {"p50": self.p50, "p99": self.p99, "p99.9": self.p999, "max": self.max},
                **({"note": self.note} if self.note else {})}


def _from_samples(name: str, late_us: np.ndarray, misses: int, note: str = "") -> Series:
    from controller.daemon import warm_percentiles  # the daemon's own warm-up rule
    p = warm_percentiles(late_us) or dict.fromkeys(("p50", "p99", "p99.9", "max"), np.nan)
    return Series(name, int(late_us.size), int(misses), p["p50"], p["p99"], p["p99.9"], p["max"],
                  samples_us=late_us, note=note)


def series_from_summary(name: str, result: dict, note: str = "") -> Series | None:
    """The daemon's wake lateness from its ``--summary`` result (``timing`` and the
    fixed-size ``timing_hist``): nothing per cycle is read back; None without figures."""
    t = result.get("timing") or {}
    if "wake_late" not in t:
        return None
    w = t["wake_late"]
    hist = (result.get("timing_hist") or {}).get("wake_late", [])
    mid = np.array([lo + (wd / 2 if wd > 1e-3 else 0.0) for lo, wd, _ in hist], float)  # bucket middles [us]
    return Series(name, int(t["cycles"]), int(t["missed"]), w["p50"], w["p99"], w["p99.9"], w["max"],
                  hist=(mid, np.array([c for *_, c in hist], np.int64)), note=note)


def parse_cyclictest(text: str, period_us: float, name: str) -> Series:
    """cyclictest -q -h N output: one 'bucket count' line per microsecond, then the summary."""
    buckets, counts = [], []
    for line in text.splitlines():
        m = re.match(r"^(\d{6})\s+(\d+)\s*$", line)
        if m:
            buckets.append(int(m.group(1)))
            counts.append(int(m.group(2)))
    mx = re.search(r"# Max Latencies:\s*(\d+)", text)
    over = re.search(r"# Histogram Overflows:\s*(\d+)", text)
    if not counts or mx is None:
        raise RuntimeError(f"cyclictest printed no histogram: {text.strip()[-300:]!r}")
    b, c = np.array(buckets, float), np.array(counts, np.int64)
    n_over = int(over.group(1)) if over else 0
    total = int(c.sum()) + n_over
    cum = np.cumsum(c)

    def pct(q: float) -> float:
        k = int(np.searchsorted(cum, q * total))
        return float(b[k]) if k < b.size else float(HIST_MAX_US)
    misses = int(c[b >= period_us].sum()) + n_over  # a wake-up later than one period
    return Series(name, total, misses, pct(0.50), pct(0.99), pct(0.999), float(mx.group(1)), hist=(b, c),
                  note=f"{n_over} samples above the {HIST_MAX_US} us histogram" if n_over else "")


class Jitter:
    def __init__(self, scenario: str, *, rate: float | None, duration: float, bus: str, rt: bool, force: bool):
        self.scen = load_scenario(scenario)
        self.rate = float(rate) if rate else float(self.scen.run.rate_hz)
        if not 1 <= self.rate <= 10_000:
            raise ConfigError(f"--rate must be 1..10000 Hz, got {self.rate:g}")
        if not duration > 0:
            raise ConfigError(f"--duration must be > 0 s, got {duration}")
        self.duration = duration
        self.period_ns = period_ns_of(self.rate)
        self.rt = rt
        self.force = force
        self.spec, _ = resolve_bus_spec(bus, standalone=True)
        if self.spec.interface == "udp_multicast" and not in_private_netns():
            raise BusSpecError(
                f"--bus {self.spec}: udp_multicast leaves this machine's network namespace; run hil jitter "
                "inside a private one ('unshare -n hil jitter ...' as root, 'unshare -rn' otherwise)")
        self.tmp = Path(tempfile.mkdtemp(prefix="hil-jitter-"))
        import yaml
        d = yaml.safe_load(scenario_path(scenario).read_text())
        d.setdefault("run", {})["rate_hz"] = self.rate
        d["run"]["mode"] = "realtime"
        self.scenario_file = self.tmp / "scenario.yaml"
        self.scenario_file.write_text(yaml.safe_dump(d))
        load_scenario(str(self.scenario_file))  # the override is valid (rate vs bus budget checked later)
        self.env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        from realtime import check_env, loop_cpu
        check_env()  # $HIL_LOOP_CPU, $HIL_CPU_DMA_LATENCY_US: input errors before any phase runs
        self.cpu = loop_cpu()  # the CPU the daemon's loop will take

    # ------------------------------------------------------------------ phases
    def cyclictest(self, name: str) -> Series | None:
        exe = shutil.which("cyclictest")
        if exe is None:
            return None
        pol = ["-p", "80", "--policy=fifo"] if self.rt else ["-p", "0", "--policy=other"]
        if self.rt:  # the stack's own PM QoS request, not cyclictest's 0 us (polling idle:
            # on a VM the host then takes the CPU away for 100 ms slices; realtime/__init__.py)
            from realtime import cpu_dma_latency_request_us
            pol.append(f"--latency={cpu_dma_latency_request_us()[0]}")
        cmd = [exe, "-q", "-m", "-D", f"{self.duration:g}", "-i", str(max(1, self.period_ns // 1000)),
               "-h", str(HIST_MAX_US), "-a", str(self.cpu), *pol]
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=self.duration + 60)
        if r.returncode != 0:
            return Series(name, 0, 0, np.nan, np.nan, np.nan, np.nan,
                          note=f"cyclictest failed ({r.returncode}): {r.stderr.strip()[-200:]}")
        return parse_cyclictest(r.stdout, self.period_ns / 1000, name)

    def empty_loop(self, name: str) -> Series:
        out = self.tmp / f"{name.replace(' ', '_')}.npy"
        cmd = [sys.executable, "-m", "controller.floor", "--period-ns", str(self.period_ns),
               "--duration", f"{self.duration:g}", "--out", str(out)] + ([] if self.rt else ["--no-rt"])
        r = subprocess.run(cmd, capture_output=True, text=True, env=self.env, cwd=ROOT, timeout=self.duration + 60)
        if r.returncode != 0:
            raise RuntimeError(f"empty loop failed: {r.stderr.strip()[-300:]}")
        info = json.loads(r.stdout.strip().splitlines()[-1])
        return _from_samples(name, np.load(out) / 1000.0, info["missed"])

    def start_sim(self) -> subprocess.Popen:
        cmd = [sys.executable, "-m", "sim_target", "--robot", self.scen.robot.model, "--bus", str(self.spec),
               "--scenario", str(self.scenario_file), "--realtime"] + ([] if self.rt else ["--no-rt"])
        sim = subprocess.Popen(cmd, cwd=ROOT, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = sim.stdout.readline()  # the banner: the bus is open
        if sim.poll() is not None or not line.startswith("sim_target:"):
            raise RuntimeError(f"sim target did not start: {line.strip()} {sim.stderr.read().strip()[-300:]}")
        return sim

    def controller(self, mcap: Path) -> tuple[Series | None, dict]:
        summary = self.tmp / "controller-summary.json"
        cmd = [sys.executable, "-m", "controller", "--scenario", str(self.scenario_file), "--bus", str(self.spec),
               "--realtime", "--duration", f"{self.duration:g}", "--out", str(mcap), "--summary", str(summary)]
        cmd += [] if self.rt else ["--no-rt"]
        cmd += ["--force"] if self.force else []
        r = subprocess.run(cmd, cwd=ROOT, env=self.env, capture_output=True, text=True, timeout=self.duration + 180)
        info: dict = {"exit_code": r.returncode}
        result = None
        if summary.is_file():  # the daemon's result (python -m controller --summary), not its stdout or log
            from controller.daemon import describe_bus_load
            result = json.loads(summary.read_text())
            if result["timing"]:
                info["timing"] = result["timing"]
            if result["bus_load"]:
                info["bus_load_text"] = describe_bus_load(result["bus_load"])
                info["bus_load"] = result["bus_load"]
        if r.returncode != 0:
            info["fault"] = (r.stderr.strip().splitlines() or ["?"])[-1]
        if r.returncode == 2:
            raise ConfigError(info["fault"])
        series = None
        if result is not None:
            series = series_from_summary("controller loop", result,
                                         note="" if r.returncode == 0 else f"stopped early: {info['fault']}")
        return series, info

    # ------------------------------------------------------------------ all
    def run(self) -> dict:
        res: dict = {"scenario": self.scen.name, "robot": self.scen.robot.model, "rate_hz": self.rate,
                     "period_ns": self.period_ns, "duration_s": self.duration, "bus": str(self.spec),
                     "realtime_setup": self.rt, "cyclictest": shutil.which("cyclictest") is not None}
        series: list[Series] = []
        for name, fn in (("cyclictest idle", self.cyclictest), ("empty loop idle", self.empty_loop)):
            s = fn(name)
            if s is not None:
                series.append(s)
        sim = self.start_sim()
        try:
            for name, fn in (("cyclictest with sim", self.cyclictest), ("empty loop with sim", self.empty_loop)):
                s = fn(name)
                if s is not None:
                    series.append(s)
            mcap = self.tmp / "controller.mcap"
            ours, info = self.controller(mcap)
        finally:
            sim.send_signal(signal.SIGTERM)
            try:
                sim.wait(20)
            except subprocess.TimeoutExpired:
                sim.kill()
        # the sim side's per-cycle budget, as python -m sim_target prints it at its exit
        for line in (sim.stdout.read() if sim.stdout else "").splitlines():
            if line.startswith("sim_target: timing "):
                res["sim_budget_us"] = json.loads(line[len("sim_target: timing "):])
        res["series"] = {s.name: s.as_dict() for s in series}
        res["controller"] = {k: v for k, v in info.items() if k != "bus_load"}
        if ours is not None:
            series.append(ours)
            res["series"][ours.name] = ours.as_dict()
        if ours is not None and info["exit_code"] == 0:  # a run that stopped early has no ratio
            ratios = {}
            for s in series[:-1]:
                if "with sim" in s.name and s.p99 > 0:
                    ratios[s.name] = round(ours.p99 / s.p99, 2)
            res["p99_ratio_vs_floor"] = ratios
            res["extra_misses_per_10k"] = {s.name: round(ours.misses_per_10k - s.misses_per_10k, 2)
                                           for s in series[:-1] if "with sim" in s.name}
        if "bus_load" in info:  # as hil inspect reads it from the log's metadata
            from hil.analysis import bus_load_from_log
            from logformat.reader import Log
            bl = bus_load_from_log(Log(self.tmp / "controller.mcap",
                                       metadata={"bus_load": {k: str(v) for k, v in info["bus_load"].items()}}))
            if bl:
                res["bus_load_measured"] = bl
        from drivers.budget import bus_cycle_budget
        b = bus_cycle_budget(self.scen.bus, self.scen.robot.dof, self.period_ns)
        res["bus_load_model"] = {"worst_case": round(b.load_worst, 4), "nominal": round(b.load_nominal, 4),
                                 "busiest_cycle": round(b.load_worst_cycle, 4)}
        self._series = series
        self._mcap = self.tmp / "controller.mcap"
        return res

    def save(self, res: dict, out: Path) -> Path | None:
        """The daemon's MCAP with the figures as ``jitter`` metadata (flattened strings)."""
        if not self._mcap.is_file():
            return None
        from scenario import flatten
        from logformat.reader import merge
        out.parent.mkdir(parents=True, exist_ok=True)
        merge(out, self._mcap, extra_metadata={"jitter": flatten(res)})
        return out

    def plot(self, out: str) -> str:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        fig, ax = plt.subplots(figsize=(9, 5))
        edges = np.logspace(-1, np.log10(2 * self.period_ns / 1000), 120)
        for s in self._series:
            if s.samples_us is not None:
                ax.hist(np.clip(s.samples_us, edges[0], edges[-1]), bins=edges, histtype="step",
                        label=f"{s.name} (p99 {s.p99:g} us)")
            elif s.hist is not None:
                b, c = s.hist
                h, _ = np.histogram(np.clip(b, edges[0], edges[-1]), bins=edges, weights=c)
                ax.stairs(h, edges, label=f"{s.name} (p99 {s.p99:g} us)")
        ax.set_yscale("log")
        ax.set_xscale("log")
        ax.set_xlabel("wake lateness after the deadline [us] (clipped to 0.1 us .. 2 periods)")
        ax.set_ylabel("cycles")
        ax.set_title(f"hil jitter: {self.scen.name} at {self.rate:g} Hz, {self.duration:g} s per phase")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out, dpi=110)
        plt.close(fig)
        return out


def format_text(res: dict) -> str:
    lines = [f"hil jitter: {res['scenario']} ({res['robot']}) at {res['rate_hz']:g} Hz on {res['bus']}, "
             f"{res['duration_s']:g} s per phase" + ("" if res["realtime_setup"] else " (--no-rt)")]
    if not res["cyclictest"]:
        lines.append("  cyclictest not installed (apt install rt-tests): floor = the empty loop only")
    lines.append(f"  {'':22s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>9s}  misses/10k  (wake lateness, us)")
    for name, s in res["series"].items():
        w = s["wake_late_us"]
        lines.append(f"  {name:22s} {w['p50']:8.1f} {w['p99']:8.1f} {w['p99.9']:8.1f} {w['max']:9.1f}  "
                     f"{s['misses_per_10k']:10.2f}" + (f"  ({s['note']})" if s.get("note") else ""))
    t = res["controller"].get("timing")
    if t:
        lines.append(f"  controller compute p50 {t['compute']['p50']} us, p99 {t['compute']['p99']} us; "
                     f"SYNC to last TPDO p50 {t['rx']['p50']} us, p99 {t['rx']['p99']} us")
    sb = res.get("sim_budget_us")
    if sb:
        what = {"answer": "SYNC to its TPDOs sent", "answer_nodes": "of which the nodes",
                "answer_sends": "the sends", "advance": "plant advance", "frame": "other frames"}
        lines.append("  sim target per cycle p50/p99: " + "; ".join(
            f"{what.get(k, k)} {v['p50']}/{v['p99']} us" for k, v in sb.items()))
    if res["controller"].get("fault"):
        lines.append(f"  controller stopped: {res['controller']['fault']} (no ratio against the floors: "
                     "the run did not complete)")
    for k, v in res.get("p99_ratio_vs_floor", {}).items():
        lines.append(f"  p99 ratio controller / {k}: {v:.2f}x (target <= 1.5x); extra misses/10k "
                     f"{res['extra_misses_per_10k'][k]:+.2f} (target <= +5)")
    m = res["bus_load_model"]
    lines.append(f"  bus load model: {100 * m['worst_case']:.1f}% worst-case stuffing, {100 * m['nominal']:.1f}% nominal")
    if "bus_load_measured" in res:
        lines.append(f"  {res['bus_load_measured']['text']}")
    return "\n".join(lines)


def jitter(scenario: str | None, *, rate: float | None, duration: float, bus: str, plot: str | None,
           as_json: bool, out: str | None, rt: bool = True, force: bool = False) -> int:
    j = Jitter(scenario or "planar-friction", rate=rate, duration=duration, bus=bus, rt=rt, force=force)
    if j.spec.interface == "udp_multicast" and os.geteuid() == 0:
        prepare_private_netns()
    if not as_json:
        print(f"hil jitter: 4 phases of {duration:g} s (floors idle, floors with the sim target, the controller)...",
              flush=True)
    res = j.run()
    path = Path(out) if out else ROOT / "logs" / f"{time.strftime('%Y%m%d-%H%M%S')}-jitter-{j.scen.name}.mcap"
    saved = j.save(res, path)
    res["log"] = str(saved) if saved else None
    if plot:
        res["plot"] = j.plot(plot)
    if as_json:
        print(json.dumps(res, default=float))
    else:
        print(format_text(res))
        if saved:
            print(f"  log: {saved}" + (f"; plot: {plot}" if plot else ""))
    shutil.rmtree(j.tmp, ignore_errors=True)
    return 0 if res["controller"].get("exit_code") == 0 else 1
