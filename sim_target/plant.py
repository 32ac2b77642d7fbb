"""The arm's plant: Pinocchio rigid-body dynamics, optionally with the drive train of
:mod:`sim_target.drivetrain` (motor, current loop, gear, rotor inertia, LuGre friction), brakes
and hard stops.

Without a drive train (``drive=None``) the joints are ideal torque sources: the paper's
Fig. 3(a) case. With it, the rotor inertia N^2 J_m is Pinocchio's ``armature`` (added to
the diagonal of M), the joint torque is what the current loop delivers, and friction acts
through the gear. Integration: semi-implicit Euler at a fixed substep (<= 0.2 ms), with the
linear friction damping treated implicitly, (M + h C_d) dq' = M (dq + h ddq_explicit).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
from numba import njit

from scenario.chain import Chain, add_jt_f, chain_aba, chain_aba_force
from scenario.robot_model import build_model
from sim_target.drivetrain import drive_substep


@njit(cache=True)
def _integrate(q, dq, ddq, h, locked, lower, upper) -> None:
    """Semi-implicit Euler, in place: dq += h ddq, q += h dq; a locked joint (brake) keeps
    dq = 0; a joint past its hard stop is clamped there and its velocity into the stop
    removed (a perfectly inelastic stop)."""
    for j in range(q.size):
        v = 0.0 if locked[j] else dq[j] + h * ddq[j]
        x = q[j] + h * v
        if x < lower[j]:
            x = lower[j]
            if v < 0.0:
                v = 0.0
        elif x > upper[j]:
            x = upper[j]
            if v > 0.0:
                v = 0.0
        q[j], dq[j] = x, v


@njit(cache=True)
def _substeps(R0, p0, axis, mass, lever, inertia, armature, a0, ee_joint, ee_R, ee_p, q, dq, tau, n, h, locked,
              lower, upper, drive, P, cur, z, friction, tau_total, meas, with_f, f) -> None:
    """:meth:`ArmPlant.step`'s n substeps in one call (q, dq, the drive's current and
    friction state in place): the drive train's substep, J(q)^T f of the force held, the
    rigid body's ddq (:func:`scenario.chain.chain_aba`, with the force
    :func:`~scenario.chain.chain_aba_force`: J from the same pass; the stepping model's armature),
    semi-implicit Euler with brakes and hard stops. The same sequence as the reference loop
    in ``step``, with Pinocchio's aba and frame Jacobian there."""
    for _ in range(n):
        if drive:
            drive_substep(P, cur, z, tau, dq, h, friction, tau_total, meas)
            joint_tau = tau_total
        else:
            joint_tau = tau
        if with_f:
            ddq = chain_aba_force(R0, p0, axis, mass, lever, inertia, armature, a0, ee_joint, ee_R, ee_p, q, dq,
                                  joint_tau, f)
        else:
            ddq = chain_aba(R0, p0, axis, mass, lever, inertia, armature, a0, q, dq, joint_tau)
        _integrate(q, dq, ddq, h, locked, lower, upper)


class ArmPlant:
    """q, dq integrated with semi-implicit Euler at a fixed substep.

    - brake closed on a joint: the joint is locked (its velocity and acceleration are zero)
    - hard stops at the URDF position limits: the position is clamped, the velocity into
      the stop is removed (a perfectly inelastic stop)
    """

    def __init__(self, urdf: str | Path, q0, *, gravity: bool = True, mass_scale: float = 1.0,
                 substep_s: float = 1e-4, ee_frame: str = "ee", drive=None, compiled: bool = True):
        self.drive = drive
        self.model = build_model(urdf, gravity=gravity, mass_scale=mass_scale,
                                 armature=drive.p.armature if drive is not None else None)
        self.data = self.model.createData()
        self.nq = self.model.nq
        # Stepping model: the implicit friction damping folded into the inertia.
        # (M + h C_d) dq' = M dq + h (tau - nle - C_d dq)  <=>  dq' = dq + h aba_{M + h C_d}(tau - C_d dq)
        self._step_model = None
        self._step_h = None
        self._debt_s = 0.0
        self._kin_q = None  # the q that ee_kinematics() last saw
        self.q = np.array(q0, dtype=float)
        if self.q.shape != (self.nq,):
            raise ValueError(f"q0 has {self.q.size} values, the model {urdf} has {self.nq} joints")
        self.dq = np.zeros(self.nq)
        self.substep_s = float(substep_s)
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        self.ee_frame = self.model.getFrameId(ee_frame)
        self.time_s = 0.0
        self.tau_measured = np.zeros(self.nq)
        """current-derived joint torque k_t N i (the commanded torque without a drive) [N m]"""
        self.torque_limited = np.zeros(self.nq, dtype=bool)
        self._lower_tri = np.tril_indices(self.nq, -1)
        self.chain: Chain | None
        """compiled substeps (``step`` without a ``contact``: one call for a period's
        substeps, scenario.chain's dynamics); None: Pinocchio's aba per substep from Python
        (``compiled=False``, the reference, or a model that is not a serial chain of
        revolute joints: ``chain_refused`` says why)"""
        self.chain, self.chain_refused = Chain.if_possible(self.model, self.ee_frame, compiled)
        self._chain_args: tuple = ()
        """the kernel's chain arguments for the stepping model (its armature), per substep length"""
        self._no_drive = (np.zeros((1, self.nq)), np.zeros(self.nq), np.zeros(self.nq))
        self._warm_kernels()

    def _warm_kernels(self) -> None:
        """Compile (or load from numba's cache) the substep kernels now, on scratch copies:
        the first call costs up to seconds, which in real time must not fall on a SYNC."""
        n = self.nq
        _integrate(np.zeros(n), np.zeros(n), np.zeros(n), 0.0, np.zeros(n, dtype=bool), self.lower, self.upper)
        add_jt_f(np.zeros(n), np.zeros(n), np.zeros((6, n)), np.zeros(3))
        if self.drive is not None:
            self.drive.warm(n)
        if self.chain is not None:  # the compiled substeps, with and without a drive and a force
            zero, off = np.zeros(n), np.zeros(n, dtype=bool)
            P, cur, z = self._no_drive if self.drive is None else (self.drive.P, self.drive.i, self.drive.z)
            for drive in {False, self.drive is not None}:
                for with_f in (False, True):
                    _substeps(*self.chain.args, zero.copy(), zero.copy(), zero, 1, 0.0, off, self.lower, self.upper,
                              drive, P, cur.copy(), z.copy(), False, np.zeros(n), np.zeros(n), with_f, np.zeros(3))

    def step(self, tau: np.ndarray, brake_closed: np.ndarray, duration_s: float,
             f_ext_world: np.ndarray | None = None, contact=None) -> np.ndarray | None:
        """Integrate ``duration_s`` with joint torques ``tau`` [N m] and an optional force
        [N] at the end effector (world frame), applied as J^T f. ``contact(p, v)``: a force
        [N] (world frame) of the end effector's position [m] and velocity [m/s], evaluated
        at every substep from the substep's own state and added to ``f_ext_world`` (a wall).

        Returns, with ``contact``, its mean over the substeps integrated [N] (the impulse it
        gave over the call / their time; at the current state if the call integrated no
        substep, a duration below the one carried), else None."""
        # whole substeps of exactly substep_s; the remainder is carried to the next call, so
        # the stepping model (which depends on h) is built once, and any duration works
        total = duration_s + self._debt_s
        n = int(total / self.substep_s + 1e-9)
        self._debt_s = total - n * self.substep_s
        h = self.substep_s
        locked = np.asarray(brake_closed, dtype=bool)
        drive = self.drive
        tau = np.asarray(tau, dtype=float)
        model, data = self.model, self.data
        if drive is not None and drive.implicit_damping:
            if self._step_h != h:
                self._step_model = pin.Model(self.model)
                self._step_model.armature = drive.p.armature + h * drive.c
                self._step_data = self._step_model.createData()
                self._step_h = h
            model, data = self._step_model, self._step_data
        q, dq = self.q.copy(), self.dq.copy()  # integrated in place (float64 arrays, never shared)
        tau_total, meas = np.empty(self.nq), np.empty(self.nq)
        lower, upper = self.lower, self.upper
        if self.chain is not None and contact is None:
            self._step_compiled(q, dq, tau, n, h, locked, tau_total, meas, f_ext_world)
            self._stepped(q, dq, tau, meas, duration_s)
            return None
        # the loop calls Pinocchio and the compiled kernels directly: at 5-15 substeps per
        # cycle, Python's attribute look-ups and numpy's temporaries were half its cost
        aba, jacobian, LWA, ee = pin.aba, pin.computeFrameJacobian, pin.LOCAL_WORLD_ALIGNED, self.ee_frame
        kin_model, kin_data = self.model, self.data
        if drive is not None:
            if h != drive._h:
                drive._prepare(h)
            P, cur, z, fr = drive.P, drive.i, drive.z, drive.has_friction
        with_f = f_ext_world is not None or contact is not None
        if with_f:
            f = np.zeros(3) if f_ext_world is None else np.asarray(f_ext_world, dtype=float)
            f_held = f
            applied = np.empty(self.nq)
        contact_sum = np.zeros(3) if contact is not None else None
        for _ in range(n):
            if drive is not None:
                drive_substep(P, cur, z, tau, dq, h, fr, tau_total, meas)  # c dq (if any) in tau_total, explicit share
                joint_tau = tau_total
            else:
                joint_tau = meas = tau
            if with_f:  # J(q)^T f at every substep, the force held over the call (a contact's: the substep's)
                Jee = jacobian(kin_model, kin_data, q, ee, LWA)
                if contact is not None:  # the jacobian's pass placed the frame: p, v of this substep
                    fc = contact(kin_data.oMf[ee].translation, Jee[:3] @ dq)
                    contact_sum += fc
                    f = f_held + fc
                add_jt_f(applied, joint_tau, Jee, f)
                ddq = aba(model, data, q, dq, applied)
            else:
                ddq = aba(model, data, q, dq, joint_tau)
            _integrate(q, dq, ddq, h, locked, lower, upper)
        self._stepped(q, dq, tau, meas, duration_s)
        if contact is None:
            return None
        if n == 0:
            p, _, J = self.ee_kinematics()
            return np.asarray(contact(p, J @ self.dq), dtype=float)
        return contact_sum / n

    def _stepped(self, q, dq, tau, meas, duration_s: float) -> None:
        """After a step's substeps: the new state, the measured torque, the time, the drives' limits."""
        self.q, self.dq = q, dq
        self.tau_measured = meas.copy() if self.drive is not None else np.array(tau)
        self.time_s += duration_s
        if self.drive is not None:
            self.torque_limited = self.drive.limited(tau, self.dq)

    def _step_compiled(self, q, dq, tau, n, h, locked, tau_total, meas, f_ext_world) -> None:
        """``step``'s substeps by :func:`_substeps`, with the stepping model's armature (the
        implicit friction damping folded in, as the reference's ``_step_model``)."""
        drive = self.drive
        if not self._chain_args or self._chain_args[0] != h:
            arm = self.chain.armature
            if drive is not None and drive.implicit_damping:
                arm = np.ascontiguousarray(drive.p.armature + h * drive.c, dtype=float)
            a = self.chain.args
            self._chain_args = (h, (*a[:6], arm, *a[7:]))
        if drive is not None:
            if h != drive._h:
                drive._prepare(h)
            P, cur, z, fr = drive.P, drive.i, drive.z, drive.has_friction
        else:
            (P, cur, z), fr = self._no_drive, False
        with_f = f_ext_world is not None
        f = np.asarray(f_ext_world, dtype=float) if with_f else np.zeros(3)
        _substeps(*self._chain_args[1], q, dq, tau, n, h, locked, self.lower, self.upper, drive is not None,
                  P, cur, z, fr, tau_total, meas, with_f, f)

    def ee_kinematics(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position [3], orientation [3x3], world-aligned linear Jacobian [3 x n]) of the end
        effector at the current q, from one Pinocchio pass, kept until q changes (``step``
        and assignments replace q, never change it in place). Shared: do not modify."""
        if self._kin_q is not self.q:
            J = pin.computeFrameJacobian(self.model, self.data, self.q, self.ee_frame, pin.LOCAL_WORLD_ALIGNED)
            M = self.data.oMf[self.ee_frame]  # placed by the same pass
            self._kin = (M.translation.copy(), M.rotation.copy(), J[:3].copy())
            self._kin_q = self.q
        return self._kin

    def ee_position(self) -> np.ndarray:
        return self.ee_kinematics()[0].copy()

    def ee_rotation(self) -> np.ndarray:
        """Orientation of the end-effector (= sensor) frame in the world [3x3]."""
        return self.ee_kinematics()[1].copy()

    def ee_jacobian(self) -> np.ndarray:
        """World-aligned linear Jacobian of the end effector [3 x n]."""
        return self.ee_kinematics()[2].copy()

    def gravity_torque(self) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, self.q).copy()

    def apparent_inertia(self) -> np.ndarray:
        """Each joint's apparent inertia at the current q, 1 / (M^-1)_ii, rotor inertias
        included [kg m^2]: what a torque on the joint alone accelerates, the others free
        (the least inertia a joint's own loop sees) [kg m^2]."""
        M = pin.crba(self.model, self.model.createData(), self.q)
        M = np.triu(M) + np.triu(M, 1).T  # crba fills the upper triangle
        return 1.0 / np.diag(np.linalg.inv(M))

    def friction_torque(self) -> np.ndarray:
        """True joint friction torque at the current state [N m] (zero without a drive)."""
        return self.drive.friction_torque(self.dq) if self.drive is not None else np.zeros(self.nq)

    def energy(self) -> tuple[float, float]:
        """(kinetic, potential) energy [J]."""
        return (pin.computeKineticEnergy(self.model, self.data, self.q, self.dq),
                pin.computePotentialEnergy(self.model, self.data, self.q))
