"""The control law: nominal model, laws (5), (7), (10), NRIC (18), (24), and the paper's
optimality (Riccati (30), V (32), L2 gain (25)) checked numerically."""
from __future__ import annotations

import textwrap

import numpy as np
import pinocchio as pin
import pytest

from controller.nric import ImpedanceController, Measured, NricGains
from controller.impedance import (
    ImpedanceGains, NullspaceBasis, law_nonredundant, law_parameterization, law_projection,
)
from controller.nominal_model import NominalModel
from hil.config import load_scenario

ROBOTS = {"planar3": (2, "hil/config/robots/planar3.urdf"), "lwa3": (3, "hil/config/robots/lwa3.urdf")}


def model_of(robot, **kw):
    k, urdf = ROBOTS[robot]
    return NominalModel(urdf, k, **kw)


def M_of(model, q):  # independent of NominalModel.mass_matrix
    M = pin.crba(model.model, model.data, q)
    return np.triu(M) + np.triu(M, 1).T


# ------------------------------------------------------------------ optimality (paper III-B, C)

def riccati_pieces(model, q, dq, K_P, K_a, h=1e-6):
    n = model.nq
    M = M_of(model, q)
    Mdot = (M_of(model, q + h * dq) - M_of(model, q - h * dq)) / (2 * h)  # along the motion
    C = pin.computeCoriolisMatrix(model.model, model.data, q, dq).copy()
    Mi = np.linalg.inv(M)
    I, Z = np.eye(n), np.zeros((n, n))
    A = np.block([[Z, I], [-Mi @ C @ K_P, -Mi @ C - K_P]])  # (22)
    B = np.vstack([Z, Mi])  # (23)
    P = np.block([[K_P @ M @ K_P + K_P @ K_a, K_P @ M], [M @ K_P, M]])  # (29)
    Pdot = np.block([[K_P @ Mdot @ K_P, K_P @ Mdot], [Mdot @ K_P, Mdot]])
    Q = np.block([[K_P @ K_P @ K_a, Z], [Z, K_a]])  # (31)
    return A, B, P, Pdot, Q, M


@pytest.mark.parametrize("robot", ["planar3", "lwa3"])
def test_riccati_30_holds_at_random_states(robot):
    model = model_of(robot)
    rng = np.random.default_rng(1)
    n = model.nq
    for _ in range(50):
        q = rng.uniform(model.lower, model.upper)
        dq = rng.uniform(-2, 2, n)
        K_P = np.diag(rng.uniform(1, 60, n))
        K_a = np.diag(rng.uniform(0.5, 40, n))
        gamma = rng.uniform(0.1, 2.0)
        R = np.linalg.inv(K_a + np.eye(n) / gamma ** 2)  # (28)
        A, B, P, Pdot, Q, _ = riccati_pieces(model, q, dq, K_P, K_a)
        res = Pdot + A.T @ P + P @ A - P @ B @ (np.linalg.inv(R) - np.eye(n) / gamma ** 2) @ B.T @ P + Q
        scale = max(np.abs(A.T @ P).max(), np.abs(Q).max(), np.abs(P @ B @ K_a @ B.T @ P).max())
        assert np.abs(res).max() / scale <= 1e-6


@pytest.mark.parametrize("robot", ["planar3", "lwa3"])
def test_storage_function_32(robot):
    model = model_of(robot)
    rng = np.random.default_rng(2)
    n = model.nq
    for _ in range(20):
        q = rng.uniform(model.lower, model.upper)
        e, de = rng.normal(size=n), rng.normal(size=n)
        K_P, K_a = np.diag(rng.uniform(1, 60, n)), np.diag(rng.uniform(0.5, 40, n))
        _, _, P, _, _, M = riccati_pieces(model, q, np.zeros(n), K_P, K_a)
        x = np.concatenate([e, de])
        s = de + K_P @ e
        assert 0.5 * x @ P @ x == pytest.approx(0.5 * s @ M @ s + 0.5 * e @ K_P @ K_a @ e, rel=1e-10)


@pytest.mark.parametrize("robot,dist", [("planar3", "sines"), ("planar3", "steps"), ("lwa3", "sines"),
                                        ("lwa3", "noise")])
def test_l2_gain_25_in_closed_loop(robot, dist):
    """int(x'Qx + tau_a'R tau_a) <= gamma^2 int(w'w) + 2 V(0) on the difference system (19)
    M_R ds/dt + C_R s = tau_a + w, simulated in continuous time (RK4) along a
    moving nominal trajectory q_N(t)."""
    model = model_of(robot)
    n = model.nq
    rng = np.random.default_rng(3)
    K_P, K_a, gamma = np.full(n, 20.0), np.full(n, 5.0), 0.5
    q0 = np.array(load_scenario("planar-ideal" if robot == "planar3" else "lwa3-sinusoid").robot.home)
    w_amp = rng.uniform(0.5, 2.0, n)
    # RK4 needs |lambda| dt < 2.8: the LWA3 wrist (M_77 ~ 5e-4 kg m^2) with gain 9 N m s/rad
    dt, T = (2e-4, 2.0) if robot == "planar3" else (4e-5, 1.0)
    noise = rng.normal(size=(int(T / dt) + 2, n))

    def q_nom(t):  # nominal trajectory and its velocity
        return q0 + 0.3 * np.sin(1.3 * t + np.arange(n)), 0.39 * np.cos(1.3 * t + np.arange(n))

    def w_of(t):
        if dist == "sines":
            return w_amp * np.sin(2 * np.pi * 0.8 * t) + 0.5 * w_amp * np.sin(2 * np.pi * 3.1 * t)
        if dist == "steps":
            return w_amp * np.sign(np.sin(2 * np.pi * 0.5 * t))
        return 2 * noise[int(t / dt)]

    def f(t, x):
        e, de = x[:n], x[n:]
        qn, dqn = q_nom(t)
        qr, dqr = qn + e, dqn + de
        M = M_of(model, qr)
        C = pin.computeCoriolisMatrix(model.model, model.data, qr, dqr)
        s = de + K_P * e
        tau_a = -(K_a + 1 / gamma ** 2) * s
        ds = np.linalg.solve(M, tau_a + w_of(t) - C @ s)
        return np.concatenate([de, ds - K_P * de]), tau_a

    x = np.concatenate([rng.normal(scale=0.05, size=n), rng.normal(scale=0.1, size=n)])
    _, _, P, _, _, _ = riccati_pieces(model, q_nom(0)[0] + x[:n], np.zeros(n), np.diag(K_P), np.diag(K_a))
    V0 = 0.5 * x @ P @ x
    lhs = rhs = 0.0
    Q = np.concatenate([K_P ** 2 * K_a, K_a])
    R = 1 / (K_a + 1 / gamma ** 2)
    t = 0.0
    while t < T - 1e-12:
        k1, tau_a = f(t, x)
        w = w_of(t)
        lhs += dt * (x @ (Q * x) + tau_a @ (R * tau_a))
        rhs += dt * gamma ** 2 * (w @ w)
        k2, _ = f(t + dt / 2, x + dt / 2 * k1)
        k3, _ = f(t + dt / 2, x + dt / 2 * k2)
        k4, _ = f(t + dt, x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += dt
    assert lhs <= rhs + 2 * V0
    assert lhs > 0.05 * (rhs + 2 * V0)  # not trivially satisfied


# ------------------------------------------------------------------ hand-derived 2-DOF arm

L1, L2, LC1, LC2, M1, M2, I1, I2 = 0.4, 0.3, 0.2, 0.15, 2.0, 1.5, 0.03, 0.02


@pytest.fixture(scope="module")
def two_link(tmp_path_factory):
    urdf = tmp_path_factory.mktemp("urdf") / "two_link.urdf"
    urdf.write_text(textwrap.dedent(f"""\
        <robot name="two_link"><link name="base"/>
          <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
            <limit lower="-3" upper="3" effort="100" velocity="5"/></joint>
          <link name="l1"><inertial><origin xyz="{LC1} 0 0"/><mass value="{M1}"/>
            <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="{I1}"/></inertial></link>
          <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><origin xyz="{L1} 0 0"/>
            <axis xyz="0 0 1"/><limit lower="-3" upper="3" effort="100" velocity="5"/></joint>
          <link name="l2"><inertial><origin xyz="{LC2} 0 0"/><mass value="{M2}"/>
            <inertia ixx="0.001" ixy="0" ixz="0" iyy="0.001" iyz="0" izz="{I2}"/></inertial></link>
          <joint name="ee_joint" type="fixed"><parent link="l2"/><child link="ee"/><origin xyz="{L2} 0 0"/></joint>
          <link name="ee"/></robot>"""))
    return NominalModel(urdf, 2, gravity=False)


def hand_terms(q, dq):
    c2, s2 = np.cos(q[1]), np.sin(q[1])
    s1, c1, s12, c12 = np.sin(q[0]), np.cos(q[0]), np.sin(q[0] + q[1]), np.cos(q[0] + q[1])
    M11 = M1 * LC1 ** 2 + I1 + M2 * (L1 ** 2 + LC2 ** 2 + 2 * L1 * LC2 * c2) + I2
    M12 = M2 * (LC2 ** 2 + L1 * LC2 * c2) + I2
    M22 = M2 * LC2 ** 2 + I2
    M = np.array([[M11, M12], [M12, M22]])
    hh = -M2 * L1 * LC2 * s2
    Cdq = np.array([hh * dq[1] * (2 * dq[0] + dq[1]), -hh * dq[0] ** 2])
    J = np.array([[-L1 * s1 - L2 * s12, -L2 * s12], [L1 * c1 + L2 * c12, L2 * c12]])
    w12 = dq[0] + dq[1]
    Jdot_dq = np.array([-L1 * c1 * dq[0] ** 2 - L2 * c12 * w12 ** 2, -L1 * s1 * dq[0] ** 2 - L2 * s12 * w12 ** 2])
    p = np.array([L1 * c1 + L2 * c12, L1 * s1 + L2 * s12])
    return M, Cdq, J, Jdot_dq, p


def test_model_matches_hand_derived_two_link(two_link):
    rng = np.random.default_rng(4)
    for _ in range(10):
        q, dq = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        dyn = two_link.compute(q, dq)
        M, Cdq, J, Jdot_dq, p = hand_terms(q, dq)
        np.testing.assert_allclose(dyn.M, M, atol=1e-12)
        np.testing.assert_allclose(dyn.C @ dq, Cdq, atol=1e-12)
        np.testing.assert_allclose(dyn.J, J, atol=1e-12)
        np.testing.assert_allclose(dyn.Jdot_dq, Jdot_dq, atol=1e-12)
        np.testing.assert_allclose(dyn.p[:2], p, atol=1e-12)


def test_law_5_matches_hand_derived_torques(two_link):
    """Non-redundant (5): tau = J^T(-(D pdot + K e)) + C dq - M J^-1 Jdot dq (g = 0), and its
    passive variant tau = J^T(-(D pdot + K e))."""
    rng = np.random.default_rng(5)
    gains = ImpedanceGains(K=np.array([50.0, 1000.0]), D=np.array([30.0, 300.0]), D_n=0.0)
    for _ in range(10):
        q, dq = rng.uniform(-2, 2, 2), rng.uniform(-2, 2, 2)
        q[1] = np.sign(q[1]) * max(abs(q[1]), 0.3)  # away from the elbow singularity
        M, Cdq, J, Jdot_dq, p = hand_terms(q, dq)
        p_d = p + np.array([0.01, -0.02])
        f = -(gains.D * (J @ dq) + gains.K * (p - p_d))
        tau = law_nonredundant(two_link.compute(q, dq), np.append(p_d, 0), gains)
        np.testing.assert_allclose(tau, J.T @ f + Cdq - M @ np.linalg.solve(J, Jdot_dq), atol=1e-9)
        passive = ImpedanceGains(gains.K, gains.D, 0.0, passive=True)
        np.testing.assert_allclose(law_nonredundant(two_link.compute(q, dq), np.append(p_d, 0), passive),
                                   J.T @ f, atol=1e-9)


def test_projection_and_parameterization_reduce_to_5_when_square(two_link):
    rng = np.random.default_rng(6)
    gains = ImpedanceGains(K=np.array([50.0, 1000.0]), D=np.array([30.0, 300.0]), D_n=3.0)
    q, dq = np.array([0.3, 1.1]), rng.uniform(-1, 1, 2)
    dyn = two_link.compute(q, dq)
    p_d = dyn.p + 0.01
    np.testing.assert_allclose(law_projection(dyn, p_d, gains), law_nonredundant(dyn, p_d, gains), atol=1e-9)


def test_projection_posture_stiffness_acts_only_in_the_null_space():
    """K_n (q - q_rest) in xi_c of (7): the task-space accelerations are those without it
    (Jbar^T (I - J^T Jbar^T) = 0), while the joint accelerations differ."""
    model = model_of("lwa3")
    rng = np.random.default_rng(11)
    for _ in range(10):
        q = rng.uniform(model.lower, model.upper) * 0.8
        dq = rng.uniform(-0.5, 0.5, model.nq)
        dyn = model.compute(q, dq)
        p_d = dyn.p + rng.uniform(-0.02, 0.02, 3)
        base = ImpedanceGains(K=np.array([50.0, 1000.0, 1000.0]), D=np.array([30.0, 300.0, 300.0]), D_n=2.0)
        posture = ImpedanceGains(base.K, base.D, base.D_n, K_n=40.0)
        q_rest = q + rng.uniform(-0.3, 0.3, model.nq)
        t0 = law_projection(dyn, p_d, base)
        t1 = law_projection(dyn, p_d, posture, q_rest)
        a0, a1 = (np.linalg.solve(dyn.M, t - dyn.C @ dq - dyn.g) for t in (t0, t1))
        np.testing.assert_allclose(dyn.J @ a1, dyn.J @ a0, atol=1e-8)
        assert np.linalg.norm(a1 - a0) > 1e-2
    with pytest.raises(ValueError, match="needs law projection"):
        ImpedanceController(model_of("planar3"), "parameterization",
                            ImpedanceGains(np.ones(2), np.ones(2), 1.0, K_n=1.0), None)


def test_parameterization_picks_a_well_posed_partition():
    """The default basis partition of the LWA3 (J_a = the spherical shoulder) is singular:
    the controller picks the best-conditioned one at the start pose and runs law (10)."""
    model = model_of("lwa3")
    q0 = np.array([0.0, 0.5, 0.0, 1.3, 0.0, 0.8, 0.0])
    assert np.linalg.svd(model.jacobian(q0)[:, :3], compute_uv=False)[-1] < 1e-9
    ctl = ImpedanceController(model, "parameterization",
                              ImpedanceGains(np.array([50.0, 1000.0, 1000.0]), np.array([30.0, 300.0, 300.0]), 2.0), None)
    cmd, _ = ctl.compute(Measured(q0, np.full(7, 0.01), np.zeros(3)), 0.003)
    assert np.all(np.isfinite(cmd.tau))
    assert np.linalg.svd(model.jacobian(q0)[:, ctl.basis.a], compute_uv=False)[-1] > 0.1
    planar = ImpedanceController(model_of("planar3"), "parameterization",
                                 ImpedanceGains(np.ones(2), np.ones(2), 1.0), None)
    planar.compute(Measured(np.array([0.4, 1.2, 0.9]), np.zeros(3), np.zeros(3)), 0.001)
    assert planar.basis.a == slice(0, 2)  # the default is the best there


@pytest.mark.parametrize("robot,free", [("planar3", None), ("planar3", (0,)), ("lwa3", (2, 4, 5, 6)), ("lwa3", (1, 2, 4, 6))])
def test_nullspace_basis_and_parameterization_terms(robot, free):
    """Law (10) in closed loop: the task accelerations are the desired ones, and the
    null-space velocity ndot = Z M dq is suppressed at the rate k_nv, with d(ZM)/dt taken
    here by a central difference of Z M (independent of the law's analytic dZ/dt). On the
    LWA3 block a must not be the spherical shoulder (joints 1-3 move the end effector in
    two directions only), hence the partitions."""
    model = model_of(robot)
    n, k = model.nq, model.task_dim
    basis = NullspaceBasis(n, k, free)
    rng = np.random.default_rng(3)
    q = np.array([0.4, 1.2, 0.9]) if robot == "planar3" else np.array([0.1, 0.5, 0.2, 1.3, -0.1, 0.8, 0.3])
    dq = rng.uniform(-0.5, 0.5, n)
    dyn = model.compute(q, dq)
    Z = basis(dyn.J)
    np.testing.assert_allclose(dyn.J @ Z.T, 0, atol=1e-12)
    K = np.array([50.0, 1000.0, 1000.0])[:k]
    gains = ImpedanceGains(K=K, D=np.array([30.0, 300.0, 300.0])[:k], D_n=5.0)
    tau = law_parameterization(dyn, dyn.p, gains, basis)
    # closed loop: the extended-space accelerations are the desired ones (no external force)
    ddq = np.linalg.solve(dyn.M, tau - dyn.C @ dq - dyn.g)
    pddot = dyn.J @ ddq + dyn.Jdot_dq
    np.testing.assert_allclose(dyn.Lambda @ pddot, -(gains.D * dyn.pdot), atol=1e-6)  # e_p = 0
    ZM = Z @ dyn.M
    h = 1e-6
    ZM_of = lambda qq: basis(model.jacobian(qq)) @ M_of(model, qq)  # noqa: E731
    dZM = (ZM_of(q + h * dq) - ZM_of(q - h * dq)) / (2 * h)
    nddot = ZM @ ddq + dZM @ dq
    L_nn = np.linalg.inv(ZM @ Z.T)
    np.testing.assert_allclose(L_nn @ nddot, -L_nn @ (gains.D_n * (ZM @ dq)), atol=1e-6)


# ------------------------------------------------------------------ closed loop, perfect model

def identify(f, p, v, a, Lambda_a):
    """Per axis least squares of f_i - (Lambda a)_i = d v_i + k e_i; returns (k, d)."""
    out = []
    for i in range(f.shape[1]):
        X = np.column_stack([p[:, i], v[:, i], np.ones(len(p))])
        coef, *_ = np.linalg.lstsq(X, f[:, i] - Lambda_a[:, i], rcond=None)
        out.append((coef[0], coef[1]))
    return out


@pytest.mark.parametrize("scenario,law,nric", [
    ("planar-ideal", "parameterization", False), ("planar-ideal", "parameterization", True),
    ("planar-ideal", "projection", False),
    ("lwa3-sinusoid", "projection", False), ("lwa3-sinusoid", "projection", True),
])
def test_closed_loop_realizes_impedance_5(scenario, law, nric):
    """Perfect model, ideal torque sources, no delay: identified K within 1% per axis."""
    s = load_scenario(scenario)
    k = s.robot.task_dim
    # the geared arm's reflected rotor inertia N^2 J_m, known to both (perfect model)
    arm = [d.gear_ratio ** 2 * d.rotor_inertia for d in s.plant.drives] if s.plant.drives else None
    model = NominalModel(s.robot.urdf_path, k, gravity=s.robot.gravity, armature=arm)
    plant = NominalModel(s.robot.urdf_path, k, gravity=s.robot.gravity, armature=arm)
    gains = ImpedanceGains(K=np.array(s.controller.impedance.stiffness), D=np.array(s.controller.impedance.damping),
                           D_n=s.controller.impedance.nullspace_damping)
    ng = NricGains(0.5, np.full(model.nq, 5.0), np.full(model.nq, 20.0)) if nric else None
    ctl = ImpedanceController(model, law, gains, ng, delay_matched=False, max_substep_s=2e-4)
    q, dq = np.array(s.robot.home), np.zeros(model.nq)
    dt, T = 2e-4, 3.0
    amp = np.array([4.0, 20.0, 20.0])[:k]
    rows = []
    for step in range(int(T / dt)):
        t = step * dt
        f = amp * (np.sin(2 * np.pi * 0.7 * t + np.arange(k)) + 0.5 * np.sin(2 * np.pi * 2.3 * t))
        f3 = np.zeros(3)
        f3[:k] = f
        cmd, it = ctl.compute(Measured(q, dq, f3), dt)
        dyn = plant.compute(q, dq)
        ddq = np.linalg.solve(dyn.M, cmd.tau + dyn.J.T @ f - dyn.C @ dq - dyn.g)
        a = dyn.J @ ddq + dyn.Jdot_dq
        rows.append((f, dyn.p[:k] - it.pose.position_desired[:k], dyn.pdot, dyn.Lambda @ a))
        dq = dq + dt * ddq
        q = q + dt * dq
    F, E, V, LA = (np.array(x) for x in zip(*rows))
    for i, (kk, dd) in enumerate(identify(F[500:], E[500:], V[500:], None, LA[500:])):
        assert kk == pytest.approx(gains.K[i], rel=0.01), (i, kk, dd)
        assert dd == pytest.approx(gains.D[i], rel=0.02), (i, kk, dd)


# ------------------------------------------------------------------ NRIC mechanics

def _planar_ctl(**kw):
    s = load_scenario("planar-friction")
    # with the rotor inertia of the 100:1 drives (0.03 kg m^2): without it the nominal plant
    # of this light arm is unstable under a 1 kHz zero-order hold with D_y = 300 N s/m
    model = NominalModel(s.robot.urdf_path, 2, gravity=False, armature=[0.03] * 3)
    return ImpedanceController.from_config(s.controller, model, **kw), s


def test_nric_off_uses_the_real_state():
    ctl, s = _planar_ctl(nric=False)
    q = np.array(s.robot.home)
    cmd, it = ctl.compute(Measured(q, np.zeros(3), np.zeros(3)), 1e-3)
    cmd2, _ = ctl.compute(Measured(q + 0.01, np.zeros(3), np.zeros(3)), 1e-3)
    assert np.all(cmd.tau_a == 0) and np.abs(cmd2.tau).max() > 0.1
    np.testing.assert_allclose(cmd2.tau, cmd2.tau_c)


def test_aux_input_24():
    ctl, s = _planar_ctl()
    q = np.array(s.robot.home)
    ctl.compute(Measured(q, np.zeros(3), np.zeros(3)), 1e-3)
    e = np.array([0.01, -0.02, 0.005])
    de = np.array([0.1, 0.0, -0.1])
    ctl.q_n, ctl.dq_n = q.copy(), np.zeros(3)
    ctl._last = None  # do not advance the nominal plant in this cycle
    cmd, it = ctl.compute(Measured(q + e, de, np.zeros(3)), 1e-3)
    g = np.array(s.controller.nric.k_aux) + 1 / s.controller.nric.gamma ** 2
    np.testing.assert_allclose(cmd.tau_a, -g * (de + np.array(s.controller.nric.k_p) * e))
    np.testing.assert_allclose(cmd.tau, cmd.tau_c + cmd.tau_a)
    np.testing.assert_allclose(it.e_rn, e)


def test_nominal_plant_realizes_5_with_J_of_q_n():
    """The nominal plant alone, driven by J(q_N)^T f, follows the impedance (5) in its own
    task space (this is why tau_ext uses J(q_N))."""
    ctl, s = _planar_ctl()
    ctl.max_substep_s = 1e-4
    q = np.array(s.robot.home)
    f = np.array([3.0, 0.0, 0.0])
    ctl.compute(Measured(q, np.zeros(3), f), 1e-3)
    for _ in range(4000):  # the nominal plant's motion does not depend on q_R (no resync here)
        cmd, it = ctl.compute(Measured(ctl.q_n.copy(), ctl.dq_n.copy(), f), 1e-3)
    assert ctl.resyncs == 0
    # static equilibrium of (5): K e = f
    np.testing.assert_allclose((it.pose_nominal.position - it.pose_nominal.position_desired)[:2] * np.array([50.0, 1000.0]), f[:2], rtol=0.02, atol=0.02)


def test_delay_matched_integrates_with_the_previous_torque():
    ctl, s = _planar_ctl()
    q = np.array(s.robot.home)
    m = Measured(q, np.zeros(3), np.zeros(3))
    ctl.compute(m, 1e-3)
    ctl._u_hist = [np.zeros(3), np.array([5.0, 0.0, 0.0])]  # c_{k-1} = 0, c_k = 5 N m on joint 1
    ctl.compute(m, 1e-3)
    assert np.allclose(ctl.dq_n, 0)  # delay-matched: [k, k+1] used c_{k-1} = 0
    ctl2, _ = _planar_ctl()
    ctl2.delay_matched = False
    ctl2.compute(m, 1e-3)
    ctl2._u_hist = [np.zeros(3), np.array([5.0, 0.0, 0.0])]
    ctl2.compute(m, 1e-3)
    assert ctl2.dq_n[0] > 0


def test_anti_windup_feeds_the_nominal_plant_what_was_sent():
    ctl, s = _planar_ctl()
    ctl.delay_matched = False
    q = np.array(s.robot.home)
    m = Measured(q, np.zeros(3), np.array([0.0, 30.0, 0.0]))  # a large push
    cmd, _ = ctl.compute(m, 1e-3)
    ctl.commit(np.zeros(3) + cmd.tau_a)  # the drives delivered no impedance torque
    np.testing.assert_allclose(ctl._u_hist[-1], 0, atol=1e-12)
    ctl.commit(cmd.tau)  # unsaturated: the nominal plant gets tau_c
    np.testing.assert_allclose(ctl._u_hist[-1], cmd.tau_c)


def test_resync_when_the_nominal_plant_runs_away():
    ctl, s = _planar_ctl()
    q = np.array(s.robot.home)
    ctl.compute(Measured(q, np.zeros(3), np.zeros(3)), 1e-3)
    ctl.q_n = q + 1.0
    ctl.compute(Measured(q, np.zeros(3), np.zeros(3)), 1e-3)
    assert ctl.resyncs == 1 and np.allclose(ctl.q_n, q, atol=1e-3)


def test_compute_is_deterministic_and_clock_free():
    import time as _t
    outs = []
    for _ in range(2):
        ctl, s = _planar_ctl()
        q = np.array(s.robot.home)
        for k in range(20):
            cmd, _ = ctl.compute(Measured(q + 1e-3 * k, np.full(3, 0.01), np.array([1.0, 2.0, 0.0])), 1e-3)
            _t.sleep(0.001 * (k % 2))
        outs.append(cmd.tau)
    np.testing.assert_array_equal(outs[0], outs[1])
