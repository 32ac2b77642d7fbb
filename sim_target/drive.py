"""Drive train of every joint, vectorized: motor + current loop + gear + LuGre friction.

Per joint (motor side unless said otherwise; N = gear ratio, omega_m = N dq):

- current loop: first order with bandwidth f_c toward i_ref = tau_cmd / (k_t N), the
  reference clipped to the current limit and to what the supply can push against the
  back-EMF:  (-V_s - k_t omega_m)/R <= i <= (V_s - k_t omega_m)/R  (k_e = k_t in SI);
- torque at the joint from the motor: eta k_t N i; measured torque reported by the drive:
  k_t N i (current-derived, the drive knows neither eta nor friction);
- rotor inertia: reflected N^2 J_m, added to the rigid-body model as Pinocchio armature;
- friction: LuGre on the motor side (Canudas de Wit et al. 1995), multiplied through the
  gear, plus joint-side viscous damping b_j:
      dz/dt = w - sigma0 |w| z / g(w),  g(w) = F_c + (F_s - F_c) exp(-(w/w_s)^2)
      F_m = sigma0 z + sigma1 dz/dt + sigma2 w,   tau_f = N F_m + b_j dq
  A joint at rest stays within its pre-sliding displacement (|z| <= F_s/sigma0, motor side)
  until the applied torque exceeds the breakaway torque N F_s, then slips; there is no
  chattering at zero velocity because the force is a smooth function of the state.

Integration (called by the plant at every substep h):
- z is advanced with the exact solution for w held over the step,
  z' = z_ss + (z - z_ss) exp(-sigma0 |w| h / g), z_ss = sign(w) g / sigma0,
  which is stable for any sigma0 |w| h / g;
- the linear damping part of the friction, c = N^2 (sigma1 + sigma2) + b_j, is returned
  separately so that the plant treats it implicitly (it is far too stiff for explicit
  Euler with the reflected inertia: e.g. 2000 N m s/rad on 0.03 kg m^2).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class DriveParams:
    N: np.ndarray
    J_m: np.ndarray
    k_t: np.ndarray
    R: np.ndarray
    V_s: np.ndarray
    I_max: np.ndarray
    f_c: np.ndarray
    eta: np.ndarray
    F_c: np.ndarray
    F_s: np.ndarray
    w_s: np.ndarray
    sigma0: np.ndarray
    sigma1: np.ndarray
    sigma2: np.ndarray
    b_j: np.ndarray

    @classmethod
    def from_config(cls, drives, friction) -> "DriveParams":
        n = len(drives)
        a = lambda f: np.array([f(d) for d in drives], dtype=float)  # noqa: E731
        fr = friction or [None] * n
        b = lambda f, dflt: np.array([f(x) if x is not None else dflt for x in fr], dtype=float)  # noqa: E731
        return cls(
            N=a(lambda d: d.gear_ratio), J_m=a(lambda d: d.rotor_inertia), k_t=a(lambda d: d.torque_constant),
            R=a(lambda d: d.resistance), V_s=a(lambda d: d.supply_voltage), I_max=a(lambda d: d.current_limit),
            f_c=a(lambda d: d.current_bandwidth_hz), eta=a(lambda d: d.efficiency),
            F_c=b(lambda f: f.coulomb, 0.0), F_s=b(lambda f: f.stiction, 0.0),
            w_s=b(lambda f: f.stribeck_velocity, 1.0), sigma0=b(lambda f: f.sigma0, 1.0),
            sigma1=b(lambda f: f.sigma1, 0.0), sigma2=b(lambda f: f.viscous, 0.0),
            b_j=b(lambda f: f.joint_damping, 0.0),
        )

    @property
    def armature(self) -> np.ndarray:
        """Reflected rotor inertia N^2 J_m [kg m^2]."""
        return self.N ** 2 * self.J_m


class DriveTrain:
    def __init__(self, p: DriveParams):
        self.p = p
        n = p.N.size
        self.i = np.zeros(n)
        """motor currents [A]"""
        self.z = np.zeros(n)
        """LuGre bristle deflection, motor side [rad]"""
        self.has_friction = bool(np.any(p.F_s > 0) or np.any(p.F_c > 0))
        self.c = p.N ** 2 * (p.sigma1 + p.sigma2) + p.b_j
        """linear friction damping at the joint, treated implicitly by the plant [N m s/rad]"""
        # constants of the hot path (tiny arrays: every numpy call counts)
        self._ktN = p.k_t * p.N
        self._inv_ktN = 1.0 / self._ktN
        self._emf_R = self._ktN / p.R
        self._Vs_R = p.V_s / p.R
        self._eta_ktN = p.eta * self._ktN
        self._F_c = np.maximum(p.F_c, 1e-12)  # g(w) > 0 even for a frictionless joint
        self._dF = p.F_s - p.F_c
        self._inv_ws = 1.0 / p.w_s
        self._inv_s0 = 1.0 / p.sigma0
        self._N_s0 = p.N * p.sigma0
        self._N_s1 = p.N * p.sigma1
        self._h = None

    def _prepare(self, h: float) -> None:
        self._h = h
        self._alpha = 1.0 - np.exp(-2 * np.pi * self.p.f_c * h)

    def current_limits(self, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(i_min, i_max) the drive can reach at joint speed dq [A]."""
        emf = self._emf_R * dq  # back-EMF k_t N dq over R
        hi = np.minimum(self.p.I_max, self._Vs_R - emf)
        lo = np.maximum(-self.p.I_max, -self._Vs_R - emf)
        return lo, np.maximum(lo, hi)

    def step_current(self, tau_cmd: np.ndarray, dq: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance the current loop by h; returns (joint torque from the motor,
        measured current-derived torque) [N m]."""
        if h != self._h:
            self._prepare(h)
        lo, hi = self.current_limits(dq)
        i_cl = np.minimum(np.maximum(tau_cmd * self._inv_ktN, lo), hi)
        self.i = np.minimum(np.maximum(self.i + (i_cl - self.i) * self._alpha, lo), hi)
        tau_m = self._ktN * self.i
        return self._eta_ktN * self.i, tau_m

    def limited(self, tau_cmd: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Joints whose commanded torque exceeds what the drive can deliver now."""
        lo, hi = self.current_limits(dq)
        i_ref = tau_cmd * self._inv_ktN
        return (i_ref < lo - 1e-9) | (i_ref > hi + 1e-9)

    def g(self, w: np.ndarray) -> np.ndarray:
        """Stribeck curve g(w) = F_c + (F_s - F_c) exp(-(w/w_s)^2), motor side [N m]."""
        return self._F_c + self._dF * np.exp(-(w * self._inv_ws) ** 2)

    def step_friction(self, dq: np.ndarray, h: float) -> np.ndarray:
        """Advance z by h at joint speed dq; returns the explicit part of the joint friction
        torque (the total is explicit + c dq_new, c = ``self.c``) [N m]."""
        if not self.has_friction:
            return 0.0
        p = self.p
        w = p.N * dq
        g = self._F_c + self._dF * np.exp(-(w * self._inv_ws) ** 2)
        rate = p.sigma0 * np.abs(w) / g
        z_ss = np.sign(w) * g * self._inv_s0
        z = z_ss + (self.z - z_ss) * np.exp(-h * rate)
        self.z = z
        # F_m = sigma0 z + sigma1 (w - sigma0 |w| z / g) + sigma2 w: the w terms go implicit
        return (self._N_s0 - self._N_s1 * rate) * z

    def friction_torque(self, dq: np.ndarray) -> np.ndarray:
        """tau_f at the current state (joint side) [N m], for logging / energy checks."""
        p = self.p
        w = p.N * dq
        g = self.g(w)
        zdot = w - p.sigma0 * np.abs(w) * self.z / g
        return p.N * (p.sigma0 * self.z + p.sigma1 * zdot + p.sigma2 * w) + p.b_j * dq

    def stored_energy(self) -> float:
        """Potential energy in the LuGre bristles, 1/2 sigma0 z^2 (motor side) [J]."""
        return float(0.5 * np.sum(self.p.sigma0 * self.z ** 2))
