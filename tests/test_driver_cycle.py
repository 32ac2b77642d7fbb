"""ArmDriver's cyclic path against frames the test plays itself (no sim): late TPDOs and
the stale-reuse limit. Real time on the in-process bus."""
from __future__ import annotations

import itertools

import pytest

from drivers.errors import NodeTimeout
from helpers import driver_pair, send_tpdo


@pytest.fixture
def pair():
    drv, master, node = driver_pair(rx_deadline_ns=3_000_000)
    yield drv, node
    master.shutdown()
    node.shutdown()


def test_a_late_tpdo_is_counted_and_never_taken_as_the_next_cycles_answer(pair):
    drv, node = pair
    send_tpdo(node, 1, 0.111)  # joint 1's answer to the previous SYNC, after its deadline
    drv.sync()
    send_tpdo(node, 1, 0.222)
    send_tpdo(node, 2, 0.333)
    st = drv.collect()
    assert st.q == pytest.approx([0.222, 0.333], abs=1e-6)
    assert st.missing == ()
    assert drv.stats.late_frames == 1


def test_stale_values_are_reused_until_the_stale_tpdo_time_then_the_node_is_named(pair):
    """Stale-TPDO time 15 ms at a 10 ms period: missing in 2 cycles is ridden through
    (each use counted), the third consecutive miss (20 ms after the first unanswered SYNC)
    stops the run naming the node."""
    drv, node = pair
    for k in range(2):
        drv.clock.next_cycle()
        drv.sync()
        send_tpdo(node, 2, 0.5)
        st = drv.collect()
        assert st.missing == (1,)
        assert drv.stats.stale_uses == k + 1
    drv.clock.next_cycle()
    drv.sync()
    send_tpdo(node, 2, 0.5)
    with pytest.raises(NodeTimeout, match=r"node 1 missed its TPDO for 3 consecutive cycles, missing for 2\d\.\d ms "
                       r"of cycles since the first unanswered SYNC \(stale-TPDO time 15 ms") as ei:
        drv.collect()
    assert ei.value.node_ids == (1,)
    assert drv.positions()[0] == 0.0  # the last value, never invented


def test_a_stall_of_the_master_itself_is_not_held_against_the_nodes(pair):
    """The master sends no SYNC for 40 ms (its own stall, longer than the 15 ms stale-TPDO
    time) while node 1 misses its answer before and after: only the cycles the master ran
    count (at most one period per SYNC), so two misses are ridden through; a third is not."""
    drv, node = pair
    for k in range(2):
        if k == 1:
            drv.clock.k += 4  # 40 ms without a cycle
        drv.clock.next_cycle()
        drv.sync()
        send_tpdo(node, 2, 0.5)
        assert drv.collect().missing == (1,)
    drv.clock.next_cycle()
    drv.sync()
    send_tpdo(node, 2, 0.5)
    with pytest.raises(NodeTimeout, match=r"node 1 missed its TPDO for 3 consecutive cycles, missing for 2\d\.\d ms"):
        drv.collect()


def test_one_late_answer_is_not_named_as_a_second_station_but_repeated_duplicates_are():
    """After a stall of the machine one cycle's answers arrive with the next cycle's: one
    plausible duplicate per COB-ID, which the fault reason must not blame on a second
    station; a second station sends its frames cycle after cycle (named from ANOMALY_MIN
    duplicates on), or other data (an implausible jump: named at once)."""
    from drivers.master.cyclic import ANOMALY_MIN
    from helpers import driver_pair, send_tpdo
    drv, master, node = driver_pair()
    try:
        def cycle(duplicates: bool):
            drv.clock.next_cycle()
            drv.sync()
            send_tpdo(node, 1, 0.1)
            send_tpdo(node, 2, 0.2)
            if duplicates:
                send_tpdo(node, 1, 0.1)
            drv.collect()
        cycle(True)
        for _ in range(3):
            cycle(False)
        assert drv.stats.counters["duplicate_tpdo"] == 1
        assert drv.tpdo_anomalies() == ""  # one duplicate: not named
        for _ in range(ANOMALY_MIN - 1):
            cycle(True)
        cycle(False)  # the last duplicate is taken at this SYNC (queued behind the cycle's answers)
        assert drv.stats.counters["duplicate_tpdo"] == ANOMALY_MIN == 3
        assert "0x181: 3 duplicate TPDOs, 0 implausible jumps: two stations may be sending" in drv.tpdo_anomalies()
        assert "0x182" not in drv.tpdo_anomalies()
        drv.exchange.jump_limit = [0.1, 0.1]  # what bring-up sets from the velocity limits [rad per period]
        drv.clock.next_cycle()
        drv.sync()
        send_tpdo(node, 1, 0.1)
        send_tpdo(node, 2, 2.5)  # another station's data on 0x182: a jump of 2.3 rad in one period
        drv.collect()
        assert "0x182: 0 duplicate TPDOs, 1 implausible jumps" in drv.tpdo_anomalies()
    finally:
        master.shutdown()
        node.shutdown()


@pytest.mark.parametrize("poll_rx", [False, True])
def test_the_receive_window_is_polled_only_when_asked_and_takes_the_same_answers(poll_rx):
    """``poll_rx`` (a daemon with a CPU of its own): every recv in the receive window is
    non-blocking, so the CPU never halts there; without it the window is slept in. The
    answers taken and the missing node are the same either way."""
    drv, master, node = driver_pair(rx_deadline_ns=2_000_000, poll_rx=poll_rx)
    # a clock that moves 50 us per reading: the window holds the same number of recvs
    # however fast or loaded the machine is (a stall cannot end it early)
    drv.clock = itertools.count(drv.clock(), 50_000).__next__
    timeouts = []
    inner = drv.link.recv

    def recv(timeout):
        timeouts.append(timeout)
        return inner(timeout)
    drv.link.recv = recv
    try:
        drv.sync()
        send_tpdo(node, 1, 0.25)  # joint 2 stays silent: the window runs to its deadline
        timeouts.clear()
        st = drv.collect()
        assert st.q[0] == pytest.approx(0.25, abs=1e-6) and st.missing == (2,)
        if poll_rx:
            assert timeouts and set(timeouts) == {0.0}
            assert len(timeouts) > 10  # polled through the 2 ms window
        else:
            assert max(timeouts) > 1e-3  # blocked for (most of) the rest of the window
    finally:
        master.shutdown()
        node.shutdown()


def test_poll_rx_is_never_used_in_lock_step():
    from drivers.master.driver import ArmDriver
    from drivers.bus import open_bus
    bus = open_bus("virtual:poll-lockstep")
    try:
        assert ArmDriver(bus, [1], ft_id=None, lockstep=True, poll_rx=True).poll_rx is False
        assert ArmDriver(bus, [1], ft_id=None, lockstep=False, poll_rx=True).poll_rx is True
        assert ArmDriver(bus, [1], ft_id=None, lockstep=False).poll_rx is False
    finally:
        bus.shutdown()


@pytest.fixture
def hub_pair():
    """Joints 1 and 2 behind the CAN FD arm hub 32 (real time, no F/T sensor)."""
    drv, master, node = driver_pair(rx_deadline_ns=3_000_000, fd=True, fd_hub_id=32)
    yield drv, node
    master.shutdown()
    node.shutdown()


def test_the_arm_hubs_frame_carries_every_joint_and_a_joint_tpdo1_is_not_taken(hub_pair):
    from helpers import send_hub_tpdo
    drv, node = hub_pair
    assert drv.node_ids == (1, 2, 32)
    drv.clock.next_cycle()
    drv.sync()
    send_tpdo(node, 1, 0.9)  # a joint's own TPDO1 (switched off at bring-up): not feedback
    send_hub_tpdo(node, [0.25, -0.5])
    st = drv.collect()
    assert st.missing == () and st.q == pytest.approx([0.25, -0.5], abs=1e-6)
    assert drv.stats.counters["unexpected_tpdo1"] == 1
    drv.clock.next_cycle()
    drv.sync()
    send_hub_tpdo(node, [0.26, -0.49])
    send_hub_tpdo(node, [0.27, -0.48])  # a second one in the cycle, after the cycle had all it awaited
    st = drv.collect()
    assert st.q == pytest.approx([0.26, -0.49], abs=1e-6)
    drv.clock.next_cycle()
    drv.sync()  # takes the second one first: late, a duplicate of its cycle, never this cycle's answer
    assert drv.stats.late_frames == 1 and drv.stats.counters["duplicate_tpdo"] == 1
    assert drv.positions() == pytest.approx([0.27, -0.48], abs=1e-6)
    send_hub_tpdo(node, [0.28, -0.47])
    assert drv.collect().q == pytest.approx([0.28, -0.47], abs=1e-6)


def test_a_missing_hub_frame_is_the_stale_rule_of_the_hub_named_with_its_joints(hub_pair):
    """Stale-TPDO time 15 ms at a 10 ms period: the hub's frame missing in 2 cycles is ridden
    through (every joint's last values used, one stale use per cycle: one node), the third
    consecutive miss stops the run naming node 32 and the joints it carries."""
    from helpers import send_hub_tpdo
    drv, node = hub_pair
    drv.clock.next_cycle()
    drv.sync()
    send_hub_tpdo(node, [0.1, 0.2])
    assert drv.collect().missing == ()
    for k in range(2):
        drv.clock.next_cycle()
        drv.sync()
        st = drv.collect()
        assert st.missing == (32,) and st.q == pytest.approx([0.1, 0.2], abs=1e-6)
        assert drv.stats.stale_uses == k + 1
    drv.clock.next_cycle()
    drv.sync()
    with pytest.raises(NodeTimeout, match=r"node 32 missed its TPDO for 3 consecutive cycles, missing for 2\d\.\d ms "
                       r".*; node 32 is the CAN FD arm hub, whose one TPDO \(0x1A0\) carries the q, dq and tau of "
                       r"joints 1, 2$") as ei:
        drv.collect()
    assert ei.value.node_ids == (32,)


@pytest.mark.parametrize("compiled", [True, False])
def test_a_joint_not_fresh_behind_the_hub_is_stale_and_named_within_the_stale_time(compiled):
    """The hub's TPDO keeps coming, but its joint sample status (0x2204) says joint 2's slot
    is not fresh (the joint stopped on the backplane): joint 2 is stale (its last values
    used, counted), and its third such cycle stops the run naming node 2 within the 15 ms
    stale-TPDO time, not after its 250 ms heartbeat; both paths alike."""
    from helpers import send_hub_tpdo
    drv, master, node = driver_pair(rx_deadline_ns=3_000_000, fd=True, fd_hub_id=32, compiled=compiled)
    try:
        drv.clock.next_cycle()
        drv.sync()
        send_hub_tpdo(node, [0.1, 0.2])
        assert drv.collect().missing == ()
        for k in range(2):
            drv.clock.next_cycle()
            drv.sync()
            send_hub_tpdo(node, [0.3, 0.2], status=0b01)
            st = drv.collect()
            assert st.missing == (2,) and st.q == pytest.approx([0.3, 0.2], abs=1e-6)
            assert drv.stats.stale_uses == k + 1
        drv.clock.next_cycle()
        drv.sync()
        send_hub_tpdo(node, [0.3, 0.2], status=0b01)
        with pytest.raises(NodeTimeout, match=r"node 2 missed its TPDO for 3 consecutive cycles, missing for "
                           r"2\d\.\d ms .*; joint 2 behind the CAN FD arm hub \(node 32\): its TPDO came without "
                           r"their sample status bit \(0x2204\), their values not fresh$") as ei:
            drv.collect()
        assert ei.value.node_ids == (2,)
    finally:
        master.shutdown()
        node.shutdown()


def test_a_silent_node_is_named_by_collect_the_step_that_finds_it_never_by_send_torques():
    """The heartbeat consumer is the last step of ``collect`` (the node monitor's cycle
    step): a node silent for longer than the consumer time (250 ms, 25 periods here) is a
    NodeTimeout from ``collect`` of the cycle that finds it; ``send_torques`` only sends."""
    drv, master, node = driver_pair(max_stale_ms=1000.0)  # the stale-TPDO rule out of the way
    try:
        found = None
        for k in range(40):
            drv.clock.next_cycle()
            drv.sync()
            send_tpdo(node, 1, 0.0)
            if k < 5:  # joint 2 answers the first 5 SYNCs, then falls silent
                send_tpdo(node, 2, 0.0)
            try:
                drv.collect()
            except NodeTimeout as exc:
                found = k, exc
                break
            drv.send_torques([0.0, 0.0])
        assert found is not None, "no NodeTimeout in 40 cycles"
        k, exc = found
        assert exc.node_ids == (2,) and "node 2 silent for more than 250 ms" in str(exc)
        assert 4 + 25 <= k <= 4 + 26  # last heard in cycle 4: found 25 periods later
    finally:
        master.shutdown()
        node.shutdown()
