"""``hil sweep``: the sweep file's validation, the points, and real sweeps through the CLI
on both engines (a real process pool, a real local Ray cluster): rows, resume, a worker
killed with kill -9, the same rows from both engines.

Runs are 2.5 s: the identification window starts 1.5 s in (tare + transient) and needs
1 s, so a 2 s run has no identified k to compare."""
from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from scenario import ConfigError
from logformat.reader import read_log
from hil.sweep import RAY_SINGLE_NODE_ENV, load_sweep

ROOT = Path(__file__).resolve().parent.parent

SWEEP4 = """\
scenario: planar-friction
duration_s: 2.5
grid:
  controller.nric.gamma: [0.2, 0.3]
seeds: [0]
compensation: [nric, none]
"""
"""the 4-point sweep both engines run"""

SWEEP_KILL = """\
scenario: planar-friction
duration_s: 4
seeds: [0, 1, 2]
"""
"""3 points of 4 s (seconds of wall each): the first is killed as soon as its process is seen"""


def hil(*args, timeout=300, **kw):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "hil", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout, **kw)


def _file(tmp_path, text, name="sweep.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _rows(out: Path) -> list[dict]:
    return json.loads((out / "results.json").read_text())


# --------------------------------------------------------------------------- the file

def test_points_are_the_product(tmp_path):
    sw = load_sweep(_file(tmp_path, """\
scenario: planar-friction
duration_s: 3
grid:
  controller.nric.gamma: [0.2, 0.3]
  plant.mass_scale: [1.0, 1.1, 1.2]
random:
  samples: 2
  seed: 7
  plant.friction.0.coulomb: [0.01, 0.02]
  run.tare_s: [0, 1]
seeds: [0, 1]
compensation: [nric, none]
"""))
    assert len(sw.points) == 2 * 3 * 2 * 2 * 2
    assert sw.keys == ("controller.nric.gamma", "plant.mass_scale", "plant.friction.0.coulomb", "run.tare_s")
    assert len({p.id for p in sw.points}) == len(sw.points)
    p0 = sw.points[0]
    assert (p0.values["controller.nric.gamma"], p0.values["plant.mass_scale"], p0.seed, p0.compensation) == (0.2, 1.0, 0, "nric")
    coulombs = {p.values["plant.friction.0.coulomb"] for p in sw.points}
    tares = {p.values["run.tare_s"] for p in sw.points}
    assert len(coulombs) == 2 and all(0.01 <= c <= 0.02 for c in coulombs)
    assert tares <= {0, 1} and all(isinstance(t, int) for t in tares)  # integer bounds: integer draws
    assert all(p.duration_s == 3.0 for p in sw.points)
    again = load_sweep(tmp_path / "sweep.yaml")  # the random draws are the seed's, every time
    assert [p.id for p in again.points] == [p.id for p in sw.points]


@pytest.mark.parametrize("body, where, expected", [
    ("scenario: planar-friction\ngrid:\n  controller.nric.gama: [0.2]\n", "grid controller.nric.gama=0.2",
     "controller.nric.gama: unknown key"),
    ("scenario: planar-friction\ngrid:\n  controller.nric.gamma:\n    - 0.2\n    - -1\n", "sweep.yaml:5: grid",
     "controller.nric.gamma: expected a value > 0.0, got -1.0"),
    ("scenario: planar-friction\ngrid:\n  controller.nric.gamma: 0.2\n", "sweep.yaml:3: grid.controller.nric.gamma",
     "expected a non-empty list"),
    ("scenario: planar-friction\nrandom:\n  samples: 2\n  plant.mass_scale: [2, 1]\n",
     "sweep.yaml:4: random.plant.mass_scale", "expected [low, high] numbers with low <= high"),
    ("scenario: planar-friction\nrandom:\n  plant.mass_scale: [1, 2]\n", "sweep.yaml:3: random.samples",
     "missing required key"),
    ("scenario: planar-friction\ncompensation: [pid]\n", "sweep.yaml:2: compensation", "unknown compensation 'pid'"),
    ("scenario: planar-friction\ngrid:\n  run.seed: [1, 2]\n", "sweep.yaml:3: grid.run.seed", "set by the sweep's seeds key"),
    ("scenario: planar-friction\nseed: [1]\n", "sweep.yaml:2: seed", "unknown key; expected one of"),
    ("scenario: nope\n", "sweep.yaml:1: scenario", "unknown scenario 'nope': expected one of"),
    ("scenario: nope.yaml\n", "sweep.yaml:1: scenario", "nope.yaml: file not found"),
    ("scenario: planar-friction\nduration_s: 0.2\n", "planar-friction.yaml", "run.tare_s: expected less than"),
    ("scenario: planar-friction\ngrid:\n  plant.mass_scale: [1.0, 1.0]\n", "sweep.yaml", "are the same run"),
    ("scenario: planar-friction\ntuned: planar-frictio\n", "sweep.yaml:2: tuned",
     "expected planar-frictio with the keys controller.nric.k_p, controller.dob.bandwidth_hz, got None"),
    ("scenario: planar-friction\ntuned: [planar-friction]\n", "sweep.yaml:2: tuned",
     "expected an arm of tuned.yaml (whose tuned gains every point runs at), got ['planar-friction']"),
])
def test_bad_sweep_file_names_file_line_key(tmp_path, body, where, expected):
    with pytest.raises(ConfigError) as e:
        load_sweep(_file(tmp_path, body))
    msg = str(e.value)
    assert where in msg and expected in msg, msg


def test_tuned_runs_every_point_at_the_gains_hil_tune_chose_and_the_grid_keeps_its_own(tmp_path):
    import yaml
    from hil.tuning import TUNED_FILE
    chosen = yaml.safe_load(TUNED_FILE.read_text())["planar-friction"]
    sw = load_sweep(_file(tmp_path, "scenario: planar-friction\ntuned: planar-friction\ngrid:\n"
                                    "  controller.dob.bandwidth_hz: [5.0, 10.0]\ncompensation: [nric, dob]\n"))
    assert sw.keys == ("controller.dob.bandwidth_hz", "controller.nric.k_p")  # in the rows, the grid's first
    assert [p.values["controller.dob.bandwidth_hz"] for p in sw.points] == [5.0, 5.0, 10.0, 10.0]
    assert all(p.values["controller.nric.k_p"] == chosen["controller.nric.k_p"] for p in sw.points)
    from scenario import load_scenario
    s = load_scenario(sw.points[0].scenario, sw.points[0].overrides)
    assert list(s.controller.nric.k_p) == chosen["controller.nric.k_p"] and s.controller.dob.bandwidth_hz == 5.0
    assert chosen["controller.nric.k_p"] != list(load_scenario("planar-friction").controller.nric.k_p)


def test_bad_sweep_exits_2_before_any_run(tmp_path):
    out = tmp_path / "out"
    r = hil("sweep", str(_file(tmp_path, "scenario: planar-friction\ngrid:\n  plant.mass_scale: [1.0, 0]\n")),
            "--out", str(out))
    assert r.returncode == 2, r.stderr
    assert "plant.mass_scale: expected a value > 0.0, got 0" in r.stderr
    assert not out.exists()
    r = hil("sweep", str(_file(tmp_path, SWEEP4)), "--jobs", "0", "--out", str(out))
    assert r.returncode == 2 and "--jobs must be >= 1" in r.stderr


def test_shipped_sweep_loads():
    sw = load_sweep("planar-friction-gamma")
    assert len(sw.points) == 48 and {p.compensation for p in sw.points} == {"nric", "none"}


def test_a_non_finite_figure_is_an_empty_cell_not_the_end_of_the_sweep(tmp_path):
    """A point whose analysis gives NaN (e.g. the RMS of a log with null samples) writes its
    row with an empty cell; results.json is strict JSON (no NaN)."""
    import json as js

    from hil.sweep import columns, make_row, write_results
    sw = load_sweep("planar-friction-gamma")
    p = sw.points[0]
    part = {"status": "ok", "exit_code": 0, "reason": "done", "rms_vs_ideal_m_x": float("nan"),
            "k_x": float("inf"), "k_y": 998.0}
    row = make_row(sw, p, part, tmp_path / "runs", tmp_path)
    assert row["rms_vs_ideal_m_x"] is None and row["k_x"] is None and row["k_y"] == 998.0
    write_results(tmp_path, columns(sw), [row])
    rows = js.loads((tmp_path / "results.json").read_text())
    assert rows[0]["rms_vs_ideal_m_x"] is None and rows[0]["k_y"] == 998.0


def test_ray_missing_exits_2_saying_how_to_install(tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"  # import ray -> ImportError, as if not installed
            "from hil.cli import main; sys.exit(main(sys.argv[1:]))")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-c", code, "sweep", str(_file(tmp_path, SWEEP4)), "--engine", "ray",
                        "--out", str(tmp_path / "out")], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    assert "Ray is not installed" in r.stderr and "pip install" in r.stderr


# --------------------------------------------------------------------------- real sweeps

@pytest.fixture(scope="module")
def local4(tmp_path_factory):
    d = tmp_path_factory.mktemp("local4")
    sweep = _file(d, SWEEP4)
    r = hil("sweep", str(sweep), "--jobs", "2", "--out", str(d / "out"))
    return sweep, d / "out", r


def test_local_sweep_rows_logs_summary(local4):
    _, out, r = local4
    assert r.returncode == 0, r.stderr
    rows = _rows(out)
    assert [x["index"] for x in rows] == [0, 1, 2, 3]
    assert [(x["controller.nric.gamma"], x["compensation"]) for x in rows] == [
        (0.2, "nric"), (0.2, "none"), (0.3, "nric"), (0.3, "none")]
    for x in rows:
        assert x["status"] == "ok" and x["exit_code"] == 0 and x["cycles"] == 2500, x
        assert x["k_desired_x"] == 50.0 and x["k_desired_y"] == 1000.0
        assert x["k_error_x"] == pytest.approx((x["k_x"] - 50.0) / 50.0, abs=1e-4)
        assert read_log(out / x["log"]).metadata["config"]["run.compensation"] == x["compensation"]
    # the paper's claim in the rows: NRIC brings K_y within 10%, impedance control alone misses it by far
    assert all(abs(x["k_error_y"]) < 0.10 for x in rows if x["compensation"] == "nric")
    assert all(abs(x["k_error_y"]) > 0.5 for x in rows if x["compensation"] == "none")
    with (out / "results.csv").open() as fh:
        import csv
        csv_rows = list(csv.DictReader(fh))
    assert list(csv_rows[0]) == list(rows[0])  # keyed the same in both
    for c, j in zip(csv_rows, rows):
        for k, v in j.items():
            assert c[k] == ("" if v is None else str(v)), k
    assert (out / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "summary.md").read_text()
    assert md.count("\n| ") == 1 + 4 and md in r.stdout + "\n"
    assert "ETA" in r.stderr and "4/4 points" in r.stderr


def test_rerun_skips_done_points(local4):
    sweep, out, _ = local4
    before = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.mcap")}
    r = hil("sweep", str(sweep), "--jobs", "2", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "(4 already done" in r.stderr
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("*.mcap")} == before


def _children(pid: int) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def _ppid(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


def _kill_first_point(proc: subprocess.Popen, find) -> int:
    """kill -9 the first point's process as soon as it is found (its run takes seconds)."""
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and proc.poll() is None:
        pid = find()
        if pid:
            os.kill(pid, signal.SIGKILL)
            return pid
        time.sleep(0.02)
    raise AssertionError("no point process found")


def _sweep_popen(sweep: Path, out: Path, *args) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    return subprocess.Popen([sys.executable, "-m", "hil", "sweep", str(sweep), "--jobs", "1", "--out", str(out), *args],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _check_killed(proc, out, lost_reason):
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode == 1, stderr  # a point did not finish: the rerun retries it
    rows = _rows(out)
    assert [x["status"] for x in rows] == ["lost", "ok", "ok"], rows
    assert lost_reason in rows[0]["reason"]
    assert "point 0" in stderr and "lost" in stderr
    return stderr


def test_local_worker_killed_is_one_lost_row_and_resumes(tmp_path):
    sweep, out = _file(tmp_path, SWEEP_KILL), tmp_path / "out"
    proc = _sweep_popen(sweep, out)
    # the driver's direct children are the points' processes (their recorders are grandchildren)
    _kill_first_point(proc, lambda: next(iter(_children(proc.pid)), None))
    _check_killed(proc, out, "killed by SIGKILL")
    r = hil("sweep", str(sweep), "--jobs", "1", "--out", str(out), "--no-logs")
    assert r.returncode == 0, r.stderr
    assert "(2 already done" in r.stderr and "1/3" not in r.stderr
    rows = _rows(out)
    assert [x["status"] for x in rows] == ["ok", "ok", "ok"]
    # --no-logs: the retried point's log (and the killed run's partial one) deleted, the others kept
    assert rows[0]["log"] is None and not list((out / "runs").glob(f"{rows[0]['point']}.*"))
    assert all((out / x["log"]).is_file() for x in rows[1:])


# --------------------------------------------------------------------------- Ray

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head(tmp_path_factory):
    """One local Ray cluster for the module (``ray start --head --block``, ended by its process group)."""
    pytest.importorskip("ray")
    with pytest.MonkeyPatch.context() as mp:
        yield from _ray_head(tmp_path_factory.mktemp("ray"), mp)


def _ray_head(tmp: Path, mp: pytest.MonkeyPatch):
    port = _free_port()
    ray_bin = Path(sys.executable).parent / "ray"
    log = tmp / "ray-start.log"
    # Ray 2.5x+ runs a cluster with token authentication, and `ray start` refuses to make the
    # token (every node needs the same one; `ray.init` makes one for its own local cluster):
    # this cluster's token in a file of its own, named to the head and, through the environment
    # the hil processes inherit, to the sweep's driver (a fresh home has no ~/.ray/auth_token)
    token = tmp / "auth_token"
    token.write_text(secrets.token_hex(32))
    token.chmod(0o600)
    mp.setenv("RAY_AUTH_TOKEN_PATH", str(token))
    with open(log, "wb") as out:  # ray's own words, for the failure message if it does not start
        proc = subprocess.Popen([str(ray_bin), "start", "--head", "--block", "--num-cpus", "2", "--port", str(port),
                                 "--node-ip-address", "127.0.0.1", "--include-dashboard", "false",
                                 "--disable-usage-stats"],
                                stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                                env=dict(os.environ, **RAY_SINGLE_NODE_ENV))  # on 127.0.0.1 (not resolved away)
    address = f"127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert proc.poll() is None, (f"ray start --head exited {proc.returncode}; it said:\n"
                                             f"{log.read_text(errors='replace')[-4000:]}")
                time.sleep(0.5)
        yield address
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(5)  # its monitor loop may take longer to notice; what is left gets SIGKILL
        except subprocess.TimeoutExpired:
            pass
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()


def test_ray_gives_the_same_rows_as_local(local4, ray_head, tmp_path):
    sweep, local_out, r0 = local4
    assert r0.returncode == 0, r0.stderr
    out = tmp_path / "ray"
    r = hil("sweep", str(sweep), "--engine", "ray", "--address", ray_head, "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert f"ray engine, cluster at {ray_head} on 127.0.0.1 with" in r.stderr
    a, b = _rows(local_out), _rows(out)
    assert len(a) == len(b) == 4
    for x, y in zip(a, b):
        x.pop("wall_s"), y.pop("wall_s")
        assert x == y
    for x in b:  # the driver wrote each worker's log
        assert read_log(out / x["log"]).complete


def test_ray_worker_killed_is_one_lost_row(tmp_path):
    """On a local cluster the sweep starts itself (--jobs 1: one worker, point 0 first)."""
    pytest.importorskip("ray")
    sweep, out = _file(tmp_path, SWEEP_KILL), tmp_path / "out"
    proc = _sweep_popen(sweep, out, "--engine", "ray")

    def find():  # the Ray worker running a point (its title), not its recorder child (forked, same title)
        for d in Path("/proc").iterdir():
            if d.name.isdigit() and _cmdline(int(d.name)).startswith("ray::_ray_point"):
                pid = int(d.name)
                try:
                    if not _cmdline(_ppid(pid)).startswith("ray::_ray_point"):
                        return pid
                except OSError:
                    continue
        return None
    _kill_first_point(proc, find)
    stderr = _check_killed(proc, out, "Ray worker died")
    assert "a local cluster on 127.0.0.1 with" in stderr  # loopback only (LOOPBACK), no other address


def test_summary_figure_and_table_for_random_and_list_keys(tmp_path):
    """summary.png and summary.md from rows of a sweep with a list-valued grid key and a
    random key (no runs: the rows' identified values are given)."""
    from hil.sweep import make_row, summary_markdown, summary_plot
    sw = load_sweep(_file(tmp_path, """\
scenario: planar-friction
grid:
  controller.impedance.stiffness: [[50, 1000], [60, 900]]
random: {samples: 2, seed: 3, plant.mass_scale: [0.9, 1.2]}
seeds: [0, 1]
compensation: [nric, none]
"""))
    rows = []
    for p in sw.points:
        part = {"status": "ok" if p.index % 7 else "fault", "exit_code": 0 if p.index % 7 else 1,
                "reason": "duration 10 s reached" if p.index % 7 else "velocity limit", "stuck": "",
                "k_error_x": 0.01 * p.seed, "k_error_y": None if p.compensation == "none" else -0.02}
        rows.append(make_row(sw, p, part, tmp_path, tmp_path))
    png = summary_plot(sw, rows, tmp_path / "summary.png")
    assert png is not None and png.read_bytes()[:4] == b"\x89PNG"
    md = summary_markdown(sw, rows)
    assert md.count("\n| ") == 1 + len(sw.points)
    assert "## Points without a result" in md and "fault: velocity limit" in md
    assert "[50, 1000]" in md
    assert summary_plot(sw, [dict(r, status="lost") for r in rows], tmp_path / "none.png") is None
