"""The shipped DBC against a real capture (marker ``vcan``): a lock-step run of the sim
target and the controller daemon on vcan0, captured by ``candump -L``; every PDO frame of
the capture decoded with cantools and ``drivers/dbc/lwa3.dbc``; the decoded joint values
equal the MCAP's ``/arm/measured`` and the decoded F/T force, tared and rotated as the
daemon does, its ``/ee/wrench``, cycle by cycle, within quantization. The same run's
/can/frames, exported with ``hil export --format candump``, hold the capture's frames."""
from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from controller.nominal_model import NominalModel
from drivers.protocol.dbc import DBC_DIR, load
from helpers import stop, vcan_run
from scenario import load_scenario
from hil.export import export, read_back
from logformat.reader import read_log

pytestmark = pytest.mark.vcan
ROOT = Path(__file__).resolve().parent.parent


def test_candump_capture_decoded_with_the_dbc_equals_the_log(tmp_path, python_exe):
    d = yaml.safe_load((ROOT / "scenario/scenarios/lwa3-sinusoid.yaml").read_text())
    d["run"]["tare_s"] = 0.03  # 10 cycles: most of a short guest run is past the tare window
    scen_path = tmp_path / "dbc.yaml"
    scen_path.write_text(yaml.safe_dump(d))
    scen = load_scenario(str(scen_path))
    cap = tmp_path / "dump.log"
    dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=cap.open("w"))
    time.sleep(1.0)
    out = tmp_path / "run.mcap"
    try:
        with vcan_run(python_exe, str(scen_path), "lwa3", out, ("--record-frames",)) as ctl:
            time.sleep(4.0)
            ctl.send_signal(signal.SIGTERM)
            _, err = ctl.communicate(timeout=120)
    finally:
        stop(dump, signal.SIGINT, timeout=10)
    assert ctl.returncode == 0, err
    db = load(DBC_DIR / "lwa3.dbc")
    frames = list(read_back(cap, "candump"))
    # cycles: the i-th SYNC of the capture is cycle i; its TPDOs follow it (lock-step)
    joints = scen.robot.joint_ids
    ft = scen.robot.ft_node_id
    cycles: list[dict] = []
    torque = None
    for m in frames:
        cob = m.arbitration_id
        if cob == 0x080:
            cycles.append({})
            continue
        if not cycles:
            continue
        if cob in [0x180 + j for j in joints] + [0x180 + ft, 0x280 + ft]:
            values = db.decode_message(cob, bytes(m.data))
            if cob == 0x280 + ft:
                torque = values
            else:
                cycles[-1][cob] = values
            cycles[-1]["torque"] = torque
    log = read_log(out)
    measured = {msg["cycle"]: msg for _, msg in log.messages["/arm/measured"]}
    wrench = {msg["cycle"]: msg for _, msg in log.messages["/ee/wrench"]}
    n = min(len(cycles), max(measured) + 1)
    assert n > 50, f"only {n} cycles captured"
    model = NominalModel(scen.robot.urdf_path, scen.robot.task_dim, gravity=scen.robot.gravity)
    scales = {j: db.get_message_by_frame_id(0x180 + j).get_signal_by_name("TorqueActualValue").scale for j in joints}
    n_tare = max(1, round(scen.run.tare_s / (scen.run.period_ns * 1e-9)))  # as the daemon's FtTare
    raw_f = []
    checked = 0
    for k in range(n):
        c = cycles[k]
        m = measured[k]
        for i, j in enumerate(joints):
            v = c[0x180 + j]
            assert abs(v["PositionActualValue"] - m["q"][i]) <= 0.5e-6 + 1e-12, (k, j)
            assert abs(v["VelocityActualValue"] - m["dq"][i]) <= 0.5e-3 + 1e-12, (k, j)
            assert abs(v["TorqueActualValue"] - m["tau"][i]) <= scales[j] / 2 + 1e-12, (k, j)
        f = np.array([c[0x180 + ft][a] for a in ("Fx", "Fy", "Fz")])
        t = np.array([c["torque"][a] for a in ("Tx", "Ty", "Tz")]) if c["torque"] else np.zeros(3)
        raw_f.append(np.concatenate([f, t]))
        w = wrench[k]
        if k < n_tare:
            assert w["force"] == [0.0, 0.0, 0.0]
            continue
        off = np.mean(raw_f[:n_tare], axis=0)
        R = model.ee_rotation(np.array(m["q"]))
        assert np.allclose(R @ (f - off[:3]), w["force"], atol=0.005 + 1e-9), k  # 0.01 N quantization / 2
        assert np.allclose(R @ (t - off[3:]), w["torque"], atol=0.0005 + 1e-9), k
        checked += 1
    assert checked > 30
    # the run's own /can/frames, exported as a candump log, are the capture's frames
    exp, count, _ = export(out, "candump", tmp_path / "export.log")
    ours = [(m.arbitration_id, bytes(m.data)) for m in read_back(exp, "candump")]
    on_bus = [(m.arbitration_id, bytes(m.data)) for m in frames]
    heartbeat = {0x700 + j for j in [*joints, ft]}  # the sim's: also before and after the master ran

    def by_id(seq):
        out: dict[int, list[bytes]] = {}
        for cob, data in seq:
            if cob not in heartbeat:
                out.setdefault(cob, []).append(data)
        return out
    assert count == len(ours)
    assert by_id(ours) == by_id(on_bus)  # every frame, and each COB-ID's frames in the wire's order
