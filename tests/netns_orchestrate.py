"""Run inside a private network namespace (``unshare -n``): bring up lo with a multicast
route, start the sim target and the controller daemon as separate processes on
udp_multicast, optionally provoke something once the daemon is up (a signal to the daemon,
a kill or a stop of the sim target, foreign traffic, a second daemon), and print one JSON
line with what happened. Beside the run, one stall probe per CPU (``realtime.stallprobe``)
records the machine's own stalls, so that a test can tell a fault it provoked from one the
machine caused; ``t_provoke_ns`` says when the provocation began (CLOCK_MONOTONIC).
Used by tests/test_daemon_processes.py and benchmarks/bench_realtime.py (never multicast in
the host namespace). Environment: ``PROBE_THRESHOLD_US`` (the probes' stall threshold),
``PROBE_WORK_US`` (their slow-CPU gauge), ``SIM_TRACE`` (the sim's ``--trace`` file),
``HOGS`` (that many CPU-bound processes at normal priority beside the run, e.g. a build)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from realtime.netns import kernel_net_counters, kernel_net_delta, prepare_private_netns  # noqa: E402
from realtime.stallprobe import steal_ms  # noqa: E402


class Injector:
    """Foreign traffic on the bus from this (third) process, ~1 kHz: random IDs none of the
    arm's nodes or the master use (random lengths and data), and 1 in 10 frames on joint
    1's TPDO1 COB-ID with a wrong length."""

    def __init__(self, bus: str):
        import threading
        from drivers.bus import open_bus
        self.bus = open_bus(bus)
        self.stop_event = threading.Event()
        self.sent = {"foreign": 0, "bad_length": 0}
        self.thread = threading.Thread(target=self.run, daemon=True)

    def start(self) -> "Injector":
        self.thread.start()
        return self

    def run(self) -> None:
        import random
        import can
        rng = random.Random(11)
        ours = {0x000, 0x080, 0x77F} | {b + n for n in (*range(1, 8), 16)
                                        for b in (0x080, 0x180, 0x200, 0x280, 0x380, 0x480, 0x580, 0x600, 0x700)}
        foreign = [i for i in range(0x800) if i not in ours and i not in (0x1F0, 0x1F1)]
        while not self.stop_event.is_set():
            if rng.random() < 0.1:
                msg = can.Message(arbitration_id=0x181, is_extended_id=False,
                                  data=bytes(rng.randrange(256) for _ in range(rng.randrange(8))))
                self.sent["bad_length"] += 1
            else:
                msg = can.Message(arbitration_id=rng.choice(foreign), is_extended_id=False,
                                  data=bytes(rng.randrange(256) for _ in range(rng.randrange(9))))
                self.sent["foreign"] += 1
            self.bus.send(msg)
            time.sleep(0.001)

    def stop(self) -> dict:
        self.stop_event.set()
        self.thread.join(5)
        self.bus.shutdown()
        return self.sent


def start_probes(env: dict) -> list[subprocess.Popen]:
    """One stall probe per CPU this process may use, each ready before the run starts
    (``PROBE_THRESHOLD_US``: the shortest stall recorded, default the probe's own)."""
    threshold = os.environ.get("PROBE_THRESHOLD_US")
    opt = ["--threshold-us", threshold] if threshold else []
    if os.environ.get("PROBE_WORK_US"):  # the slow-CPU gauge (realtime.stallprobe --work-us)
        opt += ["--work-us", os.environ["PROBE_WORK_US"]]
    probes = [subprocess.Popen([sys.executable, "-m", "realtime.stallprobe", "--cpu", str(cpu), *opt], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
              for cpu in sorted(os.sched_getaffinity(0))]
    for p in probes:
        p.stderr.readline()  # "stallprobe: ready"
    return probes


def stop_probes(probes: list[subprocess.Popen]) -> dict:
    """Every stall the probes saw, [cpu, due ns, late ns], in time order, and each CPU's longest;
    with the slow-CPU gauge on, every slow piece of work, [cpu, start ns, took ns], and each
    CPU's calibrated median."""
    stalls, longest, slow, work = [], {}, [], {}
    for p in probes:
        p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=10)
        r = json.loads(out.strip().splitlines()[-1])
        stalls += [[r["cpu"], due, late] for due, late in r["stalls"]]
        longest[str(r["cpu"])] = r["max_late_ns"]
        if "slow" in r:
            slow += [[r["cpu"], t, took] for t, took in r["slow"]]
            work[str(r["cpu"])] = r["work_median_ns"]
    out = {"stalls": sorted(stalls, key=lambda s: s[1]), "probe_max_late_ns": longest}
    if work:
        out.update({"slow_cpu": sorted(slow, key=lambda s: s[1]), "probe_work_median_ns": work})
    return out


def stop_sim_for(sim: subprocess.Popen, stop_ms: float) -> dict:
    """SIGSTOP the sim target for ``stop_ms``, timed at SCHED_FIFO 95 (when permitted) so that
    this process's own scheduling does not stretch the stop; returns when it began and how
    long it really lasted."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(95))
    except OSError:
        pass
    t_stop = time.monotonic_ns()
    os.kill(sim.pid, signal.SIGSTOP)
    end = t_stop + int(stop_ms * 1e6)
    if end - time.monotonic_ns() > 2_000_000:
        time.sleep((end - time.monotonic_ns() - 1_000_000) * 1e-9)
    while time.monotonic_ns() < end:
        pass
    os.kill(sim.pid, signal.SIGCONT)
    t_cont = time.monotonic_ns()
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return {"t_provoke_ns": t_stop, "stop_ms": (t_cont - t_stop) / 1e6}


def main() -> int:
    scenario, out, duration, mode, action = sys.argv[1:6]
    extra = sys.argv[6:]
    prepare_private_netns()
    net_before = kernel_net_counters()
    steal_before = steal_ms()
    bus = "udp_multicast:239.74.163.2"
    env = dict(os.environ, PYTHONPATH=ROOT)
    probes = start_probes(env)
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(int(os.environ.get("HOGS", "0")))]
    robot = "planar3" if scenario.startswith("planar") else "lwa3"
    trace = ["--trace", os.environ["SIM_TRACE"]] if os.environ.get("SIM_TRACE") else []  # SyncTrace
    sim = subprocess.Popen([sys.executable, "-m", "sim_target", "--robot", robot, "--bus", bus,
                            "--scenario", scenario, f"--{mode}", *trace], cwd=ROOT, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    fsize = int(os.environ.get("CTL_FSIZE_LIMIT", "0"))

    def limit_file_size():  # a disk that fills up mid-run: writes past the limit fail (EFBIG)
        import resource
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (fsize, fsize))
    ctl = subprocess.Popen([sys.executable, "-m", "controller", "--scenario", scenario, "--bus", bus,
                            "--out", out, "--duration", duration, f"--{mode}", *extra], cwd=ROOT, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           preexec_fn=limit_file_size if fsize else None, start_new_session=True)
    t_up = None
    lines = []
    extra_out = {}
    injector = None
    if action in ("sigterm", "sigkill", "kill-sim", "second-daemon", "sigkill-group", "inject") \
            or action.startswith("stop-sim:"):
        t0 = time.monotonic()
        for line in ctl.stdout:
            lines.append(line)
            if "operation enabled" in line:
                t_up = time.monotonic() - t0
                break
        if action == "inject":
            injector = Injector(bus).start()
        else:
            time.sleep(float(os.environ.get("RUN_BEFORE_SIGNAL_S", "1.0")))
        if action == "inject":
            pass
        elif action.startswith("stop-sim:"):
            extra_out.update(stop_sim_for(sim, float(action.split(":", 1)[1])))
        elif action == "sigterm":
            ctl.send_signal(signal.SIGTERM)
        elif action == "sigkill":
            ctl.send_signal(signal.SIGKILL)
        elif action == "sigkill-group":  # the daemon and its recorder child at once
            os.killpg(ctl.pid, signal.SIGKILL)
        elif action == "second-daemon":
            r2 = subprocess.run([sys.executable, "-m", "controller", "--scenario", scenario, "--bus", bus,
                                 "--out", out + ".second", "--duration", "5", f"--{mode}", *extra], cwd=ROOT,
                                env=env, capture_output=True, text=True, timeout=120)
            extra_out = {"second_rc": r2.returncode, "second_stderr": r2.stderr, "second_stdout": r2.stdout}
            ctl.send_signal(signal.SIGTERM)
        else:
            extra_out["t_kill_ns"] = extra_out["t_provoke_ns"] = time.monotonic_ns()
            sim.send_signal(signal.SIGKILL)
    t_sig = time.monotonic()
    try:
        # the run's own length (inf: until the signal) plus bring-up and the stop
        finite = duration not in ("inf", "infinity")
        out_s, err_s = ctl.communicate(timeout=float(duration) + 120 if finite else 120)
    except subprocess.TimeoutExpired:
        ctl.kill()
        out_s, err_s = ctl.communicate()
    t_exit = time.monotonic() - t_sig
    if injector is not None:
        extra_out["injected"] = injector.stop()
    if sim.poll() is None:
        sim.send_signal(signal.SIGTERM)
    try:
        sim_out, sim_err = sim.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        sim.kill()
        sim_out, sim_err = sim.communicate()
    for h in hogs:
        h.kill()
        h.wait()
    extra_out.update(stop_probes(probes))
    extra_out["kernel_net"] = kernel_net_delta(net_before, kernel_net_counters())
    extra_out["steal_ms"] = {cpu: round(v - steal_before.get(cpu, 0.0), 1) for cpu, v in steal_ms().items()}
    syncs = [int(ln.split()[1]) for ln in sim_out.splitlines() if ln.startswith("sim_target: ") and
             ln.endswith(" SYNCs received")]
    sim_timing = [json.loads(ln[len("sim_target: timing "):]) for ln in sim_out.splitlines()
                  if ln.startswith("sim_target: timing ")]
    sim_frames = [json.loads(ln[len("sim_target: frames "):]) for ln in sim_out.splitlines()
                  if ln.startswith("sim_target: frames ")]
    print(json.dumps({"rc": ctl.returncode, "stdout": "".join(lines) + out_s, "stderr": err_s,
                      "sim_rc": sim.returncode, "sim_stderr": sim_err, "t_up": t_up, "t_exit": t_exit,
                      "sim_syncs": syncs[-1] if syncs else None, "sim_timing": sim_timing[-1] if sim_timing else None,
                      "sim_frames": sim_frames[-1] if sim_frames else None,
                      **extra_out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
