"""Interop: the third-party ``canopen`` package as the master, with our shipped EDS, on the
in-process bus (and on a real vcan0 in the guest, marker ``vcan``).

- raw CiA 402 over SDO and a TPDO on SYNC (the first thing any tool does);
- canopen's own CiA 402 class ``BaseNode402``: ``setup_402_state_machine()``, the mode of
  operation (0x6061 follows 0x6060), the power states through the statusword TPDO it waits
  for (event-driven with inhibit time and event timer), quick stop, a fault (RPDO deadline)
  seen by it and cleared with its fault reset, the brake closed outside operation enabled;
- ``RemoteNode``: every readable object read, every writable one written and read back; a
  PDO re-mapped with ``pdo.read()`` / map changes / ``pdo.save()``;
- NMT through ``nmt.state``, heartbeat through ``nmt.wait_for_heartbeat``, EMCY through
  canopen's ``emcy`` consumer.
"""
from __future__ import annotations

import contextlib
import os
import struct
import subprocess
import threading
import time
from pathlib import Path

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from drivers.bus import open_bus
from drivers.protocol.codec import MappingEntry
from drivers.protocol.ds402 import Ds402State, state_from_statusword
from drivers.protocol.eds import EDS_DIR
from drivers.slave.drive import EMCY_RPDO_TIMEOUT
from helpers import stop
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.runner import SimRunner

JOINT_EDS = str(EDS_DIR / "lwa3_joint.eds")
ROOT = Path(__file__).resolve().parent.parent
SYNC_S = 0.01
"""SYNC and RPDO period of the canopen master [s] (10 ms: a slow but ordinary master)"""


class _Receptions:
    """How often canopen has received one PDO (counted in its callback), so that a test can
    wait for the PDO its SYNC brings: canopen's ``wait_for_reception`` clears its flag when
    the wait starts, and a PDO that came between the SYNC and the wait is never seen."""

    def __init__(self, pdo):
        self.count = 0
        self._cond = threading.Condition()
        pdo.add_callback(self._received)

    def _received(self, _pdo) -> None:
        with self._cond:
            self.count += 1
            self._cond.notify_all()

    def wait_past(self, count: int, timeout: float = 2.0) -> bool:
        """True once more than ``count`` receptions were counted, False after ``timeout`` [s]."""
        with self._cond:
            return self._cond.wait_for(lambda: self.count > count, timeout)


def _bootup_event(node) -> threading.Event:
    """An event set by the node's next boot-up message (NMT state 0), registered now; unlike
    canopen's ``wait_for_bootup``, it keeps a boot-up that came before the wait starts."""
    booted = threading.Event()
    node.nmt.add_heartbeat_callback(lambda state: booted.set() if state == 0 else None)
    return booted


def _rig(channel: str, *, lockstep: bool):
    scen = load_scenario("lwa3-sinusoid")
    arm = SimArm(scen, lockstep=lockstep)
    sim_bus = open_bus(f"virtual:{channel}")
    runner = SimRunner(sim_bus, arm).start()
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)

    def close():
        net.sync.stop()
        net.disconnect()
        runner.stop()
        sim_bus.shutdown()
    return net, arm, close


@pytest.fixture
def network():
    net, arm, close = _rig("interop", lockstep=True)
    yield net, arm
    close()


@pytest.fixture
def realtime_network():
    """The sim target paced by the wall clock, so that its watchdogs (RPDO deadline) run."""
    net, arm, close = _rig("interop-rt", lockstep=False)
    yield net, arm
    close()


def test_canopen_master_enables_joint_and_receives_tpdo(network):
    net, arm = network
    node = canopen.RemoteNode(3, JOINT_EDS)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    assert node.sdo["Device type"].raw & 0xFFFF == 402
    assert node.sdo["Gear ratio"]["Motor revolutions"].raw == 450
    assert node.sdo["Manufacturer device name"].raw == "lwa3 joint 3"  # segmented upload
    node.sdo["Modes of operation"].raw = 10
    assert node.sdo["Modes of operation display"].raw == 10  # follows at once (CiA 402)
    for cw in (0x06, 0x07, 0x0F):
        node.sdo["Controlword"].raw = cw
    assert state_from_statusword(node.sdo["Statusword"].raw) is Ds402State.OPERATION_ENABLED
    assert arm.joints[2].state is Ds402State.OPERATION_ENABLED
    # read the TPDO configuration through the EDS names, start the node, SYNC, receive
    node.tpdo.read()
    assert [v.name for v in node.tpdo[1].map] == [
        "Position actual value", "Velocity actual value (PDO)", "Torque actual value (PDO)"]
    rx = _Receptions(node.tpdo[1])
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    for _ in range(3):
        before = rx.count
        net.sync.transmit()  # canopen sends a 0-byte SYNC: accepted (counted) by the node
        assert rx.wait_past(before), "no TPDO1 within 2 s of the SYNC"
    assert abs(node.tpdo[1]["Position actual value"].raw - arm.plant.q[2] * 1e6) < 100
    assert arm.joints[2].counters["sync_without_counter"] >= 3


def _node402(net, nid: int) -> BaseNode402:
    node = BaseNode402(nid, JOINT_EDS)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine()  # pdo.read() over SDO; statusword TPDO and controlword RPDO found
    assert 0x6041 in node.tpdo_pointers and 0x6061 in node.tpdo_pointers and 0x6040 in node.rpdo_pointers
    net.sync.start(SYNC_S)
    node.rpdo[1].start(SYNC_S)  # RPDO1 is synchronous (type 1): canopen expects it sent cyclically
    return node


def _walk_402(node: BaseNode402, brake_open=None) -> None:
    """The CiA 402 walk through BaseNode402's own API; ``brake_open()`` (in-process only)
    reports the simulated drive's holding brake."""
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"  # logs (does not raise) when not confirmed
    assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
    assert node.sdo[0x6061].raw == 10
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED"
    if brake_open:
        assert brake_open()
    node.state = "QUICK STOP ACTIVE"
    assert node.state == "QUICK STOP ACTIVE"
    if brake_open:
        assert not brake_open()
    node.state = "SWITCH ON DISABLED"
    assert node.state == "SWITCH ON DISABLED"
    assert node.check_statusword() & 0x6F == 0x40 or node.statusword & 0x4F == 0x40
    if brake_open:
        assert not brake_open()
    node.state = "OPERATION ENABLED"  # and once more all the way up from switch on disabled
    assert node.state == "OPERATION ENABLED"
    node.state = "SWITCHED ON"
    assert node.state == "SWITCHED ON"
    if brake_open:
        assert not brake_open()


def test_basenode402_mode_and_power_states(network):
    net, arm = network
    node = _node402(net, 3)
    _walk_402(node, brake_open=lambda: arm.joint_io[2].brake_released)
    assert arm.joints[2].counters["refused_transition"] == 0


def test_basenode402_sees_rpdo_deadline_fault_and_resets_it(realtime_network):
    net, arm = realtime_network
    node = _node402(net, 2)
    node.sdo[0x1400][5].raw = 200  # RPDO1 deadline monitoring: 200 ms (20 periods: a loaded machine rides through)
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    node.state = "OPERATION ENABLED"
    assert arm.joint_io[1].brake_released
    node.emcy.reset()
    time.sleep(5 * SYNC_S)  # CiA 301: deadline monitoring starts with the first RPDO received
    assert arm.joints[1].state is Ds402State.OPERATION_ENABLED
    node.rpdo[1].stop()  # the master stops sending: the deadline passes
    err = node.emcy.wait(EMCY_RPDO_TIMEOUT, timeout=2.0)
    assert err is not None and err.code == EMCY_RPDO_TIMEOUT and err.register & 0x11 == 0x11
    deadline = time.monotonic() + 1.0
    while node.state != "FAULT" and time.monotonic() < deadline:
        node.check_statusword()
    assert node.state == "FAULT" and node.is_faulted()
    assert not arm.joint_io[1].brake_released
    assert node.sdo[0x603F].raw == EMCY_RPDO_TIMEOUT
    assert [e.code for e in node.emcy.active] == [EMCY_RPDO_TIMEOUT]
    node.rpdo[1].start(SYNC_S)
    node.reset_from_fault()  # fault reset (0x80 edge), then up to operation enabled
    assert node.state == "OPERATION ENABLED"
    assert node.sdo[0x603F].raw == 0 and node.sdo[0x1001].raw == 0
    assert node.emcy.active == []  # the error reset EMCY (0x0000) cleared canopen's list
    assert arm.joint_io[1].brake_released


def _map_rpdos(node, *maps: list[str]) -> None:
    """RPDO n = the objects ``maps[n - 1]`` (synchronous, type 1), mapped over SDO in
    pre-operational with canopen's ``rpdo.save()``."""
    node.nmt.state = "PRE-OPERATIONAL"
    node.rpdo.read()
    for n, names in enumerate(maps, 1):
        node.rpdo[n].clear()
        for name in names:
            node.rpdo[n].add_variable(name)
        node.rpdo[n].trans_type = 1
        node.rpdo[n].enabled = True
    node.rpdo.save()


def test_basenode402_drives_a_joint_in_cst_with_the_standard_target_torque_mapping(network):
    """The usual cyclic synchronous torque mapping of a third-party master, RPDO1 =
    controlword 0x6040 + target torque 0x6071 (per mille of 0x6076), mapped over SDO: the
    torque reaches the plant and moves the joint."""
    net, arm = network
    nid = 4
    joint = arm.joints[nid - 1]
    node = BaseNode402(nid, JOINT_EDS)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    _map_rpdos(node, ["Controlword", "Target torque"])
    assert [joint.store.get(0x1600, k) for k in (0, 1, 2)] == [2, 0x6040_0010, 0x6071_0010]
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine()
    node.rpdo[1]["Target torque"].raw = 0
    net.sync.start(SYNC_S)
    node.rpdo[1].start(SYNC_S)
    node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED" and node.statusword & 0x1000  # bit 12: target torque used
    q0 = arm.plant.q[nid - 1]
    permille = 100  # 10 % of the rated torque
    node.rpdo[1]["Target torque"].raw = permille
    node.rpdo[1].update()
    expected = permille * joint.params.rated_torque / 1000
    deadline = time.monotonic() + 2.0
    while abs(arm.joint_io[nid - 1].tau_command - expected) > 1e-9 and time.monotonic() < deadline:
        time.sleep(SYNC_S)
    assert arm.joint_io[nid - 1].tau_command == pytest.approx(expected)
    time.sleep(30 * SYNC_S)
    node.state = "SWITCHED ON"
    moved = arm.plant.q[nid - 1] - q0
    assert abs(moved) > 1e-3, moved  # the torque acted on the plant
    assert node.sdo[0x6071].raw == permille


def _wait_for(cond, timeout: float) -> bool:
    """Poll ``cond()`` every SYNC period until true or ``timeout`` [s] passed."""
    deadline = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(SYNC_S)
    return True


def _csp_then_csv(net, node: BaseNode402, truth, timeout: float = 10.0) -> None:
    """canopen's BaseNode402 as a csp/csv master: RPDO1 = 0x6040 + 0x607A, RPDO2 = 0x60FF
    (mapped over SDO with ``rpdo.save()``), SYNC and RPDO1 every 10 ms, RPDO2 when its
    target changes (synchronous: the drive holds it from the next SYNC on); csp to a
    target 0.05 rad from where the joint stands, then csv (switched while enabled) at 0.1
    rad/s and back to 0. ``truth()``: the joint's (q [rad], dq [rad/s]) as the sim has them."""
    node.TIMEOUT_SWITCH_STATE_FINAL = node.TIMEOUT_SWITCH_OP_MODE = 5.0  # a slow host (the guest) rides through,
    node.TIMEOUT_CHECK_TPDO = 2.0  # and a statusword TPDO (its event timer: 100 ms) that comes late
    _map_rpdos(node, ["Controlword", "Target position"], ["Target velocity"])
    node.nmt.state = "OPERATIONAL"
    node.setup_402_state_machine()
    q0 = node.sdo["Position actual value"].raw
    node.rpdo[1]["Target position"].raw = q0
    node.rpdo[2]["Target velocity"].raw = 0
    net.sync.start(SYNC_S)
    node.rpdo[1].start(SYNC_S)
    node.rpdo[2].transmit()
    node.op_mode = "CYCLIC SYNCHRONOUS POSITION"
    assert node.op_mode == "CYCLIC SYNCHRONOUS POSITION" and node.sdo[0x6061].raw == 8
    node.state = "OPERATION ENABLED"
    assert node.state == "OPERATION ENABLED" and node.statusword & 0x1000  # bit 12: follows the target
    target = q0 + 50_000  # [urad]
    node.rpdo[1]["Target position"].raw = target
    node.rpdo[1].update()
    assert _wait_for(lambda: abs(truth()[0] - target * 1e-6) < 2e-3, timeout), (truth()[0], target * 1e-6)
    node.rpdo[2]["Target velocity"].raw = 100  # [mrad/s]
    node.rpdo[2].transmit()
    node.op_mode = "CYCLIC SYNCHRONOUS VELOCITY"  # while enabled: taken at the next SYNC
    assert node.op_mode == "CYCLIC SYNCHRONOUS VELOCITY" and node.state == "OPERATION ENABLED"
    assert _wait_for(lambda: abs(truth()[1] - 0.1) < 0.01, timeout), truth()
    q1 = truth()[0]
    assert _wait_for(lambda: truth()[0] - q1 > 0.01, timeout)  # it moves on at the target velocity
    node.rpdo[2]["Target velocity"].raw = 0
    node.rpdo[2].transmit()
    assert _wait_for(lambda: abs(truth()[1]) < 0.01, timeout), truth()
    node.state = "SWITCHED ON"
    assert node.state == "SWITCHED ON"
    node.rpdo[1].stop()


def test_basenode402_drives_a_joint_in_csp_and_csv(network):
    """The issue's master: canopen's BaseNode402 in cyclic synchronous position, then
    velocity; the plant's q and dq follow the targets."""
    net, arm = network
    nid = 4
    node = BaseNode402(nid, JOINT_EDS)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 2.0
    _csp_then_csv(net, node, lambda: (arm.plant.q[nid - 1], arm.plant.dq[nid - 1]))
    assert arm.joints[nid - 1].counters["refused_mode"] == 0 and arm.joints[nid - 1].store.get(0x6061) == 9


def test_nmt_heartbeat_and_bootup_through_canopen(network):
    net, arm = network
    node = canopen.RemoteNode(5, JOINT_EDS)
    net.add_node(node)
    for state in ("OPERATIONAL", "STOPPED", "PRE-OPERATIONAL"):
        node.nmt.state = state
        # the next heartbeat may still be the old state's if it was already on its way
        got = node.nmt.wait_for_heartbeat(1.0)
        if got != state:
            got = node.nmt.wait_for_heartbeat(1.0)
        assert got == state
    booted = _bootup_event(node)
    node.nmt.state = "RESET COMMUNICATION"
    assert booted.wait(2.0), "no boot-up within 2 s of RESET COMMUNICATION"
    assert node.nmt.wait_for_heartbeat(1.0) == "PRE-OPERATIONAL"
    assert arm.joints[4].nmt.name == "PRE_OPERATIONAL"


# ---------------------------------------------------------------------------- vcan0 (guest)

@contextlib.contextmanager
def _sim_target_on_vcan0(python_exe, nid: int):
    """``python -m sim_target --robot lwa3 --bus socketcan:vcan0 --lockstep`` in its own
    process, canopen's network on vcan0 in this one with a BaseNode402 for joint ``nid``,
    listening before the target starts (its boot-up cannot be missed): (network, node)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    net = canopen.Network()
    net.connect(interface="socketcan", channel="vcan0")
    sim = None
    try:
        node = BaseNode402(nid, JOINT_EDS)
        net.add_node(node)
        booted = _bootup_event(node)
        sim = subprocess.Popen([python_exe, "-m", "sim_target", "--robot", "lwa3", "--bus", "socketcan:vcan0",
                                "--lockstep"], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True)
        assert booted.wait(120), f"no boot-up from node {nid} within 120 s"  # the sim's first start compiles (numba)
        node.sdo.RESPONSE_TIMEOUT = 2.0
        yield net, node
    finally:
        net.sync.stop()
        net.disconnect()
        if sim is not None:
            stop(sim)
    assert sim.returncode == 0, sim.stderr.read()


@pytest.mark.vcan
def test_vcan_basenode402_against_sim_target_process(python_exe):
    """The issue's set-up: ``python -m sim_target --robot lwa3 --bus socketcan:vcan0`` in
    its own process, canopen's BaseNode402 on vcan0 in this one."""
    with _sim_target_on_vcan0(python_exe, 4) as (net, node):
        node.nmt.state = "OPERATIONAL"
        node.setup_402_state_machine()
        net.sync.start(SYNC_S)
        node.rpdo[1].start(SYNC_S)
        _walk_402(node)
        node.nmt.state = "PRE-OPERATIONAL"
        got = node.nmt.wait_for_heartbeat(1.0)
        assert got == "PRE-OPERATIONAL" or node.nmt.wait_for_heartbeat(1.0) == "PRE-OPERATIONAL"


@pytest.mark.vcan
def test_vcan_basenode402_drives_the_sim_target_process_in_csp_and_csv(python_exe):
    """The csp/csv master on vcan0 against the sim target in its own process; the truth is
    what the sim samples of its plant at each SYNC, read back from its TPDO1 (0x6064
    position, 0x2001 velocity)."""
    nid = 4
    with _sim_target_on_vcan0(python_exe, nid) as (net, node):
        tpdo1 = {}

        def sampled(cob, data, t):
            pos, vel, _ = struct.unpack_from("<ihh", data)
            tpdo1["q"], tpdo1["dq"] = pos * 1e-6, vel * 1e-3
        net.subscribe(0x180 + nid, sampled)
        _csp_then_csv(net, node, lambda: (tpdo1.get("q", float("nan")), tpdo1.get("dq", float("nan"))),
                      timeout=60.0)


# ---------------------------------------------------------------------------- RemoteNode: every object

def _vars(node):
    """Every (index, sub) variable of the EDS as canopen sees it, with its SDO handle."""
    for obj in node.object_dictionary.values():
        if obj.index < 0x1000:
            continue  # dummy mapping objects: not objects a node holds
        if isinstance(obj, canopen.objectdictionary.ODVariable):
            yield obj, node.sdo[obj.index]
        else:
            for sub in obj.values():
                yield sub, node.sdo[obj.index][sub.subindex]


def _other_value(var, store_value):
    """A different value inside the object's type and range."""
    lo = var.min if var.min is not None else 0
    hi = var.max if var.max is not None else (1 << (8 * len(var) // 8)) - 1
    cand = store_value + 1
    return cand if cand <= hi else max(lo, store_value - 1)


def test_remote_node_reads_every_object_and_writes_every_writable_one(network):
    net, arm = network
    nid = 6
    joint = arm.joints[nid - 1]
    node = canopen.RemoteNode(nid, JOINT_EDS)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    read = written = refused = 0
    for var, sdo in _vars(node):
        key = (var.index, var.subindex)
        ours = joint.store.od.entry(*key)
        assert sdo.raw == joint.store.get(*key), key  # everything is readable (no write-only objects)
        read += 1
        if not ours.access.writable:
            with pytest.raises(canopen.SdoAbortedError) as err:
                sdo.raw = joint.store.get(*key)
            assert err.value.code == 0x06010002, key
            refused += 1
            continue
        old = joint.store.get(*key)
        if 0x1600 <= var.index < 0x1800 or 0x1A00 <= var.index < 0x1C00:  # a mapping: CiA 301 procedure
            comm = var.index - 0x200
            cob = node.sdo[comm][1].raw
            node.sdo[comm][1].raw = cob | 0x8000_0000
            count = node.sdo[var.index][0].raw
            node.sdo[var.index][0].raw = 0
            if var.subindex:
                sdo.raw = old  # an entry (re)written while the count is 0
            node.sdo[var.index][0].raw = count
            node.sdo[comm][1].raw = cob
            new = old
        elif var.index in (0x1400, 0x1401, 0x1800, 0x1801) and var.subindex == 1:
            new = old ^ 0x8000_0000  # COB-ID: valid <-> invalid (the id itself only while invalid)
            sdo.raw = new
        elif var.index in (0x1400, 0x1401, 0x1800, 0x1801) and var.subindex in (3, 6):
            # inhibit time, SYNC start value: only while the PDO is invalid (CiA 301)
            cob = node.sdo[var.index][1].raw
            node.sdo[var.index][1].raw = cob | 0x8000_0000
            new = _other_value(var, old)
            sdo.raw = new
            assert sdo.raw == new == joint.store.get(*key), key
            sdo.raw = old
            node.sdo[var.index][1].raw = cob
            new = old
        elif key == (0x1003, 0):
            new = 0  # the error history: only 0 (clear) may be written (CiA 301)
            sdo.raw = new
        elif key == (0x1005, 0):
            new = old  # moving the SYNC COB-ID would cut the node off this master's SYNC
            sdo.raw = new
        elif key == (0x6040, 0):
            new = 0x06  # shutdown: switch on disabled -> ready to switch on
            sdo.raw = new
            assert joint.state is Ds402State.READY_TO_SWITCH_ON
        elif key == (0x6060, 0):
            new = 10
            sdo.raw = new
            assert node.sdo[0x6061].raw == 10
        elif var.min is not None and var.min == var.max:  # one value only (0x60B2 torque offset: 0)
            with pytest.raises(canopen.SdoAbortedError) as err:
                sdo.raw = old + 1
            assert err.value.code == 0x06090031, key
            new = old
            sdo.raw = new
        else:
            new = _other_value(var, old)
            assert new != old, key
            sdo.raw = new
        assert sdo.raw == new == joint.store.get(*key), key
        if new != old and key != (0x6040, 0):
            sdo.raw = old
        written += 1
    n_ours = sum(1 for _ in joint.store.od)
    assert read == n_ours and written + refused == n_ours and written >= 40


def test_pdo_remapped_through_canopen_sends_the_new_layout(network):
    """canopen's own CiA 301 procedure (pdo.save(): invalidate, clear, map, enable): TPDO1
    re-mapped to statusword + position, TPDO2 switched off; the node sends the new layout."""
    net, arm = network
    nid = 2
    node = canopen.RemoteNode(nid, JOINT_EDS)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = 1.0
    node.tpdo.read()
    node.rpdo.read()
    assert node.tpdo[2].trans_type == 0xFF and node.tpdo[2].event_timer == 100 and node.tpdo[2].inhibit_time == 10
    node.tpdo[1].clear()
    node.tpdo[1].add_variable("Statusword")
    node.tpdo[1].add_variable("Position actual value")
    node.tpdo[1].add_variable("Modes of operation display")
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.tpdo[2].enabled = False
    node.tpdo.save()
    assert arm.joints[nid - 1].store.mapping(0x1A00) == [
        MappingEntry(0x6041, 0, 16), MappingEntry(0x6064, 0, 32), MappingEntry(0x6061, 0, 8)]
    # read back from the node itself, through a fresh canopen view (it replaces the first)
    node = canopen.RemoteNode(nid, JOINT_EDS)
    net.add_node(node)
    node.tpdo.read()
    node.rpdo.read()
    assert [v.name for v in node.tpdo[1].map] == ["Statusword", "Position actual value", "Modes of operation display"]
    assert not node.tpdo[2].enabled
    assert node.tpdo[1].length == 56  # bits
    rx = _Receptions(node.tpdo[1])
    tpdo2 = []  # on the network itself: canopen subscribes no disabled PDO, so its own wait would never see one
    net.subscribe(0x280 + nid, lambda cob, data, t: tpdo2.append(bytes(data)))
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    seen = []
    for _ in range(3):
        before = rx.count
        net.sync.transmit()
        assert rx.wait_past(before), "no TPDO1 within 2 s of the SYNC"
        seen.append(len(node.tpdo[1].data))
    assert seen == [7, 7, 7]
    assert node.tpdo[1]["Statusword"].raw == 0x0240  # switch on disabled, remote
    assert abs(node.tpdo[1]["Position actual value"].raw - arm.plant.q[nid - 1] * 1e6) < 100
    time.sleep(0.3)  # three event-timer periods (100 ms) of the TPDO2 it was
    assert tpdo2 == []  # disabled: not sent
    # the RPDO side: map the CiA 402 target torque (0x6071) instead of the PDO-scaled one
    node.rpdo[1].clear()
    node.rpdo[1].add_variable("Controlword")
    node.rpdo[1].add_variable("Target torque")
    node.rpdo[1].enabled = True
    node.nmt.state = "PRE-OPERATIONAL"
    node.rpdo.save()
    node.nmt.state = "OPERATIONAL"
    time.sleep(0.05)
    node.rpdo[1]["Controlword"].raw = 0x06
    node.rpdo[1]["Target torque"].raw = 123
    node.rpdo[1].transmit()
    net.sync.transmit()
    # an SDO read after the RPDO and the SYNC: the node takes frames in bus order, so its
    # answer comes after it latched them
    assert node.sdo[0x6071].raw == 123
    assert arm.joints[nid - 1].store.get(0x6071) == 123
    assert arm.joints[nid - 1].state is Ds402State.READY_TO_SWITCH_ON


def test_the_documented_canopen_example_drives_a_joint(network):
    """docs/examples/canopen_drive.py (shown in docs/PROTOCOL.md) as a user runs it."""
    import importlib.util
    net, arm = network
    spec = importlib.util.spec_from_file_location("canopen_drive", ROOT / "docs" / "examples" / "canopen_drive.py")
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    joint = arm.joints[6]
    applied = []
    orig = joint.apply_target

    def spy():
        orig()
        applied.append((joint.state, joint.io.tau_command, joint.io.brake_released))
    joint.apply_target = spy
    samples = example.drive(net, 7, torque_nm=0.5, hold_s=0.4)
    assert len(samples) >= 15 and all(b[0] >= a[0] for a, b in zip(samples, samples[1:]))
    assert all(abs(q - arm.plant.q[6]) < 0.5 for _, q in samples)
    enabled = [tau for st, tau, brake in applied if st is Ds402State.OPERATION_ENABLED]
    assert enabled and max(enabled) == pytest.approx(0.5, abs=joint.torque_scale)
    assert all(brake for st, _, brake in applied if st is Ds402State.OPERATION_ENABLED)
    assert joint.state is Ds402State.SWITCH_ON_DISABLED and not joint.io.brake_released
    assert joint.store.get(0x6061) == 10


def test_canopen_is_refused_by_a_can_fd_target_with_a_clear_message(capfd):
    """canopen speaks classic CAN only: a target on the CAN FD profile (bus.fd: true) takes
    none of its frames, and says so once on stderr (what came, what it expects, why)."""
    scen = load_scenario("lwa3-sinusoid", ["bus.fd=true"])
    arm = SimArm(scen, lockstep=True)
    sim_bus = open_bus("virtual:interop-fd", fd=True)
    runner = SimRunner(sim_bus, arm).start()
    net = canopen.Network()
    net.connect(interface="virtual", channel="interop-fd")
    try:
        node = net.add_node(1, JOINT_EDS)
        node.sdo.RESPONSE_TIMEOUT = 0.3
        node.sdo.MAX_RETRIES = 1
        with pytest.raises(canopen.SdoCommunicationError):
            node.sdo.upload(0x1000, 0)
        net.nmt.state = "OPERATIONAL"
        time.sleep(0.1)
    finally:
        net.disconnect()
        runner.stop()
        sim_bus.shutdown()
    assert runner.profile_refused >= 2 and runner.frames_in == 0
    assert all(n.nmt.name == "PRE_OPERATIONAL" for n in arm.nodes)  # the NMT start was not taken either
    err = capfd.readouterr().err
    assert err.count("sim target: refused a classic CAN frame 0x601 [8 bytes] on a CAN FD bus profile "
                     "(bus.fd: true)") == 1
    assert "the canopen package speaks classic CAN only" in err and "expected CAN FD frames only" in err
