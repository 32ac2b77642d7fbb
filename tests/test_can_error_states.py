"""CAN error states (issue 34): a station (or the whole bus) in error passive and bus-off,
error frames injected, on the in-process buses, from a test and from the scenario's
``bus.faults``; the nodes' EMCYs and 0x1029 behaviour; the master's reactions.
docs/RELIABILITY.md ("CAN error states") lists these tests."""
from __future__ import annotations

import errno
import itertools
import json
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import can
import pytest

from drivers.bus import (CAN_ERR_ACK, CAN_ERR_BUSOFF, CAN_ERR_CNT, CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE,
                         CAN_ERR_LOSTARB, CAN_ERR_PROT, CAN_ERR_TRX, bus_off_recovery_s, describe_error_frame,
                         error_frame, fast_recv, open_bus, send_frame)
from drivers.errors import BusError, NodeFault
from drivers.protocol import codec as c
from drivers.protocol.constants import COB_NMT, NmtCommand
from drivers.protocol.frame import Frame
from drivers.protocol.od import ERROR_BEHAVIOUR_INDEX, ERROR_REGISTER_INDEX
from drivers.protocol.nmt import NmtState
from helpers import EventsOnly, driver_pair, send_tpdo
from test_daemon_processes import needs_netns

ROOT = Path(__file__).resolve().parent.parent
_ids = itertools.count()


def _pair():
    ch = f"virtual:errstate-{next(_ids)}"
    return open_bus(ch), open_bus(ch)


def _data(cob: int) -> can.Message:
    return can.Message(arbitration_id=cob, is_extended_id=False, data=b"\x01")


# ---------------------------------------------------------------- the bus
def test_a_bus_off_station_sends_and_receives_nothing_until_its_recovery():
    """Fault: a station's controller goes bus-off (python-can ``BusState.ERROR``), restart
    after 50 ms. Expected: its sends raise ``can.CanOperationError`` (ENETDOWN), what
    reaches it is lost and counted, it reports bus-off then the restart to itself as error
    frames (as SocketCAN's kernel does), and after the restart it works again and frames
    sent after the restart are kept."""
    a, b = _pair()
    ra, rb = fast_recv(a), fast_recv(b)
    try:
        assert b.state is can.BusState.ACTIVE
        b.set_error_state(can.BusState.ERROR, restart_s=0.05)
        assert b.state is can.BusState.ERROR
        m = rb(0.0)
        assert m.is_error_frame and m.arbitration_id == CAN_ERR_BUSOFF and describe_error_frame(m) == "bus-off"
        with pytest.raises(can.CanOperationError, match="bus-off") as ei:
            b.send(_data(0x181))
        assert ei.value.error_code == errno.ENETDOWN
        with pytest.raises(BusError, match=r"send of 0x182 \[01\] failed: bus-off"):
            send_frame(b, Frame(0x182, b"\x01"))
        a.send(_data(0x201))
        assert rb(0.01) is None and b.frames_lost_bus_off == 1
        assert ra(0.0) is None  # nothing of b's reached a
        time.sleep(0.06)
        a.send(_data(0x202))  # after the restart: kept
        m = rb(0.1)
        assert m.is_error_frame and describe_error_frame(m) == "controller restarted"
        assert rb(0.1).arbitration_id == 0x202 and b.state is can.BusState.ACTIVE and b.frames_lost_bus_off == 1
        b.send(_data(0x181))
        assert ra(0.1).arbitration_id == 0x181 and rb(0.0) is None
        assert not {"send", "_recv_internal"} & set(vars(b))  # the plain paths are back: no cost per frame
    finally:
        a.shutdown()
        b.shutdown()


UDP_CHILD = textwrap.dedent("""
    import json, sys, time
    sys.path.insert(0, %(root)r)
    from realtime.netns import prepare_private_netns
    prepare_private_netns()
    import can
    from drivers.bus import describe_error_frame, fast_recv, open_bus, send_frame
    from drivers.protocol.codec import Frame
    G = "239.74.163.10"
    a, b = open_bus("udp_multicast:" + G), open_bus("udp_multicast:" + G)
    ra, rb = fast_recv(a), fast_recv(b)
    out = {}
    b.set_error_state(can.BusState.ERROR, restart_s=0.1)
    out["own_report"] = describe_error_frame(rb(0.0))
    try:
        send_frame(b, Frame(0x181, b"\\x01"))  # send_data_frame, the bus's own fast path
        out["sent_while_off"] = True
    except Exception as exc:
        out["refused"] = str(exc)
    a.send(can.Message(arbitration_id=0x201, data=b"\\x02", is_extended_id=False))
    out["received_while_off"] = rb(0.02) is not None
    out["lost"] = b.frames_lost_bus_off
    time.sleep(0.1)
    out["restarted"] = describe_error_frame(rb(0.1))
    send_frame(b, Frame(0x181, b"\\x01"))
    m = ra(0.5)
    out["after"] = m.arbitration_id if m is not None else None
    b.inject_error_frame()
    m = ra(0.5)
    out["error_frame"] = describe_error_frame(m) if m is not None and m.is_error_frame else None
    a.shutdown(); b.shutdown()
    print(json.dumps(out))
""")


@needs_netns
def test_the_udp_multicast_bus_takes_the_same_error_states():
    """The echo-free udp_multicast bus (a private network namespace): bus-off refuses its
    own fast send path too, loses what reaches it, restarts; its error frames cross."""
    r = subprocess.run(["unshare", "-n", sys.executable, "-c", UDP_CHILD % {"root": str(ROOT)}],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["own_report"] == "bus-off" and "bus-off" in res["refused"] and "sent_while_off" not in res
    assert not res["received_while_off"] and res["lost"] == 1 and res["restarted"] == "controller restarted"
    assert res["after"] == 0x181 and res["error_frame"] == "protocol violation (bit stuffing error); bus error"


def test_a_station_without_a_restart_stays_bus_off_until_set_active():
    a, b = _pair()
    try:
        b.set_error_state(can.BusState.ERROR)
        time.sleep(0.01)
        assert b.state is can.BusState.ERROR
        with pytest.raises(can.CanOperationError):
            b.send(_data(0x181))
        b.state = can.BusState.ACTIVE  # python-can's setter
        b.send(_data(0x181))
        assert fast_recv(a)(0.1).arbitration_id == 0x181
        with pytest.raises(TypeError, match="expected a can.BusState"):
            b.set_error_state("bus_off")
        with pytest.raises(ValueError, match="for a bus-off .* only"):
            b.set_error_state(can.BusState.PASSIVE, restart_s=0.1)
    finally:
        a.shutdown()
        b.shutdown()


def test_an_error_passive_station_keeps_working_and_reports_it():
    a, b = _pair()
    rb = fast_recv(b)
    try:
        b.set_error_state(can.BusState.PASSIVE)
        assert b.state is can.BusState.PASSIVE
        m = rb(0.0)
        assert describe_error_frame(m) == "controller problem (RX error passive, TX error passive)"
        b.send(_data(0x181))
        a.send(_data(0x201))
        assert fast_recv(a)(0.1).arbitration_id == 0x181 and rb(0.1).arbitration_id == 0x201
        b.set_error_state(can.BusState.ACTIVE)
        assert describe_error_frame(rb(0.0)) == "controller problem (back to error active)"
    finally:
        a.shutdown()
        b.shutdown()


def test_an_injected_error_frame_reaches_every_other_station_as_socketcan_gives_it():
    a, b = _pair()
    try:
        b.inject_error_frame()
        m = fast_recv(a)(0.1)
        assert m.is_error_frame and not m.is_extended_id and m.dlc == 8
        assert describe_error_frame(m) == "protocol violation (bit stuffing error); bus error"
        with pytest.raises(ValueError, match="expected an error frame"):
            b.inject_error_frame(_data(0x181))
    finally:
        a.shutdown()
        b.shutdown()


@pytest.mark.parametrize("msg, said", [
    (error_frame(CAN_ERR_CRTL | CAN_ERR_CNT, crtl=CAN_ERR_CRTL_RX_PASSIVE, tx_errors=12, rx_errors=130),
     "controller problem (RX error passive); error counters (TX 12, RX 130)"),
    (error_frame(CAN_ERR_TRX, trx=0x70), "transceiver problem (CANL short to ground)"),
    (error_frame(CAN_ERR_LOSTARB | CAN_ERR_ACK), "lost arbitration; no ACK on transmission"),
    (error_frame(CAN_ERR_PROT, prot=0x81), "protocol violation (single bit error, on transmission)"),
    (error_frame(0), "error frame without a class (0x000)"),
])
def test_error_frames_are_said_in_words_by_their_linux_can_error_classes(msg, said):
    assert describe_error_frame(msg) == said


def test_the_bus_off_recovery_is_128_times_11_recessive_bits():
    assert bus_off_recovery_s(1_000_000) == pytest.approx(1.408e-3)
    assert bus_off_recovery_s(125_000) == pytest.approx(11.264e-3)


# ---------------------------------------------------------------- the nodes
def _operational_ft():
    from scenario import load_scenario
    from sim_target.arm import SimArm
    arm = SimArm(load_scenario("planar-ideal"), lockstep=True)
    arm.power_on(0)
    ft = arm.ft
    ft.handle(COB_NMT, bytes([NmtCommand.START, 0]), 0)
    assert ft.nmt is NmtState.OPERATIONAL
    return arm, ft


def _emcys(frames, node):
    return [c.decode_emcy(f.data) for f in frames if f.cob_id == 0x80 + node]


def test_a_node_in_error_passive_sends_emcy_8120_once_and_keeps_working():
    """Expected: EMCY 0x8120 once (not again while still error passive), the error
    register's communication bit 4 and not its generic bit (a master counts it, no fault),
    the NMT state unchanged; said again after the controller was error active."""
    arm, ft = _operational_ft()
    ft.can_error_passive(1)
    ft.can_error_passive(2)
    (e,) = _emcys(ft.tick(3), ft.node_id)
    assert (e.code, e.error_register) == (0x8120, 0x10)
    assert ft.nmt is NmtState.OPERATIONAL and ft.store.get(ERROR_REGISTER_INDEX) == 0x10
    assert _emcys(ft.tick(4), ft.node_id) == []
    ft.can_error_active(5)
    ft.can_error_passive(6)
    assert [x.code for x in _emcys(ft.tick(7), ft.node_id)] == [0x8120]


@pytest.mark.parametrize("behaviour, after", [(0, NmtState.PRE_OPERATIONAL), (1, NmtState.OPERATIONAL),
                                              (2, NmtState.STOPPED)])
def test_a_node_back_from_bus_off_sends_emcy_8140_and_follows_its_0x1029(behaviour, after):
    """Fault: node 16 (F/T) bus-off, then back. Expected: while off it is out of the arm's
    nodes (receives nothing, sends nothing, its queued EMCYs lost); back, EMCY 0x8140 with
    the generic and communication bits, and the NMT state 0x1029:01 asks for (0
    pre-operational, 1 no change, 2 stopped)."""
    arm, ft = _operational_ft()
    ft.store.set(ERROR_BEHAVIOUR_INDEX, 1, behaviour)
    arm.bus_off(16, 10)
    assert ft not in arm.nodes and ft.counters["bus_off"] == 1
    assert [f for f in arm.tick(20) if f.cob_id & 0x7F == 16] == []
    assert arm.handle(0x080, bytes([1]), 30) is not None and ft.sync_count == 0  # a SYNC it did not get
    arm.back_on_bus(16, 40)
    assert arm.nodes.index(ft) == len(arm.joints)  # back in its place
    (e,) = _emcys(arm.tick(50), 16)
    assert (e.code, e.error_register) == (0x8140, 0x11) and ft.nmt is after


def test_a_drive_back_from_bus_off_takes_its_abort_connection_reaction():
    """A joint's 0x6007 (abort connection option, default fault) decides what its drive
    does with the communication error of a bus-off: in operation enabled, a fault with
    EMCY 0x8140."""
    from drivers.protocol.ds402 import Ds402State
    from scenario import load_scenario
    from sim_target.arm import SimArm
    arm = SimArm(load_scenario("planar-ideal"), lockstep=True)
    arm.power_on(0)
    j = arm.joints[1]
    j.handle(COB_NMT, bytes([NmtCommand.START, 0]), 0)
    j.handle(0x600 + j.node_id, bytes([0x2F, 0x60, 0x60, 0, 10, 0, 0, 0]), 0)  # 0x6060: cyclic synchronous torque
    for cw in (0x06, 0x07, 0x0F):
        j.handle(0x600 + j.node_id, bytes([0x2B, 0x40, 0x60, 0, cw, 0, 0, 0]), 0)
    assert j.state is Ds402State.OPERATION_ENABLED
    arm.bus_off(2, 1)
    arm.back_on_bus(2, 2)
    assert j.state in (Ds402State.FAULT_REACTION_ACTIVE, Ds402State.FAULT)
    assert 0x8140 in [e.code for e in _emcys(arm.tick(3), 2)]


# ---------------------------------------------------------------- the master
def test_the_master_counts_error_passive_and_names_a_node_back_from_bus_off():
    """EMCY 0x8120 (error passive, no generic bit): counted, no fault. EMCY 0x8140 (back
    from bus-off): NodeFault naming the node and saying bus-off; the node remembered."""
    drv, master, node = driver_pair()
    try:
        node.send(can.Message(arbitration_id=0x082, is_extended_id=False, data=bytes([0x20, 0x81, 0x10, 0, 0, 0, 0, 0])))
        drv.sync(); send_tpdo(node, 1, 0.0); send_tpdo(node, 2, 0.0)  # noqa: E702
        drv.collect()
        assert drv.stats.error_passive == 1
        node.send(can.Message(arbitration_id=0x082, is_extended_id=False, data=bytes([0x40, 0x81, 0x11, 0, 0, 0, 0, 0])))
        drv.sync(); send_tpdo(node, 1, 0.0); send_tpdo(node, 2, 0.0)  # noqa: E702
        with pytest.raises(NodeFault, match=r"node 2: EMCY 0x8140 \(recovered from bus-off\), error register 0x11"):
            drv.collect()
        assert set(drv.link.bus_off_nodes) == {2}
    finally:
        master.shutdown()
        node.shutdown()


def test_the_masters_own_bus_off_is_a_bus_error_saying_bus_off_at_the_next_sync():
    """The master's interface goes bus-off: its own error frame (as the kernel's) tells it,
    and the next SYNC raises BusError "bus-off" instead of riding the refused sends out."""
    drv, master, node = driver_pair()
    try:
        drv.sync(); send_tpdo(node, 1, 0.0); send_tpdo(node, 2, 0.0); drv.collect()  # noqa: E702
        master.set_error_state(can.BusState.ERROR, restart_s=1.0)
        with pytest.raises(BusError, match=r"bus-off: the master's CAN controller is off the bus \(error frame: "
                                           r"bus-off\)"):
            drv.sync()
        assert drv.stats.error_frame_kinds == {"bus-off": 1}
    finally:
        master.shutdown()
        node.shutdown()


def test_an_interface_reporting_bus_state_error_stops_the_master_at_the_next_sync():
    """An adapter that reports bus-off only by its ``BusState`` (and refused sends)."""
    drv, master, node = driver_pair()
    try:
        drv.sync(); send_tpdo(node, 1, 0.0); send_tpdo(node, 2, 0.0); drv.collect()  # noqa: E702
        master.set_error_state(can.BusState.ERROR, restart_s=1.0)
        master._pending.clear()  # no error frame: the refused send and the state only
        drv.send_torques([0.0, 0.0])
        with pytest.raises(BusError, match=r"bus-off: .*its interface reports BusState.ERROR; 2 frames refused, "
                                           r"last: send of 0x.* failed: bus-off"):
            drv.sync()
    finally:
        master.shutdown()
        node.shutdown()


# ---------------------------------------------------------------- from the scenario, the whole stack
def _run(faults: str, *, duration_s: float = 1.0, inline: bool = True, more=()):
    """planar-ideal (1 kHz) in lock-step with ``bus.faults``: the daemon's loop in this
    thread against the sim on the inline bus (as ``hil run``) or a SimRunner thread."""
    from controller.daemon import StopFlag
    from controller.launch import run
    from scenario import controller_view, load_scenario
    from sim_target.arm import SimArm
    from sim_target.inline import InlineSimBus
    from sim_target.runner import SimRunner
    s = load_scenario("planar-ideal", [f"bus.faults={faults}", f"run.duration_s={duration_s}", *more])
    arm = SimArm(s, lockstep=True)
    runner = None
    if inline:
        bus = InlineSimBus(arm)
    else:
        sim_bus, bus = _pair()
        runner = SimRunner(sim_bus, arm).start()
    rec = EventsOnly()
    try:
        res = run(controller_view(s), bus, rec, lockstep=True, nric=False, duration_s=duration_s, stop=StopFlag(),
                  log=lambda line: None)
    finally:
        bus.shutdown()
        if runner is not None:
            runner.stop()
            runner.bus.shutdown()
    return res, rec, arm


def test_bus_faults_error_passive_of_a_joint_is_counted_in_the_summary_and_the_log():
    res, rec, arm = _run("[{at_s: 0.5, state: error_passive, node: 2}]")
    assert res.exit_code == 0, res.reason
    assert res.bus_load["error_passive"] == 1 and rec.meta["can_errors"]["error_passive"] == "1"
    assert arm.joints[1].emcy_log == [0x8120]
    from controller.daemon import describe_bus_load
    assert describe_bus_load(res.bus_load).endswith(", 1 error passive")


@pytest.mark.parametrize("inline", [True, False], ids=["inline", "sim-thread"])
def test_bus_faults_bus_off_of_a_joint_is_a_fault_naming_it_and_saying_bus_off(inline):
    """Joint 2 bus-off at cycle 500 for 0.5 ms (less than a period): it misses SYNC 500, is
    back after it with EMCY 0x8140; the master's lock-step watchdog names node 2 and says
    it was bus-off. The sim's side of the schedule: the same on the inline bus and in the
    runner's thread."""
    res, rec, arm = _run("[{at_s: 0.5, state: bus_off, node: 2, restart_ms: 0.5}]", inline=inline)
    assert res.exit_code == 1 and res.cycles == 500
    assert res.reason.startswith("NodeTimeout: cycle 500: no TPDO from node 2 within") and \
        res.reason.endswith("node 2 was bus-off (EMCY 0x8140, recovered from bus-off)"), res.reason
    assert rec.meta["can_errors"]["bus_off_nodes"] == "2"
    assert 0x8140 in arm.joints[1].emcy_log


def test_bus_faults_bus_off_of_the_master_is_a_safe_stop_with_the_reason_bus_off():
    res, rec, _ = _run("[{at_s: 0.5, state: bus_off, master: true}]")
    assert res.exit_code == 1 and res.cycles == 500
    assert res.reason.startswith("BusError: cycle 499: bus-off: the master's CAN controller is off the bus"), res.reason
    assert (500, "warning", "bus.faults: the master's CAN controller: bus-off (restart after 1.408 ms) at cycle 500") \
        in rec.events
    assert rec.meta["can_errors"]["bus_off"] == "error frame: bus-off"


def test_bus_faults_error_passive_of_the_whole_bus_reaches_every_station():
    res, rec, arm = _run("[{at_s: 0.3, state: error_passive}]")
    assert res.exit_code == 0, res.reason
    assert res.bus_load["error_passive"] == len(arm.nodes) + 1  # every node's EMCY, and the master's own
    assert all(n.emcy_log == [0x8120] for n in arm.nodes)


def test_bus_faults_error_frame_is_counted_and_said_never_raised():
    res, rec, _ = _run("[{at_s: 0.3, state: error_frame, node: 1}]")
    assert res.exit_code == 0, res.reason
    assert res.bus_load["error_frames"] == 1
    assert rec.meta["can_errors"]["error frame: protocol violation (bit stuffing error); bus error"] == "1"


def test_master_bus_faults_on_an_interface_that_cannot_take_them_are_refused_before_bring_up():
    from controller.robot import CanArm
    from scenario import controller_view, load_scenario
    view = controller_view(load_scenario("planar-ideal", ["bus.faults=[{at_s: 0.5, state: bus_off, master: true}]"]))

    class Plain(can.BusABC):  # a python-can interface of its own, no settable error state
        def __init__(self, channel):
            super().__init__(channel=channel)

        def send(self, msg, timeout=None):
            pass

        def _recv_internal(self, timeout):
            return None, False
    bus = Plain(channel="plain")
    try:
        with pytest.raises(BusError, match=r"bus.faults of the master's own controller need one of the "
                                           r"project's in-process buses .*Plain cannot"):
            CanArm(view, bus, lockstep=True).master_faults(view)
    finally:
        bus.shutdown()


@pytest.mark.parametrize("fault, said", [
    ("{at_s: 1.0, state: bus_off, node: 9}", r"bus.faults\[0\].node: no node 9 on this bus: expected one of the "
                                             r"arm's \(joints 1, 2, 3, F/T 16\)"),
    ("{at_s: 1.0, state: error_passive, restart_ms: 3}", r"bus.faults\[0\].restart_ms: a restart time belongs to a "
                                                         r"bus-off"),
    ("{at_s: 100.0, state: bus_off}", r"bus.faults\[0\].at_s: expected a time within the run"),
    ("{at_s: 0, state: bus_off}", r"bus.faults\[0\].at_s: expected a value > 0.0"),
    ("{at_s: 1.0, state: warning}", r"bus.faults\[0\].state: expected one of 'error_passive', 'bus_off', "
                                    r"'error_frame', got 'warning'"),
    ("{at_s: 1.0, state: bus_off, node: 1, master: true}", r"bus.faults\[0\]: one station a fault"),
    ("{at_s: 1.0, state: bus_off, restart_ms: -1}", r"bus.faults\[0\].restart_ms: expected a value > 0.0"),
    ("{at_s: 1.0, state: bus_off, station: 2}", r"bus.faults\[0\].station: unknown key"),
])
def test_bad_bus_faults_are_refused_naming_file_line_and_what_was_expected(tmp_path, fault, said):
    from scenario import load_scenario
    from scenario.yamlfile import ConfigError
    src = (load_scenario("planar-ideal").source and open(load_scenario("planar-ideal").source).read())
    f = tmp_path / "s.yaml"
    f.write_text(src.replace("bus:\n  spec: auto\n", f"bus:\n  spec: auto\n  faults:\n    - {fault}\n"))
    with pytest.raises(ConfigError, match=said) as ei:
        load_scenario(f)
    assert f"{f}:10" in str(ei.value)
