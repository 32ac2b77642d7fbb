"""Interop: the third-party ``canopen`` package, as master with our shipped EDS, brings a
simulated joint to operation enabled over SDO and receives its TPDO on SYNC."""
from __future__ import annotations

import time

import canopen
import pytest

from drivers.protocol.ds402 import Ds402State, state_from_statusword
from drivers.protocol.eds import EDS_DIR
from hil.config import load_scenario
from sim_target.arm import SimArm
from sim_target.runner import SimRunner
from drivers.bus import open_bus


@pytest.fixture
def network():
    scen = load_scenario("lwa3-sinusoid")
    arm = SimArm(scen)
    sim_bus = open_bus("virtual:interop")
    runner = SimRunner(sim_bus, arm).start()
    net = canopen.Network()
    net.connect(interface="virtual", channel="interop")
    yield net, arm
    net.disconnect()
    runner.stop()
    sim_bus.shutdown()


def test_canopen_master_enables_joint_and_receives_tpdo(network):
    net, arm = network
    node = canopen.RemoteNode(3, str(EDS_DIR / "lwa3_joint.eds"))
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    assert node.sdo["Device type"].raw & 0xFFFF == 402
    assert node.sdo["Gear ratio"]["Motor revolutions"].raw == 450
    assert node.sdo["Manufacturer device name"].raw == "lwa3 joint 3"  # segmented upload
    node.sdo["Modes of operation"].raw = 10
    for cw in (0x06, 0x07, 0x0F):
        node.sdo["Controlword"].raw = cw
    assert state_from_statusword(node.sdo["Statusword"].raw) is Ds402State.OPERATION_ENABLED
    assert arm.joints[2].state is Ds402State.OPERATION_ENABLED
    # read the TPDO configuration through the EDS names, start the node, SYNC, receive
    node.tpdo.read()
    assert [v.name for v in node.tpdo[1].map] == [
        "Position actual value", "Velocity actual value (PDO)", "Torque actual value (PDO)"]
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    for _ in range(3):
        net.sync.transmit()  # canopen sends a 0-byte SYNC: accepted (counted) by the node
        assert node.tpdo[1].wait_for_reception(2.0) is not None
    assert node.tpdo[1]["Position actual value"].raw == round(arm.plant.q[2] * 1e6) or abs(
        node.tpdo[1]["Position actual value"].raw - arm.plant.q[2] * 1e6) < 100
    assert arm.joints[2].counters["sync_without_counter"] >= 3
