"""The nominal model's compiled rigid-body terms (scenario/chain.py) against Pinocchio's,
term by term, at random states of both arms, and the controller on either path."""
from __future__ import annotations

import textwrap

import numpy as np
import pinocchio as pin
import pytest

from scenario.chain import Chain, ChainError, cholesky_solve
from controller.nominal_model import NominalModel
from controller.nric import ImpedanceController, Measured
from scenario import load_scenario

ROBOTS = {"planar3": (2, "scenario/robots/planar3.urdf"), "lwa3": (3, "scenario/robots/lwa3.urdf")}
RTOL = 1e-12  # of each term's largest entry: rounding only


def _close(a, b, what):
    scale = max(1.0, float(np.abs(b).max()))
    err = float(np.abs(np.asarray(a) - np.asarray(b)).max())
    assert err <= RTOL * scale, f"{what}: differs from Pinocchio by {err:.3g} (scale {scale:.3g})"


def _states(n, count, seed):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield rng.uniform(-3.0, 3.0, n), rng.uniform(-4.0, 4.0, n), rng.uniform(-20.0, 20.0, n)


@pytest.mark.parametrize("robot", sorted(ROBOTS))
@pytest.mark.parametrize("kw", [{}, {"mass_scale": 1.3, "armature": "rotor"}], ids=["plain", "scaled+armature"])
def test_every_term_is_pinocchios(robot, kw):
    k, urdf = ROBOTS[robot]
    if kw.get("armature") == "rotor":
        n = NominalModel(urdf, k).nq
        kw = {**kw, "armature": [0.02 * (i + 1) for i in range(n)]}
    nm = NominalModel(urdf, k, **kw)
    assert nm.compiled, nm.chain_refused
    m, d, ch = nm.model, nm.data, nm.chain
    for q, dq, tau in _states(nm.nq, 100, seed=len(robot)):
        M, C, g, J6, Jdot6, R, p = ch.terms(q, dq)
        Cdq = C @ dq
        Mp = pin.crba(m, d, q)
        _close(M, np.triu(Mp) + np.triu(Mp, 1).T, "M (armature included)")
        _close(C, pin.computeCoriolisMatrix(m, d, q, dq), "C")
        _close(Cdq + g, pin.nonLinearEffects(m, d, q, dq), "C dq + g")
        _close(g, pin.computeGeneralizedGravity(m, d, q), "g")
        pin.computeJointJacobiansTimeVariation(m, d, q, dq)
        pin.updateFramePlacements(m, d)
        _close(J6, pin.getFrameJacobian(m, d, nm.ee, pin.LOCAL_WORLD_ALIGNED), "J")
        _close(Jdot6, pin.getFrameJacobianTimeVariation(m, d, nm.ee, pin.LOCAL_WORLD_ALIGNED), "Jdot")
        _close(p, d.oMf[nm.ee].translation, "ee position")
        _close(R, d.oMf[nm.ee].rotation, "ee rotation")
        _close(ch.forward_dynamics(q, dq, tau), pin.aba(m, d, q, dq, tau), "ddq (aba)")


@pytest.mark.parametrize("robot", sorted(ROBOTS))
def test_nominal_model_paths_agree(robot):
    """NominalModel compiled against its reference (Pinocchio's passes): every field of
    Dynamics, the kinematics, and the substeps of the nominal plant."""
    k, urdf = ROBOTS[robot]
    fast, ref = NominalModel(urdf, k), NominalModel(urdf, k, compiled=False)
    assert fast.compiled and not ref.compiled and ref.chain_refused == "compiled=False"
    for q, dq, tau in _states(fast.nq, 50, seed=7):
        a, b = fast.compute(q, dq), ref.compute(q, dq)
        for f in ("M", "C", "Cdq", "g", "J", "Jdot_dq", "Jdot", "p", "pdot", "M_inv", "Lambda"):
            _close(getattr(a, f), getattr(b, f), f)
        _close(fast.kinematics(q)[0], ref.kinematics(q)[0], "kinematics p")
        _close(fast.kinematics(q)[1], ref.kinematics(q)[1], "kinematics J")
        _close(fast.jacobian(q), ref.jacobian(q), "jacobian")
        _close(fast.ee_position(q), ref.ee_position(q), "ee_position")
        _close(fast.ee_rotation(q), ref.ee_rotation(q), "ee_rotation")
        for qa, qb in zip(fast.integrate(q, dq, tau, 1e-3, 3), ref.integrate(q, dq, tau, 1e-3, 3)):
            _close(qa, qb, "integrate")


@pytest.mark.parametrize("scenario", ["planar-friction", "lwa3-sinusoid"])
def test_the_controller_is_the_same_on_either_path(scenario):
    """NRIC with the scenario's nominal model, compiled and reference, each closing the loop
    at the scenario's rate around its own copy of the same "real" arm (Pinocchio, links 10%
    heavier, the drives' rotor inertia, one period of delay, 1 ms substeps) pushed by a varying force, with a stale sample now and then:
    the commands and the nominal states agree to rounding over 2000 cycles."""
    s = load_scenario(scenario)
    k, urdf = s.robot.task_dim, s.robot.urdf_path
    nom = s.controller.nominal  # as the daemon builds it
    ctl = [ImpedanceController.from_config(s.controller, NominalModel(
        urdf, k, gravity=s.robot.gravity, mass_scale=nom.mass_scale, armature=nom.armature, compiled=c))
        for c in (True, False)]
    rotor = [d.gear_ratio ** 2 * d.rotor_inertia for d in s.plant.drives]  # the drives' inertia at the joint
    real = NominalModel(urdf, k, gravity=s.robot.gravity, mass_scale=1.1, armature=rotor, compiled=False)
    n = real.nq
    period = s.run.period_ns * 1e-9
    sub = max(1, round(period / 1e-3))
    rng = np.random.default_rng(3)
    arms = [[np.asarray(s.robot.home, float), np.zeros(n), np.zeros(n)] for _ in ctl]  # q, dq, the torque acting
    worst = 0.0
    for i in range(2000):
        t = i * period
        f = np.array([2.0 * np.sin(2 * np.pi * 0.7 * t), -1.0 + 1.0 * np.cos(2 * np.pi * 0.3 * t), 1.0])
        age = np.where(rng.random(n) < 0.02, period, 0.0)
        taus = []
        for c, arm in zip(ctl, arms):
            cmd, _ = c.compute(Measured(q=arm[0].copy(), dq=arm[1].copy(), force=f, age_s=age), period)
            tau = np.clip(cmd.tau, -80.0, 80.0)
            c.commit(tau)
            taus.append(tau)
            ext = real.jacobian(arm[0]).T @ f[:k]
            # the command latched at this SYNC acts from the next one (one period of bus delay)
            arm[0], arm[1] = real.integrate(arm[0], arm[1], arm[2] + ext, period / sub, sub)
            arm[2] = tau
        worst = max(worst, float(np.abs(taus[0] - taus[1]).max()))
        assert worst <= 1e-9 * max(1.0, float(np.abs(taus[1]).max())), f"cycle {i}: {taus[0]} != {taus[1]}"
    np.testing.assert_allclose(ctl[0].q_n, ctl[1].q_n, rtol=0, atol=1e-10)
    assert ctl[0].resyncs == ctl[1].resyncs == 0
    assert np.abs(arms[0][0] - np.asarray(s.robot.home)).max() > 1e-3  # the force moved the arm


def test_cholesky_solve_gives_nan_for_a_matrix_that_is_not_positive_definite():
    """As Pinocchio's aba for a state that ran away (NaN), never a raise inside the loop."""
    assert np.isnan(cholesky_solve(np.array([[1.0, 2.0], [2.0, 1.0]]), np.ones(2))).all()
    B = np.array([[4.0, 1.0], [1.0, 3.0]])
    np.testing.assert_allclose(cholesky_solve(B, np.array([1.0, 2.0])), np.linalg.solve(B, [1.0, 2.0]), rtol=1e-14)
    nm = NominalModel(*reversed(ROBOTS["planar3"]))
    nan = np.full(nm.nq, np.nan)
    assert np.isnan(nm.forward_dynamics(nan, nan, nan)).all()
    assert np.isnan(pin.aba(nm.model, nm.data, nan, nan, nan)).all()


def _urdf(tmp_path, joints: str) -> str:
    link = lambda name: f"""<link name="{name}"><inertial><mass value="1"/><origin xyz="0 0 0.1"/>
        <inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>"""
    body = "\n".join(link(n) for n in ("base", "l1", "l2")) + joints
    path = tmp_path / "arm.urdf"
    path.write_text(textwrap.dedent(f"""<?xml version="1.0"?><robot name="t">{body}
        <link name="ee_link"/><joint name="ee_fixed" type="fixed"><parent link="l2"/><child link="ee_link"/>
        <origin xyz="0 0 0.2"/></joint></robot>""").replace("ee_link", "ee"))
    return str(path)


@pytest.mark.parametrize("joints, why", [
    ("""<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
        <limit lower="-3" upper="3" effort="10" velocity="3"/></joint>
        <joint name="j2" type="prismatic"><parent link="l1"/><child link="l2"/><axis xyz="1 0 0"/>
        <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>""", "expected a revolute joint"),
    ("""<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
        <limit lower="-3" upper="3" effort="10" velocity="3"/></joint>
        <joint name="j2" type="revolute"><parent link="base"/><child link="l2"/><axis xyz="0 1 0"/>
        <limit lower="-3" upper="3" effort="10" velocity="3"/></joint>""", "a serial chain"),
], ids=["prismatic", "branched"])
def test_a_model_that_is_not_a_revolute_chain_keeps_pinocchios_passes(tmp_path, joints, why):
    nm = NominalModel(_urdf(tmp_path, joints), 1)  # x only: two joints
    assert not nm.compiled and why in nm.chain_refused
    with pytest.raises(ChainError, match=why):
        Chain.from_model(nm.model, nm.ee)
    q, dq = np.array([0.3, 0.2]), np.array([0.1, -0.4])
    ref = pin.computeGeneralizedGravity(nm.model, nm.data, q).copy()
    np.testing.assert_allclose(nm.compute(q, dq).g, ref)  # the reference path still answers


def test_a_revolute_chain_with_an_unaligned_axis_is_compiled(tmp_path):
    joints = """<joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0.6 0.8"/>
        <origin xyz="0.1 0 0.3" rpy="0.2 0.1 -0.3"/><limit lower="-3" upper="3" effort="10" velocity="3"/></joint>
        <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/><axis xyz="1 0 0"/>
        <origin xyz="0 0.2 0.1"/><limit lower="-3" upper="3" effort="10" velocity="3"/></joint>"""
    fast = NominalModel(_urdf(tmp_path, joints), 1)
    ref = NominalModel(_urdf(tmp_path, joints), 1, compiled=False)
    assert fast.compiled, fast.chain_refused
    for q, dq, _ in _states(2, 20, seed=1):
        a, b = fast.compute(q, dq), ref.compute(q, dq)
        for f in ("M", "C", "g", "J", "Jdot", "p"):
            _close(getattr(a, f), getattr(b, f), f)
