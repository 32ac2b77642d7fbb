"""The arm's plant: Pinocchio rigid-body dynamics, optionally with the drive train of
:mod:`sim_target.drive` (motor, current loop, gear, rotor inertia, LuGre friction), brakes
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

from hil.config.robot_model import build_model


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


class ArmPlant:
    """q, dq integrated with semi-implicit Euler at a fixed substep.

    - brake closed on a joint: the joint is locked (its velocity and acceleration are zero)
    - hard stops at the URDF position limits: the position is clamped, the velocity into
      the stop is removed (a perfectly inelastic stop)
    """

    def __init__(self, urdf: str | Path, q0, *, gravity: bool = True, mass_scale: float = 1.0,
                 substep_s: float = 1e-4, ee_frame: str = "ee", drive=None):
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
        self._warm_kernels()

    def _warm_kernels(self) -> None:
        """Compile (or load from numba's cache) the substep kernels now, on scratch copies:
        the first call costs up to seconds, which in real time must not fall on a SYNC."""
        n = self.nq
        _integrate(np.zeros(n), np.zeros(n), np.zeros(n), 0.0, np.zeros(n, dtype=bool), self.lower, self.upper)
        if self.drive is not None:
            self.drive.warm(n)

    def step(self, tau: np.ndarray, brake_closed: np.ndarray, duration_s: float,
             f_ext_world: np.ndarray | None = None) -> None:
        """Integrate ``duration_s`` with joint torques ``tau`` [N m] and an optional force
        [N] at the end effector (world frame), applied as J^T f."""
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
        if drive is not None and np.any(drive.c > 0):
            if self._step_h != h:
                self._step_model = pin.Model(self.model)
                self._step_model.armature = drive.p.armature + h * drive.c
                self._step_data = self._step_model.createData()
                self._step_h = h
            model, data = self._step_model, self._step_data
        q, dq = np.array(self.q, dtype=float), np.array(self.dq, dtype=float)  # integrated in place
        tau_total, meas = np.empty(self.nq), np.empty(self.nq)
        lower, upper = self.lower, self.upper
        for _ in range(n):
            if drive is not None:
                drive.substep(tau, dq, h, tau_total, meas)  # c dq (if any) is in tau_total, explicit share
                applied = tau_total
            else:
                applied = meas = tau
            if f_ext_world is not None:
                J = pin.computeFrameJacobian(self.model, self.data, q, self.ee_frame, pin.LOCAL_WORLD_ALIGNED)[:3]
                applied = applied + J.T @ f_ext_world
            ddq = pin.aba(model, data, q, dq, applied)
            _integrate(q, dq, ddq, h, locked, lower, upper)
        self.q, self.dq = q, dq
        self.tau_measured = meas.copy() if drive is not None else np.array(tau)
        self.time_s += duration_s
        if drive is not None:
            self.torque_limited = drive.limited(tau, self.dq)

    def ee_position(self) -> np.ndarray:
        pin.framesForwardKinematics(self.model, self.data, self.q)
        return self.data.oMf[self.ee_frame].translation.copy()

    def ee_rotation(self) -> np.ndarray:
        """Orientation of the end-effector (= sensor) frame in the world [3x3]."""
        pin.framesForwardKinematics(self.model, self.data, self.q)
        return self.data.oMf[self.ee_frame].rotation.copy()

    def ee_jacobian(self) -> np.ndarray:
        """World-aligned linear Jacobian of the end effector [3 x n]."""
        return pin.computeFrameJacobian(self.model, self.data, self.q, self.ee_frame,
                                        pin.LOCAL_WORLD_ALIGNED)[:3].copy()

    def gravity_torque(self) -> np.ndarray:
        return pin.computeGeneralizedGravity(self.model, self.data, self.q).copy()

    def friction_torque(self) -> np.ndarray:
        """True joint friction torque at the current state [N m] (zero without a drive)."""
        return self.drive.friction_torque(self.dq) if self.drive is not None else np.zeros(self.nq)

    def energy(self) -> tuple[float, float]:
        """(kinetic, potential) energy [J]."""
        return (pin.computeKineticEnergy(self.model, self.data, self.q, self.dq),
                pin.computePotentialEnergy(self.model, self.data, self.q))
