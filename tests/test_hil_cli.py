"""hil CLI with real subprocesses and real files: run, inspect (text, JSON, killed files),
scenarios; impedance identification on a synthetic log with known K and D."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from controller.api import Command, EePose, Internals, JointState, LoopTiming, Wrench
from controller.log_records import cycle_record, internals_record
from logformat.recorder import Recorder
from drivers.master.state import ArmState
from helpers import fd_heartbeat_load, is_heartbeat
from scenario import flatten, controller_view, load_scenario
from logformat.reader import read_log

ROOT = Path(__file__).resolve().parent.parent
TOPICS = {"/arm/measured", "/arm/command", "/arm/nominal", "/ee/wrench", "/ee/pose", "/ee/pose_nominal", "/ee/task",
          "/tf", "/robot_description", "/loop/timing", "/loop/events", "/sim/truth"}


def hil(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("REQUIRE_VCAN", None)
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.parametrize("scenario", ["planar-ideal", "planar-friction", "lwa3-sinusoid", "lwa3-zero-stiffness"])
def test_short_lockstep_run_writes_one_mcap_with_every_topic(tmp_path, scenario):
    out = tmp_path / "run.mcap"
    r = hil("run", scenario, "--duration", "1.0", "--lockstep", "--out", str(out), "--bus", "virtual:t-" + scenario)
    assert r.returncode == 0, r.stderr
    assert f"wrote {out}" in r.stdout
    with out.open("rb") as fh:  # the mcap package's reader, not our code path
        reader = make_reader(fh)
        summary = reader.get_summary()
        counts = {ch.topic: summary.statistics.channel_message_counts.get(cid, 0)
                  for cid, ch in summary.channels.items()}
        schemas = {s.encoding for s in summary.schemas.values()}
    assert set(counts) == TOPICS
    n = round(1.0 * load_scenario(scenario).run.rate_hz)
    assert counts["/arm/measured"] == n
    assert counts["/sim/truth"] in (n, n + 1)  # + the SYNC of the clean stop's hold cycle
    assert schemas == {"jsonschema"}


def test_scenarios_lists_one_line_each():
    r = hil("scenarios")
    assert r.returncode == 0
    lines = r.stdout.strip().splitlines()
    assert {ln.split()[0] for ln in lines} == {"planar-ideal", "planar-friction", "lwa3-sinusoid", "lwa3-zero-stiffness",
                                               "lwa3-contact"}


def test_bad_inputs_exit_2():
    r = hil("run", "nope")
    assert r.returncode == 2 and "unknown scenario 'nope'" in r.stderr
    r = hil("run", "planar-ideal", "--bus", "virtual:x", "--duration", "-1")
    assert r.returncode == 2 and "--duration must be > 0" in r.stderr
    r = hil("inspect", "/nonexistent.mcap")
    assert r.returncode == 2 and "no such log file" in r.stderr


def record_pose(rec: Recorder, k: int, t_ns: int, q, force, p, p_d, v) -> None:
    """One cycle of a synthetic log: the measured end-effector pose and force, zeros elsewhere."""
    z, z3 = np.zeros(len(q)), np.zeros(3)
    pose = EePose(np.asarray(p, float), np.asarray(v, float), np.asarray(p_d, float))
    rec.record(k, t_ns, cycle_record(ArmState(k, np.asarray(q, float), z, z, z3, z3, (), 0),
                                     Wrench(np.asarray(force, float), z3), Command(z, z, z),
                                     LoopTiming(0, 0, 0, False, 0, 0)),
               internals_record(Internals(JointState(z, z), pose, EePose(z3, z3, z3), z, 0)))


def synthetic_log(path: Path, K=(80.0, 1200.0), D=(25.0, 250.0), m=(1.3, 2.1), rate=1000.0, T=12.0,
                  v_noise=0.0, nric: bool | None = None):
    """A log whose measured end effector obeys m a + D v + K e = f per axis (RK4, 10 steps
    per sample), with two frequencies per axis so that k, d and m are separable.
    v_noise [m/s]: white noise on the logged velocity (the TPDOs' quantization)."""
    s = load_scenario("planar-ideal")
    meta = flatten(controller_view(s))
    meta["controller.impedance.stiffness"] = repr(list(K))
    meta["controller.impedance.damping"] = repr(list(D))
    if nric is not None:
        meta["run.nric"] = str(nric)  # as the daemon writes it
    rec = Recorder(path, 3, meta, blocking=True)
    dt = 1.0 / rate
    n = int(T * rate)
    amps, freqs = ((4.0, 2.0), (20.0, 10.0)), ((0.3, 1.1), (0.4, 1.3))

    def force(i, t):
        return sum(A * np.sin(2 * np.pi * f * t) for A, f in zip(amps[i], freqs[i]))

    x = np.zeros((n, 2)); v = np.zeros((n, 2)); F = np.zeros((n, 2))
    for i in range(2):
        def deriv(t, xx, vv):
            return vv, (force(i, t) - D[i] * vv - K[i] * xx) / m[i]
        xi = vi = 0.0
        h = dt / 10
        for k in range(n):
            x[k, i], v[k, i], F[k, i] = xi, vi, force(i, k * dt)
            for j in range(10):
                t = k * dt + j * h
                a1, b1 = deriv(t, xi, vi)
                a2, b2 = deriv(t + h / 2, xi + h / 2 * a1, vi + h / 2 * b1)
                a3, b3 = deriv(t + h / 2, xi + h / 2 * a2, vi + h / 2 * b2)
                a4, b4 = deriv(t + h, xi + h * a3, vi + h * b3)
                xi += h / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
                vi += h / 6 * (b1 + 2 * b2 + 2 * b3 + b4)
    v = v + np.random.default_rng(7).normal(0.0, v_noise, v.shape) if v_noise else v
    q = np.array(s.robot.home)
    for k in range(n):
        record_pose(rec, k, int(k * 1e9 / rate), q, force=[F[k, 0], F[k, 1], 0.0],
                    p=[0.5 + x[k, 0], 0.2 + x[k, 1], 0.0], p_d=[0.5, 0.2, 0.0], v=[v[k, 0], v[k, 1], 0.0])
    assert rec.close()


def test_inspect_json_identifies_known_impedance_within_1_percent(tmp_path):
    p = tmp_path / "synthetic.mcap"
    synthetic_log(p)
    r = hil("inspect", str(p), "--json")
    assert r.returncode == 0, r.stderr
    [res] = json.loads(r.stdout)
    ax = res["impedance"]["axes"]
    for a, (K, D) in (("x", (80.0, 25.0)), ("y", (1200.0, 250.0))):
        assert ax[a]["k"] == pytest.approx(K, rel=0.01) and ax[a]["d"] == pytest.approx(D, rel=0.01)
    assert res["topics"]["/arm/measured"]["count"] == 12000
    assert res["topics"]["/arm/measured"]["rate_hz"] == pytest.approx(1000.0, rel=1e-3)


def test_inspect_smoothing_removes_the_bias_of_a_noisy_velocity(tmp_path):
    """np.gradient of a noisy v makes a an errors-in-variables regressor: unsmoothed, least
    squares shrinks m and k absorbs -m w^2. The default smoothing must keep k within 1%."""
    p = tmp_path / "noisy.mcap"
    synthetic_log(p, v_noise=0.002)
    raw = json.loads(hil("inspect", str(p), "--json", "--smooth", "0").stdout)[0]["impedance"]["axes"]
    res = json.loads(hil("inspect", str(p), "--json").stdout)[0]["impedance"]["axes"]
    assert raw["x"]["m"] < 0.5 * 1.3 and abs(raw["x"]["k_error"]) > 0.02  # the bias is real
    for a, (K, D, m) in (("x", (80.0, 25.0, 1.3)), ("y", (1200.0, 250.0, 2.1))):
        assert res[a]["k"] == pytest.approx(K, rel=0.01) and res[a]["d"] == pytest.approx(D, rel=0.01)
        assert res[a]["m"] == pytest.approx(m, rel=0.1)


def test_inspect_reads_a_killed_runs_file(tmp_path):
    p = tmp_path / "synthetic.mcap"
    synthetic_log(p, T=6.0)
    data = p.read_bytes()
    cut = tmp_path / "killed.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])  # as a SIGKILL would leave it: no summary
    log = read_log(cut)
    assert not log.complete and log.note
    assert 0 < len(log.messages["/arm/measured"]) < 6000
    r = hil("inspect", str(cut))
    assert r.returncode == 0 and "[incomplete]" in r.stdout and "note:" in r.stdout


def test_analysis_reads_a_log_cut_at_any_byte(tmp_path):
    """A killed run's file ends at an arbitrary byte, so its topics end at different cycles
    (the pose, the task velocities and the wrench are messages of their own): the analysis
    uses what all of them have, wherever the cut falls (40 cuts 1% apart)."""
    from hil.analysis import analyze
    p = tmp_path / "synthetic.mcap"
    synthetic_log(p, T=6.0)
    data = p.read_bytes()
    cut = tmp_path / "cut.mcap"
    for k in range(40):
        cut.write_bytes(data[: int(len(data) * (0.40 + 0.01 * k))])
        log = read_log(cut)
        r = analyze(log)
        assert not log.complete and r["cycles"] > 0, k


def test_raw_frames_are_recorded_when_switched_on(tmp_path):
    import yaml
    d = yaml.safe_load((ROOT / "scenario/scenarios/planar-ideal.yaml").read_text())
    d["bus"]["record_frames"] = True
    scen = tmp_path / "frames.yaml"
    scen.write_text(yaml.safe_dump(d))
    out = tmp_path / "run.mcap"
    r = hil("run", str(scen), "--duration", "0.6", "--lockstep", "--out", str(out), "--bus", "virtual:frames")
    assert r.returncode == 0, r.stderr
    log = read_log(out)
    frames = [m for _, m in log.messages["/can/frames"]]
    cyc = [f for f in frames if f["cycle"] == 100]
    ids = {(f["id"], f["direction"]) for f in cyc}
    assert (0x080, "tx") in ids and {(0x201, "tx"), (0x202, "tx"), (0x203, "tx")} <= ids
    assert {(0x181, "rx"), (0x182, "rx"), (0x183, "rx"), (0x190, "rx")} <= ids
    sync = next(f for f in cyc if f["id"] == 0x080)
    assert sync["data"] == "65"  # SYNC counter 101 (cycle 100), hex
    assert len(frames) > 600 * 8
    # (off by default: the shipped scenarios' logs have exactly TOPICS, without /can/frames)


def test_plot_and_overlay_write_pngs_with_the_expected_axes(tmp_path):
    from hil.plot import plot_logs
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    synthetic_log(a, T=4.0)
    synthetic_log(b, K=(40.0, 900.0), T=4.0)
    png, axes = plot_logs([read_log(a), read_log(b)], tmp_path / "overlay.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert [x[:2] for x in axes] == [("displacement e_x [mm]", "force f_x [N]"), ("displacement e_y [mm]", "force f_y [N]"),
                                     ("time [s]", "e_x [mm]"), ("time [s]", "e_y [mm]")]
    assert all(x[2] == 3 for x in axes)  # two runs overlaid + the ideal
    r = hil("inspect", str(a), "--plot", str(tmp_path / "one.png"))
    assert r.returncode == 0 and (tmp_path / "one.png").stat().st_size > 10_000


def _processes_mentioning(token: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if token.encode() in (d / "cmdline").read_bytes():
                    pids.append(int(d.name))
            except OSError:
                pass
    return pids


def test_ctrl_c_during_hil_run_stops_cleanly_and_leaves_no_process(tmp_path):
    import signal
    import time
    out = tmp_path / "interrupted.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "hil", "run", "planar-friction", "--duration", "600", "--lockstep",
                          "--bus", "virtual:ctrlc", "--out", str(out)], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in p.stderr:  # progress is on stderr
        if "t =    1.0 / 600 s simulated" in line:
            break
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    assert "stopped by SIGINT" in stderr and f"wrote {out}" in stdout
    time.sleep(0.5)
    assert _processes_mentioning(str(out)) == []  # the recorder child is gone too
    log = read_log(out)
    assert log.complete and log.messages["/loop/events"][-1][1]["message"] == "clean stop: stopped by SIGINT"


def push_log(path: Path, D=30.0, m=6.0, rate=333.0, T=10.0, stuck=False):
    """Zero stiffness along x: m a + D v = f for pushes of +2 N at 1-2 s and -2 N at 5-6 s
    (the arm stays where each push left it); ``stuck``: friction holds x at 0 throughout.
    y obeys a stiff spring under a sinusoid, so that it is identifiable."""
    s = load_scenario("lwa3-zero-stiffness")
    meta = flatten(controller_view(s))
    meta["run.rate_hz"] = repr(rate)
    rec = Recorder(path, 7, meta, blocking=True)
    dt, n = 1.0 / rate, int(T * rate)
    x = v = 0.0
    q = np.array(s.robot.home)
    for k in range(n):
        t = k * dt
        fx = 2.0 * ((1.0 <= t < 2.0) - (5.0 <= t < 6.0))
        fy = 10.0 * np.sin(2 * np.pi * 0.3 * t)
        if not stuck:
            v += dt * (fx - D * v) / m
            x += dt * v
        y = fy / 1000.0
        record_pose(rec, k, int(k * 1e9 / rate), q, force=[fx, fy, 0.0],
                    p=[x, 0.5 + y, 0.4], p_d=[0.0, 0.5, 0.4], v=[v, 0.0, 0.0])
    assert rec.close()


def test_zero_stiffness_push_holds_and_a_stuck_axis(tmp_path):
    from hil.reproduce import push_holds
    p = tmp_path / "push.mcap"
    push_log(p)
    holds = push_holds(read_log(p))
    moved = [h for h in holds if abs(h[2]) > 0.01]
    assert len(moved) == 1  # after the first push (2 N / 30 N s/m * 1 s ~ 6 cm); the second returns it
    t0, t1, e0, e1 = moved[0]
    assert 2.0 < t0 < 3.5 and t1 > 4.5 and e0 == pytest.approx(2.0 / 30.0, rel=0.15) and e1 == pytest.approx(e0, rel=0.01)
    s = tmp_path / "stuck.mcap"
    push_log(s, stuck=True)
    r = hil("inspect", str(s), "--json")
    assert r.returncode == 0, r.stderr
    ax = json.loads(r.stdout)[0]["impedance"]["axes"]
    assert ax["x"]["stuck"] and ax["x"]["k"] is None and "did not move" in ax["x"]["note"]
    assert not ax["y"].get("stuck") and ax["y"]["k"] is not None
    assert "did not move" in hil("inspect", str(s)).stdout


def test_can_fd_run_at_1khz_and_inspect_report_the_fd_load(tmp_path):
    """hil run on the CAN FD profile (lock-step, lwa3 at 1 kHz): every frame in the log is
    the FD profile's (the arm RPDO of 32 bytes, no RPDO1s; the arm hub's one TPDO of 64
    bytes, no joint TPDO1s), and hil inspect reports the FD model load and the load
    measured from the recorded frames beside it."""
    out = tmp_path / "fd.mcap"
    r = hil("run", "lwa3-sinusoid", "--lockstep", "--set", "bus.fd=true", "--set", "run.rate_hz=1000",
            "--duration", "0.8", "--record-frames", "--out", str(out), "--bus", "virtual:fd-run")
    assert r.returncode == 0, r.stderr
    assert "bus load 38.9% worst-case stuffing" in r.stdout and "CAN FD data phase at 5 Mbit/s" in r.stdout
    log = read_log(out)
    # heartbeats (0x701..0x77F) are produced every 100 ms of wall time, so they fall into
    # whichever cycles the machine's speed puts them in: the cyclic frames without them
    cyc = [m for _, m in log.messages["/can/frames"] if m["cycle"] == 500 and not is_heartbeat(m["id"])]
    assert {(f["id"], len(f["data"]) // 2) for f in cyc if f["direction"] == "tx"} == {(0x080, 1), (0x1F0, 32)}
    assert {(f["id"], len(f["data"]) // 2) for f in cyc if f["direction"] == "rx"} == {(0x1A0, 64), (0x190, 8)} | (
        {(0x290, 8)} if any(f["id"] == 0x290 for f in cyc) else set())
    r = hil("inspect", str(out), "--json")
    assert r.returncode == 0, r.stderr
    load = json.loads(r.stdout)[0]["bus_load"]
    assert load["worst_case"] == pytest.approx(0.38855, abs=1e-4) and "CAN FD" in load["text"]
    assert load["measured"]["source"] == "/can/frames"
    # measured = the model's cyclic load + the heartbeats the run's wall time produced (each a
    # 1-byte FD frame) + the clean stop's SDOs (< 0.004), - the first cycle's gap
    hb, hb_load = fd_heartbeat_load(log, load["measured"]["duration_s"])
    assert load["measured"]["load_worst"] == pytest.approx(0.38855 + hb_load, abs=0.006), hb
    # the frames leave the log as FD frames (candump: '##' with the BRS flag)
    r = hil("export", str(out), "--format", "candump", "--out", str(tmp_path / "fd.log"))
    assert r.returncode == 0, r.stderr
    lines = (tmp_path / "fd.log").read_text().splitlines()
    assert all(ln.split()[2].split("##")[1][:1] == "1" for ln in lines)  # every frame FD, flags: BRS
    assert sum(1 for ln in lines if ln.split()[2].startswith("1F0##1")) >= 700
