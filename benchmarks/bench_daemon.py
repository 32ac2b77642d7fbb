"""Daemon wake lateness and deadline misses, with and without recording, the sim target
in another process on udp_multicast inside a private network namespace.

    unshare -n .venv/bin/python benchmarks/bench_daemon.py [--seconds 20] [--repeats 2] [--live]

(The script refuses to run in the host's network namespace: it must not send multicast
out of the machine.) For each scenario it alternates runs with and without the recorder
and prints each run's /loop timing summary as the daemon measured it, the per-cycle budget
of both sides (the master's wake-up, SYNC to last TPDO, compute and sends; the sim
target's SYNC answer, plant advance and other frames, as ``python -m sim_target`` prints
them), then the medians.
``--live``: the two arms are recording, and recording with ``--live`` and a client
connected that subscribes to every channel (a Foxglove WebSocket client in a thread of
this script, counting what it receives), the ratio being the live view's cost to the loop.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from realtime.netns import in_private_netns, prepare_private_netns  # noqa: E402
BUS = "udp_multicast:239.74.163.2"
EXTRA: list[str] = []
LIVE_PORT = 8765


def live_client(port: int, stop, counts: dict) -> None:
    """Connect (retrying until the daemon's recorder serves), subscribe to every advertised
    channel, count the messages per topic until the server goes or ``stop`` is set."""
    import time
    from websockets.sync.client import connect
    t_end = time.monotonic() + 60
    while not stop.is_set():
        try:
            ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"])
            break
        except OSError:
            if time.monotonic() > t_end:
                return
            time.sleep(0.1)
    else:
        return
    topics: dict[int, str] = {}
    with ws:
        while not stop.is_set():
            try:
                m = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            except Exception:  # noqa: BLE001 - the server went away at the end of the run
                return
            if isinstance(m, str):
                msg = json.loads(m)
                if msg["op"] == "advertise":
                    subs = []
                    for c in msg["channels"]:
                        topics[len(topics)] = c["topic"]
                        subs.append({"id": len(topics) - 1, "channelId": c["id"]})
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif m[0] == 1:
                t = topics.get(int.from_bytes(m[1:5], "little"), "?")
                counts[t] = counts.get(t, 0) + 1


def relaxed(scenario: str, tmp: Path) -> Path:
    """The scenario with a receive deadline of 0.9 periods and a stale-TPDO time of at least
    10 periods: the Python sim over udp_multicast answers a SYNC in ~0.3 ms typically but
    several ms now and then, and this benchmark measures the loop, not the sim's latency (reported)."""
    import yaml
    from scenario import scenario_path
    d = yaml.safe_load(scenario_path(scenario).read_text())
    d.setdefault("bus", {})["rx_deadline_fraction"] = 0.9
    d["controller"].setdefault("safety", {})["max_stale_ms"] = max(20.0, 10e3 / d["run"]["rate_hz"])
    p = tmp / f"{scenario}-bench.yaml"
    p.write_text(yaml.safe_dump(d))
    return p


def one(scenario: str, record: bool, seconds: float, tmp: Path, relax: bool, live: bool = False) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    robot = "planar3" if scenario.startswith("planar") else "lwa3"
    from scenario import scenario_path
    scenario_file = relaxed(scenario, tmp) if relax else scenario_path(scenario)
    sim_out = (tmp / f"{scenario}-sim.out").open("w+")
    sim = subprocess.Popen([sys.executable, "-m", "sim_target", "--robot", robot, "--bus", BUS, "--scenario",
                            str(scenario_file), "--realtime", *EXTRA], cwd=ROOT, env=env, stdout=sim_out,
                           stderr=subprocess.DEVNULL)
    args = [sys.executable, "-m", "controller", "--scenario", str(scenario_file), "--bus", BUS, "--realtime",
            "--duration", str(seconds), "--no-nric", *EXTRA]
    args += ["--out", str(tmp / f"{scenario}.mcap")] if record else ["--no-log"]
    counts: dict[str, int] = {}
    if live:
        import threading
        args += ["--live", str(LIVE_PORT)]
        stop = threading.Event()
        client = threading.Thread(target=live_client, args=(LIVE_PORT, stop, counts), daemon=True)
        client.start()
    r = subprocess.run(args, cwd=ROOT, env=env, capture_output=True, text=True, timeout=seconds + 120)
    if live:
        stop.set()
        client.join(5)
    sim.send_signal(signal.SIGTERM)
    sim.wait(30)
    sim_out.seek(0)
    sim_line = next((ln for ln in sim_out.read().splitlines() if ln.startswith("sim_target: timing ")), None)
    sim_out.close()
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("controller: timing ")), None)
    if r.returncode != 0 or line is None:
        return {"error": (r.stderr.strip().splitlines() or ["?"])[-1]}
    t = json.loads(line[len("controller: timing "):])
    t["sim"] = json.loads(sim_line[len("sim_target: timing "):]) if sim_line else {}
    stale = next((ln for ln in r.stdout.splitlines() if "stale TPDO uses" in ln), "")
    t["summary"] = stale.split(": ", 2)[-1] if stale else ""
    if live:
        t["live_messages"] = counts
        if not counts:
            return {"error": "the live client received nothing"}
    return t


def ratio_report(scenario: str, res: dict, names=("no log", "recording")) -> None:
    """Recording against no log, per statistic: the ratio of the medians over the completed
    runs and a bootstrap 90% interval of it (resampling runs), so that a difference can be
    told from the run-to-run spread (on a VM the per-run maximum is one stall)."""
    rng = np.random.default_rng(0)
    for key, q in (("wake_late", "p99"), ("wake_late", "max"), ("compute", "p99"), ("compute", "max")):
        a = np.array([t[key][q] for t in res[False] if "error" not in t])
        b = np.array([t[key][q] for t in res[True] if "error" not in t])
        if len(a) < 2 or len(b) < 2:
            print(f"{scenario:16s} {key} {q}: too few completed runs to compare ({len(a)} {names[0]}, {len(b)} {names[1]})")
            continue
        boot = [np.median(rng.choice(b, len(b))) / np.median(rng.choice(a, len(a))) for _ in range(2000)]
        lo, hi = np.percentile(boot, [5, 95])
        print(f"{scenario:16s} {key} {q}: {names[1]} / {names[0]} = {np.median(b) / np.median(a):.2f}x "
              f"(90% bootstrap {lo:.2f}-{hi:.2f}); {names[0]} {np.round(np.sort(a), 1).tolist()}, "
              f"{names[1]} {np.round(np.sort(b), 1).tolist()} us")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--scenario", action="append", help="scenario(s) to run (default planar-friction and lwa3-sinusoid)")
    ap.add_argument("--relaxed", action="store_true",
                    help="receive deadline 0.9 periods and 10 stale cycles (for machines where the defaults fault)")
    ap.add_argument("--no-rt", action="store_true", help="pass --no-rt to the daemon (no SCHED_FIFO/affinity/mlockall)")
    ap.add_argument("--live", action="store_true",
                    help="compare recording with recording + --live and a subscribed client (instead of no log)")
    ap.add_argument("--out-dir", default="/tmp/bench_daemon",
                    help="where the recorded MCAPs go (default /tmp/bench_daemon; /dev/shm takes the disk out)")
    a = ap.parse_args()
    if a.no_rt:
        EXTRA.append("--no-rt")
    if not in_private_netns():
        sys.exit("bench_daemon: run me inside a private network namespace: unshare -n ... (never multicast here)")
    prepare_private_netns()
    tmp = Path(a.out_dir)
    tmp.mkdir(parents=True, exist_ok=True)
    names = ("recording", "live+client") if a.live else ("no log", "recording")
    for scenario in a.scenario or ("planar-friction", "lwa3-sinusoid"):
        res = {True: [], False: []}
        for _ in range(a.repeats):
            for arm in (False, True):  # arm True: recording (or, with --live, recording + live view)
                record = arm or a.live
                t = one(scenario, record, a.seconds, tmp, a.relaxed, live=a.live and arm)
                res[arm].append(t)
                tag = f"{names[arm]:11s}"
                if "error" in t:
                    print(f"{scenario:16s} {tag}  run failed: {t['error']}")
                    continue
                w = t["wake_late"]
                print(f"{scenario:16s} {tag}  wake late p50 {w['p50']:7.1f} us  p99 {w['p99']:7.1f}  max {w['max']:8.1f}"
                      f"   compute p99 {t['compute']['p99']:6.1f} us   misses/10k {t['misses_per_10k']:6.2f}"
                      f"   ({t['cycles']} cycles; rx p99 {t['rx']['p99']:.0f} us)"
                      + (f"   live messages {sum(t['live_messages'].values())}" if "live_messages" in t else ""),
                      flush=True)
                print(f"{'':16s} {'':9s}  per-cycle budget p50/p99 [us]: master: wake late "
                      f"{w['p50']:.0f}/{w['p99']:.0f}, SYNC to last TPDO {t['rx']['p50']:.0f}/{t['rx']['p99']:.0f}, "
                      f"compute + RPDO sends {t['compute']['p50']:.0f}/{t['compute']['p99']:.0f}; sim: "
                      + ", ".join(f"{k} {v['p50']:.0f}/{v['p99']:.0f}" for k, v in t["sim"].items()), flush=True)
        ratio_report(scenario, res, names)
        for arm in (False, True):
            ok = [t for t in res[arm] if "error" not in t]
            if ok:
                med = lambda k, q: np.median([t[k][q] for t in ok])  # noqa: E731
                print(f"{scenario:16s} median {names[arm]}: wake p99 {med('wake_late', 'p99'):.1f} us, "
                      f"max {med('wake_late', 'max'):.1f} us, compute p99 {med('compute', 'p99'):.1f} us, "
                      f"misses/10k {np.median([t['misses_per_10k'] for t in ok]):.2f}")


if __name__ == "__main__":
    main()
