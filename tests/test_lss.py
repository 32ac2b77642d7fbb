"""LSS (CiA 305) in the nodes: every command's frames in and out, the node without a node id
that waits for LSS, a configured id taken at the next reset, a stored one at power-on; and
the third-party ``canopen`` LSS master (``network.lss``) commissioning a spare F/T sensor of
the simulated arm over the in-process bus (and over vcan0 in the guest, marker ``vcan``)."""
from __future__ import annotations

import os
import struct
import subprocess
import threading
import time

import canopen
import pytest

from drivers.protocol.constants import UNCONFIGURED_NODE_ID
from drivers.protocol.eds import EDS_DIR
from drivers.protocol.lss import BIT_TIMINGS_BPS, LssCommand as C, LssMode, lss_frame
from drivers.protocol.od import FT_PRODUCT_CODE, IDENTITY_INDEX, VENDOR_ID
from helpers import ROOT, stop
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.devices import FtNode, WrenchIO

SERIAL = 0x0000_0105
"""the spare F/T sensor's serial number (0x1018:4)"""
REVISION = 0x0001_0000
IDENTITY = (VENDOR_ID, FT_PRODUCT_CODE, REVISION, SERIAL)
NEW_ID = 20
FT_EDS = str(EDS_DIR / "ft_sensor.eds")


def lss(node, cs: C, body: bytes = b"", now: int = 0) -> list[bytes]:
    """An LSS request to ``node``: the data of each frame it answers (all on 0x7E4)."""
    f = lss_frame(0x7E5, cs, body)
    out = node.handle(f.cob_id, f.data, now)
    assert all(o.cob_id == 0x7E4 and len(o.data) == 8 for o in out if o.cob_id != 0x700 + node.node_id)
    return [o.data for o in out if o.cob_id == 0x7E4]


def u32(v: int) -> bytes:
    return struct.pack("<I", v)


def answer(cs: int, body: bytes = b"") -> bytes:
    return bytes((cs,)) + body.ljust(7, b"\0")


def spare(node_id: int = UNCONFIGURED_NODE_ID) -> FtNode:
    node = FtNode(node_id, WrenchIO(), compiled=False, serial_number=SERIAL)
    return node


def configuration(node) -> None:
    assert lss(node, C.SWITCH_STATE_GLOBAL, b"\x01") == []
    assert node.lss.mode is LssMode.CONFIGURATION


def selective(node, identity=IDENTITY) -> list[bytes]:
    out = []
    for cs, value in zip((C.SWITCH_SELECTIVE_VENDOR, C.SWITCH_SELECTIVE_PRODUCT, C.SWITCH_SELECTIVE_REVISION,
                          C.SWITCH_SELECTIVE_SERIAL), identity):
        out += lss(node, cs, u32(value))
    return out


# ---------------------------------------------------------------------------- frames per command

def test_switch_state_global_has_no_answer_and_sets_the_state():
    node = spare(5)
    node.power_on(0)
    assert node.lss.mode is LssMode.WAITING
    configuration(node)
    assert lss(node, C.SWITCH_STATE_GLOBAL, b"\x00") == [] and node.lss.mode is LssMode.WAITING
    lss(node, C.SWITCH_STATE_GLOBAL, b"\x02")
    assert node.counters["malformed"] == 1 and node.lss.mode is LssMode.WAITING


def test_switch_state_selective_needs_all_four_parts_in_order():
    node = spare(5)
    node.power_on(0)
    assert selective(node, (VENDOR_ID, FT_PRODUCT_CODE, REVISION, SERIAL + 1)) == []
    assert node.lss.mode is LssMode.WAITING
    assert lss(node, C.SWITCH_SELECTIVE_SERIAL, u32(SERIAL)) == []  # without the first three
    assert node.lss.mode is LssMode.WAITING
    assert selective(node) == [answer(0x44)]
    assert node.lss.mode is LssMode.CONFIGURATION
    assert selective(node) == []  # only in waiting state


def test_inquire_identity_and_node_id_in_configuration_state_only():
    node = spare(5)
    node.power_on(0)
    assert lss(node, C.INQUIRE_VENDOR) == []
    configuration(node)
    for cs, value in zip((C.INQUIRE_VENDOR, C.INQUIRE_PRODUCT, C.INQUIRE_REVISION, C.INQUIRE_SERIAL), IDENTITY):
        assert lss(node, cs) == [answer(cs, u32(value))]
    assert node.store.get(IDENTITY_INDEX, 4) == SERIAL  # the dictionary is the source
    assert lss(node, C.INQUIRE_NODE_ID) == [answer(0x5E, b"\x05")]


@pytest.mark.parametrize("new, code", [(1, 0), (127, 0), (0xFF, 0), (0, 1), (128, 1), (0xFE, 1)])
def test_configure_node_id_answers_0_or_1_out_of_range(new, code):
    node = spare(5)
    node.power_on(0)
    assert lss(node, C.CONFIGURE_NODE_ID, bytes((new,))) == []  # waiting: not for this slave
    configuration(node)
    assert lss(node, C.CONFIGURE_NODE_ID, bytes((new,))) == [answer(0x11, bytes((code, 0)))]
    assert node.lss.pending_node_id == (new if code == 0 else 5)
    assert node.node_id == 5  # taken at the next reset, not now


@pytest.mark.parametrize("selector, index, code", [(0, 0, 0), (0, 2, 0), (0, 8, 0), (0, 5, 1), (0, 9, 1), (1, 0, 1)])
def test_configure_bit_timing_and_activate(selector, index, code):
    node = spare(5)
    node.power_on(0)
    configuration(node)
    assert lss(node, C.CONFIGURE_BIT_TIMING, bytes((selector, index))) == [answer(0x13, bytes((code, 0)))]
    assert node.lss.bitrate_bps == 1_000_000  # until activated
    assert lss(node, C.ACTIVATE_BIT_TIMING, struct.pack("<H", 10)) == []
    assert node.lss.bitrate_bps == (BIT_TIMINGS_BPS[index] if code == 0 else 1_000_000)


def test_store_configuration_keeps_the_id_and_bit_timing_over_a_power_cycle():
    node = spare(5)
    node.power_on(0)
    configuration(node)
    lss(node, C.CONFIGURE_NODE_ID, bytes((NEW_ID,)))
    lss(node, C.CONFIGURE_BIT_TIMING, b"\x00\x03")
    assert lss(node, C.STORE_CONFIGURATION) == [answer(0x17, b"\x00\x00")]
    out = node.power_on(1_000)
    assert node.node_id == NEW_ID and [(f.cob_id, f.data) for f in out] == [(0x700 + NEW_ID, b"\x00")]
    assert node.lss.bitrate_bps == 250_000 and node.lss.mode is LssMode.WAITING
    assert node.default_node_id == 5


def test_identify_remote_slave_answers_inside_the_ranges():
    node = spare(5)
    node.power_on(0)

    def identify(rev_lo, rev_hi, ser_lo, ser_hi, vendor=VENDOR_ID):
        out = []
        for cs, v in zip(range(0x46, 0x4C), (vendor, FT_PRODUCT_CODE, rev_lo, rev_hi, ser_lo, ser_hi)):
            out += lss(node, C(cs), u32(v))
        return out
    assert identify(REVISION, REVISION, SERIAL, SERIAL) == [answer(0x4F)]
    assert identify(0, 0xFFFF_FFFF, 0, 0xFFFF_FFFF) == [answer(0x4F)]
    assert identify(0, REVISION - 1, 0, 0xFFFF_FFFF) == []
    assert identify(0, 0xFFFF_FFFF, SERIAL + 1, 0xFFFF_FFFF) == []
    assert identify(0, 0xFFFF_FFFF, 0, 0xFFFF_FFFF, vendor=VENDOR_ID + 1) == []
    assert lss(node, C.IDENTIFY_SERIAL_HIGH, u32(SERIAL)) == []  # the last part alone
    configuration(node)
    assert identify(0, 0xFFFF_FFFF, 0, 0xFFFF_FFFF) == [answer(0x4F)]  # in either state


def test_identify_non_configured_remote_slave():
    node = spare()
    node.power_on(0)
    assert lss(node, C.IDENTIFY_NON_CONFIGURED) == [answer(0x50)]
    configured = spare(5)
    configured.power_on(0)
    assert lss(configured, C.IDENTIFY_NON_CONFIGURED) == []


def fastscan(nodes, now: int = 0) -> list[int] | None:
    """The CiA 305 fastscan as a master runs it (bit by bit, most significant first): the
    LSS address found, or None if no non-configured node answered."""
    def ask(id_number, bit, sub, nxt):
        f = lss_frame(0x7E5, C.FASTSCAN, struct.pack("<IBBB", id_number, bit, sub, nxt))
        frames = [o for n in nodes for o in n.handle(f.cob_id, f.data, now) if o.cob_id == 0x7E4]
        assert all(o.data == answer(0x4F) for o in frames)
        return bool(frames)
    if not ask(0, 0x80, 0, 0):
        return None
    found = [0, 0, 0, 0]
    for sub in range(4):
        for bit in range(31, -1, -1):
            if not ask(found[sub], bit, sub, sub):
                found[sub] |= 1 << bit
        assert ask(found[sub], 0, sub, (sub + 1) & 3)
    return found


def test_fastscan_finds_the_non_configured_node_and_switches_it_to_configuration():
    node, other, configured = spare(), FtNode(UNCONFIGURED_NODE_ID, WrenchIO(), compiled=False,
                                              serial_number=SERIAL + 2), spare(5)
    for n in (node, other, configured):
        n.power_on(0)
    assert fastscan([node, other, configured]) == list(IDENTITY)  # the lowest address wins
    assert node.lss.mode is LssMode.CONFIGURATION
    assert other.lss.mode is LssMode.WAITING and configured.lss.mode is LssMode.WAITING
    assert fastscan([configured]) is None
    assert fastscan([other, configured]) == [VENDOR_ID, FT_PRODUCT_CODE, REVISION, SERIAL + 2]


def test_fastscan_with_a_bad_bit_check_or_sub_is_counted():
    node = spare()
    node.power_on(0)
    for body in (struct.pack("<IBBB", 0, 32, 0, 0), struct.pack("<IBBB", 0, 0, 4, 0), struct.pack("<IBBB", 0, 0, 0, 4)):
        assert lss(node, C.FASTSCAN, body) == []
    assert node.counters["malformed"] == 3


@pytest.mark.parametrize("data", [b"\x5e", b"\x5e" + bytes(8), b"\x01" + bytes(7), b"\x44" + bytes(7)])
def test_a_frame_that_is_no_lss_request_is_counted_and_not_answered(data):
    node = spare(5)
    node.power_on(0)
    configuration(node)
    assert node.handle(0x7E5, data, 0) == []
    assert node.counters["malformed"] == 1


# ---------------------------------------------------------------------------- a node without an id

def test_a_node_without_an_id_waits_for_lss_silently():
    node = spare()
    assert node.power_on(0) == []
    for cob, data in ((0x000, b"\x01\x00"), (0x080, b""), (0x6FF, bytes([0x40, 0x18, 0x10, 4, 0, 0, 0, 0])),
                      (0x000, b"\x82\x00")):
        assert node.handle(cob, data, 1) == []
    assert node.tick(10**9) == [] and node.nmt.name == "INITIALISING"
    assert node.wants(0x7E5) and node.wants(0x000) and not node.wants(0x080) and not node.wants(0x77F)


@pytest.mark.parametrize("start", ["reset communication", "reset node", "switch to waiting"])
def test_the_node_given_an_id_boots_with_it_at_a_reset_or_back_in_waiting(start):
    node = spare()
    node.power_on(0)
    assert fastscan([node]) == list(IDENTITY)
    assert lss(node, C.CONFIGURE_NODE_ID, bytes((NEW_ID,))) == [answer(0x11, b"\x00\x00")]
    assert node.handle(0x000, b"\x82\x05", 1) == []  # a reset for node 5: not this one
    if start == "switch to waiting":
        f = lss_frame(0x7E5, C.SWITCH_STATE_GLOBAL, b"\x00")
        out = node.handle(f.cob_id, f.data, 2)
    else:
        out = node.handle(0x000, (b"\x82" if start == "reset communication" else b"\x81") + b"\x00", 2)
    assert [(f.cob_id, f.data) for f in out] == [(0x700 + NEW_ID, b"\x00")]
    assert node.nmt.name == "PRE_OPERATIONAL" and node.node_id == NEW_ID
    assert node.store.get(0x1014) == 0x080 + NEW_ID and node.store.get(0x1800, 1) & 0x7FF == 0x180 + NEW_ID
    resp = node.handle(0x600 + NEW_ID, bytes([0x40, 0x18, 0x10, 4, 0, 0, 0, 0]), 3)
    assert [(f.cob_id, f.data) for f in resp] == [(0x580 + NEW_ID, bytes([0x43, 0x18, 0x10, 4]) + u32(SERIAL))]
    assert node.power_on(4) == [] and node.node_id == UNCONFIGURED_NODE_ID  # not stored: no id again


def test_a_configured_node_takes_a_new_id_at_its_next_reset_and_0xff_makes_it_wait():
    node = spare(5)
    node.power_on(0)
    assert selective(node) == [answer(0x44)]
    lss(node, C.CONFIGURE_NODE_ID, bytes((NEW_ID,)))
    assert node.handle(0x605, bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0]), 1)[0].cob_id == 0x585  # the old id until then
    out = node.handle(0x000, b"\x82\x05", 2)
    assert [(f.cob_id, f.data) for f in out] == [(0x700 + NEW_ID, b"\x00")]
    assert node.handle(0x605, bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0]), 3) == []
    lss(node, C.CONFIGURE_NODE_ID, b"\xff")
    assert node.handle(0x000, b"\x81\x00", 4) == [] and node.nmt.name == "INITIALISING"
    assert lss(node, C.IDENTIFY_NON_CONFIGURED) == [answer(0x50)]


def test_bad_node_id_and_serial_number_are_refused():
    with pytest.raises(ValueError, match="node id 0: 1..127 expected, or 0xFF"):
        FtNode(0, WrenchIO(), compiled=False)
    with pytest.raises(ValueError, match="serial number -1: 0..0xFFFFFFFF"):
        FtNode(5, WrenchIO(), compiled=False, serial_number=-1)
    arm = SimArm(load_scenario("lwa3-sinusoid"))
    with pytest.raises(ValueError, match="other than the arm's own F/T sensor's"):
        arm.add_unconfigured_ft(0)


def test_the_arm_keeps_its_compiled_sync_answer_while_a_spare_waits_for_lss():
    arm = SimArm(load_scenario("lwa3-sinusoid"), compiled=True)
    node = arm.add_unconfigured_ft(SERIAL)
    arm.power_on(0)
    assert node.node_id == UNCONFIGURED_NODE_ID and 0x7FF not in arm.transmitted_cob_ids()
    arm.handle(0x000, b"\x01\x00", 1)
    for j in arm.joints:  # the steady state: the statusword TPDO synchronous (as our master sets it), enabled
        j.store.write(0x1801, 2, b"\0")
        j.store.write(0x6060, 0, bytes([10]))
        for cw in (0x06, 0x07, 0x0F):
            j.store.write(0x6040, 0, struct.pack("<H", cw))
    calls = arm.group.kernel_calls
    out = arm.handle(0x080, b"\x01", 2)
    assert arm.group.kernel_calls == calls + 1 and {0x181, 0x190} <= {f.cob_id for f in out}
    found = fastscan([arm], 3)
    assert found == list(IDENTITY)  # the arm's own nodes have ids: only the spare took part


# ---------------------------------------------------------------------------- canopen's LSS master

def _commission(net: canopen.Network, response_s: float) -> None:
    """What a user does with canopen's LSS master to commission the spare: find it by
    fastscan, read its identity, address it selectively again, give it an id, store it,
    reset communication, then read its serial number over SDO at the new id."""
    master = net.lss
    master.RESPONSE_TIMEOUT = response_s
    found, address = master.fast_scan()
    assert found and address == list(IDENTITY)
    assert master.inquire_lss_address(C.INQUIRE_SERIAL) == SERIAL
    assert master.inquire_node_id() == UNCONFIGURED_NODE_ID
    master.send_switch_state_global(master.WAITING_STATE)
    assert master.send_switch_state_selective(*IDENTITY)
    assert [master.inquire_lss_address(cs) for cs in (C.INQUIRE_VENDOR, C.INQUIRE_PRODUCT, C.INQUIRE_REVISION,
                                                      C.INQUIRE_SERIAL)] == list(IDENTITY)
    with pytest.raises(canopen.lss.LssError, match="LSS Error: 1"):
        master.configure_node_id(0)
    master.configure_node_id(NEW_ID)
    master.store_configuration()
    node = canopen.RemoteNode(NEW_ID, FT_EDS)
    net.add_node(node)
    node.sdo.RESPONSE_TIMEOUT = max(response_s, 1.0)
    booted = threading.Event()
    node.nmt.add_heartbeat_callback(lambda state: booted.set() if state == 0 else None)
    net.nmt.send_command(0x82)  # reset communication, to all nodes
    assert booted.wait(10 * response_s + 5), "no boot-up at the new node id"
    assert node.sdo.upload(IDENTITY_INDEX, 4) == u32(SERIAL)
    assert node.sdo.upload(0x1014, 0) == u32(0x080 + NEW_ID)


def test_canopen_lss_master_commissions_the_spare_in_process():
    arm = SimArm(load_scenario("lwa3-sinusoid"))
    spare_node = arm.add_unconfigured_ft(SERIAL)
    from drivers.bus import open_bus
    from sim_target.runner import SimRunner
    sim_bus = open_bus("virtual:lss")
    runner = SimRunner(sim_bus, arm).start()
    net = canopen.Network()
    net.connect(interface="virtual", channel="lss")
    try:
        _commission(net, 0.1)
        assert spare_node.node_id == NEW_ID and spare_node.lss.stored_node_id == NEW_ID
    finally:
        net.disconnect()
        runner.stop()
        sim_bus.shutdown()


@pytest.mark.vcan
def test_vcan_canopen_lss_master_commissions_the_spare_of_a_sim_target_process(python_exe):
    """``python -m sim_target --unconfigured-ft SERIAL`` on vcan0 in its own process,
    canopen's LSS master in this one."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    net = canopen.Network()
    net.connect(interface="socketcan", channel="vcan0")
    sim = None
    try:
        booted = threading.Event()
        net.subscribe(0x701, lambda _id, data, _t: booted.set() if data[:1] == b"\x00" else None)
        sim = subprocess.Popen([python_exe, "-m", "sim_target", "--robot", "lwa3", "--bus", "socketcan:vcan0",
                                "--lockstep", "--unconfigured-ft", hex(SERIAL)], cwd=ROOT, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        assert booted.wait(120), "no boot-up from node 1 within 120 s"  # the sim's first start compiles (numba)
        time.sleep(0.5)
        _commission(net, 1.0)
    finally:
        net.disconnect()
        if sim is not None:
            stop(sim)
    out = sim.stdout.read()
    assert sim.returncode == 0, sim.stderr.read()
    assert f"a spare F/T sensor (serial {SERIAL}) waiting for LSS" in out


@pytest.mark.parametrize("serial", ["0", "0x100000000", "five"])
def test_sim_target_refuses_a_spare_serial_it_cannot_use(capsys, serial):
    from sim_target.__main__ import main
    with pytest.raises(SystemExit) as exc:
        main(["--robot", "lwa3", "--bus", "socketcan:vcan0", "--unconfigured-ft", serial])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"--unconfigured-ft: serial number {serial!r}: 1..0xFFFFFFFF (decimal or 0x hexadecimal) expected" in err
