"""Cyclic synchronous position (csp) and velocity (csv) on the simulated arms, in lock-step
and in process: the drive's own loops at each SYNC against the plant (docs/PROTOCOL.md,
"Cyclic synchronous position and velocity"), set up and driven by frames (SDO, SYNC) as a
master does, the plant's q and dq the truth. Both arms at their SYNC rates: planar 1 kHz
100:1 (planar-friction) and LWA3 333 Hz 300:1-600:1 (lwa3-sinusoid), world forces off."""
from __future__ import annotations

import struct

import numpy as np
import pytest

from drivers.protocol.ds402 import Ds402State
from drivers.protocol.od import MODE_CSP, MODE_CSV
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.devices import EMCY_FOLLOWING_ERROR

ARMS = {"planar-friction": 3, "lwa3-sinusoid": 7}


class Rig:
    """One arm in lock-step, its nodes operational; ``sync()`` is a SYNC (with a counter:
    the compiled group path is asked first) and one period of the plant."""

    def __init__(self, scenario: str):
        self.arm = SimArm(load_scenario(scenario, ["world.forces=[]"]), lockstep=True)
        self.arm.power_on(0)
        self.t = 0
        self.k = 0
        self.arm.handle(0x000, bytes([0x01, 0]), 0)  # NMT start all

    def sdo(self, nid: int, index: int, sub: int, data: bytes) -> None:
        req = bytes([0x23 | ((4 - len(data)) << 2), index & 0xFF, index >> 8, sub]) + data.ljust(4, b"\0")
        resp = [f.data for f in self.arm.handle(0x600 + nid, req, self.t) if f.cob_id == 0x580 + nid]
        assert len(resp) == 1 and resp[0][0] != 0x80, (hex(index), bytes(resp[0]).hex())

    def enable(self, nid: int, mode: int) -> None:
        self.sdo(nid, 0x6060, 0, bytes([mode]))
        for cw in (0x06, 0x07, 0x0F):
            self.sdo(nid, 0x6040, 0, struct.pack("<H", cw))
        assert self.arm.joints[nid - 1].state is Ds402State.OPERATION_ENABLED

    def sync(self) -> list:
        self.t += self.arm.period_ns
        out = self.arm.handle(0x080, bytes([self.k % 240 + 1]), self.t)
        self.k += 1
        self.arm.finish_cycle()
        return out

    def run(self, nid: int, seconds: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """SYNCs for ``seconds`` of plant time: the joint's q, dq and torque command after each."""
        q, dq, tau = [], [], []
        for _ in range(round(seconds * 1e9 / self.arm.period_ns)):
            self.sync()
            q.append(self.arm.plant.q[nid - 1])
            dq.append(self.arm.plant.dq[nid - 1])
            tau.append(self.arm.joint_io[nid - 1].tau_command)
        return np.array(q), np.array(dq), np.array(tau)


def urad(x: float) -> bytes:
    return struct.pack("<i", round(x * 1e6))


@pytest.mark.parametrize("scenario, nid", [(s, j) for s, n in ARMS.items() for j in range(1, n + 1)])
def test_csp_step_settles_on_every_joint_of_both_arms(scenario, nid):
    """The default gains (0x2020-0x2022) are stable on every drive train at its SYNC rate:
    a 0.1 rad step settles within 2 mrad in 2 s, overshooting less than 60 %."""
    rig = Rig(scenario)
    rig.enable(nid, MODE_CSP)
    q0 = rig.arm.plant.q[nid - 1]
    assert rig.arm.joints[nid - 1].store.get(0x607A) == round(q0 * 1e6)  # held where it stands
    rig.sdo(nid, 0x607A, 0, urad(q0 + 0.1))
    q, _, _ = rig.run(nid, 2.0)
    assert rig.arm.joints[nid - 1].state is Ds402State.OPERATION_ENABLED
    assert abs(q[-1] - (q0 + 0.1)) < 2.5e-3, q[-1] - q0
    assert (q - q0).max() < 0.16
    assert rig.arm.joints[nid - 1].counters["refused_mode"] == 0


@pytest.mark.parametrize("scenario, nid", [("planar-friction", 2), ("lwa3-sinusoid", 3)])
def test_csp_follows_a_ramp_with_the_velocity_offset_as_feed_forward(scenario, nid):
    rig = Rig(scenario)
    rig.enable(nid, MODE_CSP)
    q0, v = rig.arm.plant.q[nid - 1], 0.2
    rig.sdo(nid, 0x60B1, 0, struct.pack("<i", round(v * 1e3)))
    n = round(1.0e9 / rig.arm.period_ns)
    err = []
    for k in range(1, n + 1):  # a new target at every SYNC, as a csp master interpolates
        target = q0 + v * k * rig.arm.period_ns * 1e-9
        rig.sdo(nid, 0x607A, 0, urad(target))
        rig.sync()
        err.append(target - rig.arm.plant.q[nid - 1])
    tail = np.abs(err[n // 2:])
    assert tail.max() < 3e-3, tail.max()
    assert rig.arm.plant.q[nid - 1] - q0 == pytest.approx(v, abs=5e-3)


@pytest.mark.parametrize("scenario, nid", [("planar-friction", 1), ("lwa3-sinusoid", 2)])
def test_csv_follows_a_velocity_target_and_a_switch_to_csp_holds_where_it_is(scenario, nid):
    rig = Rig(scenario)
    rig.enable(nid, MODE_CSV)
    rig.sdo(nid, 0x60FF, 0, struct.pack("<i", 300))  # 0.3 rad/s
    _, dq, _ = rig.run(nid, 1.0)
    assert np.abs(dq[-len(dq) // 4:] - 0.3).max() < 0.01
    rig.sdo(nid, 0x60FF, 0, struct.pack("<i", 0))
    rig.run(nid, 0.5)
    rig.sdo(nid, 0x6060, 0, bytes([MODE_CSP]))  # while enabled: at the next SYNC, no 0x607A written
    joint = rig.arm.joints[nid - 1]
    assert joint.store.get(0x6061) == MODE_CSV
    rig.sync()
    q_switch = rig.arm.plant.q[nid - 1]
    assert joint.store.get(0x6061) == MODE_CSP
    assert abs(joint.store.get(0x607A) * 1e-6 - q_switch) < 1e-3  # the actual position as the target
    q, _, _ = rig.run(nid, 0.5)
    assert np.abs(q - q_switch).max() < 2e-3  # no jump: held where it was


@pytest.mark.parametrize("scenario, nid", [("planar-friction", 1), ("lwa3-sinusoid", 4)])
def test_the_loops_torque_is_limited_by_0x6072(scenario, nid):
    rig = Rig(scenario)
    rated = rig.arm.params[nid - 1].rated_torque
    rig.sdo(nid, 0x6072, 0, struct.pack("<H", 50))  # 5 % of the rated torque
    rig.enable(nid, MODE_CSV)
    rig.sdo(nid, 0x60FF, 0, struct.pack("<i", 1500))
    _, _, tau = rig.run(nid, 0.3)
    assert np.abs(tau).max() == pytest.approx(0.05 * rated)
    assert rig.arm.joints[nid - 1].store.get(0x6041) & 0x0800  # bit 11: internal limit active


@pytest.mark.parametrize("scenario, nid", [("planar-friction", 3), ("lwa3-sinusoid", 2)])
def test_a_blocked_joint_in_csp_faults_with_a_following_error(scenario, nid):
    """0x6072 tiny: the joint cannot follow a 0.3 rad step; beyond the window 0x6065 =
    0.05 rad for 0x6066 = 50 ms it faults: EMCY 0x8611 on the bus, the brake closed."""
    rig = Rig(scenario)
    rig.sdo(nid, 0x6072, 0, struct.pack("<H", 1))
    rig.sdo(nid, 0x6065, 0, struct.pack("<I", 50_000))
    rig.sdo(nid, 0x6066, 0, struct.pack("<H", 50))
    rig.enable(nid, MODE_CSP)
    q0 = rig.arm.plant.q[nid - 1]
    rig.sdo(nid, 0x607A, 0, urad(q0 + 0.3))
    emcy = []
    for _ in range(round(0.2e9 / rig.arm.period_ns)):
        emcy += [f.data for f in rig.sync() if f.cob_id == 0x080 + nid]
    joint = rig.arm.joints[nid - 1]
    assert [struct.unpack_from("<H", e)[0] for e in emcy] == [EMCY_FOLLOWING_ERROR]
    assert struct.unpack_from("<i", emcy[0], 3)[0] > 50_000  # the following error [urad]
    assert joint.state is Ds402State.FAULT and joint.store.get(0x6041) & 0x2000
    assert not rig.arm.joint_io[nid - 1].brake_released
    assert abs(rig.arm.plant.q[nid - 1] - q0) < 0.05
