"""The CAN FD profile on a real SocketCAN vcan0 (marker ``vcan``): vcan0 with the CAN FD MTU
(72; the test sets it, as root in the guest, and puts the classic 16 back), the sim target
as its own process, ArmDriver in the test, both opening socketcan with ``fd=True``;
candump captures the exchange and every frame of it is checked to be an FD frame with
bit-rate switch, the arm RPDO one 32-byte frame per cycle and the arm hub's TPDO one
64-byte frame per cycle in place of the joints' TPDO1s."""
from __future__ import annotations

import re
import signal
import subprocess
import time

import numpy as np
import pytest

from drivers.budget import bus_cycle_budget
from drivers.bus import open_bus, socketcan_mtu
from drivers.errors import BusError
from helpers import captured_cycles, fd_heartbeat_load
from scenario import load_scenario, scenario_yaml
from logformat.reader import read_log

pytestmark = pytest.mark.vcan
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
    """The CAN FD profile as it defaults (the arm hub on): the sim target's hub, node 32,
    sends every joint's q, dq, tau in one 64-byte frame per cycle and no joint sends its
    TPDO1; the master's arm RPDO is one 32-byte frame per cycle."""
    from drivers.protocol import codec as c
    scen = load_scenario("lwa3-sinusoid", ["bus.fd=true", "run.rate_hz=1000"])
    scen_file = tmp_path / "fd.yaml"
    scen_file.write_text(scen_yaml := scenario_yaml(scen))
    assert "fd: true" in scen_yaml and "fd_arm_tpdo: true" in scen_yaml
    cap = tmp_path / "capture.log"
    n_cycles = 200
    run = captured_cycles(python_exe, cap, ["--robot", "lwa3", "--bus", "socketcan:vcan0", "--scenario",
                                            str(scen_file), "--lockstep"], n_cycles,
                          lambda drv: np.arange(1, 8) * np.array([j.torque_scale for j in drv.joints]) * 10,
                          fd=True, period_ns=scen.run.period_ns, fd_hub_id=scen.bus.fd_hub_node_id)
    assert run.sim_returncode == 0, run.sim_stderr
    assert "refused" not in run.sim_stderr
    scales = np.array([j.torque_scale for j in run.drv.joints])
    lines = [ln.strip() for ln in cap.read_text().splitlines() if ln.strip()]
    frames = [FD_LINE.match(ln) for ln in lines]
    assert len(lines) > 4 * n_cycles and all(frames), [ln for ln, m in zip(lines, frames) if not m][:5]
    assert all(int(m.group(3), 16) & 1 for m in frames)  # bit-rate switch on every frame
    parsed = [(int(m.group(2), 16), bytes.fromhex(m.group(4))) for m in frames]
    assert (0x720, b"\x00") in parsed  # the hub's boot-up
    rpdos = [d for cob, d in parsed if cob == 0x1F0]
    assert len(rpdos) >= n_cycles and all(len(d) == 32 for d in rpdos)
    counts = np.frombuffer(rpdos[n_cycles // 2], dtype="<i2")[1:14:2]  # each joint's torque slot
    assert np.all(counts == np.round(run.tau / scales))
    assert not any(0x201 <= cob <= 0x207 for cob, _ in parsed)  # no classic per-joint RPDO1
    hub = [d for cob, d in parsed if cob == 0x1A0]
    assert len(hub) == n_cycles and all(len(d) == 64 for d in hub)  # one per SYNC
    assert not any(0x181 <= cob <= 0x187 for cob, _ in parsed)  # the joints' TPDO1 switched off
    q, _, _ = c.decode_fd_arm_tpdo_values(hub[-1], scales)
    np.testing.assert_allclose(run.drv.positions(), q, rtol=0, atol=1e-12)  # the master's q: the hub's


def test_daemon_and_sim_target_on_fd_vcan0_until_sigterm(tmp_path, python_exe, fd_vcan):
    """``python -m sim_target`` and ``python -m controller`` with one FD scenario file on
    vcan0 (MTU 72): the daemon reports the FD model load, runs, stops clean on SIGTERM, and
    its measured load is the FD count of the frames it exchanged."""
    from helpers import vcan_run
    scen_file = tmp_path / "fd.yaml"
    scen_file.write_text(scenario_yaml(load_scenario("planar-ideal", ["bus.fd=true", "run.rate_hz=1000"])))
    out = tmp_path / "run.mcap"
    with vcan_run(python_exe, str(scen_file), "planar3", out, ("--record-frames",)) as ctl:
        time.sleep(3.0)
        ctl.send_signal(signal.SIGTERM)
        out_s, err_s = ctl.communicate(timeout=120)
    assert ctl.returncode == 0, err_s
    assert "nominal, CAN FD data phase at 5 Mbit/s" in out_s, out_s  # the measured load's line
    log = read_log(out)
    meta = log.metadata
    assert meta["config"]["bus.fd"] == "True" and meta["bus_load"]["data_bitrate_bps"] == "5000000"
    assert int(meta["bus_load"]["cycles"]) > 100
    # lock-step: the load per simulated second; the FD model's 28.4% (with the arm hub) plus the
    # heartbeats (1-byte FD frames), which come every 100 ms of *wall* time: as many as the
    # guest's speed made, counted in the logged frames of the cyclic phase
    assert meta["config"]["bus.fd_arm_tpdo"] == "True"
    scen = load_scenario("planar-ideal", ["bus.fd=true", "run.rate_hz=1000"])
    model = bus_cycle_budget(scen.bus, 3, scen.run.period_ns).load_worst
    hb, hb_load = fd_heartbeat_load(log, float(meta["bus_load"]["duration_s"]))
    assert 0.2830 <= model <= 0.2840 and hb > 0
    assert float(meta["bus_load"]["load_worst"]) == pytest.approx(model + hb_load, abs=0.002), (meta["bus_load"], hb)
