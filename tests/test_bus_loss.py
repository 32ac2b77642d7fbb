"""Frame loss on the bus (issue 33, ``bus.loss``): cyclic TPDOs and torque RPDOs lost on the
in-process lock-step bus, seeded; what the stack does with a lost frame (the master's stale
rule, the drives' latched torque) measured, on the compiled and the reference node paths.
docs/RELIABILITY.md ("Frame loss") lists these tests."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from drivers.bus import FrameLoss
from drivers.errors import NodeTimeout
from drivers.protocol.constants import rpdo_cob, tpdo_cob
from scenario import ConfigError, controller_view, load_scenario

from helpers import EventsOnly


def _binomial_bound(n: int, p: float) -> float:
    """5 standard deviations of a binomial count: a fixed seed either is inside it or not,
    every time (deterministic); another seed is outside it with probability < 1e-6."""
    return 5.0 * math.sqrt(n * p * (1.0 - p))


def _arm(*sets: str, compiled: bool = True):
    """planar-ideal (1 kHz, joints 1-3, F/T 16) in lock-step with ``sets``: the sim on the
    inline bus, the master (CanArm) brought up and enabled, and a record of the frames the
    bus lost (COB-IDs, cleared by the caller)."""
    from controller.robot import CanArm
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    scen = load_scenario("planar-ideal", list(sets))
    arm = SimArm(scen, lockstep=True, compiled=compiled)
    bus = InlineSimBus(arm)
    robot = CanArm(controller_view(scen), bus, lockstep=True)
    robot.configure()
    robot.activate()
    lost_now: list[int] = []
    loss = bus.frame_loss
    draw = loss.lost

    def spy(cob: int) -> bool:
        out = draw(cob)
        if out:
            lost_now.append(cob)
        return out
    loss.lost = spy  # the bus calls its loss's ``lost`` per frame: seen here, drawn unchanged
    return scen, arm, bus, robot, lost_now


PROFILES = {"classic": (), "packed": ("bus.packed_rpdo=true",), "fd": ("bus.fd=true",)}
"""The bus profiles a lost frame is checked on: one RPDO1 per joint, the packed RPDOs, CAN FD
(the arm hub's TPDO in place of the joints', one arm RPDO)."""


@pytest.mark.parametrize("profile, compiled", [("classic", True), ("classic", False), ("packed", True), ("fd", True)],
                         ids=["compiled", "reference", "packed-rpdo", "can-fd"])
def test_loss_acts_at_its_rate_per_kind_and_a_lost_tpdo_makes_exactly_that_node_stale(profile, compiled):
    """2000 cycles at 10% TPDO and 30% RPDO loss: the frames lost of each kind within 5
    binomial standard deviations of the rate (seed 0: deterministic), none in cycle 0; every
    cycle the master's missing nodes are exactly those whose TPDO the bus lost in it (the F/T
    sensor when its TPDO1 or TPDO2 was, on CAN FD the arm hub when its TPDO was), each one
    stale use; no cycle waits for a lost frame."""
    scen, arm, bus, robot, lost_now = _arm("bus.loss.tpdo=0.1", "bus.loss.rpdo=0.3", *PROFILES[profile],
                                           compiled=compiled)
    ft, hub = scen.robot.ft_node_id, scen.bus.hub_node_id
    by_cob = {tpdo_cob(1, nid): nid for nid in scen.robot.joint_ids} | {tpdo_cob(1, ft): ft, tpdo_cob(2, ft): ft}
    if hub is not None:
        by_cob[tpdo_cob(1, hub)] = hub
    stale_uses, slowest = 0, 0.0
    try:
        for k in range(2000):
            lost_now.clear()
            t0 = time.monotonic()
            st, stale_nodes, late = robot.read()
            slowest = max(slowest, time.monotonic() - t0)
            want = {by_cob[c] for c in lost_now if c in by_cob}
            assert set(st.missing) == want, (k, st.missing, lost_now)
            assert stale_nodes == len(want) and late == 0
            if k == 0:
                assert not lost_now and not bus.frame_loss.active
            stale_uses += len(want)
            robot.write(np.zeros(3))
    finally:
        bus.shutdown()
    loss = bus.frame_loss
    assert robot.stats.stale_uses == stale_uses > 0
    for kind, p in (("tpdo", 0.1), ("rpdo", 0.3)):
        n, lost = loss.passed[kind], loss.lost_count[kind]
        assert abs(lost - p * n) <= _binomial_bound(n, p), (kind, lost, n)
    # cycles 1..1999: 3 joint TPDO1 (on CAN FD the hub's TPDO) and the F/T TPDO1 each, its TPDO2
    # every 4th; 3 RPDO1 each (one packed RPDO, or the FD arm RPDO)
    assert loss.passed["tpdo"] == 1999 * (2 if profile == "fd" else 4) + sum(1 for k in range(1, 2000)
                                                                            if (k + 1) % 4 == 0)
    assert loss.passed["rpdo"] == 1999 * (3 if profile == "classic" else 1)
    assert slowest < 1.0  # a wait for a lost frame would be the lock-step watchdog's 2 s
    assert loss.summary() == ", ".join(f"{k} {loss.lost_count[k]} of {loss.passed[k]} "
                                       f"({100 * loss.lost_count[k] / loss.passed[k]:.2f}%)" for k in ("tpdo", "rpdo"))


@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "reference"])
def test_a_lost_rpdo_leaves_the_drive_on_the_torque_it_latched_last(compiled):
    """30% RPDO loss, a new torque per joint every cycle: after each SYNC every drive applies
    the torque of the last RPDO that reached it (the cycle before's, or older when that one
    was lost); the plant sees it (``tau_command``)."""
    scen, arm, bus, robot, lost_now = _arm("bus.loss.rpdo=0.3", compiled=compiled)
    ids = scen.robot.joint_ids
    expect = np.zeros(3)
    held = 0
    try:
        for k in range(400):
            robot.read()
            applied = np.array([io.tau_command for io in arm.joint_io])
            np.testing.assert_allclose(applied, expect, atol=0.006, err_msg=f"cycle {k}")
            tau = np.array([0.1 * ((k + j) % 5 + 1) * (-1) ** j for j in range(3)])  # every cycle new, 0.1 apart
            lost_now.clear()
            robot.write(tau)
            for j, nid in enumerate(ids):
                if rpdo_cob(1, nid) in lost_now:
                    held += 1
                else:
                    expect[j] = tau[j]
    finally:
        bus.shutdown()
    assert held == bus.frame_loss.lost_count["rpdo"] > 0
    assert bus.frame_loss.summary().startswith("rpdo ")  # only the lossy kind is said (hil run prints it)


def test_a_lock_step_run_whose_tpdos_are_all_lost_stops_at_the_stale_tpdo_time_without_hanging():
    """Every TPDO lost from cycle 1: the master takes each cycle's missing answers as at the
    receive deadline (0.5 ms at 1 kHz) and stops when a node was missing for longer than the
    stale-TPDO time (20 ms): the 21st cycle, naming every node; in milliseconds of wall
    time, not a lock-step watchdog (2 s) per cycle."""
    scen, arm, bus, robot, _ = _arm("bus.loss.tpdo=1.0")
    t0 = time.monotonic()
    try:
        with pytest.raises(NodeTimeout, match=r"cycle 21: nodes 1, 2, 3, 16 missed their TPDO for 21 consecutive "
                                              r"cycles, missing for 20\.5 ms") as ei:
            for _ in range(100):
                robot.read()
                robot.write(np.zeros(3))
    finally:
        bus.shutdown()
    assert time.monotonic() - t0 < 1.0
    assert set(ei.value.node_ids) == {1, 2, 3, 16}


def test_the_same_seed_loses_the_same_frames_and_each_kind_draws_on_its_own():
    """FrameLoss alone: one seed, one pattern; another seed, another; a kind's pattern does
    not depend on the other kind's rate; inactive, or at rate 0, nothing is lost."""
    cobs = {"tpdo": {0x181, 0x182}, "rpdo": {0x201, 0x202}}

    def pattern(rates, seed, kind_cob, n=2000):
        fl = FrameLoss(rates, cobs, (seed, 2))
        assert not any(fl.lost(kind_cob) for _ in range(10))  # not active yet
        fl.active = True
        out = []
        for _ in range(n):
            out.append(fl.lost(kind_cob))
            fl.lost(0x201)  # the other kind drawn in between (when lossy) changes nothing of this one
        return out
    a = pattern({"tpdo": 0.2, "rpdo": 0.0}, 0, 0x181)
    assert a == pattern({"tpdo": 0.2, "rpdo": 0.0}, 0, 0x181)
    assert a == pattern({"tpdo": 0.2, "rpdo": 0.5}, 0, 0x181)
    assert a != pattern({"tpdo": 0.2, "rpdo": 0.0}, 1, 0x181)
    assert not any(pattern({"tpdo": 0.2, "rpdo": 0.0}, 0, 0x201))  # rate 0: never lost
    assert all(pattern({"tpdo": 1.0, "rpdo": 0.0}, 0, 0x182))
    assert not any(pattern({"tpdo": 0.2, "rpdo": 0.0}, 0, 0x701))  # not a lossy COB-ID


def test_bad_bus_loss_is_refused_naming_where_and_what_was_expected(tmp_path, capsys):
    for setting, said in (("bus.loss.tpdo=1.5", r"bus\.loss\.tpdo: expected a value <= 1\.0, got 1\.5"),
                          ("bus.loss.rpdo=-0.1", r"bus\.loss\.rpdo: expected a value >= 0\.0, got -0\.1"),
                          ("bus.loss.tpdo=lots", r"bus\.loss\.tpdo: expected a number, got 'lots'"),
                          ("bus.loss.sync=0.1", r"bus\.loss\.sync: unknown key; expected one of rpdo, tpdo")):
        with pytest.raises(ConfigError, match=said):
            load_scenario("planar-ideal", [setting])
    with pytest.raises(ConfigError, match=r"bus\.loss: frame loss is drawn on the in-process lock-step bus .*expected "
                                          r"run\.mode: lockstep with it \(run\.mode is realtime\)"):
        load_scenario("planar-ideal", ["bus.loss.tpdo=0.1", "run.mode=realtime"])
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner
    with pytest.raises(ValueError, match=r"bus\.loss: frame loss is drawn on the in-process lock-step bus .*not by "
                                         r"the runner"):
        SimRunner(None, SimArm(load_scenario("planar-ideal", ["bus.loss.rpdo=0.1"]), lockstep=True))
    from scenario import SCENARIO_DIR
    from sim_target.__main__ import main as sim_target_main
    lossy = tmp_path / "planar-lossy.yaml"
    text = (SCENARIO_DIR / "planar-ideal.yaml").read_text()
    assert text.count("bus:\n  spec: auto\n") == 1
    lossy.write_text(text.replace("bus:\n  spec: auto\n", "bus:\n  spec: auto\n  loss:\n    tpdo: 0.1\n"))
    assert load_scenario(str(lossy)).bus.loss.tpdo == 0.1
    assert sim_target_main(["--robot", "planar3", "--bus", "udp_multicast:239.74.163.2", "--scenario", str(lossy),
                            "--cycles", "1"]) == 2
    assert "bus.loss is drawn on the in-process lock-step bus of 'hil run' only" in capsys.readouterr().err
    from hil.run import run_outcome
    with pytest.raises(ValueError, match=r"bus\.loss is drawn on the in-process lock-step bus: expected lock-step on "
                                         r"a virtual bus with it, got real time on virtual:bad-loss"):
        run_outcome("planar-ideal", bus="virtual:bad-loss", mode="realtime", overrides=["bus.loss.tpdo=0.1"],
                    quiet=True)
    for rates, said in (({"tpdo": 2.0}, r"frame loss tpdo: expected a probability in \[0, 1\], got 2\.0"),
                        ({"x": 0.1}, r"frame loss x: no COB-IDs given for it"),):
        with pytest.raises(ValueError, match=said):
            FrameLoss(rates, {"tpdo": {0x181}}, (0, 2))
    with pytest.raises(ValueError, match=r"COB-ID 0x181 is both tpdo and rpdo"):
        FrameLoss({"tpdo": 0.1, "rpdo": 0.1}, {"tpdo": {0x181}, "rpdo": {0x181}}, (0, 2))


def test_without_loss_the_lock_step_master_keeps_its_watchdog():
    """No bus.loss: the inline bus has no frame loss and the master is not lossy, so a
    TPDO that does not come (here: joint 2's, kept from the master in cycle 5) is the
    lock-step watchdog's fault, a NodeTimeout after the watchdog's wait, not a stale use
    (docs/RELIABILITY.md)."""
    from controller.robot import CanArm
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    scen = load_scenario("planar-ideal")
    arm = SimArm(scen, lockstep=True)
    bus = InlineSimBus(arm)
    try:
        robot = CanArm(controller_view(scen), bus, lockstep=True)
        assert bus.frame_loss is None and not robot.driver.link.lossy
        robot.configure()
        robot.activate()
        robot.driver.watchdog_s = 0.2  # the test's wait (the driver's own is >= 1 s)
        handle, cob, drop = arm.handle, tpdo_cob(1, 2), []

        def without_joint_2s_tpdo(*a, **kw):
            frames = handle(*a, **kw)
            return [f for f in frames if f.cob_id != cob] if drop else frames
        arm.handle = without_joint_2s_tpdo
        for k in range(5):
            st, stale_nodes, _ = robot.read()
            assert st.missing == () and stale_nodes == 0, k
            robot.write(np.zeros(3))
        drop.append(True)  # from cycle 5's SYNC on
        t0 = time.monotonic()
        with pytest.raises(NodeTimeout, match=r"cycle 5: no TPDO from node 2 within the 0\.2 s lock-step watchdog"):
            robot.read()
        assert time.monotonic() - t0 >= 0.2  # waited the watchdog out: no frame is taken as lost without bus.loss
        assert robot.stats.stale_uses == 0
    finally:
        bus.shutdown()


def test_the_lwa3_bus_sweep_takes_bus_loss_whole_per_point_and_its_rows_read_back(tmp_path):
    """robustness-lwa3-bus.yaml sweeps bus.loss as a mapping ({tpdo, rpdo}): every point's
    scenario has those rates, the committed rows file keeps the mapping as JSON and reads
    it back to the same points (hil.robustness), and the document names it in words."""
    from hil.robustness import _point_key, _value_text, read_rows, rows_text
    from hil.sweep import SWEEP_DIR, load_sweep
    sw = load_sweep(SWEEP_DIR / "robustness-lwa3-bus.yaml")
    assert sw.keys[0] == "bus.loss" and len(sw.points) <= 32
    levels = []
    for p in sw.points:
        v = p.values["bus.loss"]
        s = load_scenario(p.scenario, p.overrides)
        assert (s.bus.loss.tpdo, s.bus.loss.rpdo) == (v["tpdo"], v["rpdo"]) and s.run.rate_hz == 333.0
        levels.append((v["tpdo"], v["rpdo"]))
    assert levels[0] == (0.0, 0.0) and len(set(levels)) >= 4
    rows = [{"index": p.index, "seed": p.seed, "compensation": p.compensation, **p.values, "status": "ok",
             "reason": "done", "stuck": "", "nric_resyncs": 0} for p in sw.points]
    prov = {"commit": "a" * 40, "sweep": "s", "sweep_sha256": "0", "scenario": "c", "scenario_sha256": "0"}
    f = tmp_path / "robustness-lwa3-bus.csv"
    f.write_text(rows_text(sw, rows, prov))
    back, _ = read_rows(f, sw)
    assert [r["bus.loss"] for r in back] == [p.values["bus.loss"] for p in sw.points]
    assert ({_point_key(r, r["seed"], r["compensation"], sw.keys) for r in back}
            == {_point_key(p.values, p.seed, p.compensation, sw.keys) for p in sw.points})
    assert _value_text({"tpdo": 0.1, "rpdo": 0.05}) == "tpdo 0.1, rpdo 0.05"


def _daemon_run(seed: int) -> tuple:
    from controller.daemon import StopFlag
    from controller.launch import run
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    s = load_scenario("planar-ideal", ["bus.loss.tpdo=0.1", "bus.loss.rpdo=0.1", "run.duration_s=0.6",
                                       f"run.seed={seed}"])
    bus = InlineSimBus(SimArm(s, lockstep=True))
    rec = EventsOnly()
    try:
        res = run(controller_view(s), bus, rec, lockstep=True, nric=True, duration_s=0.6, stop=StopFlag(),
                  log=lambda line: None)
    finally:
        bus.shutdown()
    loss = bus.frame_loss
    # the log's metadata says what the wire took, as the bus counted it, beside the master's stale uses
    assert rec.meta["frame_loss"] == {
        "tpdo_rate": "0.1", "tpdo_lost": str(loss.lost_count["tpdo"]), "tpdo_passed": str(loss.passed["tpdo"]),
        "rpdo_rate": "0.1", "rpdo_lost": str(loss.lost_count["rpdo"]), "rpdo_passed": str(loss.passed["rpdo"])}
    assert rec.meta["watchdogs"]["stale_uses"] == str(res.stale)
    return res.exit_code, res.reason, res.cycles, res.stale, dict(bus.frame_loss.lost_count)


def test_a_lossy_lock_step_run_of_the_daemon_completes_and_repeats_exactly():
    """The daemon's loop with NRIC on a bus losing 10% of each kind: the run completes
    (exit 0, every cycle), its stale uses counted; the same seed gives the same run, another
    seed other losses."""
    a = _daemon_run(0)
    assert a[0] == 0 and a[2] == 600, a
    assert a[3] > 0 and a[4]["tpdo"] > 0 and a[4]["rpdo"] > 0
    assert _daemon_run(0) == a
    assert _daemon_run(1)[4] != a[4]
