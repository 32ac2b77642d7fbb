"""The master's compiled cyclic exchange (drivers/protocol/master_kernels.py) against the
reference path (ArmDriver(compiled=False)): fed the same frames, cycle by cycle, both give
the same ArmState, the same sent bytes, the same counters and anomalies; the range error
of a torque is the same; nothing compiles once the driver is built."""
from __future__ import annotations

import sys
import time
from collections import deque

import can
import numpy as np
import pytest

from drivers.bus import UncheckedRecv
from drivers.errors import ProtocolError
from drivers.master.cyclic import ENABLE_OPERATION
from drivers.master.driver import ArmDriver
from drivers.protocol import codec as c
from drivers.protocol.constants import COB_SYNC, emcy_cob, heartbeat_cob, rpdo_cob, sdo_tx_cob, tpdo_cob
from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.inline import InlineSimBus

CYCLES = 10_000
FRAME_NS = 7_000
"""what the scripted bus lets the drivers' clock run per frame taken [ns]"""


class ScriptClock:
    """A driver's clock [ns] that only the test and its bus move: two drivers fed the same
    frames read the same times, whatever the machine does."""

    def __init__(self, t: int):
        self.t = t

    def __call__(self) -> int:
        return self.t


class ScriptBus(UncheckedRecv, can.BusABC):
    """The master's end of a scripted bus: ``send`` records (COB-ID, data, FD) and, with
    ``echo`` (as udp_multicast), gives the frame back; ``recv`` takes the frames queued,
    the clock running ``FRAME_NS`` per frame, or, with none queued, lets the clock run
    through the wait (a receive deadline passes). Read unchecked (``UncheckedRecv``), as
    the project's own buses are: one hook call per receive, the clock advanced once."""

    def __init__(self, clock: ScriptClock, fd: bool, echo: bool = False):
        self.clock, self.fd = clock, fd
        self.receive_own_messages = echo
        self.rx: deque[can.Message] = deque()
        self.sent: list[tuple[int, bytes, bool]] = []
        self.channel_info = "script"
        super().__init__(channel="script")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append((msg.arbitration_id, bytes(msg.data), msg.is_fd))
        if self.receive_own_messages:
            self.rx.append(can.Message(arbitration_id=msg.arbitration_id, data=bytes(msg.data), is_rx=True,
                                       is_extended_id=False, is_fd=msg.is_fd, bitrate_switch=msg.bitrate_switch))


    def _recv_internal(self, timeout: float | None):
        if self.rx:
            self.clock.t += FRAME_NS
            return self.rx.popleft(), False
        if timeout:
            self.clock.t += max(1, round(timeout * 1e9))
        return None, False


def brought_up_arm(scenario: str, overrides: tuple[str, ...]):
    """The scenario's simulated arm, brought up (PDOs mapped, joints enabled) by a master
    on the in-process lock-step bus; returns the scenario, the arm, that master and the
    arm's time [ns] (real time from 0 during the bring-up; the test's clocks go on from it)."""
    scen = load_scenario(scenario, overrides)
    arm = SimArm(scen, lockstep=True)
    t = ScriptClock(0)
    bus = InlineSimBus(arm, clock=t, idle_sleep_s=0.0)
    t0 = time.monotonic_ns()

    def tick() -> int:
        t.t = time.monotonic_ns() - t0
        return t.t
    drv = ArmDriver(bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns, lockstep=True,
                    packed_rpdo=scen.bus.packed_rpdo, fd=scen.bus.fd, fd_hub_id=scen.bus.hub_node_id,
                    clock=tick, compiled=False)
    drv.bring_up(check_master=False)
    return scen, arm, drv, tick()


def twin(scen, up: ArmDriver, t0: int, compiled: bool, echo: bool) -> ArmDriver:
    """A real-time master on a scripted bus, with what bring-up read (``up``)."""
    clock = ScriptClock(t0)
    drv = ArmDriver(ScriptBus(clock, scen.bus.fd, echo), scen.robot.joint_ids, scen.robot.ft_node_id,
                    period_ns=scen.run.period_ns, lockstep=False, packed_rpdo=scen.bus.packed_rpdo, fd=scen.bus.fd,
                    fd_hub_id=scen.bus.hub_node_id, clock=clock, compiled=compiled)
    drv.joints = up.joints
    drv.exchange.scales = up.exchange.scales
    drv.exchange.jump_limit = up.exchange.jump_limit
    drv.exchange._q[:], drv.exchange._dq[:] = up.exchange._q, up.exchange._dq
    drv.exchange._sw = list(up.exchange._sw)
    drv.taps = []
    drv.frame_tap = lambda t, cob, data, tx: drv.taps.append((t, cob, data, tx))
    return drv


def foreign(rng, drv: ArmDriver, k: int) -> tuple[int, bytes, dict]:
    """One frame that is no answer of the arm, of the kinds a bus can carry."""
    j = int(rng.integers(len(drv.joint_ids)))
    nid = drv.joint_ids[j]
    hub = drv.hub_id is not None
    n = len(drv.joint_ids)
    kinds = [
        (heartbeat_cob(99), bytes((5,)), {}),  # a node not of this arm
        (0x80 + nid, bytes(8), {"is_error_frame": True}),
        (tpdo_cob(1, nid), b"", {"is_remote_frame": True}),
        (tpdo_cob(1, nid), bytes(8), {"is_extended_id": True}),
        (tpdo_cob(1, drv.hub_id if hub else nid), bytes(5), {}),  # malformed length
        (tpdo_cob(2, nid), c.encode_joint_tpdo2(int(rng.integers(0x10000)), 0, 10), {}),
        (emcy_cob(nid), c.encode_emcy(nid, 0x0000, 0).data, {}),  # error reset: no fault
        (rpdo_cob(1, nid), bytes(4), {}),  # another station on our own COB-ID
        (heartbeat_cob(nid), bytes(2), {}),  # malformed heartbeat
        (sdo_tx_cob(nid), bytes(8), {}),
        (tpdo_cob(2, drv.ft_id), c.encode_ft_tpdo2((0.1, -0.2, 0.3), k & 0xFFFF), {}),
        (tpdo_cob(1, drv.ft_id), c.encode_ft_tpdo1((1.0, float(rng.normal()), 3.0), 0), {}),
    ]
    # another station's feedback: a duplicate with an implausible jump
    if hub:
        q = rng.uniform(-2, 2, n)
        kinds.append((tpdo_cob(1, drv.hub_id), c.encode_fd_arm_tpdo(q, np.zeros(n), np.zeros(n), drv.exchange.scales), {}))
        kinds.append((tpdo_cob(1, nid), c.encode_joint_tpdo1(0.5, 0.0, 0.0, drv.exchange.scales[j]), {}))  # switched off
    else:
        kinds.append((tpdo_cob(1, nid), c.encode_joint_tpdo1(float(rng.uniform(-2, 2)), 0.0, 0.0, drv.exchange.scales[j]), {}))
    return kinds[int(rng.integers(len(kinds)))]


def assert_same_state(a, b) -> None:
    """Every field equal; the arrays bit for bit (same dtype, shape and bytes)."""
    for name in ("cycle", "statuswords", "rx_ns", "missing"):
        assert getattr(a, name) == getattr(b, name), name
    for name in ("q", "dq", "tau", "force", "torque"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), name
    assert {type(w) for w in a.statuswords + b.statuswords} == {int}


def torques(st, target: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """A PD hold about ``target`` [rad], within ``limit`` [N m]."""
    return np.clip(40.0 * (target - st.q) - 4.0 * st.dq, -limit, limit)


PROFILES = {"classic": (), "packed": ("bus.packed_rpdo=true",), "fd_hub": ("bus.fd=true",)}
FAST = ("run.rate_hz=1000",)
"""the 7-joint arm at 1 kHz: a third of the plant's substeps per cycle (the test's time is the sim's)"""


@pytest.mark.parametrize("profile", PROFILES)
@pytest.mark.parametrize("scenario", ["lwa3-sinusoid", "planar-friction"])
def test_compiled_and_reference_give_the_same_states_and_frames(scenario, profile):
    """10,000 cycles against the simulated arm, the same received frames handed to both
    (answers dropped, duplicated, late; foreign frames of every kind), the torques from the
    states: identical ArmStates, sent frames, frame-tap records (times too), counters,
    anomaly reports. The arm hears the reference's frames (the same bytes, asserted). The
    planar arm's bus gives the masters their own frames back (as udp_multicast)."""
    scen, arm, up, t0 = brought_up_arm(scenario, FAST + PROFILES[profile])
    echo = scenario == "planar-friction"
    ref, cmp = twin(scen, up, t0, compiled=False, echo=echo), twin(scen, up, t0, compiled=True, echo=echo)
    assert (ref.compiled, cmp.compiled) == (False, True) and ref.link.echoes is cmp.link.echoes is echo
    rng = np.random.default_rng(7)
    q0 = up.exchange._q.copy()
    limit = 0.5 * np.array([j.rated_torque for j in up.joints])  # half the rated torques
    targets = q0 + 0.2 * np.sin(1e-3 * np.arange(CYCLES)[:, None] + np.arange(len(q0)))  # changing
    period = scen.run.period_ns
    pending: list = []  # the arm's answers to RPDOs and heartbeats, delivered with the next cycle's
    late: list = []
    seen = {"drop": 0, "dup": 0, "late": 0}
    reports = []

    def to_arm(frames, now):
        out = []
        for cob, data, _ in frames:
            out += arm.handle(cob, data, now)
            if cob == COB_SYNC:
                arm.finish_cycle()
                out += arm.tick(now)
        return [(f.cob_id, f.data, {}) for f in out]

    def deliver(frames):  # the same messages to both (a driver never changes one it receives)
        fd = scen.bus.fd
        msgs = [can.Message(arbitration_id=cob, data=data, is_rx=True, is_fd=fd, bitrate_switch=fd,
                            **({"is_extended_id": False} | kw)) for cob, data, kw in frames]
        ref.bus.rx.extend(msgs)
        cmp.bus.rx.extend(msgs)

    def exchange(step):
        for d in (ref, cmp):
            d.bus.sent.clear()
        step(ref), step(cmp)
        assert ref.bus.sent == cmp.bus.sent
        return ref.bus.sent

    for k in range(CYCLES):
        for d in (ref, cmp):
            d.clock.t = max(d.clock.t, t0 + k * period)
        assert ref.clock.t == cmp.clock.t
        deliver(late)
        late = []
        now = ref.clock.t
        answers = pending + to_arm(exchange(lambda d: d.sync()), now)
        script = []
        for fr, r in zip(answers, rng.random(len(answers))):
            pdo = 0x180 <= fr[0] < 0x580  # heartbeats are not dropped: the joints behind the hub send no other
            if pdo and k > 0 and r < 0.02:
                seen["drop"] += 1
            elif r < 0.04:
                script += [fr, fr]
                seen["dup"] += 1
            elif pdo and k > 0 and r < 0.06:
                late.append(fr)
                seen["late"] += 1
            else:
                script.append(fr)
        if rng.random() < 0.1:
            script.insert(int(rng.integers(len(script) + 1)), foreign(rng, ref, k))
        deliver(script)
        a, b = ref.collect(), cmp.collect()
        assert_same_state(a, b)
        tau = torques(a, targets[k], limit)
        cw = 0x1F if k % 97 == 0 else ENABLE_OPERATION  # enable operation too, in other bits: RPDO1 when packed
        pending = to_arm(exchange(lambda d: d.send_torques(tau, controlword=cw)), ref.clock.t)
        if k % 100 == 0:
            reports.append(ref.tpdo_anomalies())
            assert reports[-1] == cmp.tpdo_anomalies()
    assert ref.stats == cmp.stats
    assert ref.taps == cmp.taps
    assert sum(r != "" for r in reports) > 10  # reports that named COB-IDs, the same
    assert ref.exchange._sw == cmp.exchange._sw != list(up.exchange._sw)
    # the run met what it is for: every kind of disturbance, and the rules they trigger
    assert min(seen.values()) > 100
    st = ref.stats
    assert st.stale_uses and st.late_frames and st.malformed and st.foreign_ignored and st.echo_ignored
    assert st.counters["duplicate_tpdo"] and st.counters["implausible_jump"] and st.counters["non_data_frames"]
    assert st.counters["error_frames"] and st.emcy and st.cycles == CYCLES
    assert 0.01 < np.abs(arm.plant.q - q0).max() < 1.5  # moved, and held: the loop was closed on the states


@pytest.mark.parametrize("profile", PROFILES)
def test_a_torque_out_of_range_names_the_joint_the_same_on_both_paths(profile):
    scen = load_scenario("lwa3-sinusoid", PROFILES[profile])
    msgs, sent = [], []
    for compiled in (False, True):
        clock = ScriptClock(0)
        drv = ArmDriver(ScriptBus(clock, scen.bus.fd), scen.robot.joint_ids, scen.robot.ft_node_id,
                        packed_rpdo=scen.bus.packed_rpdo, fd=scen.bus.fd, fd_hub_id=scen.bus.hub_node_id,
                        clock=clock, compiled=compiled)
        drv.exchange.scales = [0.01, 0.01, 0.01, 0.01, 0.02, 0.01, 0.01]
        for bad in (1e4, -400.0, float("nan"), float("inf"), 40_000):
            tau = [0] * 7 if isinstance(bad, int) else np.zeros(7)  # a list of ints: its repr in the message
            tau[5] = bad
            with pytest.raises(ProtocolError) as ei:
                drv.send_torques(tau)
            msgs.append(str(ei.value))
        with pytest.raises(ProtocolError) as ei:
            drv.send_torques([0.0] * 7, controlword=0x1_0000)
        msgs.append(str(ei.value))
        sent.append(drv.bus.sent)
    ref, cmp = msgs[:len(msgs) // 2], msgs[len(msgs) // 2:]
    assert ref == cmp
    assert sent[0] == sent[1]  # the frames before the refused one went out, the same
    named = {"classic": "joint 6: target torque: ", "packed": "joints 5, 6, 7: target torque 2: ",
             "fd_hub": "CAN FD arm RPDO: target torque 6: "}[profile]
    assert ref[0].startswith(named) and "10000.0 is 1000000 counts at 0.01/count" in ref[0]
    assert "not finite" in ref[2] and "40000 is 4000000 counts" in ref[4]
    if profile == "classic":
        assert ref[0].endswith("(+-327.7 N m)")
        assert len(sent[0]) == 5 * 5  # joints 1..5 of each of the five refused torques
    elif profile == "packed":
        assert len(sent[0]) == 5 and all(cob == 0x1F0 for cob, _, _ in sent[0])
    else:
        assert sent[0] == []


def test_nothing_compiles_once_built_and_the_compiled_path_is_the_one_that_ran(monkeypatch):
    """1,000 cycles on the arm (CAN FD arm hub and classic): no kernel gains a signature, no
    module is imported, and the codec's per-frame PDO functions are never called (they
    raise here); the reference path on the same arm does call them."""
    from drivers.protocol import master_kernels as mk
    for overrides in ((), ("bus.fd=true",)):
        scen, arm, up, t0 = brought_up_arm("planar-friction", overrides)
        drv = ArmDriver(up.bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns,
                        lockstep=True, fd=scen.bus.fd, fd_hub_id=scen.bus.hub_node_id, clock=up.clock)
        drv.exchange.scales, drv.exchange.jump_limit = up.exchange.scales, up.exchange.jump_limit
        signatures = {k: len(k.signatures) for k in (mk.decode_tpdos, mk.encode_torques)}
        modules = set(sys.modules)
        with monkeypatch.context() as m:
            for name in ("decode_joint_tpdo1_values", "decode_fd_arm_tpdo_values", "decode_ft_tpdo1",
                         "decode_ft_tpdo2", "encode_joint_rpdo1", "encode_fd_arm_rpdo", "encode_sync"):
                m.setattr(c, name, _refuse)
            for _ in range(1000):
                drv.sync()
                st = drv.collect()
                drv.send_torques(-0.5 * st.dq)
            assert st.missing == () and st.q.any()
            assert {k: len(k.signatures) for k in signatures} == signatures
            assert set(sys.modules) == modules
            ref = ArmDriver(up.bus, scen.robot.joint_ids, scen.robot.ft_node_id, period_ns=scen.run.period_ns,
                            lockstep=True, fd=scen.bus.fd, fd_hub_id=scen.bus.hub_node_id, clock=up.clock,
                            compiled=False)
            ref.exchange._sync_counter = drv.exchange._sync_counter
            with pytest.raises(AssertionError, match="the reference path's codec call"):
                ref.sync()
                ref.collect()


def _refuse(*args, **kw):
    raise AssertionError("the reference path's codec call")


def test_the_environment_chooses_the_reference_path(monkeypatch):
    from drivers.bus import open_bus
    bus = open_bus("virtual:kernels-env")
    try:
        monkeypatch.setenv("HIL_REFERENCE_PATH", "1")
        assert ArmDriver(bus, [1], ft_id=None).compiled is False
        assert ArmDriver(bus, [1], ft_id=None, compiled=True).compiled is True
        monkeypatch.delenv("HIL_REFERENCE_PATH")
        assert ArmDriver(bus, [1], ft_id=None).compiled is True
    finally:
        bus.shutdown()
