"""Late and stale cycles must never destabilise the arm (the 1 kHz real-time fault "joint 3
velocity -3.1 rad/s beyond its limit 3.0 rad/s" after many missed deadlines and stale TPDOs).

Deterministic and without real time: the daemon's own ``ControlLoop.update`` (tare, the
scenario's controller, the safety chain) on a ``PeriodicScheduler`` whose clock is a
virtual one, around the simulated arm's plant (``sim_target.arm.SimArm``). Seeded faults:

- late cycles: a cycle overruns by 1-5 periods (the scheduler skips the deadlines, the
  next SYNC is that much late); meanwhile the drives hold the command latched at the last
  SYNC and the arm moves on with it (as a real arm does, and as the sim's ``_catch_up``
  integrates a gap with the last cycle's commands);
- stale samples: a joint's TPDO misses the receive deadline for up to the stale-TPDO time
  (20 ms) and the master re-uses its last q, dq (``ArmState.missing``), one joint or all.

Measured: the real arm's joint velocities (the plant's, not the samples), the tracking
error e_RN and the safety chain (no stop). Before the fix the controller was told one
period whatever the real interval and took a repeated sample as fresh: the nominal plant
ran away from the frozen sample, e_RN ramped and (24) pushed the arm along its motion.
"""
from __future__ import annotations

import numpy as np
import pytest

from controller.baselines import controller_factory
from controller.daemon import ControlLoop
from controller.nominal_model import NominalModel
from controller.safety import JointLimits, SafetyChain
from controller.scheduler import PeriodicScheduler
from controller.tare import FtTare
from drivers.master.state import ArmState
from scenario import controller_view, load_scenario
from sim_target.arm import SimArm


class _VirtualClock:
    """Integer ns; ``sleep`` advances it (the scheduler sleeps exactly to the deadline)."""

    def __init__(self):
        self.ns = 0

    def __call__(self) -> int:
        return self.ns

    def sleep(self, s: float) -> None:
        self.ns += int(round(s * 1e9))


def _closed_loop(scenario: str, duration_s: float, *, p_late: float, max_late_periods: int, p_stale: float,
                 max_stale_ms: float = 20.0, seed: int = 0, compensation: str = "nric"):
    """The loop with faults injected; returns a dict of what was measured."""
    scen = load_scenario(scenario)
    view = controller_view(scen)
    r, c = view.robot, view.controller
    arm = SimArm(scen, lockstep=True)  # its plant advanced by hand below, on the virtual wall clock
    n = arm.plant.nq
    period_ns = scen.run.period_ns
    loop = ControlLoop(view, robot=None, recorder=None, lockstep=False, log=lambda *a: None)
    loop.model = NominalModel(r.urdf_path, r.task_dim, gravity=r.gravity, mass_scale=c.nominal.mass_scale,
                              armature=c.nominal.armature)
    loop.ctl = controller_factory(c, compensation)(loop.model)
    P = arm.params
    limits = JointLimits(tuple(r.joint_ids),
                         np.array([p.rated_torque_mnm * 1e-3 for p in P]) * c.safety.torque_limit_fraction,
                         np.array([p.position_min_urad * 1e-6 for p in P]),
                         np.array([p.position_max_urad * 1e-6 for p in P]),
                         np.array([p.velocity_max_mrad_s * 1e-3 for p in P]))
    loop.safety = SafetyChain(limits, c.safety.torque_rate_limit)
    loop.tare = FtTare(max(1, round(view.run.tare_s / loop.period_s)))
    clock = _VirtualClock()
    sched = PeriodicScheduler(period_ns, clock=clock, sleep=clock.sleep, spin_ns=0, start_ns=0)
    rng = np.random.default_rng(seed)
    brake = np.zeros(n, dtype=bool)
    latched, sent = np.zeros(n), np.zeros(n)  # acting since the last SYNC; sent for the next one
    plant_ns = 0
    fresh_q, fresh_dq = arm.plant.q.copy(), arm.plant.dq.copy()
    stale_left, stale_joints = 0, np.zeros(n, dtype=bool)
    max_stale_cycles = max(1, int(max_stale_ms * 1e6 // period_ns))
    out = {"late": 0, "missed": 0, "stale": 0, "max_dq": np.zeros(n), "max_e_rn": 0.0, "dq_max": limits.dq_max,
           "fault": None}
    for k in range(round(duration_s * 1e9 / period_ns)):
        loop.k = k
        if k > 0 and rng.random() < p_late:  # this cycle's wake-up is late: the last one overran
            clock.ns += int(rng.integers(1, max_late_periods + 1)) * period_ns + int(rng.integers(0, period_ns // 2))
            out["late"] += 1
            if rng.random() < 0.5 and stale_left == 0:  # a late cycle often comes with late TPDOs
                stale_left = int(rng.integers(1, max_stale_cycles + 1))
                stale_joints = np.ones(n, bool) if rng.random() < 0.5 else np.eye(n, dtype=bool)[rng.integers(n)]
        elif stale_left == 0 and rng.random() < p_stale:
            stale_left = int(rng.integers(1, max_stale_cycles + 1))
            stale_joints = np.ones(n, bool) if rng.random() < 0.5 else np.eye(n, dtype=bool)[rng.integers(n)]
        loop.tick = tick = sched.wait()
        out["missed"] += tick.missed
        # the arm up to this SYNC, driven all along by the command latched at the last one
        now = clock.ns
        if now > plant_ns:
            arm.advance(now - plant_ns, (latched, brake))
            plant_ns = now
        latched = sent  # SYNC: the drives latch the last cycle's command
        q, dq = arm.plant.q.copy(), arm.plant.dq.copy()
        out["max_dq"] = np.maximum(out["max_dq"], np.abs(dq))
        missing: tuple[int, ...] = ()
        if stale_left:
            stale_left -= 1
            out["stale"] += 1
            q[stale_joints], dq[stale_joints] = fresh_q[stale_joints], fresh_dq[stale_joints]
            missing = tuple(nid for nid, s in zip(r.joint_ids, stale_joints) if s)
        fresh_q, fresh_dq = q.copy(), dq.copy()
        st = ArmState(k, q, dq, arm.plant.tau_measured.copy(), np.array(arm.wrench_io.force),
                      np.array(arm.wrench_io.torque), (0x0237,) * n, 0, missing)
        try:
            cmd, internals, _ = loop.update(st)
        except Exception as exc:  # the safety chain's stop (a limit) or a failed law
            out["fault"] = f"cycle {k}: {exc}"
            break
        sent = cmd.tau
        if internals is not None:
            out["max_e_rn"] = max(out["max_e_rn"], float(np.abs(internals.e_rn).max()))
        clock.ns += 100_000  # read + update take 0.1 ms of the period
    out["resyncs"] = getattr(loop.ctl, "resyncs", 0)
    return out


FAULTS = {"p_late": 0.05, "max_late_periods": 5, "p_stale": 0.01}
"""5% of the cycles late by 1-5 periods (and half of those with a stale stretch), 1% more
stale stretches; a stale stretch lasts up to the stale-TPDO time (20 ms) on one joint or all"""


@pytest.mark.parametrize("scenario,duration_s,seed", [("planar-friction", 4.0, 0), ("planar-friction", 4.0, 1),
                                                       ("lwa3-sinusoid", 4.0, 0)])
def test_late_and_stale_cycles_keep_the_arm_well_within_its_velocity_limits(scenario, duration_s, seed):
    """No stop, every joint below half its velocity limit, e_RN bounded, no resync."""
    calm = _closed_loop(scenario, duration_s, p_late=0.0, max_late_periods=1, p_stale=0.0, seed=seed)
    got = _closed_loop(scenario, duration_s, seed=seed, **FAULTS)
    assert calm["fault"] is None and calm["late"] == calm["stale"] == 0
    assert got["late"] > 0 and got["stale"] > 0 and got["missed"] >= got["late"]  # the faults happened
    assert got["fault"] is None, got
    assert np.all(got["max_dq"] < 0.5 * got["dq_max"]), (got["max_dq"], got["dq_max"])
    # the impedance behaviour stays bounded: the real arm keeps following the nominal plant
    # (e_RN within a few times the calm run's and a few mrad) and nothing resynced
    assert got["resyncs"] == 0, got
    assert got["max_e_rn"] < max(4.0 * calm["max_e_rn"], 5e-3), (got["max_e_rn"], calm["max_e_rn"])
    assert np.all(got["max_dq"] < 2.0 * calm["max_dq"] + 0.05), (got["max_dq"], calm["max_dq"])


@pytest.mark.parametrize("compensation", ["none", "dob", "friction_ff"])
def test_late_and_stale_cycles_with_the_baselines(compensation):
    """The same faults with the other compensations (the law on the measured state)."""
    got = _closed_loop("planar-friction", 2.0, compensation=compensation, **FAULTS)
    assert got["fault"] is None, got
    assert np.all(got["max_dq"] < 0.5 * got["dq_max"]), got["max_dq"]
