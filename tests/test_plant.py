"""Plant physics invariants (not snapshots): energy, friction, stick-slip, reflected
inertia, drive limits, brake, gravity hold, world forces, F/T sensor, determinism."""
from __future__ import annotations

import dataclasses

import numpy as np
import pinocchio as pin
import pytest

from scenario import load_scenario
from sim_target.arm import SimArm
from sim_target.drivetrain import DriveParams, DriveTrain
from sim_target.plant import ArmPlant
from sim_target.world import World


def plant_of(scenario: str, *, drive: bool = True, gravity: bool | None = None, substep: float | None = None,
             friction: bool = True, q0=None):
    s = load_scenario(scenario)
    d = None
    if drive:
        d = DriveTrain(DriveParams.from_config(s.plant.drives, s.plant.friction if friction else None))
    g = s.robot.gravity if gravity is None else gravity
    return ArmPlant(s.robot.urdf_path, q0 if q0 is not None else s.robot.home, gravity=g,
                          substep_s=substep or s.plant.substep_s, drive=d), s


def total_energy(p: ArmPlant) -> float:
    M = pin.crba(p.model, p.data, p.q)
    M = np.triu(M) + np.triu(M, 1).T
    return 0.5 * p.dq @ M @ p.dq + pin.computePotentialEnergy(p.model, p.data, p.q)


def kinetic(p: ArmPlant) -> float:
    M = pin.crba(p.model, p.data, p.q)
    M = np.triu(M) + np.triu(M, 1).T
    return 0.5 * p.dq @ M @ p.dq


@pytest.mark.parametrize("scenario", ["planar-ideal", "lwa3-sinusoid"])
def test_energy_conserved_without_friction_and_motor(scenario):
    # the planar arm swings in a vertical plane; the LWA3 (no torque, no brake) would fall
    # onto its hard stops under gravity within the second, so it coasts without gravity
    p, _ = plant_of(scenario, drive=False, gravity=scenario == "planar-ideal", substep=2e-5)
    p.dq = np.linspace(0.8, -0.5, p.nq) * (0.3 if scenario == "lwa3-sinusoid" else 1.0)
    e0, kmax, worst = total_energy(p), kinetic(p), 0.0
    zero, free = np.zeros(p.nq), np.zeros(p.nq, bool)
    for _ in range(200):  # 1 s
        p.step(zero, free, 0.005)
        assert np.all(p.q > p.lower) and np.all(p.q < p.upper)  # no hard stop touched
        kmax = max(kmax, kinetic(p))
        worst = max(worst, abs(total_energy(p) - e0))
    assert worst <= 1e-3 * kmax


@pytest.mark.parametrize("scenario", ["planar-friction", "lwa3-sinusoid"])
def test_friction_only_removes_energy(scenario):
    """Zero current commanded, joints coasting: mechanical energy + LuGre bristle energy
    never increases (beyond integration noise) and ends far below where it started."""
    p, _ = plant_of(scenario, gravity=False)
    p.dq = np.full(p.nq, 0.5)
    e_prev = total_energy(p) + p.drive.stored_energy()
    e_start = e_prev
    zero, free = np.zeros(p.nq), np.zeros(p.nq, bool)
    for _ in range(1000):
        p.step(zero, free, 0.001)
        e = total_energy(p) + p.drive.stored_energy()
        assert e <= e_prev + 1e-6 * e_start
        e_prev = e
    assert e_prev < 0.1 * e_start


def test_stick_below_breakaway_slip_above():
    """Planar joint 1, no gravity, other joints braked: 0.8 x breakaway stays within the
    pre-sliding displacement; 1.2 x breakaway slips. The bristle stiffness sigma0 makes the
    stuck joint an elastic contact: a step load may overshoot to twice its static
    deflection, so the bound is 2 F_s / (sigma0 N) at the joint; at rest the bristles carry
    the whole load (sigma0 z = applied motor-side torque) and the velocity is zero."""
    s = load_scenario("planar-friction")
    dr, fr = s.plant.drives[0], s.plant.friction[0]
    breakaway = dr.gear_ratio * fr.stiction  # joint side [N m]
    presliding = fr.stiction / fr.sigma0 / dr.gear_ratio  # joint side [rad]
    for factor, moves in ((0.8, False), (1.2, True)):
        p, _ = plant_of("planar-friction", gravity=False)
        q0 = p.q.copy()
        tau = np.zeros(3)
        tau[0] = factor * breakaway / dr.efficiency  # the gear passes eta of the motor torque
        brake = np.array([False, True, True])
        for _ in range(1000):
            p.step(tau, brake, 0.001)
        moved = abs(p.q[0] - q0[0])
        if moves:
            assert moved > 0.05, moved
        else:
            assert moved <= 2 * presliding, (moved, presliding)
            assert abs(p.dq[0]) < 1e-9  # at rest: no chattering, no creep
            assert fr.sigma0 * p.drive.z[0] == pytest.approx(factor * fr.stiction, rel=1e-6)


@pytest.mark.parametrize("scale", [0.5, 3.0])
def test_friction_scale_moves_the_breakaway_torque(scale):
    """plant.friction_scale through the scenario (the path a sweep takes): the sim's joint
    sticks at 0.8 x and slips at 1.2 x the scaled breakaway torque, and its viscous
    friction is scaled too; the LuGre bristles are not."""
    s = load_scenario("planar-friction", [f"plant.friction_scale={scale}"])
    dr, fr = s.plant.drives[0], s.plant.friction[0]
    np.testing.assert_allclose(SimArm(s).plant.drive.p.sigma2, scale * np.array([f.viscous for f in s.plant.friction]))
    assert SimArm(s).plant.drive.p.sigma0[0] == fr.sigma0
    breakaway = scale * dr.gear_ratio * fr.stiction  # joint side [N m]
    for factor, moves in ((0.8, False), (1.2, True)):
        p = SimArm(load_scenario("planar-friction", [f"plant.friction_scale={scale}", "robot.gravity=false"])).plant
        q0 = p.q.copy()
        tau = np.array([factor * breakaway / dr.efficiency, 0.0, 0.0])
        for _ in range(1000):
            p.step(tau, np.array([False, True, True]), 0.001)
        assert (abs(p.q[0] - q0[0]) > 0.05) == moves, (factor, p.q[0] - q0[0])


def test_reflected_inertia_is_pinocchio_armature():
    p, s = plant_of("lwa3-sinusoid")
    bare = pin.buildModelFromUrdf(str(s.robot.urdf_path))
    M_geared = pin.crba(p.model, p.data, p.q)
    M_bare = pin.crba(bare, bare.createData(), p.q)
    expect = np.array([d.gear_ratio ** 2 * d.rotor_inertia for d in s.plant.drives])
    np.testing.assert_allclose(np.diag(M_geared - M_bare), expect, rtol=1e-12)
    # and the dynamics use it: aba = (M_bare + N^2 J_m)^-1 (tau - nle)
    tau = np.linspace(-5, 5, 7)
    M = np.triu(M_geared) + np.triu(M_geared, 1).T
    nle = pin.nonLinearEffects(p.model, p.data, p.q, p.dq)
    np.testing.assert_allclose(pin.aba(p.model, p.data, p.q, p.dq, tau), np.linalg.solve(M, tau - nle), rtol=1e-9)


def test_drive_saturates_at_the_current_limit_and_loses_torque_with_speed():
    s = load_scenario("lwa3-sinusoid")
    d = DriveTrain(DriveParams.from_config(s.plant.drives, None))
    p = d.p
    big = np.full(7, 1e4)
    for _ in range(200):  # at rest: current limit
        _, meas = d.step_current(big, np.zeros(7), 1e-4)
    np.testing.assert_allclose(meas, p.k_t * p.N * p.I_max, rtol=1e-6)
    # at speed: back-EMF leaves (V_s - k_t N dq) / R of current
    dq = 0.9 * (p.V_s - p.R * p.I_max) / (p.k_t * p.N) + 0.2 * p.V_s / (p.k_t * p.N)
    for _ in range(200):
        _, meas = d.step_current(big, dq, 1e-4)
    i_emf = (p.V_s - p.k_t * p.N * dq) / p.R
    np.testing.assert_allclose(meas, p.k_t * p.N * np.minimum(p.I_max, i_emf), rtol=1e-6)
    assert np.all(meas < p.k_t * p.N * p.I_max)
    assert np.all(d.limited(big, dq))


def test_current_loop_bandwidth():
    s = load_scenario("planar-friction")
    d = DriveTrain(DriveParams.from_config(s.plant.drives, None))
    tau = np.full(3, 5.0)
    h, n = 1e-5, 0
    tau_c = 1 / (2 * np.pi * s.plant.drives[0].current_bandwidth_hz)
    meas = np.zeros(3)
    while meas[0] < (1 - np.exp(-1)) * 5.0:
        _, meas = d.step_current(tau, np.zeros(3), h)
        n += 1
    assert n * h == pytest.approx(tau_c, rel=0.05)  # first-order time constant


def test_brake_holds_lwa3_against_gravity():
    p, _ = plant_of("lwa3-sinusoid")
    q0 = p.q.copy()
    for _ in range(1000):
        p.step(np.zeros(7), np.ones(7, bool), 0.001)
    np.testing.assert_array_equal(p.q, q0)
    assert np.abs(p.gravity_torque()).max() > 10  # gravity really acts there


@pytest.mark.parametrize("drive", [False, True])
def test_gravity_compensation_holds_the_arm(drive):
    p, s = plant_of("lwa3-sinusoid", drive=drive, friction=False)
    q0 = p.q.copy()
    eta = np.array([d.efficiency for d in s.plant.drives]) if drive else 1.0
    for _ in range(500):
        p.step(p.gravity_torque() / eta, np.zeros(7, bool), 0.002)
    assert np.abs(p.q - q0).max() < 1e-3


def test_world_profiles_and_tare_window():
    s = load_scenario("lwa3-zero-stiffness")
    w = World(s.world, np.zeros(3), s.run.tare_s)
    assert np.all(w.force(0.2, np.zeros(3), np.zeros(3)) == 0)  # tare window
    assert w.force(1.5, np.zeros(3), np.zeros(3))[0] == pytest.approx(2.5)  # push, ramped in
    assert w.force(1.1, np.zeros(3), np.zeros(3))[0] == pytest.approx(1.25)  # half way up the ramp
    assert w.force(3.0, np.zeros(3), np.zeros(3))[0] == pytest.approx(0.0, abs=1e-9)  # +2.5 then -2.5
    assert w.force(5.5, np.zeros(3), np.zeros(3))[0] == pytest.approx(-2.5)
    assert w.force(7.0, np.zeros(3), np.zeros(3))[0] == pytest.approx(0.0, abs=1e-9)
    assert w.force(8.5, np.zeros(3), np.zeros(3))[0] == pytest.approx(2.5)
    assert w.force(9.5, np.zeros(3), np.zeros(3))[0] == pytest.approx(0.0, abs=1e-9)
    hand = load_scenario("lwa3-sinusoid").world.forces[0]
    assert hand.kind == "operator"
    wo = World(dataclasses.replace(s.world, forces=(hand,)), np.zeros(3), 0.5)
    # operator hand: a spring-damper to the hand's moving rest point, t = 10 s (9.5 s after start)
    (a1, a2), (f1, f2), t = hand.amplitude, hand.frequency, 9.5
    x_h = a1 * np.sin(2 * np.pi * f1 * t) + a2 * np.sin(2 * np.pi * f2 * t)
    v_h = 2 * np.pi * (a1 * f1 * np.cos(2 * np.pi * f1 * t) + a2 * f2 * np.cos(2 * np.pi * f2 * t))
    assert wo.force(10.0, np.array([0.01, 0, 0]), np.zeros(3))[0] == pytest.approx(
        hand.stiffness * (x_h - 0.01) + hand.damping * v_h, rel=1e-9)


def test_ft_sensor_reports_world_force_in_the_ee_frame_with_offset():
    s = load_scenario("lwa3-sinusoid")
    s = dataclasses.replace(s, world=dataclasses.replace(s.world, sensor=dataclasses.replace(s.world.sensor, noise_n=0.0)))
    arm = SimArm(s)
    arm.f_sample = np.array([1.0, 2.0, 3.0])  # what the sensor reads at the sample (sim_target.arm)
    arm._publish()
    R = arm.plant.ee_rotation()
    np.testing.assert_allclose(arm.wrench_io.force, R.T @ arm.f_sample + np.array(s.world.sensor.offset_n), atol=1e-12)


def test_external_force_moves_the_ideal_arm_as_J_T_f():
    p, _ = plant_of("planar-ideal", drive=False)
    f = np.array([5.0, 0.0, 0.0])
    J = p.ee_jacobian()
    M = pin.crba(p.model, p.data, p.q)
    M = np.triu(M) + np.triu(M, 1).T
    dq_expect = np.linalg.solve(M, J.T @ f) * 1e-4  # from rest, no gravity: one substep
    p.step(np.zeros(3), np.zeros(3, bool), 1e-4, f)
    np.testing.assert_allclose(p.dq, dq_expect, rtol=1e-6)


def test_lockstep_sim_is_bit_identical_with_friction_noise_and_forces():
    def run():
        arm = SimArm(load_scenario("planar-friction"))
        arm.power_on(0)
        for j in arm.joints:  # straight to operation enabled, as the master would
            j.store.set(0x6060, 0, 10)
            for cw in (0x06, 0x07, 0x0F):
                j._controlword(cw)
        out = []
        for k in range(1500):
            for j in arm.joints:
                j.store.set(0x2003, 0, int(100 * np.sin(0.01 * k)))
            arm.advance(arm.period_ns)
            out.append((arm.plant.q.copy(), arm.wrench_io.force))
        return out
    a, b = run(), run()
    assert all(np.array_equal(x[0], y[0]) and x[1] == y[1] for x, y in zip(a, b))


@pytest.mark.parametrize("scenario", ["planar-friction", "lwa3-sinusoid", "planar-ideal"])
def test_the_compiled_substeps_are_the_reference_loops(scenario):
    """ArmPlant.step's substeps in one compiled call (scenario.chain's dynamics) against the
    reference loop (Pinocchio's aba and frame Jacobian per substep from Python): drive train
    and LuGre friction (stick-slip included), a force at the end effector, a brake closed for
    a while, joint 1 driven into its hard stop (reached on the planar arm); 2 s of cycles
    agree to rounding all along."""
    s = load_scenario(scenario)

    def plant(compiled):
        d = None if s.plant.ideal else DriveTrain(DriveParams.from_config(s.plant.drives, s.plant.friction))
        return ArmPlant(s.robot.urdf_path, s.robot.home, gravity=s.robot.gravity, substep_s=s.plant.substep_s,
                        drive=d, compiled=compiled)
    fast, ref = plant(True), plant(False)
    assert fast.chain is not None and ref.chain is None and ref.chain_refused == "compiled=False"
    n, period = fast.nq, s.run.period_ns * 1e-9
    lim = np.array([d.rated_torque for d in s.plant.drives]) if s.plant.drives else np.full(n, 2.0)
    hit_stop = False
    for k in range(int(2.0 / period)):
        t = k * period
        tau = 0.6 * lim * np.sin(2 * np.pi * 0.8 * t + np.arange(n))
        tau[0] = lim[0] if t > 1.5 else tau[0]  # into joint 1's hard stop
        brake = np.zeros(n, dtype=bool)
        brake[-1] = 0.5 < t < 0.8
        f = np.array([5.0 * np.sin(3 * t), -4.0, 2.0]) if k % 3 else None
        for p in (fast, ref):
            p.step(tau, brake, period, f)
        scale = 1.0 + np.abs(ref.dq).max()
        assert np.abs(fast.q - ref.q).max() <= 1e-9 * scale, (k, fast.q - ref.q)
        assert np.abs(fast.dq - ref.dq).max() <= 1e-9 * scale, (k, fast.dq - ref.dq)
        np.testing.assert_allclose(fast.tau_measured, ref.tau_measured, rtol=1e-9, atol=1e-9)
        if ref.drive is not None:
            np.testing.assert_allclose(fast.drive.z, ref.drive.z, rtol=1e-9, atol=1e-12)
        hit_stop |= bool(ref.q[0] >= ref.upper[0] - 1e-12 or ref.q[0] <= ref.lower[0] + 1e-12)
    assert np.abs(ref.q - np.asarray(s.robot.home)).max() > 0.05  # the arm moved
    assert hit_stop or scenario != "planar-friction"  # the stop was reached there (the LWA3's is farther)
