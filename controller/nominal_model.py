"""The controller's nominal model of the arm (Pinocchio, from the same URDF).

Everything the laws need at one state, in SI units, world-aligned task frame:
M, C (Coriolis matrix, C dq = Coriolis/centrifugal torques), g, the end-effector position
Jacobian J (task rows only: x, y for the planar arm; x, y, z for the LWA3), Jdot dq, and
the task-space inertia Lambda = (J M^-1 J^T)^-1.
The controller's own parameters (mass scale, armature) come from the scenario's
``controller.nominal`` section; the true plant parameters are never seen here.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from numba import njit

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


class NominalModel:
    def __init__(self, urdf: str | Path, task_dim: int, *, gravity: bool = True, mass_scale: float = 1.0,
                 armature=None, ee_frame: str = "ee"):
        self.model = build_model(urdf, gravity=gravity, mass_scale=mass_scale, armature=armature)
        self.data = self.model.createData()
        self.nq = self.model.nq
        self.task_dim = task_dim
        self.ee = self.model.getFrameId(ee_frame)
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()

    def compute(self, q: np.ndarray, dq: np.ndarray) -> Dynamics:
        """All terms at (q, dq): eight Pinocchio passes and one compiled kernel for the
        products (each small numpy call cost ~1 us, more than a Pinocchio pass)."""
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
        """ddq of M ddq + C dq + g = tau (articulated-body algorithm)."""
        return pin.aba(self.model, self.data, q, dq, tau)

    def ee_position(self, q: np.ndarray) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.ee].translation.copy()

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(end-effector position [3], task rows of the world-aligned Jacobian) with one FK."""
        m, d = self.model, self.data
        pin.computeJointJacobians(m, d, q)
        pin.updateFramePlacements(m, d)
        J = pin.getFrameJacobian(m, d, self.ee, pin.LOCAL_WORLD_ALIGNED)[:self.task_dim].copy()
        return d.oMf[self.ee].translation.copy(), J

    def ee_rotation(self, q: np.ndarray) -> np.ndarray:
        """Orientation of the end-effector (= F/T sensor) frame in the base frame."""
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.data.oMf[self.ee].rotation.copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """Task rows of the world-aligned end-effector Jacobian at q."""
        return pin.computeFrameJacobian(self.model, self.data, q, self.ee, pin.LOCAL_WORLD_ALIGNED)[:self.task_dim].copy()
