"""The compiled SYNC answer (drivers/protocol/node_kernels.py, ``SimArm(compiled=True)``)
against the pure-Python reference path: byte-identical frames for the same input frames,
the same object values over SDO, a TPDO remap rebuilding the kernel's rows, and the
kernel answering the steady state without compiling anything after construction."""
from __future__ import annotations

import math
import struct
from collections import deque

import can
import numpy as np
import pytest

from drivers.master.driver import ArmDriver
from drivers.protocol import codec as c
from drivers.protocol import node_kernels as nk
from drivers.protocol.constants import COB_SYNC
from drivers.protocol.od import JointParams
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.devices import JointIO, JointNode

CYCLES = 10_000


class TwinArmBus(can.BusABC):
    """A bus whose far end is two arms of one scenario, the compiled and the reference:
    every frame the master sends goes to both, and their answers (to the frame, to the
    SYNC's plant step and tick) must be the same frames in the same order. One plant is
    stepped (the compiled arm's) and its state published into both, so that the nodes
    sample the same changing plant."""

    def __init__(self, compiled: SimArm, reference: SimArm):
        self.arms = (compiled, reference)
        reference.plant = compiled.plant  # one plant, published into both arms
        self.now = 0
        self._rx: deque[can.Message] = deque()
        self.answers = 0
        super().__init__(channel="twin")
        self._queue(self._same(*(a.power_on(self.now) for a in self.arms)))

    def _same(self, a: list, b: list) -> list:
        assert a == b, f"t={self.now}: compiled {a} != reference {b}"
        self.answers += 1
        return a

    def _queue(self, frames) -> None:
        fd = self.arms[0].fd
        for f in frames:
            self._rx.append(can.Message(arbitration_id=f.cob_id, data=f.data, is_extended_id=False, is_rx=True, is_fd=fd,
                                        bitrate_switch=fd))

    def deliver(self, cob: int, data: bytes) -> None:
        """One frame to both arms (the master's, or the test's own SDO requests)."""
        self.now += 10_000
        comp, ref = self.arms
        self._queue(self._same(comp.handle(cob, data, self.now), ref.handle(cob, data, self.now)))
        if cob == COB_SYNC:
            np.testing.assert_array_equal(comp.commands()[0], ref.commands()[0])
            comp.finish_cycle()
            ref.advance_pending, ref.f_ext, ref.f_sample = False, comp.f_ext, comp.f_sample
            ref.sim_time_ns = comp.sim_time_ns
            ref._publish()
            self._queue(self._same(comp.tick(self.now), ref.tick(self.now)))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.deliver(msg.arbitration_id, bytes(msg.data))

    def _recv_internal(self, timeout):
        if not self._rx:
            self.now += 100_000
            self._queue(self._same(*(a.tick(self.now) for a in self.arms)))
        return (self._rx.popleft() if self._rx else None), False


def _sdo_write(bus: TwinArmBus, nid: int, index: int, sub: int, value: int, size: int) -> None:
    data = value.to_bytes(size, "little")
    bus.deliver(0x600 + nid, bytes([0x23 | (4 - size) << 2, index & 0xFF, index >> 8, sub]) + data.ljust(4, b"\0"))


def _events(bus: TwinArmBus, arms, k: int) -> None:
    """The services mid-run, at cycle ``k``: quick stop, disable, fault and fault reset,
    re-enable, a TPDO remap, transmission type changes, a refused mode write, an RPDO remapped
    to the CiA 402 target torque 0x6071, RPDOs of the wrong length, a SYNC start value."""
    cw = lambda nid, v: _sdo_write(bus, nid, 0x6040, 0, v, 2)  # noqa: E731
    if k == 1000:
        cw(2, 0x02)  # quick stop (0x605A = 6: stays in quick stop active)
    elif k == 1050:
        cw(2, 0x0F)  # enable operation again (transition 16)
    elif k == 2000:
        cw(1, 0x00)  # disable voltage
    elif k in (2050, 3050):
        for v in (0x06, 0x07, 0x0F):
            cw(1 if k == 2050 else 3, v)
    elif k == 3000:
        for a in arms:
            a.joints[2].fault(0x5530, bus.now)  # the same fault in both (EMCY)
    elif k == 3040:
        cw(3, 0x80)  # fault reset (rising edge)
    elif k == 4000:  # remap joint 1's TPDO1: statusword, position, torque per mille
        _sdo_write(bus, 1, 0x1800, 1, 0x8000_0181, 4)
        _sdo_write(bus, 1, 0x1A00, 0, 0, 1)
        for i, m in enumerate((0x6041_0010, 0x6064_0020, 0x6077_0010), 1):
            _sdo_write(bus, 1, 0x1A00, i, m, 4)
        _sdo_write(bus, 1, 0x1A00, 0, 3, 1)
        _sdo_write(bus, 1, 0x1800, 1, 0x181, 4)
    elif k == 5000:
        _sdo_write(bus, 2, 0x1801, 2, 0xFF, 1)  # joint 2's statusword TPDO event-driven
        _sdo_write(bus, 16, 0x1800, 2, 3, 1)  # the F/T force TPDO every 3rd SYNC
    elif k == 6000:
        _sdo_write(bus, 2, 0x1801, 2, 0, 1)
    elif k == 7000:
        _sdo_write(bus, 1, 0x6060, 0, 0, 1)  # leaving the torque mode while enabled: refused
    elif k == 8000:  # joint 3's RPDO1 maps 0x6071 where 0x2003 was: the master's counts read
        # as per mille of 0x6076, mostly beyond 0x6072 (clamped, statusword bit 11)
        store = arms[0].joints[2].store
        cob, count = store.get(0x1400, 1), store.get(0x1600, 0)
        at = [store.get(0x1600, i) for i in range(1, count + 1)].index(0x2003_0010) + 1
        _sdo_write(bus, 3, 0x1400, 1, 0x8000_0000 | cob, 4)
        _sdo_write(bus, 3, 0x1600, 0, 0, 1)
        _sdo_write(bus, 3, 0x1600, at, 0x6071_0010, 4)
        _sdo_write(bus, 3, 0x1600, 0, count, 1)
        _sdo_write(bus, 3, 0x1400, 1, cob, 4)
    elif k == 8500 and not arms[0].fd:  # joint 2's RPDO1 too short (not processed, EMCY
        # 0x8210), then too long (its first bytes used, EMCY 0x8220): the latch's direct path
        # takes only the exact length (on CAN FD the hub's arm RPDO carries the torques)
        rpdo = arms[0].joints[1]._rpdo_by_cob
        cob = min(rpdo)
        size = rpdo[cob].layout.size
        bus.deliver(cob, bytes(size - 1))
        bus.deliver(cob, bytes([0x0F, 0]) + bytes(size))
    elif k == 9000:  # the F/T force TPDO (type 3) from the SYNC with counter 5 on
        _sdo_write(bus, 16, 0x1800, 1, 0x8000_0190, 4)
        _sdo_write(bus, 16, 0x1800, 6, 5, 1)
        _sdo_write(bus, 16, 0x1800, 1, 0x190, 4)


@pytest.mark.parametrize("scenario,overrides", [
    ("lwa3-sinusoid", ()), ("lwa3-sinusoid", ("bus.packed_rpdo=true",)), ("lwa3-sinusoid", ("bus.fd=true",)),
    ("planar-friction", ()), ("planar-friction", ("bus.packed_rpdo=true",)), ("planar-friction", ("bus.fd=true",)),
    # the encoder's quantised q and its difference velocity, the F/T bias drifting: what both paths sample
    ("lwa3-sinusoid", ("plant.encoder_counts=65536", "world.sensor.drift_n_s=[0.2, -0.1, 0.05]")),
    ("lwa3-contact", ()),  # a wall at every substep: the wrench both paths pack is the wall's at the sample
])
def test_the_compiled_arm_answers_byte_for_byte_as_the_reference(scenario, overrides):
    """A bring-up by our master, then 10,000 cycles of changing torques with the services
    of :func:`_events`: every input frame gets the same frames from both arms; at the end
    every object reads back the same over SDO; the kernel answered most SYNCs."""
    scen = load_scenario(scenario, overrides)
    arms = (SimArm(scen, lockstep=True, compiled=True), SimArm(scen, lockstep=True, compiled=False))
    bus = TwinArmBus(*arms)
    drv = ArmDriver(bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns, lockstep=True,
                    boot_timeout_s=5.0, packed_rpdo=scen.bus.packed_rpdo, fd=scen.bus.fd,
                    fd_hub_id=scen.bus.hub_node_id)
    drv.bring_up()
    n = len(scen.robot.joint_ids)
    amp = np.array([0.3 * p.rated_torque for p in arms[0].params])
    for k in range(CYCLES):
        drv.sync()
        drv.send_torques(amp * np.sin(0.01 * k + np.arange(n)))
        _events(bus, arms, k)
    for a, b in zip(*(arm.nodes for arm in arms)):
        for e in a.store.od:
            try:
                va = a.store.read(e.index, e.subindex)
            except Exception as exc:  # noqa: BLE001 - write-only objects: the same abort in both
                va = repr(exc)
            try:
                vb = b.store.read(e.index, e.subindex)
            except Exception as exc:  # noqa: BLE001
                vb = repr(exc)
            assert va == vb, f"node {a.node_id} 0x{e.index:04X}:{e.subindex}"
        assert a.counters == b.counters and a.sync_count == b.sync_count
    assert arms[0].group.kernel_calls > 0.85 * CYCLES  # the rest: the services, the event-driven TPDO2
    assert arms[1].group is None
    assert bus.answers > 2 * CYCLES


@pytest.fixture
def arm():
    """A planar arm, every node operational and every joint enabled (the steady state)."""
    a = SimArm(load_scenario("planar-ideal"), lockstep=True, compiled=True)
    a.power_on(0)
    a.handle(0x000, bytes([0x01, 0]), 0)
    for j in a.joints:
        j.store.write(0x1801, 2, b"\0")  # the statusword TPDO at the SYNC after a change, as our master sets it
        for cw in (0x06, 0x07, 0x0F):
            j.store.write(0x6060, 0, bytes([10]))
            j.store.write(0x6040, 0, struct.pack("<H", cw))
    return a


def _sync(a: SimArm, k: int) -> list[c.Frame]:
    for j in a.joints:
        a.handle(0x200 + j.node_id, c.encode_joint_rpdo1(0x0F, 0.1 * math.sin(k), j.torque_scale), k)
    out = a.handle(COB_SYNC, bytes([k % 240 + 1]), k)
    a.finish_cycle()
    return out


def test_a_remap_rebuilds_the_kernels_tpdo_rows(arm):
    """Joint 1's TPDO1 remapped over SDO to statusword + position: the kernel packs the new
    layout (from the process image, in its new order)."""
    j = arm.joints[0]
    _sync(arm, 1)
    j.store.write(0x1800, 1, struct.pack("<I", 0x8000_0181))
    j.store.write(0x1A00, 0, b"\0")
    j.store.write(0x1A00, 1, struct.pack("<I", 0x6041_0010))
    j.store.write(0x1A00, 2, struct.pack("<I", 0x6064_0020))
    j.store.write(0x1A00, 0, b"\x02")
    j.store.write(0x1800, 1, struct.pack("<I", 0x181))
    assert j._tables.tp[0, nk.T_COUNT] == 2 and j._tables.tp[0, nk.T_SIZE] == 6
    calls = arm.group.kernel_calls
    frame = next(f for f in _sync(arm, 2) if f.cob_id == 0x181)
    assert arm.group.kernel_calls == calls + 1
    assert frame.data == struct.pack("<Hi", j.store.get(0x6041), j.store.get(0x6064))
    assert j.store.get(0x6041) & 0x6F == 0x27  # operation enabled


def test_the_steady_state_is_one_kernel_call_and_nothing_compiles(arm):
    """1,000 steady SYNCs: each answered by the kernel, no new numba signature; a node that
    needs a service (a quick stop) takes the Python path for that SYNC."""
    _sync(arm, 0)
    kernels = [nk.sync_answer, nk.pack_tpdos]
    sigs = [len(k.signatures) for k in kernels]
    calls = arm.group.kernel_calls
    for k in range(1, 1001):
        assert any(f.cob_id == 0x181 for f in _sync(arm, k))
    assert arm.group.kernel_calls == calls + 1000
    assert [len(k.signatures) for k in kernels] == sigs
    j = arm.joints[0]
    arm.handle(0x201, c.encode_joint_rpdo1(0x02, 0.0, j.torque_scale), 0)  # quick stop, latched
    arm.handle(COB_SYNC, bytes([1001 % 240 + 1]), 0)
    assert arm.group.kernel_calls == calls + 1000  # the Python path
    assert j.state.name == "QUICK_STOP_ACTIVE"


def test_a_lone_compiled_node_latches_and_packs_as_the_reference():
    """A joint node on its own (no group): the same frames and latch as the reference."""
    nodes = [JointNode(3, JointParams(), JointIO(q=0.25, dq=-0.5, tau_measured=1.5), period_ns=1_000_000,
                       compiled=compiled) for compiled in (True, False)]
    frames = []
    for j in nodes:
        out = j.power_on(0) + j.handle(0x000, bytes([0x01, 3]), 0)
        j.store.write(0x6060, 0, bytes([10]))  # cyclic synchronous torque
        for cw in (0x06, 0x07, 0x0F):
            out += j.handle(0x203, c.encode_joint_rpdo1(cw, 1.0, j.torque_scale), 1)
            out += j.handle(COB_SYNC, b"\x01", 2)
        out += j.handle(0x203, c.encode_joint_rpdo1(0x0F, -2.0, j.torque_scale), 3)
        assert list(j._latched) == [(0x6040, 0), (0x2003, 0)]
        out += j.handle(COB_SYNC, b"\x02", 4)
        assert j._latched is None
        frames.append(out)
    assert frames[0] == frames[1]
    assert nodes[0].io.tau_command == nodes[1].io.tau_command == -2.0
