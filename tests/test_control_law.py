"""The control law: nominal model, laws (5), (7), (10), NRIC (18), (24), and the L2 gain
(25) and passivity (38)-(39) of the controller's own code in a closed loop (with mutants
that must fail them; the balances: tests/nric_balance.py)."""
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
from scenario import load_scenario
from nric_balance import Trajectory, l2_gain_25, passivity_39

ROBOTS = {"planar3": (2, "scenario/robots/planar3.urdf"), "lwa3": (3, "scenario/robots/lwa3.urdf")}


def model_of(robot, **kw):
    k, urdf = ROBOTS[robot]
    return NominalModel(urdf, k, **kw)


def M_of(model, q):  # independent of NominalModel.mass_matrix
    M = pin.crba(model.model, model.data, q)
    return np.triu(M) + np.triu(M, 1).T


# ------------------------------------------------------------------ L2 gain (25), passivity (39) of the controller's own code

def _closed_loop(scenario: str = "planar-friction", T: float = 3.0, seed: int = 0, overrides=(), gains=None,
                 mutant=None, compiled: bool = True):
    """The shipped controller (ImpedanceController as the daemon builds it, the scenario's
    own nominal model: armature 0) closing the loop at its rate around a different "real"
    arm: links 10% heavier, the drives' rotor inertia (0.03 kg m^2 at the joint), Coulomb
    1.5 N m (smoothed) + viscous 0.5 N m s/rad, one period of bus delay (the command of k
    acts over [k+1, k+2]), a sinusoidal external force sensed perfectly. Integrated at 10
    substeps per period. ``overrides``: ``--set`` strings on the scenario; ``gains``: a
    function of the controller's ImpedanceGains to the ones it runs with (a mutant);
    ``mutant``: a function that changes the built controller in place (another of the
    mutants below); ``compiled``: the nominal model's path (False: Pinocchio's passes and
    the controller's Python reference, for a mutant of a Python function). Returns (the Trajectory: the real state = the sim's truth, the nominal state and the
    torques as the controller computed them, the force it was given; the controller; the
    real arm's model)."""
    s = load_scenario(scenario, overrides)
    k = 2 if s.robot.model == "planar3" else 3
    nom = NominalModel(s.robot.urdf_path, k, gravity=s.robot.gravity, mass_scale=s.controller.nominal.mass_scale,
                       armature=s.controller.nominal.armature, compiled=compiled)
    real = NominalModel(s.robot.urdf_path, k, gravity=s.robot.gravity, mass_scale=1.1, armature=[0.03] * nom.nq)
    ctl = ImpedanceController.from_config(s.controller, nom)
    if gains is not None:
        ctl.gains = gains(ctl.gains)
    if mutant is not None:
        mutant(ctl)
    n, dt, sub = nom.nq, 1.0 / s.run.rate_hz, 10
    q, dq = np.array(s.robot.home, float), np.zeros(n)
    ph = np.random.default_rng(seed).uniform(0, 2 * np.pi, 2)
    applied = np.zeros(n)
    rows = []
    for i in range(int(T / dt)):
        t = i * dt
        f = np.array([3 * np.sin(2 * np.pi * 0.7 * t + ph[0]), 12 * np.sin(2 * np.pi * 0.95 * t + ph[1]), 0.0])
        cmd, it = ctl.compute(Measured(q.copy(), dq.copy(), f), dt)
        ctl.commit(cmd.tau)
        row = (q.copy(), dq.copy(), it.nominal.q.copy(), it.nominal.dq.copy(), cmd.tau.copy(), cmd.tau_a.copy(),
               f.copy(), it.resyncs)
        J = real.jacobian(q)
        fr_sum = np.zeros(n)
        for _ in range(sub):
            fr = -1.5 * np.tanh(dq / 0.01) - 0.5 * dq
            fr_sum += fr / sub
            dq = dq + dt / sub * real.forward_dynamics(q, dq, applied + J.T @ f[:k] + fr)
            q = q + dt / sub * dq
        rows.append(row + (applied + fr_sum, f.copy()))  # the truth of [k, k+1]: tau_joint, f_ext
        applied = cmd.tau
    return Trajectory.from_rows(dt, rows), ctl, real


L2_MISMATCH_MAX = 0.05
"""Largest int |w_20 - w_19|^2 / int |w_20|^2 (nric_balance.l2_gain_25's ``mismatch``) of a
loop that is the system (18)-(20): a correct loop reads 3e-4 here (ideal torque sources,
the truth's friction averaged over each interval: what is left is the rigid body's M_R, C_R
held over the period) and ~1e-2 on the sim target's log (its current loop lags the command
by ~0.1 ms and the truth gives the friction at the SYNCs only); the mutants below read 0.5
and more. 0.05 is 5x the largest correct and 10x under the smallest mutant."""


def _l2_gain_terms(tr, ctl, real, scenario: str = "planar-friction") -> dict:
    """(25) with the scenario's configured gains (not the controller's: a controller that
    runs with other gains is what must fail), w from (20) with the truth of the loop's real
    arm and the scenario's nominal model (nric_balance.l2_gain_25)."""
    n = load_scenario(scenario).controller.nric
    return l2_gain_25(tr, np.array(n.k_p), np.array(n.k_aux), n.gamma, real, ctl.model)


def _l2_holds(b: dict) -> bool:
    """The loop is the system (18)-(20) (w from (20) explains the difference dynamics) and
    the bound (25) holds with that w."""
    return b["mismatch"] <= L2_MISMATCH_MAX and b["lhs"] <= b["rhs"]


def test_l2_gain_25_of_the_controllers_own_tau_a():
    """(25) with x(0) = 0 on a closed loop of the shipped controller, w from (20) with the
    loop's truth (the real arm's torque and friction over each interval, its true M_R, C_R)
    against the controller's nominal model, never from the trajectory's differences: the
    loop is the system (18)-(20) (mismatch under L2_MISMATCH_MAX), the bound holds and is not
    loose (lhs over 0.3 rhs: Young's inequality in (33) costs at most a factor 2 for the
    worst w; this loop reads 0.54, so a bound that held only because lhs vanished would
    show), and the nominal plant never resynced."""
    tr, ctl, real = _closed_loop()
    assert tr.x0() == 0  # x(0) = 0
    b = _l2_gain_terms(tr, ctl, real)
    assert ctl.resyncs == 0
    assert b["mismatch"] <= L2_MISMATCH_MAX, b
    assert 0.3 * b["rhs"] < b["lhs"] <= b["rhs"], b


def _arm_gets_more_tau_c(ctl):
    """The command carries 1.5 tau_c while the nominal plant integrates tau_c: the arm and
    (18) no longer receive the same impedance torque (e.g. a scale applied after the
    anti-windup's bookkeeping)."""
    from controller.api import Command

    class Mutant(type(ctl)):
        def compute(self, meas, period_s):
            cmd, it = super().compute(meas, period_s)
            self._last = Command(1.5 * cmd.tau_c + cmd.tau_a, cmd.tau_c, cmd.tau_a)
            return self._last, it

        def commit(self, tau_sent):
            super().commit(tau_sent - 0.5 * self._last.tau_c)
    ctl.__class__ = Mutant


def _nominal_without_tau_ext(ctl):
    """The nominal plant (18) integrated without tau_ext = J(q_N)^T f."""
    class Mutant(type(ctl)):
        def _advance_nominal(self, u, force, period_s):
            super()._advance_nominal(u, 0.0 * force, period_s)
    ctl.__class__ = Mutant


def _nominal_half_step(ctl):
    """The nominal plant integrated over half the period (a unit slip in the step)."""
    class Mutant(type(ctl)):
        def _advance_nominal(self, u, force, period_s):
            super()._advance_nominal(u, force, 0.5 * period_s)
    ctl.__class__ = Mutant


def _gains(ka: float = 1.0, gamma: float = 1.0, kp: float = 1.0):
    """The controller runs with K_a x ka, gamma x gamma, K_P x kp (the test keeps the
    configured ones)."""
    def mutate(ctl):
        ctl.nric = NricGains(ctl.nric.gamma * gamma, ctl.nric.K_a * ka, ctl.nric.K_P * kp)
    return mutate


L2_MUTANTS = {
    # mutant: (what it changes, what catches it: "mismatch" = the loop is not (18)-(20),
    # "bound" = (25) is broken, "both")
    "arm gets 1.5 tau_c": (_arm_gets_more_tau_c, "both"),
    "nominal plant without tau_ext": (_nominal_without_tau_ext, "both"),
    "nominal plant over half the period": (_nominal_half_step, "mismatch"),
    "K_a = 0": (_gains(ka=0.0), "bound"),
    "K_a x0.3, gamma x3": (_gains(ka=0.3, gamma=3.0), "bound"),
    "K_P x0.3": (_gains(kp=0.3), "bound"),
    "K_a x3": (_gains(ka=3.0), "resync"),
}


@pytest.mark.parametrize("mutant", list(L2_MUTANTS))
def test_l2_gain_25_fails_for_a_wrong_controller(mutant):
    """The check above can fail, and not only for a wrong tau_a (what the residual of (19)
    alone could see: with w = M_R ds/dt + C_R s - tau_a, (25) holds for any trajectory once
    tau_a = -(K_a + I/gamma^2) s). With w from (20) each mutant is caught where the test
    says: an arm that receives another tau_c than the nominal plant, a nominal plant not
    integrated as (18), and gains other than the configured ones (K_a x3 beyond the
    one-cycle-delay limit: the loop runs away, resyncs)."""
    mutate, caught_by = L2_MUTANTS[mutant]
    tr, ctl, real = _closed_loop(mutant=mutate)
    if caught_by == "resync":
        assert ctl.resyncs > 0, mutant
        return
    assert ctl.resyncs == 0, mutant  # caught by the checks, not by the loop running away
    b = _l2_gain_terms(tr, ctl, real)
    assert not _l2_holds(b), (mutant, b)
    by_mismatch, by_bound = b["mismatch"] > L2_MISMATCH_MAX, b["lhs"] > b["rhs"]
    assert {"mismatch": by_mismatch, "bound": by_bound, "both": by_mismatch and by_bound}[caught_by], (mutant, b)
    # the residual of (19) alone misses every mutant that leaves tau_a = -(K_a + I/gamma^2) s
    if caught_by != "bound":
        assert b["lhs"] <= b["rhs_19"], (mutant, b)


PASSIVE = ("controller.passive=true",)
"""The passive impedance law of paper II-D: Coriolis terms not cancelled."""


def _passivity_terms(tr, ctl, real) -> dict:
    """(39) with the controller's own K_P, nominal model, K and p_D (nric_balance.passivity_39)."""
    return passivity_39(tr, ctl.nric.K_P, real, ctl.model, ctl.gains.K, ctl.p_desired)


def test_passivity_39_of_the_controllers_own_code():
    """(38)-(39) on a closed loop of the shipped controller with the passive law (10), x(0) = 0.

    Derivation (continuous time). The difference system (19), tau_a + w = M_R ds/dt + C_R s,
    with Pinocchio's C (M_R-dot = C_R + C_R^T, so s^T (M_R-dot/2 - C_R) s = 0):
        d/dt (1/2 s^T M_R s) = s^T M_R ds/dt + 1/2 s^T M_R-dot s = s^T w + s^T tau_a,
    and s^T tau_a = -s^T (K_a + I/gamma^2) s <= 0 by (24). The nominal plant (18), M_N ddq_N
    + C_N dq_N + g_N = tau_ext + tau_c, with tau_c the passive law (10) (controller/
    impedance.py, passive=True): f_c = -(D pdot + K e) + Jbar^T g, eta_c = Lambda_nn (Z g -
    k_nv ndot), ndot = Z M dq. Since [J; Z M] has the inverse [Jbar, Z^T Lambda_nn] (J Z^T =
    0), J^T Jbar^T + M Z^T Lambda_nn Z = I, and the law is
        tau_c = g - J^T (D pdot + K e) - k_nv M Z^T Lambda_nn ndot
    (all at q_N). With S_DN = 1/2 dq_N^T M_N dq_N + 1/2 e^T K e (e = p(q_N) - p_D, task rows:
    kinetic energy of (18) and the impedance spring; law (10) has no null-space position
    term, so nothing else), skew-symmetry again removes dq^T C dq - 1/2 dq^T M-dot dq and
    the spring's power pdot^T K e cancels:
        dS_DN/dt = tau_ext^T dq_N - pdot^T D pdot - k_nv ndot^T Lambda_nn ndot <= tau_ext^T dq_N,
    i.e. the passive impedance controller of II-D is passive with this S_DN. Summed:
        dS_o/dt = w^T s + tau_ext^T dq_N - s^T (K_a + I/gamma^2) s - pdot^T D pdot
                  - k_nv ndot^T Lambda_nn ndot <= w^T s + tau_ext^T dq_N,           (39)
    integrated: S_o(t) - S_o(0) <= int_0^t (w^T s + tau_ext^T dq_N) dt. (The law that
    cancels the Coriolis terms adds the power dq^T (C dq - (Gamma terms)) to dS_DN/dt, cubic
    in the velocity: at this run's speeds it moves S_DN by ~0.1%, far inside the margin,
    so it is not one of the mutants below.)

    What the implementation adds and the check covers: tau_a acts one period late (bus
    delay), the nominal plant is integrated by the controller's own semi-implicit Euler with
    the impedance torque of the cycle before (delay matching) and the zero-order-held force,
    and the real arm differs from the nominal (mass, rotor inertia, friction, J(q_R)^T f
    against J(q_N)^T f), all of it in w as (19) defines it. The tolerance of the discrete
    form is PASSIVITY_REL_TOL = 2e-3 of the gross supply (sum of |w^T s dt| and |tau_ext^T
    dq_N dt|): the test measures the chain-rule residuals of both halves (nric_balance.
    passivity_39: the midpoint rule on the real arm's s, ~1e-7 of the gross supply; the
    nominal plant's semi-implicit Euler step, kinetic energy against work, ~3e-4) and
    asserts they are under half of it, and the mutants below break (39) by more than 100
    times it."""
    tr, ctl, real = _closed_loop(overrides=PASSIVE)
    assert ctl.gains.passive
    assert tr.x0() == 0 and ctl.resyncs == 0
    b = _passivity_terms(tr, ctl, real)
    assert b["s0"] == 0, b  # x(0) = 0 and the nominal plant at rest at p_D
    assert b["res_rn"] + b["res_dn"] < 0.5 * b["tol"], b
    assert b["gap"] <= b["tol"], b  # (39) at every t
    assert b["lhs"] <= b["rhs"], b
    # the storage moved: not a balance of zeros
    assert b["d_s_dn"] > 0 and b["gross"] > 100 * b["tol"], b


def _flip_tau_a(orig):
    def mutated(q_r, dq_r, q_n, dq_n, K_P, gain):
        e, tau_a = orig(q_r, dq_r, q_n, dq_n, K_P, gain)
        return e, -tau_a
    return mutated


def _minus_kp(orig):
    def mutated(q_r, dq_r, q_n, dq_n, K_P, gain):  # s built as de - K_P e
        return orig(q_r, dq_r, q_n, dq_n, -K_P, gain)
    return mutated


@pytest.mark.parametrize("mutant", ["tau_a wrong sign", "s = de - K_P e in tau_a", "impedance damping -D"])
def test_passivity_39_fails_for_a_wrong_controller(monkeypatch, mutant):
    """The check above can fail: the aux input (24) with the wrong sign, or with s of the
    wrong sign of K_P (s^T tau_a > 0 where K_P e dominates de), and the impedance law (10)
    with negative damping (the nominal loop is not passive) each break (39) before the
    nominal plant's first resync, by more than 100 times the tolerance (and by more than
    the measured discretisation residuals, which grow as the loop runs away). The aux
    input's mutants replace the Python ``_aux_input`` and so run on the controller's
    reference path (test_chain_dynamics ties the compiled one to it)."""
    import dataclasses

    import controller.nric as nric_mod
    gains = None
    if mutant == "impedance damping -D":
        gains = lambda g: dataclasses.replace(g, D=-g.D)  # noqa: E731
    else:
        wrap = _flip_tau_a if mutant == "tau_a wrong sign" else _minus_kp
        monkeypatch.setattr(nric_mod, "_aux_input", wrap(nric_mod._aux_input))
    tr, ctl, real = _closed_loop(T=1.0, overrides=PASSIVE, gains=gains, compiled=gains is not None)
    assert tr.x0() == 0
    b = _passivity_terms(tr.until_first_resync(), ctl, real)
    assert b["gap"] > 100 * b["tol"], (mutant, b)
    assert b["gap"] > b["res_rn"] + b["res_dn"], (mutant, b)  # not a discretisation artefact either


PORT_REL_TOL = 0.01
"""Tolerance of the port balance (nric_balance.port_balance) of the lossless loop below,
relative to its gross supply: the law is held over each control period (zero-order hold),
and a sampled spring injects energy of the order of its period (measured on the passive law:
2.4% of the gross supply at 1 ms, 0.4% at the 0.2 ms used here); the Coriolis-cancelling
law's excess there is 25%."""


def _port_loop(passive: bool, T: float = 3.0, dt: float = 2e-4, sub: int = 4):
    """The shipped law (10) of planar-friction on its own model as the arm (perfect model,
    ideal torque sources, no delay, NRIC off), made lossless (D = 0, k_nv = 0) so that its
    port balance is an equality: the storage of nric_balance.port_balance changes by exactly
    the operator's supply for the passive law; the Coriolis-cancelling one adds the power
    dq^T (C dq - J^T Lambda Jdot dq ...) of its cancelled terms, of either sign, cubic in the
    speed. The force is the closed-loop tests' sines, the arm integrated at ``sub`` substeps.
    Returns the balance."""
    from nric_balance import port_balance
    s = load_scenario("planar-friction", (f"controller.passive={'true' if passive else 'false'}",
                                          "controller.impedance.damping=[0.0, 0.0]",
                                          "controller.impedance.nullspace_damping=0.0"))
    arm = NominalModel(s.robot.urdf_path, 2, gravity=False)
    ctl = ImpedanceController.from_config(s.controller, arm, nric=False)
    assert ctl.gains.passive == passive
    q, dq = np.array(s.robot.home, float), np.zeros(3)
    Q, DQ, F = [], [], []
    for i in range(int(T / dt)):
        t = i * dt
        f = np.array([3 * np.sin(2 * np.pi * 0.7 * t), 12 * np.sin(2 * np.pi * 0.95 * t), 0.0])
        cmd, _ = ctl.compute(Measured(q.copy(), dq.copy(), f), dt)
        Q.append(q.copy()), DQ.append(dq.copy()), F.append(f)
        for _ in range(sub):
            dq = dq + dt / sub * arm.forward_dynamics(q, dq, cmd.tau + arm.jacobian(q).T @ f[:2])
            q = q + dt / sub * dq
    return port_balance(np.array(Q), np.array(DQ), np.array(F), arm, ctl.gains.K, ctl.p_desired)


def test_passivity_at_the_port_tells_the_passive_law_from_the_coriolis_cancelling_one():
    """Passivity at the physical port (f, pdot): the operator's supplied energy int f . pdot
    against the storage 1/2 dq^T M dq + 1/2 e^T K e. With the damping on, both laws pass
    (the damping dissipates far more than the cancelled Coriolis terms create at these
    speeds), which is why the balance (39) could not tell them apart; made lossless, the
    passive law (10) keeps S(t) - S(0) <= int f . pdot within PORT_REL_TOL of the gross
    supply at every t, and the Coriolis-cancelling law stores energy nobody supplied: more
    than 10 x that tolerance."""
    passive, cancelling = _port_loop(True), _port_loop(False)
    assert passive["gross"] > 1.0, passive  # the operator did work: not a balance of zeros
    assert passive["gap"] <= PORT_REL_TOL * passive["gross"], passive
    assert cancelling["gap"] > 10 * PORT_REL_TOL * cancelling["gross"], cancelling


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
    # the shipped nominal model (armature 0, as configured): what the daemon builds
    model = NominalModel(s.robot.urdf_path, 2, gravity=False, mass_scale=s.controller.nominal.mass_scale,
                         armature=s.controller.nominal.armature)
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
    q = np.array(s.robot.home)
    f = np.array([3.0, 0.0, 0.0])
    ctl.compute(Measured(q, np.zeros(3), f), 1e-3)
    # the real arm held 0.2 rad away on joint 2 and 3: the nominal plant's motion must not
    # depend on q_R (no resync within resync_rad 0.3), and J(q_R) differs from J(q_N)
    q_r = q + np.array([0.0, 0.2, -0.2])
    for _ in range(4000):
        cmd, it = ctl.compute(Measured(q_r, np.zeros(3), f), 1e-3)
    assert ctl.resyncs == 0
    # static equilibrium of (5): K e = f
    e_n = (it.pose_nominal.position - it.pose_nominal.position_desired)[:2]
    np.testing.assert_allclose(e_n * np.array([50.0, 1000.0]), f[:2], rtol=0.02, atol=0.02)
    # and the test tells the two apart: driven by J(q_R)^T f the nominal plant would settle
    # elsewhere: the task force it would balance, J(q_N)^-T J(q_R)^T f, is outside the
    # tolerance of the check above
    J_n, J_r = ctl.model.jacobian(ctl.q_n), ctl.model.jacobian(q_r)
    f_seen = np.linalg.pinv(J_n.T) @ (J_r.T @ f[:2])
    assert not np.allclose(f_seen, f[:2], rtol=0.02, atol=0.02), f_seen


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
