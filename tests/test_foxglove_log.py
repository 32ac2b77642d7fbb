"""The log as Foxglove and other MCAP tools see it (issue 18, DESIGN 3.7): an independent
reader (Node: @mcap/core reads, @mcap/support decompresses, ajv validates every message
against its channel's JSON Schema) decodes every channel of a fresh run's log; the pose,
transform and log channels carry Foxglove's schema names and their content is right (the
orientation against the controller's own FK, every URDF link on /tf at 50 Hz); log times
are wall-clock (epoch start + cycle x period in lock-step) with the start as metadata and
the cycle in every message; and files of the format before still read alike."""
from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

import logformat as lf
from scenario import load_scenario
from logformat.reader import read_log
from test_hil_cli import ROOT, hil

NODE_DIR = ROOT / "tests" / "mcap_reader_node"


@pytest.fixture(scope="module")
def node_reader():
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("node/npm not installed (apt-get install nodejs npm)")
    if not (NODE_DIR / "node_modules" / "@mcap" / "core").is_dir():
        r = subprocess.run(["npm", "ci", "--no-audit", "--no-fund"], cwd=NODE_DIR, capture_output=True, text=True,
                           timeout=600)
        assert r.returncode == 0, r.stderr

    def read(path: Path) -> dict:
        r = subprocess.run(["node", str(NODE_DIR / "read.mjs"), str(path)], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        return json.loads(r.stdout)
    return read


@pytest.fixture(scope="module")
def lwa3_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("fx") / "lwa3.mcap"
    before = time.time_ns()
    r = hil("run", "lwa3-sinusoid", "--duration", "1.0", "--lockstep", "--out", str(out), "--bus", "virtual:fx-lwa3")
    assert r.returncode == 0, r.stderr
    return out, before, time.time_ns()


def test_an_independent_reader_decodes_every_channel_and_foxglove_schemas_are_named(lwa3_run, node_reader):
    out, _, _ = lwa3_run
    d = node_reader(out)
    topics = d["topics"]
    assert set(topics) == {"/arm/measured", "/arm/command", "/arm/nominal", "/ee/wrench", "/ee/pose", "/ee/pose_nominal",
                           "/ee/task", "/tf", "/loop/timing", "/loop/events", "/robot_description", "/sim/truth"}
    for name, t in topics.items():
        assert t["error"] is None and t["count"] > 0 and t["decoded"] == t["count"], (name, t)
    assert {n: topics[n]["schema"] for n in ("/ee/pose", "/ee/pose_nominal", "/tf", "/loop/events")} == {
        "/ee/pose": "foxglove.PoseInFrame", "/ee/pose_nominal": "foxglove.PoseInFrame",
        "/tf": "foxglove.FrameTransforms", "/loop/events": "foxglove.Log"}
    assert topics["/robot_description"]["schema"] == "std_msgs/String"
    urdf = Path(load_scenario("lwa3-sinusoid").robot.urdf_path).read_text()
    assert topics["/robot_description"]["first"] == {"data_chars": len(urdf)}
    assert [a["name"] for a in d["attachments"]] == ["lwa3.urdf"]
    last = topics["/loop/events"]["last"]
    assert last["level"] == 2 and last["message"].startswith("clean stop") and last["name"] == "controller"


def _rot(x, y, z, w) -> np.ndarray:
    """The rotation matrix of a unit quaternion (x, y, z, w)."""
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def test_poses_and_transforms_agree_with_the_controllers_kinematics(lwa3_run):
    from controller.nominal_model import NominalModel
    out, _, _ = lwa3_run
    log = read_log(out)
    scen = load_scenario("lwa3-sinusoid")
    nm = NominalModel(scen.robot.urdf_path, 3)
    meas = {m["cycle"]: m["q"] for _, m in log.messages["/arm/measured"]}
    for _, m in log.messages["/ee/pose"][::97]:
        assert m["frame_id"] == "base"
        q = np.array(meas[m["cycle"]])
        np.testing.assert_allclose(lf.pose_position(m), nm.ee_position(q), atol=1e-9)
        # the rotation matrix of the quaternion (x, y, z, w) is the FK's
        np.testing.assert_allclose(_rot(*lf.pose_orientation(m)), nm.ee_rotation(q), atol=1e-9)
    tf = log.messages["/tf"]
    n = len(log.messages["/arm/measured"])
    every = round(scen.run.rate_hz / lf.TF_HZ)
    assert [m["cycle"] for _, m in tf] == list(range(0, n, every))  # decimated to 50 Hz
    chain = ["base"] + [f"link{i}" for i in range(1, 8)] + ["ee"]  # the LWA3 URDF's tree: a chain
    for _, m in tf:
        assert [(t["parent_frame_id"], t["child_frame_id"]) for t in m["transforms"]] == list(zip(chain, chain[1:]))
    # composing the tree from base to ee gives the FK of the measured q
    p, R = np.zeros(3), np.eye(3)
    for t in tf[-1][1]["transforms"]:
        p = p + R @ np.array([t["translation"][k] for k in "xyz"])
        R = R @ _rot(*(t["rotation"][k] for k in "xyzw"))
    q = np.array(meas[tf[-1][1]["cycle"]])
    np.testing.assert_allclose(p, nm.ee_position(q), atol=1e-9)
    np.testing.assert_allclose(R, nm.ee_rotation(q), atol=1e-9)


def test_log_times_are_wall_clock_with_the_start_in_metadata_and_the_cycle_in_every_message(lwa3_run):
    out, before, after = lwa3_run
    period = load_scenario("lwa3-sinusoid").run.period_ns
    with out.open("rb") as fh:
        reader = make_reader(fh)
        clock = next(m.metadata for m in reader.iter_metadata() if m.name == "clock")
        t0 = int(clock["t0_epoch_ns"])
        assert before < t0 < after and clock["t0_utc"].startswith(time.strftime("%Y-%m-%d", time.gmtime(t0 / 1e9)))
        per_topic: dict[str, list] = {}
        for _, ch, m in reader.iter_messages():
            per_topic.setdefault(ch.topic, []).append((m.log_time, json.loads(m.data)))
    for topic, msgs in per_topic.items():
        if topic == "/robot_description":  # once, before the first cycle: the URDF, not a cycle's
            assert len(msgs) == 1 and msgs[0][0] <= t0
            continue
        assert all(isinstance(m["cycle"], int) for _, m in msgs), topic
        if topic in ("/loop/events",):
            continue
        # lock-step: exactly the epoch start + cycle x period (the truth merged onto it too)
        assert all(t == t0 + m["cycle"] * period for t, m in msgs), topic
    pose = per_topic["/ee/pose"][5]
    assert pose[1]["timestamp"] == {"sec": pose[0] // 10**9, "nsec": pose[0] % 10**9}


def _to_old_format(src: Path, dst: Path) -> None:
    """The file as the recorder wrote it before issue 18: /ee/pose and /ee/pose_nominal in
    the project's own schemas (with p_D and the velocities), lwa3_hil.Event with string
    levels, no /ee/task, /tf or /robot_description, log times from 0."""
    old = {"/ee/pose": ("lwa3_hil.EePose", ("position", "position_desired", "velocity")),
           "/ee/pose_nominal": ("lwa3_hil.EePoseNominal", ("position", "velocity")),
           "/loop/events": ("lwa3_hil.Event", ("level", "text"))}
    with src.open("rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        t0 = int(meta["clock"].pop("t0_epoch_ns"))
        task = {}
        msgs = []
        for sch, ch, m in reader.iter_messages():
            d = json.loads(m.data)
            if ch.topic == "/ee/task":
                task[d["cycle"]] = d
            msgs.append((sch, ch, m, d))
    with dst.open("wb") as fo:
        w = Writer(fo, compression=CompressionType.ZSTD)
        w.start()
        chans = {}
        for cid, ch in summary.channels.items():
            if ch.topic in ("/ee/task", "/tf", "/robot_description"):
                continue
            s = summary.schemas[ch.schema_id]
            title, fields = old.get(ch.topic, (s.name, None))
            data = json.dumps({"title": title, "type": "object", "properties": {f: {} for f in ("cycle", *fields)}}
                              ).encode() if fields else s.data
            chans[ch.topic] = w.register_channel(ch.topic, "json", w.register_schema(title, "jsonschema", data))
        for name, md in meta.items():
            w.add_metadata(name, md)
        for _, ch, m, d in msgs:
            if ch.topic not in chans:
                continue
            c = d["cycle"]
            if ch.topic == "/ee/pose":
                d = {"cycle": c, "position": lf.pose_position(d), "position_desired": task[c]["position_desired"],
                     "velocity": task[c]["velocity"]}
            elif ch.topic == "/ee/pose_nominal":
                d = {"cycle": c, "position": lf.pose_position(d), "velocity": task[c]["velocity_nominal"]}
            elif ch.topic == "/loop/events":
                level, text = lf.event_of(d)
                d = {"cycle": c, "level": level, "text": text}
            w.add_message(chans[ch.topic], log_time=m.log_time - t0, publish_time=m.log_time - t0,
                          data=json.dumps(d).encode())
        w.finish()


def test_files_of_the_format_before_read_alike_in_inspect_and_plot(tmp_path):
    new = tmp_path / "new.mcap"
    r = hil("run", "planar-ideal", "--duration", "2.8", "--lockstep", "--out", str(new), "--bus", "virtual:fx-old")
    assert r.returncode == 0, r.stderr
    old = tmp_path / "old.mcap"
    _to_old_format(new, old)
    assert read_log(old).messages["/ee/pose"][0][1].keys() == {"cycle", "position", "position_desired", "velocity"}
    a, b = (json.loads(hil("inspect", str(p), "--json").stdout)[0] for p in (new, old))
    assert a["impedance"]["axes"]["x"]["k"] is not None
    assert a["impedance"] == b["impedance"] and a["cycles"] == b["cycles"] and a["timing_us"] == b["timing_us"]
    from hil.plot import plot_logs
    _, axes_new = plot_logs([read_log(new)], tmp_path / "new.png")
    _, axes_old = plot_logs([read_log(old)], tmp_path / "old.png")
    assert [x[:3] for x in axes_new] == [x[:3] for x in axes_old]
    log = read_log(old)
    assert lf.event_of(log.messages["/loop/events"][-1][1])[1].startswith("clean stop")
