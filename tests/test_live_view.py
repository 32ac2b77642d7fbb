"""The live view (``hil run --live PORT``): during a lock-step run a WebSocket client
speaking the Foxglove WebSocket protocol (v1 message format: serverInfo, advertise,
subscribe, binary message data) subscribes to /ee/pose and /ee/wrench and decodes them by
the advertised schemas, decimated to about 50 Hz of wall time; the log still gets every
cycle. The SDK (foxglove-sdk >= 0.2x) negotiates the protocol under its current name
``foxglove.sdk.v1``, which Foxglove states is the same protocol as ``foxglove.websocket.v1``;
the client offers both."""
from __future__ import annotations

import asyncio
import json
import os
import socket
import struct
import subprocess
import sys
import time

import pytest

from logformat.reader import read_log
from test_hil_cli import ROOT, hil

websockets = pytest.importorskip("websockets")
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
OP_MESSAGE_DATA = 0x01  # binary: opcode, subscription id (u32 LE), log time (u64 LE ns), payload


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _watch(port: int, want: int, deadline_s: float) -> tuple[str, dict, dict[str, list]]:
    t_end = time.monotonic() + deadline_s
    while True:  # the server starts with the recorder, after the scenario is loaded
        try:
            ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS)
            break
        except OSError:
            if time.monotonic() > t_end:
                raise
            await asyncio.sleep(0.1)
    async with ws:
        info, channels = None, {}
        while not channels:
            m = json.loads(await ws.recv())
            if m["op"] == "serverInfo":
                info = m
            elif m["op"] == "advertise":
                channels = {c["topic"]: c for c in m["channels"]}
        topics = ["/ee/pose", "/ee/wrench"]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
            {"id": i, "channelId": channels[t]["id"]} for i, t in enumerate(topics)]}))
        got: dict[str, list] = {t: [] for t in topics}
        while min(map(len, got.values())) < want:
            data = await asyncio.wait_for(ws.recv(), max(0.1, t_end - time.monotonic()))
            if isinstance(data, bytes) and data[0] == OP_MESSAGE_DATA:
                sid, t_ns = struct.unpack_from("<IQ", data, 1)
                assert channels[topics[sid]]["encoding"] == "json"
                got[topics[sid]].append((t_ns, json.loads(data[13:])))
        return ws.subprotocol, {"info": info, "channels": channels}, got


def test_a_foxglove_websocket_client_decodes_pose_and_wrench_during_a_lockstep_run(tmp_path):
    port = _free_port()
    out = tmp_path / "live.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen([sys.executable, "-m", "hil", "run", "planar-ideal", "--duration", "8", "--lockstep",
                          "--bus", "virtual:live", "--live", str(port), "--out", str(out)], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        proto, server, got = asyncio.run(_watch(port, 15, 60.0))
    finally:
        stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    assert proto in SUBPROTOCOLS
    assert f"live view on ws://127.0.0.1:{port}" in stderr
    ch = server["channels"]
    assert ch["/ee/pose"]["schemaName"] == "foxglove.PoseInFrame" and ch["/tf"]["schemaName"] == "foxglove.FrameTransforms"
    assert ch["/loop/events"]["schemaName"] == "foxglove.Log"
    assert json.loads(ch["/ee/pose"]["schema"])["title"] == "foxglove.PoseInFrame"
    poses, wrenches = got["/ee/pose"], got["/ee/wrench"]
    for t_ns, m in poses:
        assert m["frame_id"] == "base" and set(m["pose"]["position"]) == {"x", "y", "z"}
        assert m["timestamp"] == {"sec": t_ns // 10**9, "nsec": t_ns % 10**9}
        assert abs(t_ns - time.time_ns()) < 600e9  # wall-clock log time
    for _, m in wrenches:
        assert len(m["force"]) == 3 and len(m["torque"]) == 3 and isinstance(m["cycle"], int)
    cycles = [m["cycle"] for _, m in poses]
    gaps = sorted(b - a for a, b in zip(cycles, cycles[1:]))
    assert all(g > 0 for g in gaps)
    # decimated: one cycle per 20 ms of wall time, the loop running a cycle per ~0.5 ms
    assert gaps[len(gaps) // 2] >= 5, gaps
    log = read_log(out)  # the file is whole: every cycle, whatever the live view took
    assert log.complete and len(log.messages["/arm/measured"]) == 8000


def test_a_live_port_in_use_is_refused_before_the_run_with_exit_2(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        out = tmp_path / "x.mcap"
        r = hil("run", "planar-ideal", "--duration", "1", "--lockstep", "--bus", "virtual:busy", "--live", str(port),
                "--out", str(out))
    assert r.returncode == 2 and f"cannot listen on 127.0.0.1:{port}" in r.stderr
    errors = [ln for ln in r.stderr.strip().splitlines() if "warning: bus load" not in ln]  # planar-ideal's 92%
    assert len(errors) == 1 and not out.exists()


def test_the_daemon_refuses_live_without_a_log():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "controller", "--scenario", "planar-ideal", "--bus", "socketcan:vcan0",
                        "--no-log", "--live"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--live needs the log" in r.stderr


@pytest.mark.vcan
def test_the_daemon_alone_serves_live_over_vcan0(tmp_path, python_exe):
    """``python -m controller --live PORT`` as its own process (what ``hil run`` starts on
    socketcan): a client decodes pose and wrench, and SIGTERM still finishes the log."""
    import signal
    from helpers import vcan_run
    port = _free_port()
    out = tmp_path / "vcan-live.mcap"
    with vcan_run(python_exe, "planar-ideal", "planar3", out, ("--live", str(port))) as ctl:
        _, server, got = asyncio.run(_watch(port, 3, 120.0))
        ctl.send_signal(signal.SIGTERM)
        _, err = ctl.communicate(timeout=120)
    assert ctl.returncode == 0, err
    assert f"live view on ws://127.0.0.1:{port}" in err
    assert server["channels"]["/ee/pose"]["schemaName"] == "foxglove.PoseInFrame"
    assert all(m["frame_id"] == "base" for _, m in got["/ee/pose"])
    assert all(len(m["force"]) == 3 for _, m in got["/ee/wrench"])
    assert read_log(out).complete
