"""The CAN FD profile on a real SocketCAN vcan0 (marker ``vcan``): vcan0 with the CAN FD MTU
(72; the test sets it, as root in the guest, and puts the classic 16 back), the sim target
as its own process, ArmDriver in the test, both opening socketcan with ``fd=True``;
candump captures the exchange and every frame of it is checked to be an FD frame with
bit-rate switch, the arm RPDO one 32-byte frame per cycle."""
from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.bus import open_bus, socketcan_mtu
from drivers.errors import BusError
from drivers.master.driver import ArmDriver
from helpers import stop
from hil.config import load_scenario, scenario_yaml

pytestmark = pytest.mark.vcan
ROOT = Path(__file__).resolve().parent.parent
FD_LINE = re.compile(r"^\((\d+\.\d+)\)\s+vcan0\s+([0-9A-F]{3})##([0-9A-F])([0-9A-F]*)$")
"""candump -L of a CAN FD frame: ID##<flags nibble><data>, flags bit 0 = BRS"""


def _set_mtu(mtu: int) -> None:
    for cmd in (["ip", "link", "set", "vcan0", "down"], ["ip", "link", "set", "vcan0", "mtu", str(mtu)],
                ["ip", "link", "set", "vcan0", "up"]):
        subprocess.run(cmd, check=True, capture_output=True, timeout=30)


@pytest.fixture
def fd_vcan():
    before = socketcan_mtu("vcan0")
    _set_mtu(72)
    yield
    _set_mtu(before or 16)


def test_opening_for_fd_is_refused_on_a_classic_mtu():
    if socketcan_mtu("vcan0") != 16:
        _set_mtu(16)
    with pytest.raises(BusError, match=r"vcan0 has MTU 16, a classic-CAN-only interface; expected MTU 72"):
        open_bus("socketcan:vcan0", fd=True)


def test_fd_bring_up_and_cycles_at_1khz_between_two_processes(tmp_path, python_exe, fd_vcan):
    scen = load_scenario("lwa3-sinusoid", ["bus.fd=true", "run.rate_hz=1000"])
    scen_file = tmp_path / "fd.yaml"
    scen_file.write_text(scen_yaml := scenario_yaml(scen))
    assert "fd: true" in scen_yaml
    cap = tmp_path / "capture.log"
    dump = subprocess.Popen(["candump", "-L", "vcan0"], stdout=cap.open("w"), stderr=subprocess.PIPE)
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    sim = subprocess.Popen([python_exe, "-m", "sim_target", "--robot", "lwa3", "--bus", "socketcan:vcan0",
                            "--scenario", str(scen_file), "--lockstep"], cwd=ROOT, env=env,
                           stderr=subprocess.PIPE, text=True)
    bus = open_bus("socketcan:vcan0", fd=True)
    n_cycles = 200
    try:
        drv = ArmDriver(bus, range(1, 8), 16, period_ns=scen.run.period_ns, lockstep=True, boot_timeout_s=120,
                        sdo_timeout_s=5.0, fd=True)
        drv.bring_up()
        scales = np.array([j.torque_scale for j in drv.joints])
        tau = np.arange(1, 8) * scales * 10
        for _ in range(n_cycles):
            drv.sync()
            st = drv.collect()
            assert not st.missing
            drv.send_torques(tau)
        assert drv.shutdown() == []
        time.sleep(0.5)
    finally:
        bus.shutdown()
        stop(sim)
        dump.send_signal(signal.SIGINT)
        dump.wait(10)
    err = sim.stderr.read()
    assert sim.returncode == 0, err
    assert "refused" not in err
    lines = [ln.strip() for ln in cap.read_text().splitlines() if ln.strip()]
    frames = [FD_LINE.match(ln) for ln in lines]
    assert len(lines) > 9 * n_cycles and all(frames), [ln for ln, m in zip(lines, frames) if not m][:5]
    assert all(int(m.group(3), 16) & 1 for m in frames)  # bit-rate switch on every frame
    parsed = [(int(m.group(2), 16), bytes.fromhex(m.group(4))) for m in frames]
    rpdos = [d for cob, d in parsed if cob == 0x1F0]
    assert len(rpdos) >= n_cycles and all(len(d) == 32 for d in rpdos)
    counts = np.frombuffer(rpdos[n_cycles // 2], dtype="<i2")[1:14:2]  # each joint's torque slot
    assert np.all(counts == np.round(tau / scales))
    assert not any(0x201 <= cob <= 0x207 for cob, _ in parsed)  # no classic per-joint RPDO1
    assert sum(1 for cob, d in parsed if 0x181 <= cob <= 0x187 and len(d) == 8) >= 7 * n_cycles


def test_daemon_and_sim_target_on_fd_vcan0_until_sigterm(tmp_path, python_exe, fd_vcan):
    """``python -m sim_target`` and ``python -m controller`` with one FD scenario file on
    vcan0 (MTU 72): the daemon reports the FD model load, runs, stops clean on SIGTERM, and
    its measured load is the FD count of the frames it exchanged."""
    from helpers import vcan_run
    from mcap.reader import make_reader
    scen_file = tmp_path / "fd.yaml"
    scen_file.write_text(scenario_yaml(load_scenario("planar-ideal", ["bus.fd=true", "run.rate_hz=1000"])))
    out = tmp_path / "run.mcap"
    with vcan_run(python_exe, str(scen_file), "planar3", out) as ctl:
        time.sleep(3.0)
        ctl.send_signal(signal.SIGTERM)
        out_s, err_s = ctl.communicate(timeout=120)
    assert ctl.returncode == 0, err_s
    assert "nominal, CAN FD data phase at 5 Mbit/s" in out_s, out_s  # the measured load's line
    with out.open("rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert meta["config"]["bus.fd"] == "True" and meta["bus_load"]["data_bitrate_bps"] == "5000000"
    assert int(meta["bus_load"]["cycles"]) > 100
    # lock-step: the load per simulated second; the FD model's 34.8% plus the heartbeats
    assert 0.348 <= float(meta["bus_load"]["load_worst"]) <= 0.37
