"""The world's wall (sim_target/world.py ``wall``) evaluated at every plant substep: a stiff
wall at a 333 Hz control period settles where the force held over the period (the
zero-order hold it replaced) pumps energy into the contact; at rest the wall pushes back
with k * penetration = the known push; the sensor and /sim/truth read it."""
from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from scenario import load_scenario
from scenario.schema import ForceProfile
from sim_target.arm import SimArm

K_WALL = 1e5
"""wall stiffness [N/m]: the stiff end of the contact study"""
PUSH_N = 10.0
"""the constant push along +x into the wall [N]"""
WALL_AT = 0.002
"""the wall's surface from the start position along +x [m]"""
JOINT_DAMPING = 0.5
"""the torque -c dq the test commands (held over each control period), c [N m s/rad]"""


def wall_arm(wall_damping: float = 50.0, rate_hz: float = 333.0) -> SimArm:
    """planar-ideal (no gravity, no friction) pushed along +x into a wall, no sensor noise
    or offset, nothing else acting."""
    s = load_scenario("planar-ideal")
    forces = (ForceProfile(kind="constant", axis="x", amplitude=(PUSH_N,), ramp_s=0.2),
              ForceProfile(kind="wall", axis="x", stiffness=K_WALL, damping=wall_damping, position=WALL_AT, ramp_s=0.0))
    world = dataclasses.replace(s.world, forces=forces,
                                sensor=dataclasses.replace(s.world.sensor, noise_n=0.0, noise_nm=0.0,
                                                           offset_n=(0.0, 0.0, 0.0)))
    s = dataclasses.replace(s, world=world, run=dataclasses.replace(s.run, rate_hz=rate_hz, tare_s=0.0))
    return SimArm(s)


def contact_energy(arm: SimArm) -> float:
    """Kinetic + the wall's spring - the push's work [J] (no gravity: planar-ideal)."""
    p = arm.plant
    M = pin.crba(p.model, p.data, p.q)
    M = np.triu(M) + np.triu(M, 1).T
    x = p.ee_position()[0] - arm.world.p0[0]
    pen = max(0.0, x - WALL_AT)
    return 0.5 * p.dq @ M @ p.dq + 0.5 * K_WALL * pen ** 2 - PUSH_N * x


def run(arm: SimArm, seconds: float, held_wall: bool = False) -> list[float]:
    """Step the arm ``seconds`` with tau = -c dq per control period; the energy after each.
    ``held_wall``: the wall's force evaluated at the period's start and held over it (the
    zero-order hold the per-substep wall replaced), for the comparison."""
    out = []
    closed = np.zeros(arm.plant.nq, dtype=bool)
    for _ in range(int(seconds / (arm.period_ns * 1e-9))):
        tau = -JOINT_DAMPING * arm.plant.dq
        if held_wall:
            p, _, J = arm.plant.ee_kinematics()
            f = arm.world.force(arm.sim_time_ns * 1e-9, p, J @ arm.plant.dq)
            arm.plant.step(tau, closed, arm.period_ns * 1e-9, f)
            arm.sim_time_ns += arm.period_ns
        else:
            arm.advance(arm.period_ns, (tau, closed))
        out.append(contact_energy(arm))
    return out


def test_a_stiff_wall_at_333_hz_settles_where_the_held_wall_pumps_energy_into_the_contact():
    # wall damping 50 N s/m: below the hold's negative damping k T / 2 = 150 N s/m
    e = np.array(run(wall_arm(wall_damping=50.0), 4.0))
    arm = wall_arm(wall_damping=50.0)
    held = np.array(run(arm, 4.0, held_wall=True))
    # per substep: the contact's energy (kinetic + spring - push work) starts at 0 and only
    # falls (the push ramps in with x >= 0, the damping dissipates), down to the static
    # minimum -F d - F^2 / (2 k) of the arm resting in the wall
    assert e.max() <= 1e-9
    assert e[-1] == pytest.approx(-PUSH_N * WALL_AT - PUSH_N ** 2 / (2 * K_WALL), rel=1e-3)
    # held over the period: the hold creates energy (the artefact the per-substep wall removes)
    assert held.max() > 0.1 and held[-1] > e[-1] + 0.01


def test_at_rest_the_wall_pushes_back_with_k_times_the_penetration_equal_to_the_push():
    arm = wall_arm()
    run(arm, 6.0)
    p = arm.plant
    assert np.abs(p.dq).max() < 1e-5  # at rest
    pen = p.ee_position()[0] - (arm.world.p0[0] + WALL_AT)
    # static equilibrium: the wall's k pen balances the push (no gravity, no friction; the
    # arm's only other force is -c dq = 0 at rest; J^T f = 0 needs f = 0 in the plane)
    assert pen == pytest.approx(PUSH_N / K_WALL, rel=1e-3)
    assert arm.f_sample[0] == pytest.approx(0.0, abs=1e-3 * PUSH_N)  # push + wall = 0 at the sample
    assert arm.world.wall_force(arm.sim_time_ns * 1e-9, p.ee_position(), np.zeros(3))[0] == \
        pytest.approx(-K_WALL * pen, rel=1e-12)
    # the truth (the interval's mean) and the sensor (the sample) agree at rest, the sensor
    # in its own frame
    np.testing.assert_allclose(arm.f_ext, arm.f_sample, atol=1e-3)
    np.testing.assert_allclose(arm.wrench_io.force, p.ee_rotation().T @ arm.f_sample, atol=1e-12)


def test_in_motion_the_sensor_reads_the_wall_at_the_sample_and_the_truth_its_mean_over_the_interval():
    arm = wall_arm(wall_damping=0.0)
    closed, zero = np.zeros(arm.plant.nq, dtype=bool), np.zeros(arm.plant.nq)
    twin = wall_arm(wall_damping=0.0).plant  # replays one interval, collecting the substeps' wall forces
    checked = 0
    for _ in range(int(1.0 / (arm.period_ns * 1e-9))):
        t = arm.sim_time_ns * 1e-9
        p, _, J = arm.plant.ee_kinematics()
        held = arm.world.held_force(t, p, J @ arm.plant.dq)
        twin.q, twin.dq, twin._debt_s = arm.plant.q.copy(), arm.plant.dq.copy(), arm.plant._debt_s
        arm.advance(arm.period_ns, (zero, closed))
        p, _, J = arm.plant.ee_kinematics()
        np.testing.assert_allclose(arm.f_sample, held + arm.world.wall_force(t, p, J @ arm.plant.dq), atol=1e-12)
        np.testing.assert_allclose(arm.wrench_io.force, arm.plant.ee_rotation().T @ arm.f_sample, atol=1e-12)
        if arm.f_sample[0] == held[0] or checked:
            continue  # not yet in the wall (or checked at the first interval in it)
        sub = []

        def wall(pp, vv):
            f = arm.world.wall_force(t, pp, vv)
            sub.append(f.copy())
            return f
        mean = twin.step(zero, closed, arm.period_ns * 1e-9, held, contact=wall)
        np.testing.assert_array_equal(twin.q, arm.plant.q)  # the same interval
        assert len(sub) >= 30  # 3 ms at 0.1 ms substeps
        np.testing.assert_allclose(mean, np.mean(sub, axis=0), rtol=1e-12)
        np.testing.assert_allclose(arm.f_ext, held + mean, atol=1e-12)  # the truth: the interval's mean
        # ... which is not the sample's value while the wall's force changes
        assert abs(arm.f_ext[0] - arm.f_sample[0]) > 1e-3
        checked += 1
    assert checked, "the push never brought the arm to the wall"


def test_without_a_wall_the_sensor_reads_the_held_force_as_before():
    s = load_scenario("planar-ideal")
    arm = SimArm(s)
    closed = np.zeros(arm.plant.nq, dtype=bool)
    for _ in range(700):
        arm.advance(arm.period_ns, (np.zeros(arm.plant.nq), closed))
    assert not arm.world.has_walls and arm.f_sample is arm.f_ext and np.abs(arm.f_ext).max() > 0


# --------------------------------------------------------------------------- the contact study's judgement

def test_the_predicted_contact_force_is_the_desired_stiffness_in_series_with_the_wall():
    from hil.analysis import predicted_contact_force
    # 20 N toward a wall 10 mm from p_D, K = 1000 N/m: 10 N left after K d, shared k_w / (K + k_w)
    assert predicted_contact_force(1e5, 20.0, 1000.0, 0.01) == pytest.approx(1e5 * 10.0 / 101_000, rel=1e-12)
    assert predicted_contact_force(1e3, 20.0, 1000.0, 0.01) == pytest.approx(5.0, rel=1e-12)
    assert predicted_contact_force(1e5, 5.0, 1000.0, 0.01) == 0.0  # the push stops 5 mm short of the wall


def _contact_row(index, seed, **over):
    r = {"index": index, "seed": seed, "compensation": "nric", "world.forces.3.stiffness": 1e4, "status": "ok",
         "reason": "done", "stuck": "z", "nric_resyncs": 0}  # z stuck in the wall: not an identification axis
    for a in "xy":
        r.update({f"k_error_{a}": 0.02, f"d_error_{a}": -0.03, f"stiffer_slope_{a}": 1.01,
                  f"rms_vs_ideal_m_{a}": 1e-3, f"z_verdict_{a}": "impedance", f"z_coherence_{a}": 0.99})
    r.update({"contact_force_mean_n_z": 9.2, "contact_force_predicted_n_z": 9.0909, "contact_force_error_z": 0.012,
              "contact_force_rms_n_z": 0.3, "contact_losses_z": 0})
    r.update(over)
    return r


def _judge_contact(*rows):
    from hil.robustness import group
    (g,) = group(list(rows), ("world.forces.3.stiffness",), ("x", "y"), ("z",))
    return g


def test_a_contact_point_holds_only_without_losses_with_the_predicted_force_and_no_chatter():
    from hil.robustness import HOLD_TOL
    assert _judge_contact(_contact_row(0, 0), _contact_row(1, 1))["holds"]
    g = _judge_contact(_contact_row(0, 0), _contact_row(1, 1, contact_losses_z=3))
    assert not g["holds"] and g["judged"] and g["why"] == "contact z lost 3 times after the first contact"
    g = _judge_contact(_contact_row(0, 0, contact_force_error_z=HOLD_TOL + 0.05))
    assert not g["holds"] and g["why"] == "contact force z off by +15%"
    g = _judge_contact(_contact_row(0, 0, contact_force_rms_n_z=2.0))
    assert not g["holds"] and g["why"] == "contact force z oscillates (RMS 22% of the predicted)"
    g = _judge_contact(_contact_row(0, 0, contact_force_mean_n_z=None, contact_force_error_z=None))
    assert not g["holds"] and g["why"] == "no settled contact on z on 1 of 1 seeds"
    g = _judge_contact(_contact_row(0, 0, contact_force_predicted_n_z=None))
    assert not g["holds"] and g["why"] == "contact z not measured"
    # the identification axes are still judged beside the contact
    g = _judge_contact(_contact_row(0, 0, k_error_y=-0.3))
    assert not g["holds"] and g["why"] == "K_y off by -30%"


def test_the_contact_study_s_rows_carry_the_contact_columns_and_read_back():
    from hil.robustness import SWEEP_DIR, read_rows, row_columns, rows_text
    from hil.sweep import load_sweep
    sw = load_sweep(SWEEP_DIR / "robustness-lwa3-contact.yaml")
    assert sw.contact_axes == ("z",) and len(sw.points) <= 48
    assert {"contact_force_mean_n_z", "contact_losses_z"} <= set(row_columns(sw))
    prov = {"commit": "a" * 40, "sweep": "s", "sweep_sha256": "0", "scenario": "c", "scenario_sha256": "0"}
    row = {c: None for c in row_columns(sw)}
    row.update(_contact_row(0, 0))
    text = rows_text(sw, [row], prov)
    import tempfile
    from pathlib import Path
    with tempfile.TemporaryDirectory() as d:
        f = Path(d) / "robustness-lwa3-contact.csv"
        f.write_text(text)
        (back,), _ = read_rows(f, sw)
    assert back["contact_force_mean_n_z"] == 9.2 and back["contact_losses_z"] == 0


def test_the_compiled_and_the_reference_arm_and_real_time_read_the_same_wall():
    """The wall's force reaches the sensor through ``SimArm._publish`` alike on the compiled
    path (the IO array) and the reference (the node objects), lock-step or real time: the
    same plant stepping gives the same wrench, sample for sample."""
    base = wall_arm(wall_damping=50.0)
    arms = [SimArm(base.scenario, compiled=True), SimArm(base.scenario, compiled=False),
            SimArm(base.scenario, lockstep=False)]
    closed = np.zeros(base.plant.nq, dtype=bool)
    touched = False
    for _ in range(400):
        tau = -JOINT_DAMPING * arms[0].plant.dq
        for a in arms:
            a.advance(a.period_ns, (tau, closed))
        ref = arms[0]
        touched |= ref.plant.ee_position()[0] > ref.world.p0[0] + WALL_AT  # in the wall
        for a in arms[1:]:
            np.testing.assert_array_equal(a.plant.q, ref.plant.q)
            np.testing.assert_array_equal(a.f_ext, ref.f_ext)
            assert a.wrench_io.force == ref.wrench_io.force
    assert touched, "the arm never reached the wall"
