"""ArmDriver against the simulated nodes on the in-process bus: bring-up, exchange,
refused transitions, SDO aborts surfaced, a node that never boots, faults."""
from __future__ import annotations

import itertools
import re
import time

import can
import numpy as np
import pytest

from drivers.bus import open_bus
from drivers.master.driver import ArmDriver
from drivers.protocol.ds402 import Ds402State
from drivers.errors import BusError, NodeFault, NodeTimeout, ProtocolError, SdoAbortError
from drivers.protocol.constants import COB_SYNC, MASTER_NODE_ID, Abort, heartbeat_cob
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.runner import SimRunner

_ids = itertools.count()


def _wait_until(cond, timeout_s: float = 2.0) -> bool:
    """Poll ``cond()`` on state the sim thread changes until it holds or ``timeout_s`` [s]
    passed (a deadline, not a sleep: a stalled sim thread only makes the wait longer)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.001)
    return True


def _pdos(sent):
    """The frames sent other than SYNC and the master's heartbeat (0x77F): the heartbeat is
    produced every heartbeat_ms of wall time, so it may fall inside any window a test taps."""
    return [x for x in sent if x[0] not in (COB_SYNC, heartbeat_cob(MASTER_NODE_ID))]


@pytest.fixture
def rig(request):
    """(driver, arm, runner) on a fresh virtual channel; lwa3 lock-step by default."""
    params = getattr(request, "param", {})
    scen = load_scenario(params.get("scenario", "lwa3-sinusoid"), params.get("overrides", ()))
    lockstep = params.get("lockstep", True)
    ch = f"virtual:it-{next(_ids)}"
    arm = SimArm(scen, lockstep=lockstep)
    sim_bus, bus = open_bus(ch), open_bus(ch)
    runner = SimRunner(sim_bus, arm, wire_time=params.get("wire_time", False))
    if params.get("drop_node"):
        arm.nodes = [n for n in arm.nodes if n.node_id != params["drop_node"]]
    runner.start()
    fd = params.get("master_fd", scen.bus.fd)
    hub = scen.bus.hub_node_id if fd else None  # as the daemon
    drv = ArmDriver(bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns,
                    lockstep=lockstep, boot_timeout_s=params.get("boot_timeout_s", 3.0),
                    packed_rpdo=params.get("packed", False), fd=fd, fd_hub_id=hub)
    yield drv, arm, runner
    runner.stop()
    sim_bus.shutdown()
    bus.shutdown()


def test_bring_up_reads_the_joints_and_enables(rig):
    drv, arm, _ = rig
    t0, c0 = time.perf_counter(), time.process_time()
    joints = drv.bring_up()
    took, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"bring-up {took * 1e3:.0f} ms wall, {cpu * 1e3:.0f} ms CPU (both threads)")
    # its work, not the machine's mood: the CPU time of both sides (a stall or another
    # process taking the CPU adds none); the wall time is the fixed 0.3 s listen and the SDOs
    assert cpu < 0.5  # 7 joints + F/T
    assert [j.node_id for j in joints] == list(range(1, 8))
    assert [j.gear_ratio for j in joints] == [d.gear_ratio for d in arm.scenario.plant.drives]
    assert [j.rated_torque for j in joints] == pytest.approx([370, 370, 176, 176, 41.6, 20.1, 9.6])
    assert joints[0].torque_scale == pytest.approx(0.05) and joints[4].torque_scale == pytest.approx(0.01)
    assert joints[1].position_max == pytest.approx(arm.plant.upper[1])
    assert all(n.state is Ds402State.OPERATION_ENABLED for n in arm.joints)
    assert all(io.brake_released for io in arm.joint_io)
    assert arm.joints[0].store.get(0x1017) == drv.heartbeat_ms
    assert arm.joints[0].store.get(0x6060) == 10


def test_cyclic_exchange_matches_the_plant(rig):
    drv, arm, _ = rig
    drv.bring_up()
    sampled = []  # plant state at each SYNC, recorded just before the lock-step integration
    advance = arm.advance
    arm.advance = lambda d: (sampled.append(arm.plant.q.copy()), advance(d))
    # gravity hold plus more than joint 1's breakaway (600 x 0.026 N m) so the arm moves
    tau = arm.plant.gravity_torque() + np.array([40.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    qs = []
    for k in range(50):
        assert drv.sync() == k
        st = drv.collect()
        assert st.cycle == k and not st.missing
        qs.append(st.q)
        drv.send_torques(tau)
    # the sim thread integrates after it sent the TPDOs: the 50th sample may still be on its way
    assert _wait_until(lambda: len(sampled) >= 50), len(sampled)
    # TPDO of cycle k = plant state at SYNC k, quantised to 1 urad
    np.testing.assert_allclose(np.array(qs), np.array(sampled[:50]), atol=0.51e-6)
    assert np.abs(qs[-1] - qs[0]).max() > 1e-3
    # the torque of cycle k acts from SYNC k+1: measured torque equals the command (ideal drive)
    np.testing.assert_allclose(st.tau, tau, atol=0.05)
    assert drv.stats.deadline_misses == 0 and drv.stats.cycles == 50
    assert arm.cycles == 50
    assert st.rx_ns > 0


@pytest.mark.parametrize("rig", [{"packed": True}, {"packed": True, "scenario": "planar-ideal"}], indirect=True)
def test_packed_rpdo_carries_every_joints_torque_in_one_frame_per_four_joints(rig):
    """Packed RPDO (DESIGN 3.2): each node maps its slot of 0x1F0/0x1F1 over SDO at
    bring-up, dummy entries for the others; quick stop still goes out per joint."""
    drv, arm, _ = rig
    drv.bring_up()
    n = len(drv.joint_ids)
    assert [j.store.get(0x1401, 1) for j in arm.joints] == [0x1F0] * min(n, 4) + [0x1F1] * (n - 4)
    sent = []
    drv.frame_tap = lambda t, cob, data, tx: sent.append((cob, len(data))) if tx else None
    tau = np.linspace(1.0, 3.0, n) * np.array([j.torque_scale for j in drv.joints]) * 100
    drv.sync(); drv.collect(); drv.send_torques(tau)
    drv.sync(); drv.collect()
    scales = np.array([j.torque_scale for j in drv.joints])
    assert np.all(np.abs([io.tau_command for io in arm.joint_io] - tau) <= 0.5 * scales + 1e-12)  # +-1/2 count
    assert _pdos(sent) == ([(0x1F0, 8), (0x1F1, 2 * (n - 4))] if n > 4 else [(0x1F0, 2 * n)])
    assert not any(j.counters["rpdo_too_short"] or j.counters["rpdo_too_long"] for j in arm.joints)
    drv.quick_stop()
    drv.collect()
    assert all(j.state is Ds402State.QUICK_STOP_ACTIVE for j in arm.joints)


@pytest.mark.parametrize("rig", [{"overrides": ["bus.fd=true"]},
                                 {"overrides": ["bus.fd=true"], "scenario": "planar-ideal"}], indirect=True)
def test_fd_arm_rpdo_configured_over_sdo_carries_every_joint_in_one_fd_frame(rig):
    """CAN FD profile: each joint's RPDO1 is mapped at bring-up over SDO to its slot of the
    one arm RPDO 0x1F0 (32-bit dummies for the other joints); every frame on the bus is an
    FD frame with bit-rate switch; the torques and a quick stop arrive through it."""
    drv, arm, runner = rig
    sniff = open_bus(f"virtual:{runner.bus.channel_id}", fd=True)
    drv.bring_up()
    n = len(drv.joint_ids)
    for k, j in enumerate(arm.joints):
        assert j.store.get(0x1400, 1) == 0x1F0 and j.store.get(0x1400, 2) == 1
        entries = [j.store.get(0x1600, s) for s in range(1, j.store.get(0x1600, 0) + 1)]
        assert entries == [0x0007_0020] * k + [0x6040_0010, 0x2003_0010] + [0x0007_0020] * (n - 1 - k)
    sent = []
    drv.frame_tap = lambda t, cob, data, tx: sent.append((cob, len(data))) if tx else None
    scales = np.array([j.torque_scale for j in drv.joints])
    tau = np.linspace(1.0, 3.0, n) * scales * 100
    drv.sync(); drv.collect(); drv.send_torques(tau)
    drv.sync(); drv.collect()
    assert np.all(np.abs([io.tau_command for io in arm.joint_io] - tau) <= 0.5 * scales + 1e-12)  # +-1/2 count
    assert _pdos(sent) == [(0x1F0, 4 * n if n == 3 else 32)]
    assert not any(j.counters["rpdo_too_short"] or j.counters["rpdo_too_long"] or j.counters["malformed"]
                   for j in arm.joints)
    drv.quick_stop()
    drv.collect()
    assert all(j.state is Ds402State.QUICK_STOP_ACTIVE for j in arm.joints)
    seen = []
    while (m := sniff.recv(0.0)) is not None:
        seen.append(m)
    sniff.shutdown()
    assert len(seen) > 100 and all(m.is_fd and m.bitrate_switch for m in seen)
    assert runner.profile_refused == 0


@pytest.mark.parametrize("rig", [{"overrides": ["bus.fd=true"]},
                                 {"overrides": ["bus.fd=true"], "scenario": "planar-ideal"}], indirect=True)
def test_fd_arm_hub_configured_over_sdo_sends_every_joints_feedback_in_one_frame(rig):
    """CAN FD profile with the arm hub (bus.fd_arm_tpdo, on by default): at bring-up, over
    SDO, every joint's TPDO1 is switched off (the CiA 301 valid bit) and the hub's TPDO1 is
    mapped (3 entries per joint, then its joint sample status and sample counter); then each
    SYNC brings one hub frame (64 bytes for the lwa3, 32 for planar3) instead of the joints'
    TPDO1s, carrying every joint's q, dq and tau as sampled at that SYNC, and the joints'
    statusword TPDO2 as before."""
    from drivers.protocol import codec as c
    drv, arm, runner = rig
    n = len(drv.joint_ids)
    assert arm.hub is not None and arm.hub.node_id == drv.hub_id == 32
    assert drv.node_ids == (*drv.joint_ids, 16, 32)
    drv.bring_up()
    for j in arm.joints:
        assert j.store.get(0x1800, 1) == 0x8000_0000 | (0x180 + j.node_id)  # switched off
        assert j.store.get(0x1801, 1) == 0x280 + j.node_id and j.store.get(0x1801, 2) == 0  # statusword as before
    hub = arm.hub.store
    assert hub.get(0x1800, 1) == 0x1A0 and hub.get(0x1800, 2) == 1
    assert [hub.get(0x1A00, s) for s in range(1, hub.get(0x1A00, 0) + 1)] == [
        idx << 16 | k << 8 | bits for k in range(1, n + 1) for idx, bits in ((0x2200, 32), (0x2201, 16), (0x2202, 16))
    ] + [0x2204_0008, 0x2205_0008]
    assert hub.get(0x1017) == drv.heartbeat_ms and hub.get(0x1016, 1) >> 16 == 0x7F
    assert arm.hub.nmt.name == "OPERATIONAL"
    received = []
    drv.frame_tap = lambda t, cob, data, tx: received.append((cob, len(data))) if not tx else None
    sampled = []  # plant state at each SYNC, recorded just before the lock-step integration
    advance = arm.advance
    arm.advance = lambda d: (sampled.append((arm.plant.q.copy(), arm.plant.dq.copy())), advance(d))
    tau = arm.plant.gravity_torque() + np.eye(n)[0] * (40.0 if n == 7 else 2.0)
    states = []
    for k in range(40):
        drv.sync()
        st = drv.collect()
        assert st.cycle == k and not st.missing
        # the torque as each joint sampled it at this SYNC (its 0x2002, at its scale)
        assert st.tau == pytest.approx([j.store.get(0x2002) * j.torque_scale for j in arm.joints], abs=1e-12)
        states.append(st)
        drv.send_torques(tau)
    assert _wait_until(lambda: len(sampled) >= 40), len(sampled)  # the sim integrates after its answer
    np.testing.assert_allclose([s.q for s in states], [q for q, _ in sampled[:40]], atol=0.51e-6)
    np.testing.assert_allclose([s.dq for s in states], [dq for _, dq in sampled[:40]], atol=0.51e-3)
    assert np.abs(states[-1].q - states[0].q).max() > 1e-4  # it moved
    hub_frames = [x for x in received if x[0] == 0x1A0]
    assert len(hub_frames) == 40 and set(hub_frames) == {(0x1A0, c.fd_arm_tpdo_length(n))} == {
        (0x1A0, {3: 32, 7: 64}[n])}
    assert hub.get(0x2204) == (1 << n) - 1  # every joint fresh at every SYNC
    assert not any(0x181 <= cob <= 0x180 + n for cob, _ in received)
    assert drv.stats.counters["unexpected_tpdo1"] == 0 and drv.stats.malformed == 0
    assert runner.profile_refused == 0


@pytest.mark.parametrize("rig", [{"overrides": ["bus.fd=true", "bus.fd_arm_tpdo=false"]}], indirect=True)
def test_without_the_arm_hub_every_joint_sends_its_tpdo1_on_fd(rig):
    """bus.fd_arm_tpdo: false: no hub node, the joints' TPDO1s (8 bytes each) as on classic CAN."""
    drv, arm, _ = rig
    assert arm.hub is None and drv.hub_id is None and 32 not in drv.node_ids
    drv.bring_up()
    assert all(j.store.get(0x1800, 1) == 0x180 + j.node_id for j in arm.joints)
    received = []
    drv.frame_tap = lambda t, cob, data, tx: received.append((cob, len(data))) if not tx else None
    drv.sync()
    assert not drv.collect().missing
    assert sorted(x for x in received if x[0] < 0x190) == [(0x180 + j, 8) for j in range(1, 8)]


@pytest.mark.parametrize("rig", [{"overrides": ["bus.fd=true"]}], indirect=True)
def test_a_lost_arm_hub_is_named_with_the_joints_it_carries(rig):
    """The hub falls silent after bring-up (lock-step): the watchdog's NodeTimeout names
    node 32 and says its one TPDO carries joints 1..7; the stop still reaches the joints."""
    drv, arm, _ = rig
    drv.watchdog_s = 1.0
    drv.bring_up()
    drv.sync()
    drv.collect()
    arm.nodes.remove(arm.hub)
    drv.sync()
    with pytest.raises(NodeTimeout, match=r"no TPDO from node 32 within the 1 s lock-step watchdog; node 32 is the "
                       r"CAN FD arm hub, whose one TPDO \(0x1A0\) carries the q, dq and tau of joints "
                       r"1, 2, 3, 4, 5, 6, 7") as ei:
        drv.collect()
    assert ei.value.node_ids == (32,)
    assert drv.shutdown(sdo_timeout_s=0.5) == []  # the joints are still heard: their stop is confirmed
    assert all(j.state is Ds402State.SWITCH_ON_DISABLED for j in arm.joints)


@pytest.mark.parametrize("rig", [{"overrides": ["bus.fd=true"]}], indirect=True)
def test_a_joint_stopped_behind_the_hub_is_found_by_the_hubs_sample_status_not_its_heartbeat(rig):
    """Joint 2 NMT-stopped after bring-up (lock-step): the hub still sends every joint's
    slot, joint 2's with the values it sampled last, but its sample status 0x2204 clears
    joint 2's bit, so the cycle that follows names node 2 at once (not the 250 ms heartbeat
    consumer, not the 1 s watchdog); the hub's sample counter counts its SYNCs."""
    drv, arm, _ = rig
    drv.bring_up()
    drv.sync()
    drv.collect()
    counter = arm.hub.store.get(0x2205)
    assert arm.hub.store.get(0x2204) == 0x7F and counter > 0
    drv.link.send_raw(0x000, bytes([0x02, 2]))  # NMT stop, node 2
    drv.sync()
    t0 = time.monotonic()
    with pytest.raises(NodeTimeout, match=r"node 2 .*; joint 2 behind the CAN FD arm hub \(node 32\): its TPDO came "
                       r"without their sample status bit \(0x2204\), their values not fresh$") as ei:
        drv.collect()
    assert time.monotonic() - t0 < 0.25 and ei.value.node_ids == (2,)
    assert arm.joints[1].nmt.name == "STOPPED" and arm.hub.store.get(0x2204) == 0x7F & ~0b10
    assert arm.hub.store.get(0x2205) == (counter + 1) & 0xFF


@pytest.mark.parametrize("rig", [{"overrides": ["bus.fd=true"], "scenario": "planar-ideal"}], indirect=True)
def test_a_hub_that_carries_other_joints_is_refused_at_bring_up(rig):
    drv, arm, _ = rig
    deadline = time.monotonic() + 10
    while arm.hub.nmt.name == "INITIALISING":  # the runner's power-on (a store reset) first
        assert time.monotonic() < deadline, "the sim's runner never powered the nodes on"
        time.sleep(0.001)
    arm.hub.store.set(0x2203, 1, 9)  # the hub's backplane says slot 1 holds node 9
    with pytest.raises(ProtocolError, match=r"node 32: the CAN FD arm hub carries joints \[9, 2, 3\] \(0x2203\), "
                       r"expected this arm's \[1, 2, 3\] in joint order"):
        drv.bring_up()


@pytest.mark.parametrize("rig,got,want", [
    ({"overrides": ["bus.fd=true"], "master_fd": False}, "a CAN FD", "classic CAN bus profile (bus.fd: false)"),
    ({"master_fd": True}, "a classic CAN", "CAN FD bus profile (bus.fd: true)"),
], indirect=["rig"])
def test_the_two_profiles_are_never_mixed_on_one_bus(rig, got, want):
    """A master of one profile and nodes of the other: the bring-up stops at the first
    frame of the other profile (the nodes' boot-up), naming it and what was expected."""
    drv, arm, _ = rig
    with pytest.raises(BusError, match=f"{got} frame 0x7[0-9A-F]{{2}} \\[1 bytes\\] on a {re.escape(want)}"):
        drv.bring_up()
    assert all(n.nmt.name == "PRE_OPERATIONAL" for n in arm.nodes)  # nothing was configured


@pytest.mark.parametrize("rig", [{"wire_time": True}], indirect=True)
def test_emulated_wire_time_delays_the_answers_by_their_bits_in_arbitration_order(rig):
    """bus.wire_time: every frame takes its worst-case-stuffed bits at 1 Mbit/s on one
    shared wire; the nodes' TPDOs go out lowest COB-ID first."""
    from drivers.budget import frame_bits
    drv, _, _ = rig
    drv.bring_up()
    order = []
    drv.frame_tap = lambda t, cob, data, tx: order.append(cob) if not tx else None
    floor_ns = (frame_bits(1) + 8 * frame_bits(8)) * 1000  # SYNC, then 7 joint TPDO1 + F/T TPDO1
    rx = []
    for k in range(20):
        order.clear()
        drv.sync()
        st = drv.collect()
        drv.send_torques(np.zeros(7))
        # the first SYNC after enable also carries every joint's TPDO2 (0x281..), on the wire
        # after the TPDO1s that collect() waits for: all seven taken in before the next SYNC
        tpdo2s = 7 if k == 0 else 0
        deadline = time.monotonic() + 1.0
        while sum(0x281 <= cob <= 0x287 for cob in order) < tpdo2s and time.monotonic() < deadline:
            drv._pump(0.001)
        drv._pump(0.0)
        rx.append(st.rx_ns)
        data = [cob for cob in order if 0x181 <= cob <= 0x290]
        assert data == sorted(data), (k, [hex(x) for x in data])
        if k == 0:
            assert sum(0x281 <= cob <= 0x287 for cob in data) == 7
    assert min(rx) >= floor_ns  # never faster than the wire


@pytest.mark.parametrize("rig,delay", [({"overrides": [f"plant.delay_cycles={d}"]}, d) for d in (1, 2, 3)],
                         indirect=["rig"])
def test_plant_delay_cycles_holds_the_command_in_the_drives(rig, delay):
    """plant.delay_cycles = d: a torque computed at cycle 0 acts over [SYNC d, SYNC d+1]
    and is seen in the current-derived torque sampled at SYNC d+1, never before; d = 1 is
    the bus's own delay (test_one_cycle_delay)."""
    drv, arm, _ = rig
    drv.bring_up()
    seen = []
    for k in range(delay + 4):
        drv.sync()
        seen.append(drv.collect().tau[0])
        drv.send_torques([10.0 if k == 0 else 0.0] + [0.0] * 6)
    # seen[k] is sampled at SYNC k: the command of cycle 0 acted over [SYNC d, SYNC d+1]
    assert seen[delay + 1] == pytest.approx(10.0, abs=0.05), seen
    assert all(abs(x) < 0.05 for i, x in enumerate(seen) if i != delay + 1), seen


def _acting_delays(drv, cycles: int) -> list[int]:
    """Joint 1 commanded (c + 1) x 0.1 N m in cycle c: for every cycle m, the delay in SYNCs
    (m - 1 - c) of the command c that acted over [SYNC m - 1, SYNC m], read from the
    current-derived torque sampled at SYNC m (-1: none yet)."""
    drv.bring_up()
    seen = []
    for c in range(cycles):
        drv.sync()
        seen.append(drv.collect().tau[0])
        drv.send_torques([(c + 1) * 0.1] + [0.0] * 6)
    out = []
    for m, tau in enumerate(seen):
        c = round(tau / 0.1) - 1
        assert abs(tau - (c + 1) * 0.1) < 0.02 or c == -1, (m, tau)  # one of the commands sent, whole
        out.append(m - 1 - c if c >= 0 else -1)
    return out


@pytest.mark.parametrize("rig,delay,jitter", [({"overrides": [f"plant.delay_cycles={d}", f"plant.delay_jitter_cycles={j}",
                                                              "run.seed=4"]}, d, j) for d, j in ((1, 1), (2, 2))],
                         indirect=["rig"])
def test_plant_delay_jitter_varies_the_delay_in_its_range_and_keeps_the_order(rig, delay, jitter):
    """plant.delay_jitter_cycles = J: every command acts delay_cycles to delay_cycles + J
    SYNCs after the cycle it was computed in, each delay in that range occurs, and the
    commands act in the order they were sent (none older after a newer one): a delay that
    varies per cycle, from the seed."""
    drv, _, _ = rig
    delays = _acting_delays(drv, 200)
    commands = [m - 1 - d for m, d in enumerate(delays) if d >= 0]
    assert commands == sorted(commands), "an older command acted after a newer one"
    steady = [d for d in delays[delay + jitter + 2:]]
    assert min(steady) >= delay and max(steady) <= delay + jitter, sorted(set(steady))
    assert set(steady) == set(range(delay, delay + jitter + 1)), sorted(set(steady))


def test_plant_delay_jitter_is_the_seeds():
    """The same seed draws the same delays; another seed others; J = 0 is the fixed delay."""
    def delays(*overrides):
        scen = load_scenario("lwa3-sinusoid", ["plant.delay_cycles=2", *overrides])
        ch = f"virtual:it-{next(_ids)}"
        arm = SimArm(scen, lockstep=True)
        sim_bus, bus = open_bus(ch), open_bus(ch)
        runner = SimRunner(sim_bus, arm)
        runner.start()
        try:
            drv = ArmDriver(bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns,
                            lockstep=True)
            return _acting_delays(drv, 60)
        finally:
            runner.stop()
            sim_bus.shutdown()
            bus.shutdown()
    a, b = delays("plant.delay_jitter_cycles=2", "run.seed=1"), delays("plant.delay_jitter_cycles=2", "run.seed=1")
    assert a == b
    assert delays("plant.delay_jitter_cycles=2", "run.seed=2") != a
    assert set(delays()[4:]) == {2}


@pytest.mark.parametrize("rig", [{"overrides": ["plant.delay_cycles=3"]},
                                 {"overrides": ["plant.delay_cycles=2", "plant.delay_jitter_cycles=2"]}],
                         indirect=True, ids=["fixed", "jitter"])
def test_plant_delay_drops_what_a_stopped_drive_held(rig):
    """A command held in the drives does not survive a stop: 10 N m commanded at cycle 0
    (due over [SYNC 3, SYNC 4]), a quick stop at SYNC 2, the drives enabled again: the
    10 N m never reaches the joint."""
    drv, arm, _ = rig
    drv.bring_up()
    drv.sync(); drv.collect(); drv.send_torques([10.0] + [0.0] * 6)
    drv.sync(); drv.collect(); drv.send_torques([0.0] * 7)  # SYNC 1 latched the 10 N m
    drv.quick_stop()
    drv.collect()  # the quick stop's SYNC answered: the drives have stopped
    assert not arm.joint_io[0].brake_released
    drv.bring_up()
    seen = []
    for _ in range(4):
        drv.sync()
        seen.append(drv.collect().tau[0])
        drv.send_torques([0.0] * 7)
    assert arm.joint_io[0].brake_released
    assert max(abs(x) for x in seen) < 0.05, seen


def test_torque_outside_the_pdo_range_names_the_joint(rig):
    from drivers.errors import ProtocolError
    drv, _, _ = rig
    drv.bring_up()
    drv.sync(); drv.collect()
    with pytest.raises(ProtocolError, match=r"joint 3: target torque: 400.0 is 40000 counts"):
        drv.send_torques([0.0, 0.0, 400.0, 0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ProtocolError, match=r"joint 1: target torque: value is not finite"):
        drv.send_torques([float("nan")] + [0.0] * 6)


def test_one_cycle_delay(rig):
    """The torque computed at cycle k is latched at SYNC k+1 (CiA 301 synchronous RPDO)."""
    drv, arm, _ = rig
    drv.bring_up()
    drv.sync(); drv.collect(); drv.send_torques([10.0] + [0.0] * 6)  # computed in cycle 0
    time.sleep(0.02)
    assert arm.joint_io[0].tau_command == 0.0  # latched, not applied before SYNC 1
    drv.sync(); st1 = drv.collect(); drv.send_torques([0.0] * 7)
    assert arm.joint_io[0].tau_command == pytest.approx(10.0, abs=0.05)  # acts over [SYNC 1, SYNC 2]
    assert st1.tau[0] == 0.0  # sampled at SYNC 1: the current of the previous interval
    drv.sync(); st2 = drv.collect()
    assert st2.tau[0] == pytest.approx(10.0, abs=0.05)


def test_shutdown_closes_brakes_and_stops(rig):
    drv, arm, _ = rig
    with drv:
        drv.bring_up()
        drv.sync(); drv.collect(); drv.send_torques([0.0] * 7)
    # the NMT stop is unconfirmed (no answer in CANopen): wait for the nodes to have taken it
    _wait_until(lambda: all(n.nmt.value == "stopped" for n in arm.nodes))
    assert all(not io.brake_released for io in arm.joint_io)
    assert all(n.state is Ds402State.SWITCH_ON_DISABLED for n in arm.joints)
    assert all(n.nmt.value == "stopped" for n in arm.nodes)


def test_quick_stop(rig):
    drv, arm, _ = rig
    drv.bring_up()
    drv.quick_stop()  # controlword 0x02 in every RPDO, latched at the SYNC it sends
    drv.collect()
    assert all(n.state is Ds402State.QUICK_STOP_ACTIVE for n in arm.joints)
    assert all(not io.brake_released for io in arm.joint_io)


def test_sdo_aborts_surface_with_code_and_meaning(rig):
    drv, _, _ = rig
    drv.wait_for_nodes()
    with pytest.raises(SdoAbortError) as e:
        drv.sdo_write(3, 0x6041, 0, b"\0\0")
    assert e.value.code == Abort.READ_ONLY and e.value.node_id == 3
    assert "0x06010002 (attempt to write a read only object)" in str(e.value)
    with pytest.raises(SdoAbortError) as e:
        drv.sdo_read(3, 0x5FFF, 0)
    assert e.value.code == Abort.NO_OBJECT
    with pytest.raises(SdoAbortError) as e:
        drv.sdo_write(3, 0x6060, 0, bytes([7]))  # only mode 10 is offered
    assert e.value.code == Abort.VALUE_RANGE
    with pytest.raises(SdoAbortError) as e:  # mapping while the PDO is valid
        drv.sdo_write(3, 0x1A00, 0, bytes([0]))
    assert e.value.code == Abort.DEVICE_STATE
    with pytest.raises(SdoAbortError) as e:  # heartbeat time into a TPDO
        drv.sdo_write(3, 0x1800, 1, (0x80000183).to_bytes(4, "little"))
        drv.sdo_write(3, 0x1A00, 0, bytes([0]))
        drv.sdo_write(3, 0x1A00, 1, (0x10170010).to_bytes(4, "little"))
    assert e.value.code == Abort.NOT_MAPPABLE


@pytest.mark.parametrize("start,cw", [
    (Ds402State.SWITCH_ON_DISABLED, 0x07),  # switch on without shutdown first
    (Ds402State.SWITCH_ON_DISABLED, 0x0F),  # enable operation from switch on disabled
    (Ds402State.READY_TO_SWITCH_ON, 0x80),  # fault reset without a fault
    (Ds402State.SWITCH_ON_DISABLED, 0x02),  # quick stop when not enabled: stays (no transition)
])
def test_refused_transitions_are_counted_and_state_kept(rig, start, cw):
    drv, arm, _ = rig
    drv.wait_for_nodes()
    node = arm.joints[2]
    drv.sdo_write(3, 0x6060, 0, bytes([10]))
    if start is Ds402State.READY_TO_SWITCH_ON:
        drv.sdo_write(3, 0x6040, 0, (0x06).to_bytes(2, "little"))
    assert drv.joint_state(3) is start
    before = node.counters["refused_transition"]
    drv.sdo_write(3, 0x6040, 0, cw.to_bytes(2, "little"))
    assert drv.joint_state(3) is start
    if cw != 0x02:
        assert node.counters["refused_transition"] == before + 1


def test_enable_refused_without_torque_mode(rig):
    drv, arm, _ = rig
    drv.wait_for_nodes()
    for cw in (0x06, 0x07, 0x0F):
        drv.sdo_write(2, 0x6040, 0, cw.to_bytes(2, "little"))
    assert drv.joint_state(2) is Ds402State.SWITCHED_ON  # mode 0x6060 still 0
    assert arm.joints[1].counters["refused_transition"] == 1


@pytest.mark.parametrize("rig", [{"drop_node": 5, "boot_timeout_s": 0.5}], indirect=True)
def test_node_that_never_boots_is_named(rig):
    drv, _, _ = rig
    with pytest.raises(NodeTimeout) as e:
        drv.bring_up()
    assert e.value.node_ids == (5,) and "node 5 sent no boot-up or heartbeat" in str(e.value)


def test_malformed_and_foreign_frames_never_crash_a_node(rig):
    drv, arm, _ = rig
    drv.bring_up()
    import can
    bad = [
        can.Message(arbitration_id=0x603, data=b"\x40\x00", is_extended_id=False),  # short SDO
        can.Message(arbitration_id=0x603, data=bytes.fromhex("e000100000000000"), is_extended_id=False),
        can.Message(arbitration_id=0x203, data=b"\x0f", is_extended_id=False),  # short RPDO
        can.Message(arbitration_id=0x000, data=b"\x07\x03", is_extended_id=False),  # bad NMT
        can.Message(arbitration_id=0x080, data=b"\x00\x01", is_extended_id=False),  # bad SYNC length
        can.Message(arbitration_id=0x183, is_remote_frame=True, dlc=8, is_extended_id=False),  # RTR
        can.Message(arbitration_id=0x645, data=b"\x40\x00\x10\x00\0\0\0\0", is_extended_id=False),  # other node
        can.Message(arbitration_id=0x12345, data=b"\x01", is_extended_id=True),
    ]
    for m in bad:
        drv.bus.send(m)
    n3 = arm.joints[2]
    _wait_until(lambda: n3.counters["rpdo_too_short"] and n3.counters["rtr_ignored"] and n3.counters["malformed"] >= 2
                and n3.sdo.aborts_sent >= 2)
    drv._pump(0.05)  # the aborts in
    assert n3.counters["rpdo_too_short"] == 1 and n3.counters["malformed"] >= 2
    assert n3.counters["rtr_ignored"] == 1
    assert n3.sdo.aborts_sent >= 2  # both bad SDO requests answered with an abort
    for k in range(5):  # still cycling
        drv.sync(); st = drv.collect(); drv.send_torques([0.0] * 7)
    assert not st.missing and n3.state is Ds402State.OPERATION_ENABLED


@pytest.mark.parametrize("rig", [{"lockstep": False}], indirect=True)
def test_realtime_sync_loss_is_a_joint_fault_with_emcy(rig):
    drv, arm, _ = rig
    drv.period_ns = arm.period_ns
    # 200 ms watchdogs (the driver's default is 20): a stall of this thread while the sim
    # thread runs must not fault the joints inside the three cycles below
    drv.sync_watchdog_ms = drv.rpdo_timeout_ms = 200
    drv.bring_up()
    assert all(j.store.get(0x2010) == 200 and j.store.get(0x1400, 5) == 200 for j in arm.joints)
    for _ in range(3):
        t_last_sync = time.monotonic()
        drv.sync(); drv.collect(); drv.send_torques([0.0] * 7)
    # no SYNC and no RPDO from here: wait for every joint's EMCY, the master's heartbeat
    # going on (only SYNC/RPDO stop)
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline and not set(drv.joint_ids) <= {n for n, _, _ in drv.emcy_events}:
        drv._pump(0.01)
        drv.service()
    t_detected = time.monotonic()
    assert {n for n, _, _ in drv.emcy_events} == set(drv.joint_ids), drv.emcy_events
    assert t_detected - t_last_sync > 0.200  # not before the watchdog time
    codes = {code for _, code, _ in drv.emcy_events}
    assert codes <= {0x8100, 0x8250}, [hex(x) for x in codes]
    assert all(n.state is Ds402State.FAULT for n in arm.joints)
    assert all(not io.brake_released for io in arm.joint_io)
    assert arm.joints[0].store.get(0x1001) & 0x10  # communication error bit
    with pytest.raises(NodeFault, match=r"EMCY 0x8(100|250)"):
        drv.sync(); drv.collect()
    # recovery only through fault reset and re-enable
    drv.emcy_events.clear()
    drv.service()
    drv.enable_joint(1)
    assert arm.joints[0].state is Ds402State.OPERATION_ENABLED


@pytest.mark.parametrize("rig", [{"lockstep": False}], indirect=True)
def test_a_fault_left_from_the_last_run_is_reported_and_reset_by_the_next_bring_up(rig):
    """NMT reset communication (the start of bring-up) keeps a drive fault (CiA 301: it
    resets the communication, not the application): the next bring-up reads it (0x603F),
    reports it in JointInfo.fault_at_start and clears it by an explicit fault reset."""
    drv, arm, _ = rig
    drv.period_ns = arm.period_ns
    drv.sync_watchdog_ms = drv.rpdo_timeout_ms = 100
    drv.bring_up()
    for _ in range(3):
        drv.sync(); drv.collect(); drv.send_torques([0.0] * 7)  # noqa: E702
    deadline = time.monotonic() + 2.0  # the run ends without a clean stop: SYNC, RPDOs, heartbeat stop
    while time.monotonic() < deadline and not all(n.state is Ds402State.FAULT for n in arm.joints):
        drv._pump(0.01)
    assert all(n.state is Ds402State.FAULT for n in arm.joints)
    joints = drv.bring_up()
    assert [j.fault_at_start for j in joints] == [n.emcy_log[0] for n in arm.joints]
    assert {j.fault_at_start for j in joints} <= {0x8100, 0x8130, 0x8250}
    assert all(n.state is Ds402State.OPERATION_ENABLED and n.store.get(0x603F) == 0 for n in arm.joints)
    drv.sync(); drv.collect()  # noqa: E702 (no fault raised: the error resets came)


def test_lockstep_is_deterministic():
    def run():
        scen = load_scenario("planar-ideal")
        ch = f"virtual:det-{next(_ids)}"
        arm = SimArm(scen)
        sb, mb = open_bus(ch), open_bus(ch)
        r = SimRunner(sb, arm).start()
        drv = ArmDriver(mb, scen.robot.joint_ids, 16, period_ns=scen.run.period_ns)
        drv.bring_up()
        qs = []
        for k in range(100):
            drv.sync(); st = drv.collect()
            drv.send_torques([0.5 * np.sin(0.05 * k), -0.3, 0.1])
            qs.append(st.q.copy())
        r.stop(); sb.shutdown(); mb.shutdown()
        return np.array(qs)
    a, b = run(), run()
    assert np.array_equal(a, b)
    assert np.abs(a[-1] - a[0]).max() > 1e-3  # the arm actually moved


def test_heartbeat_consumer_names_the_silent_node(rig):
    drv, arm, runner = rig
    # consumer time 5 producer times: a gap of up to 200 ms in the sim thread's heartbeats
    # names no live node
    drv.heartbeat_ms, drv.heartbeat_consumer_ms = 50, 250
    drv.bring_up()  # configures 0x1017 = 50 ms on every node
    t_end = time.monotonic() + 0.3
    while time.monotonic() < t_end:
        drv._pump(0.005)
    drv.check_heartbeats()  # everyone alive
    arm.nodes.remove(arm.joints[3])  # node 4 goes silent (no heartbeat, no answers)
    t_end = time.monotonic() + 0.6  # well past the consumer time
    while time.monotonic() < t_end:
        drv._pump(0.005)
    with pytest.raises(NodeTimeout) as e:
        drv.check_heartbeats()
    assert e.value.node_ids == (4,) and "node 4 silent for more than 250 ms" in str(e.value)


def test_own_echoed_frames_are_ignored(rig):
    """udp_multicast echoes a bus's own frames: SYNC/RPDO/NMT/SDO-request ids are not input."""
    import can
    drv, _, _ = rig
    drv.bring_up()
    echo = open_bus(f"virtual:{drv.bus.channel_id}")
    try:
        for cob, data in ((0x080, b"\x05"), (0x203, b"\x0f\x00\x00\x00"), (0x000, b"\x01\x00"),
                          (0x603, b"\x40\x00\x10\x00\0\0\0\0"), (0x77F, b"\x05")):
            echo.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
        before = drv.stats.echo_ignored
        drv.sync(); st = drv.collect(); drv.send_torques([0.0] * 7)
        drv._pump(0.05)
        assert drv.stats.echo_ignored >= before + 5 and not st.missing
    finally:
        echo.shutdown()


def test_frames_a_bus_gives_back_are_logged_once_as_sent_and_another_stations_on_our_ids_as_received():
    """udp_multicast gives the master every frame it sent back: the frame log (/can/frames,
    ``frame_tap``) has each once, as sent, not a second time as received; on a bus that
    does not echo, a frame of another station on one of our COB-IDs is logged as received.
    A virtual bus with ``receive_own_messages`` stands for the echoing one."""
    from drivers.bus import echoes_own_frames
    scen = load_scenario("planar-ideal", ())
    logs = {}
    for echoing in (True, False):
        ch = f"virtual:it-{next(_ids)}"
        sim_bus, bus, other = open_bus(ch), open_bus(ch, receive_own_messages=echoing), open_bus(ch)
        assert echoes_own_frames(bus) is echoing
        runner = SimRunner(sim_bus, SimArm(scen, lockstep=True)).start()
        drv = ArmDriver(bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns, lockstep=True)
        taps = logs[echoing] = []
        drv.frame_tap = lambda t, cob, data, tx: taps.append((cob, bytes(data), tx))
        try:
            drv.bring_up()
            for _ in range(5):
                drv.sync(); drv.collect(); drv.send_torques([0.0] * 3)  # noqa: E702
            other.send(can.Message(arbitration_id=COB_SYNC, data=b"\xf0", is_extended_id=False))
            drv.sync(); drv.collect()  # noqa: E702
        finally:
            runner.stop()
            for b in (sim_bus, bus, other):
                b.shutdown()
        if echoing:
            assert drv.stats.echo_ignored >= sum(tx for *_, tx in taps)
    received_on_ours = {e: [(cob, data) for cob, data, tx in taps if not tx and cob in drv.link.own]
                        for e, taps in logs.items()}
    assert received_on_ours == {True: [], False: [(COB_SYNC, b"\xf0")]}
    # the same frames sent either way (the master's heartbeat left out: it goes by the wall clock)
    hb = heartbeat_cob(MASTER_NODE_ID)
    sent = {e: [(cob, data) for cob, data, tx in taps if tx and cob != hb] for e, taps in logs.items()}
    assert sent[True] == sent[False] and len(sent[True]) > 30


def test_the_sim_target_polls_for_the_sync_only_around_its_due_time():
    """SimRunner.SYNC_SPIN_NS (a target in its own process, real time): recv blocks until
    the spin window before the next SYNC is due, polls (timeout 0) from then to three spins
    past it, and blocks again after that (a master that stopped sending SYNC is not polled
    for); off in lock-step and by default (a thread beside an in-process master)."""
    scen = load_scenario("lwa3-sinusoid")
    period = scen.run.period_ns
    now = [0]
    bus = open_bus(f"virtual:spin-{next(_ids)}")
    try:
        r = SimRunner(bus, SimArm(scen, lockstep=False), clock=lambda: now[0], sync_spin_ns=SimRunner.SYNC_SPIN_NS)
        spin = r.sync_spin_ns
        assert spin == 300_000
        assert r._recv_timeout(period, spin) == r.poll_s  # no SYNC seen yet
        r.last_sync_ns = 1_000_000_000
        due = r.last_sync_ns + period
        for t, expected in ((due - 2_500_000, r.poll_s), (due - spin - 200_000, 200e-6), (due - spin, 0.0),
                            (due, 0.0), (due + 3 * spin - 1, 0.0), (due + 3 * spin, r.poll_s)):
            now[0] = t
            assert r._recv_timeout(period, spin) == pytest.approx(expected), t - due
        assert SimRunner(bus, SimArm(scen, lockstep=False)).sync_spin_ns == 0
        assert SimRunner(bus, SimArm(scen, lockstep=True), sync_spin_ns=300_000).sync_spin_ns == 0
    finally:
        bus.shutdown()


def test_a_sync_the_real_time_plant_is_behind_is_answered_before_the_gap_is_integrated():
    """Real time: when a SYNC comes more than a quarter period after the plant's time (the
    sim was held up, or the SYNC is late), its TPDOs go out first and the plant integrates
    the gap afterwards, with the commands that acted in it (the last cycle's, not the ones
    latched at this SYNC); then the coming period, as after every SYNC. The answer never
    waits for an integration. A fake clock: the SYNC comes 10 ms after the plant's time."""
    scen = load_scenario("planar-ideal", ())
    arm = SimArm(scen, lockstep=False)
    sim_bus, master = open_bus("virtual:late-sync"), open_bus("virtual:late-sync")
    clock = itertools.chain([0], itertools.repeat(10_000_000)).__next__
    runner = SimRunner(sim_bus, arm, clock=clock)
    tpdo1s = {0x180 + n for n in scen.robot.joint_ids}
    seen: set[int] = set()
    calls = []
    real_advance, real_handle = arm.advance, arm.handle

    def advance(duration_ns, commands=None):
        while (m := master.recv(0.0)) is not None:
            seen.add(m.arbitration_id)
        calls.append((duration_ns, tpdo1s <= seen, (commands or arm.commands())[0].copy()))
        real_advance(duration_ns, commands)

    def handle(cob_id, data, now_ns, *, rtr=False):
        out = real_handle(cob_id, data, now_ns, rtr=rtr)
        if cob_id == 0x000:  # after NMT start: as if the drives had acted with 1 N m last cycle
            for io in arm.joint_io:
                io.brake_released, io.tau_command = True, 1.0
        return out
    arm.advance, arm.handle = advance, handle
    try:
        master.send(can.Message(arbitration_id=0x000, data=bytes([0x01, 0]), is_extended_id=False))
        master.send(can.Message(arbitration_id=COB_SYNC, data=b"\x01", is_extended_id=False))
        runner.run(until=lambda: arm.cycles >= 1)
    finally:
        sim_bus.shutdown()
        master.shutdown()
    period = scen.run.period_ns
    assert [(d, answered) for d, answered, _ in calls] == [(10_000_000, True), (period, True)]
    assert calls[0][2].tolist() == [1.0] * 3  # the gap: the commands that acted in it
    assert calls[1][2].tolist() == [0.0] * 3  # the coming period: this SYNC's (drives not enabled)
    assert runner.times.summary()["catch_up"]["count"] == 1
    assert runner.plant_wall_ns == 10_000_000 + period


def test_emcy_faults_of_one_cycle_name_every_node_and_an_error_reset_does_not_hide_them(rig):
    """Every joint's SYNC watchdog firing at once (a stall) is one NodeFault naming all of
    them, grouped by code; another node's error reset (0x0000) in the same cycle does not
    hide a fault, and a node's own later reset clears its own."""
    from drivers.protocol import codec as c
    drv, _, runner = rig
    drv.bring_up()
    inject = open_bus(f"virtual:{runner.bus.channel_id}")
    try:
        def emcys(*events):
            for node, code, reg in events:
                f = c.encode_emcy(node, code, reg)
                inject.send(can.Message(arbitration_id=f.cob_id, data=f.data, is_extended_id=False))
        drv.sync(); drv.collect(); drv.send_torques(np.zeros(7))  # noqa: E702
        emcys(*[(n, 0x8100, 0x11) for n in (1, 2, 3, 4, 5, 6, 7)], (16, 0x5000, 0x01))
        drv.sync()
        with pytest.raises(NodeFault) as ei:
            drv.collect()
        assert str(ei.value) == ("nodes 1, 2, 3, 4, 5, 6, 7: EMCY 0x8100 (communication: SYNC/heartbeat lost), "
                                 "error register 0x11; node 16: EMCY 0x5000 (device hardware), error register 0x01")
        assert ei.value.code == 0x5000 and ei.value.node_id == 16
        drv.emcy_events.clear()
        emcys((3, 0x8250, 0x11), (4, 0x0000, 0x00), (5, 0x8250, 0x11), (5, 0x0000, 0x00))
        drv.sync()
        with pytest.raises(NodeFault, match=r"^node 3: EMCY 0x8250 \([^;]*\), error register 0x11$") as ei:
            drv.collect()
        assert ei.value.node_id == 3
    finally:
        inject.shutdown()
