"""The LWA3 at 1 kHz on the CAN FD profile with the arm hub (issue 22): lwa3-sinusoid in
lock-step through ``hil run``'s own code with ``bus.fd=true run.rate_hz=1000``, with NRIC
and with impedance control alone, judged by ``hil reproduce``'s acceptance (the
regression tests' tolerance: NRIC's K within 10%, impedance alone >= 1.5x stiffer by the
signed slope, the RMS against the ideal >= 5x smaller with NRIC); the NRIC run records its
frames, which show every joint's q arriving in the hub's one frame per cycle.

The two runs are as long as test_paper_claims.py's lwa3-sinusoid (16 s: the x axis has a
0.08 Hz component) and run two at a time (the machine has two cores)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helpers import map_in_spawned_workers
from hil.analysis import analyze
from logformat.reader import read_log
from hil.reproduce import acceptance

SCENARIO = "lwa3-sinusoid"
DURATION_S = 16.0
OVERRIDES = ("bus.fd=true", "run.rate_hz=1000")


def _one_run(args: tuple[bool, str]) -> int:
    from hil.run import run
    nric, out = args
    return run(SCENARIO, bus="auto", nric=nric, overrides=OVERRIDES, mode="lockstep", out=out,
               duration=DURATION_S, quiet=True, record_frames=nric)


@pytest.fixture(scope="module")
def fd_logs(tmp_path_factory) -> dict[bool, Path]:
    """{nric: log path} of the two runs (NRIC on records its frames)."""
    tmp = tmp_path_factory.mktemp("fd-acceptance")
    jobs = [(nric, str(tmp / f"fd-{int(nric)}.mcap")) for nric in (True, False)]
    rcs = map_in_spawned_workers(_one_run, jobs)
    assert rcs == [0, 0], rcs
    return {nric: Path(path) for nric, path in jobs}


def test_paper_acceptance_holds_on_fd_at_1khz(fd_logs):
    on, off = (analyze(read_log(fd_logs[nric])) for nric in (True, False))
    checks = acceptance(SCENARIO, on, off)
    failed = [text for text, ok in checks if not ok]
    assert checks and not failed, "\n".join(failed)
    assert on["bus_load"]["worst_case"] == pytest.approx(0.38855, abs=1e-4)  # the model, with the hub


def test_every_joints_q_comes_from_the_hubs_one_frame(fd_logs):
    """Each cycle of the NRIC run: the master received the hub's TPDO (0x1A0, 64 bytes) once
    and no joint TPDO1 (0x181..0x187); the q logged on /arm/measured is the hub frame's,
    decoded; the daemon's measured load is the model's plus the heartbeats."""
    from drivers.protocol import codec as c
    from scenario import load_scenario
    log = read_log(fd_logs[True])
    cfg = log.metadata["config"]
    assert (cfg["bus.fd"], cfg["bus.fd_arm_tpdo"], cfg["bus.fd_hub_node_id"]) == ("True", "True", "32")
    scen = load_scenario(SCENARIO, OVERRIDES)
    scales = [round(d.torque_scale * 1e6) * 1e-6 for d in scen.plant.drives]  # 0x2000 [uN m/count], as read
    by_cycle: dict[int, list] = {}
    for _, m in log.messages["/can/frames"]:
        if m["direction"] == "rx" and m["cycle"] >= 0:
            by_cycle.setdefault(m["cycle"], []).append((m["id"], bytes.fromhex(m["data"])))
    measured = {m["cycle"]: m for _, m in log.messages["/arm/measured"]}
    n = int(DURATION_S * 1000)
    assert len(measured) == n and set(by_cycle) >= set(range(n - 1))
    for k in range(n - 1):  # the last cycle's frames may follow the log's last record
        frames = by_cycle[k]
        hub = [d for cob, d in frames if cob == 0x1A0]
        assert len(hub) == 1 and len(hub[0]) == 64, (k, [hex(cob) for cob, _ in frames])
        assert not any(0x181 <= cob <= 0x187 for cob, _ in frames), k
        q, dq, tau = c.decode_fd_arm_tpdo_values(hub[0], scales)
        np.testing.assert_allclose(measured[k]["q"], q, rtol=0, atol=1e-12)
        np.testing.assert_allclose(measured[k]["tau"], tau, rtol=0, atol=1e-12)
    load = {k: float(v) for k, v in log.metadata["bus_load"].items()}
    # the model's 38.9% plus the heartbeats (1-byte FD frames, 0x701..0x77F), which come every
    # 100 ms of *wall* time: as many as the run's speed made, counted in its logged frames
    from helpers import fd_heartbeat_load
    hb, hb_load = fd_heartbeat_load(log, load["duration_s"])
    print(f"load {load['load_worst']}, heartbeats {hb} -> +{hb_load:.5f}")
    assert load["load_worst"] == pytest.approx(0.38855 + hb_load, abs=0.002), (load, hb)
