"""The controller's nominal model of the arm (Pinocchio, from the same URDF).

Everything the laws need at one state, in SI units, world-aligned task frame:
M, C (Coriolis matrix, C dq = Coriolis/centrifugal torques), g, the end-effector position
Jacobian J (task rows only: x, y for the planar arm; x, y, z for the LWA3), Jdot dq, and
the task-space inertia Lambda = (J M^-1 J^T)^-1.
The controller's own parameters (mass scale, armature) come from the scenario's
``controller.nominal`` section; the true plant parameters are never seen here.

Two paths give the same terms (to rounding, tests/test_chain_dynamics.py): compiled
(the default), one numba call of :mod:`scenario.chain` per state and one per period of
the nominal plant's substeps; and Pinocchio's passes called from Python (``compiled=False``,
and any model that is not a serial chain of revolute joints), the reference.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from numba import njit

from scenario.chain import Chain, chain_aba, chain_kinematics, chain_terms
from controller.smallmat import inv, mm, mm_t, mv, symmetric_from_upper
from scenario.robot_model import build_model


@dataclass(frozen=True)
class Dynamics:
    """Nominal model terms at one state (q, dq)."""

    q: np.ndarray
    """joint positions [rad]"""
    dq: np.ndarray
    """joint velocities [rad/s]"""
    M: np.ndarray
    """joint-space inertia (armature included) [kg m^2]"""
    C: np.ndarray
    """Coriolis matrix, C @ dq = Coriolis and centrifugal torques [N m s/rad]"""
    Cdq: np.ndarray
    """C @ dq, the Coriolis and centrifugal torques [N m]"""
    g: np.ndarray
    """gravity torques [N m]"""
    J: np.ndarray
    """end-effector position Jacobian, task rows, world-aligned [m/rad]"""
    Jdot_dq: np.ndarray
    """Jdot @ dq, task rows [m/s^2]"""
    Jdot: np.ndarray
    """time derivative of J along dq, task rows [m/(rad s)]"""
    p: np.ndarray
    """end-effector position, 3 components [m]"""
    pdot: np.ndarray
    """end-effector velocity J dq, task rows [m/s]"""
    M_inv: np.ndarray
    """M^-1"""
    Lambda: np.ndarray
    """task-space inertia (J M^-1 J^T)^-1 [kg]"""


@njit(cache=True)
def _terms(M_upper, M_inv_upper, C, dq, J6, Jdot6, k):
    """From Pinocchio's outputs: (M, M^-1 symmetric, C dq, J, Jdot (task rows), Jdot dq,
    pdot = J dq, Lambda = (J M^-1 J^T)^-1)."""
    M = symmetric_from_upper(M_upper)
    M_inv = symmetric_from_upper(M_inv_upper)
    J = J6[:k].copy()
    Jdot = Jdot6[:k].copy()
    Lam = inv(mm_t(mm(J, M_inv), J))
    return M, M_inv, mv(C, dq), J, Jdot, mv(Jdot, dq), mv(J, dq), Lam


@njit(cache=True)
def chain_dynamics(R0, p0, axis, mass, lever, inertia, armature, a0, ee_joint, ee_R, ee_p, q, dq, k):
    """Every term of :class:`Dynamics` but q, dq from :func:`scenario.chain.chain_terms`."""
    M, C, g, J6, Jdot6, R_ee, p = chain_terms(R0, p0, axis, mass, lever, inertia, armature, a0,
                                              ee_joint, ee_R, ee_p, q, dq)
    Cdq = mv(C, dq)
    M_inv = inv(M)
    for i in range(M_inv.shape[0]):  # exactly symmetric, as Pinocchio's computeMinverse
        for j in range(i):
            M_inv[i, j] = M_inv[j, i]
    J = J6[:k].copy()
    Jdot = Jdot6[:k].copy()
    Lam = inv(mm_t(mm(J, M_inv), J))
    return M, C, Cdq, g, J, Jdot, mv(Jdot, dq), p, mv(J, dq), M_inv, Lam


@njit(cache=True)
def _chain_integrate(R0, p0, axis, mass, lever, inertia, armature, a0, q, dq, tau, h, n):
    """n semi-implicit Euler substeps of h [s] with tau held: dq' = dq + h ddq, q' = q + h dq'."""
    for _ in range(n):
        ddq = chain_aba(R0, p0, axis, mass, lever, inertia, armature, a0, q, dq, tau)
        dq = dq + h * ddq
        q = q + h * dq
    return q, dq


class NominalModel:
    def __init__(self, urdf: str | Path, task_dim: int, *, gravity: bool = True, mass_scale: float = 1.0,
                 armature=None, ee_frame: str = "ee", compiled: bool = True):
        self.model = build_model(urdf, gravity=gravity, mass_scale=mass_scale, armature=armature)
        self.data = self.model.createData()
        self.nq = self.model.nq
        self.task_dim = task_dim
        self.ee = self.model.getFrameId(ee_frame)
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        self.chain: Chain | None
        """the compiled path's parameters; None: Pinocchio's passes (``compiled=False``, or a
        model that is not a serial chain of revolute joints: ``chain_refused`` says why)"""
        self.chain, self.chain_refused = Chain.if_possible(self.model, self.ee, compiled)
        self.kernel_args: tuple = self.chain.args if self.chain is not None else ()
        """the compiled kernels' leading arguments (:attr:`Chain.args`; empty on the reference path)"""
        self._fd_args = self.kernel_args[:8]
        self._kin_args = (*self.kernel_args[:3], *self.kernel_args[8:])

    @property
    def compiled(self) -> bool:
        return self.chain is not None

    def compute(self, q: np.ndarray, dq: np.ndarray) -> Dynamics:
        """All terms at (q, dq): compiled, one call; the reference, eight Pinocchio passes
        and one compiled kernel for the products (each small numpy call cost ~1 us, more
        than a Pinocchio pass)."""
        if self.chain is not None:
            M, C, Cdq, g, J, Jdot, Jdot_dq, p, pdot, M_inv, Lam = chain_dynamics(*self.kernel_args, q, dq, self.task_dim)
            return Dynamics(q=q, dq=dq, M=M, C=C, Cdq=Cdq, g=g, J=J, Jdot_dq=Jdot_dq, Jdot=Jdot, p=p, pdot=pdot,
                            M_inv=M_inv, Lambda=Lam)
        m, d, k = self.model, self.data, self.task_dim
        M_up = pin.crba(m, d, q)  # upper triangles (the armature included); copied by _terms
        M_inv_up = pin.computeMinverse(m, d, q)
        C = pin.computeCoriolisMatrix(m, d, q, dq).copy()
        g = pin.computeGeneralizedGravity(m, d, q).copy()
        # one pass: placements, J and dJ/dt of every joint along dq
        pin.computeJointJacobiansTimeVariation(m, d, q, dq)
        pin.updateFramePlacements(m, d)
        J6 = pin.getFrameJacobian(m, d, self.ee, pin.LOCAL_WORLD_ALIGNED)
        Jdot6 = pin.getFrameJacobianTimeVariation(m, d, self.ee, pin.LOCAL_WORLD_ALIGNED)
        M, M_inv, Cdq, J, Jdot, Jdot_dq, pdot, Lam = _terms(M_up, M_inv_up, C, dq, J6, Jdot6, k)
        return Dynamics(q=q, dq=dq, M=M, C=C, Cdq=Cdq, g=g, J=J, Jdot_dq=Jdot_dq, Jdot=Jdot,
                        p=d.oMf[self.ee].translation.copy(), pdot=pdot, M_inv=M_inv, Lambda=Lam)

    def forward_dynamics(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """ddq of M ddq + C dq + g = tau (the reference: Pinocchio's articulated-body algorithm)."""
        if self.chain is not None:
            return chain_aba(*self._fd_args, np.asarray(q, float), np.asarray(dq, float), np.asarray(tau, float))
        return pin.aba(self.model, self.data, q, dq, tau)

    def integrate(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, h: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """The model's motion under tau held: n semi-implicit Euler substeps of h [s],
        dq' = dq + h ddq, q' = q + h dq' (new arrays); compiled, one call for all n."""
        if self.chain is not None:
            return _chain_integrate(*self._fd_args, q, dq, tau, float(h), int(n))
        for _ in range(n):
            dq = dq + h * pin.aba(self.model, self.data, q, dq, tau)
            q = q + h * dq
        return q, dq

    def ee_position(self, q: np.ndarray) -> np.ndarray:
        if self.chain is not None:
            return chain_kinematics(*self._kin_args, np.asarray(q, float))[1]
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.ee].translation.copy()

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(end-effector position [3], task rows of the world-aligned Jacobian) with one FK."""
        if self.chain is not None:
            _, p, J6 = chain_kinematics(*self._kin_args, np.asarray(q, float))
            return p, J6[:self.task_dim].copy()
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        J = pin.getFrameJacobian(m, d, self.ee, pin.LOCAL_WORLD_ALIGNED)[:self.task_dim].copy()
        return d.oMf[self.ee].translation.copy(), J

    def ee_rotation(self, q: np.ndarray) -> np.ndarray:
        """Orientation of the end-effector (= F/T sensor) frame in the base frame."""
        if self.chain is not None:
            return chain_kinematics(*self._kin_args, np.asarray(q, float))[0]
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.ee].rotation.copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Task rows of the world-aligned end-effector Jacobian at q."""
        if self.chain is not None:
            return chain_kinematics(*self._kin_args, np.asarray(q, float))[2][:self.task_dim].copy()
        return pin.computeFrameJacobian(self.model, self.data, q, self.ee, pin.LOCAL_WORLD_ALIGNED)[:self.task_dim].copy()
