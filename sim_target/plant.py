"""The arm's rigid-body plant: Pinocchio forward dynamics with brakes and hard stops.

This is the plain rigid-body model the joint nodes integrate (ideal torque sources: the
drive produces exactly the commanded torque, saturated at the joint's rated torque). The
drive train (gears, rotor inertia, friction, motor) is layered on it by the plant issue.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin


class RigidBodyPlant:
    """q, dq integrated with semi-implicit Euler at a fixed substep.

    - brake closed on a joint: the joint is locked (its velocity and acceleration are zero)
    - hard stops at the URDF position limits: the position is clamped, the velocity into
      the stop is removed (a perfectly inelastic stop)
    """

    def __init__(self, urdf: str | Path, q0, *, gravity: bool = True, mass_scale: float = 1.0,
                 substep_s: float = 1e-4, ee_frame: str = "ee"):
        self.model = pin.buildModelFromUrdf(str(urdf))
        if mass_scale != 1.0:
            for i in range(1, self.model.njoints):
                inert = self.model.inertias[i]
                self.model.inertias[i] = pin.Inertia(inert.mass * mass_scale, inert.lever,
                                                     inert.inertia * mass_scale)
        if not gravity:
            self.model.gravity.linear[:] = 0.0
        self.data = self.model.createData()
        self.nq = self.model.nq
        self.q = np.array(q0, dtype=float)
        if self.q.shape != (self.nq,):
            raise ValueError(f"q0 has {self.q.size} values, the model {urdf} has {self.nq} joints")
        self.dq = np.zeros(self.nq)
        self.substep_s = float(substep_s)
        self.lower = self.model.lowerPositionLimit.copy()
        self.upper = self.model.upperPositionLimit.copy()
        self.ee_frame = self.model.getFrameId(ee_frame)
        self.time_s = 0.0

    def step(self, tau: np.ndarray, brake_closed: np.ndarray, duration_s: float,
             f_ext_world: np.ndarray | None = None) -> None:
        """Integrate ``duration_s`` with joint torques ``tau`` [N m] and an optional force
        [N] at the end effector (world frame), applied as J^T f."""
        n = max(1, round(duration_s / self.substep_s))
        h = duration_s / n
        locked = np.asarray(brake_closed, dtype=bool)
        for _ in range(n):
            tau_total = tau
            if f_ext_world is not None:
                J = pin.computeFrameJacobian(self.model, self.data, self.q, self.ee_frame,
                                             pin.LOCAL_WORLD_ALIGNED)[:3]
                tau_total = tau + J.T @ f_ext_world
            ddq = pin.aba(self.model, self.data, self.q, self.dq, tau_total)
            ddq[locked] = 0.0
            self.dq = self.dq + h * ddq
            self.dq[locked] = 0.0
            self.q = self.q + h * self.dq
            low, high = self.q < self.lower, self.q > self.upper
            if low.any() or high.any():
                self.q = np.clip(self.q, self.lower, self.upper)
                self.dq[low & (self.dq < 0)] = 0.0
                self.dq[high & (self.dq > 0)] = 0.0
        self.time_s += duration_s

    def ee_position(self) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, self.q)
        return self.data.oMf[self.ee_frame].translation.copy()

    def gravity_torque(self) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, self.q).copy()

    def energy(self) -> tuple[float, float]:
        """(kinetic, potential) energy [J]."""
        return (pin.computeKineticEnergy(self.model, self.data, self.q, self.dq),
                pin.computePotentialEnergy(self.model, self.data, self.q))
