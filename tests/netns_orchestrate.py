"""Run inside a private network namespace (``unshare -n``): bring up lo with a multicast
route, start the sim target and the controller daemon as separate processes on
udp_multicast, optionally SIGTERM the daemon after it is up, and print one JSON line
with what happened. Used by tests/test_daemon_processes.py (never multicast in the host
namespace)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from drivers.bus import prepare_private_netns  # noqa: E402


def main() -> int:
    scenario, out, duration, mode, action = sys.argv[1:6]
    extra = sys.argv[6:]
    prepare_private_netns()
    bus = "udp_multicast:239.74.163.2"
    env = dict(os.environ, PYTHONPATH=ROOT)
    robot = "planar3" if scenario.startswith("planar") else "lwa3"
    sim = subprocess.Popen([sys.executable, "-m", "sim_target", "--robot", robot, "--bus", bus,
                            "--scenario", scenario, f"--{mode}"], cwd=ROOT, env=env,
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
    if action in ("sigterm", "sigkill", "kill-sim", "second-daemon", "sigkill-group"):
        t0 = time.monotonic()
        for line in ctl.stdout:
            lines.append(line)
            if "operation enabled" in line:
                t_up = time.monotonic() - t0
                break
        time.sleep(float(os.environ.get("RUN_BEFORE_SIGNAL_S", "1.0")))
        if action == "sigterm":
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
            extra_out["t_kill_ns"] = time.monotonic_ns()
            sim.send_signal(signal.SIGKILL)
    t_sig = time.monotonic()
    try:
        out_s, err_s = ctl.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        ctl.kill()
        out_s, err_s = ctl.communicate()
    t_exit = time.monotonic() - t_sig
    if sim.poll() is None:
        sim.send_signal(signal.SIGTERM)
    try:
        sim_out, sim_err = sim.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        sim.kill()
        sim_out, sim_err = sim.communicate()
    syncs = [int(ln.split()[1]) for ln in sim_out.splitlines() if ln.startswith("sim_target: ") and
             ln.endswith(" SYNCs received")]
    print(json.dumps({"rc": ctl.returncode, "stdout": "".join(lines) + out_s, "stderr": err_s,
                      "sim_rc": sim.returncode, "sim_stderr": sim_err, "t_up": t_up, "t_exit": t_exit,
                      "sim_syncs": syncs[-1] if syncs else None, **extra_out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
