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

The per-substep arithmetic is compiled (numba, per joint, in float64 as numpy computes
it): on 3-7 joints numpy's per-call overhead was most of the cost (about 30 us of numpy
calls per substep against a few us of arithmetic, docs/BENCHMARKS.md). ``exp`` may round
differently from numpy's in the last bit.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@njit(cache=True, inline="always")
def _current_joint(i, tau_cmd, dq, alpha, inv_ktN, emf_R, Vs_R, I_max):
    """One joint's current loop over one substep: the new current [A], clipped to what the
    supply can push against the back-EMF and to the current limit."""
    emf = emf_R * dq
    lo = max(-I_max, -Vs_R - emf)
    hi = max(lo, min(I_max, Vs_R - emf))
    i_cl = min(max(tau_cmd * inv_ktN, lo), hi)
    return min(max(i + (i_cl - i) * alpha, lo), hi)


@njit(cache=True, inline="always")
def _friction_joint(z, dq, h, N, F_c, dF, inv_ws, sigma0, inv_s0, N_s0, N_s1):
    """One joint's LuGre bristle over one substep (exact for w held): (new z, explicit part
    of the joint friction torque [N m])."""
    w = N * dq
    g = F_c + dF * math.exp(-(w * inv_ws) ** 2)
    rate = sigma0 * abs(w) / g
    z_ss = (1.0 if w > 0 else -1.0 if w < 0 else 0.0) * g * inv_s0
    z_new = z_ss + (z - z_ss) * math.exp(-h * rate)
    # F_m = sigma0 z + sigma1 (w - sigma0 |w| z / g) + sigma2 w: the w terms go implicit
    return z_new, (N_s0 - N_s1 * rate) * z_new


# rows of the per-joint constants array handed to the kernels (one array: a numba call
# costs about 60 ns per argument it unboxes, and the kernels run at every substep)
(P_ALPHA, P_INV_KTN, P_EMF_R, P_VS_R, P_I_MAX, P_ETA_KTN, P_KTN, P_N, P_F_C, P_DF, P_INV_WS, P_SIGMA0, P_INV_S0,
 P_N_S0, P_N_S1, P_C) = range(16)
N_PARAMS = 16


@njit(cache=True)
def _current_step(P, i, tau_cmd, dq, tau_out, meas_out):
    for j in range(i.size):
        i[j] = _current_joint(i[j], tau_cmd[j], dq[j], P[P_ALPHA, j], P[P_INV_KTN, j], P[P_EMF_R, j], P[P_VS_R, j],
                              P[P_I_MAX, j])
        tau_out[j] = P[P_ETA_KTN, j] * i[j]
        meas_out[j] = P[P_KTN, j] * i[j]


@njit(cache=True)
def drive_substep(P, i, z, tau_cmd, dq, h, friction, tau_out, meas_out):
    """Current loop, friction and the implicit damping's explicit share in one pass: the
    joint torque for the rigid body [N m] and the measured current-derived torque."""
    for j in range(i.size):
        ij = _current_joint(i[j], tau_cmd[j], dq[j], P[P_ALPHA, j], P[P_INV_KTN, j], P[P_EMF_R, j], P[P_VS_R, j],
                            P[P_I_MAX, j])
        i[j] = ij
        meas_out[j] = P[P_KTN, j] * ij
        t = P[P_ETA_KTN, j] * ij
        if friction:
            z[j], f = _friction_joint(z[j], dq[j], h, P[P_N, j], P[P_F_C, j], P[P_DF, j], P[P_INV_WS, j],
                                      P[P_SIGMA0, j], P[P_INV_S0, j], P[P_N_S0, j], P[P_N_S1, j])
            t = t - f
        tau_out[j] = t - P[P_C, j] * dq[j]


@njit(cache=True)
def _limited(P, tau_cmd, dq, out) -> None:
    """out[j]: joint j's commanded torque needs a current outside what the drive can reach
    at speed dq (the supply against the back-EMF, the current limit)."""
    for j in range(out.size):
        emf = P[P_EMF_R, j] * dq[j]
        lo = max(-P[P_I_MAX, j], -P[P_VS_R, j] - emf)
        hi = max(lo, min(P[P_I_MAX, j], P[P_VS_R, j] - emf))
        i_ref = tau_cmd[j] * P[P_INV_KTN, j]
        out[j] = i_ref < lo - 1e-9 or i_ref > hi + 1e-9


@njit(cache=True)
def _friction_torque(N, sigma0, sigma1, sigma2, b_j, F_c, dF, inv_ws, z, dq):
    """tau_f = N (sigma0 z + sigma1 dz/dt + sigma2 w) + b_j dq, w = N dq (joint side) [N m]."""
    out = np.empty(dq.size)
    for j in range(dq.size):
        w = N[j] * dq[j]
        g = F_c[j] + dF[j] * math.exp(-(w * inv_ws[j]) ** 2)
        zdot = w - sigma0[j] * abs(w) * z[j] / g
        out[j] = N[j] * (sigma0[j] * z[j] + sigma1[j] * zdot + sigma2[j] * w) + b_j[j] * dq[j]
    return out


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
    def from_config(cls, drives, friction, friction_scale: float = 1.0) -> "DriveParams":
        """``friction_scale`` multiplies every joint's Coulomb, breakaway and viscous friction
        (``plant.friction_scale``; the LuGre bristle parameters and the joint damping stay)."""
        n = len(drives)
        a = lambda f: np.array([f(d) for d in drives], dtype=float)  # noqa: E731
        fr = friction or [None] * n
        b = lambda f, dflt: np.array([f(x) if x is not None else dflt for x in fr], dtype=float)  # noqa: E731
        return cls(
            N=a(lambda d: d.gear_ratio), J_m=a(lambda d: d.rotor_inertia), k_t=a(lambda d: d.torque_constant),
            R=a(lambda d: d.resistance), V_s=a(lambda d: d.supply_voltage), I_max=a(lambda d: d.current_limit),
            f_c=a(lambda d: d.current_bandwidth_hz), eta=a(lambda d: d.efficiency),
            F_c=friction_scale * b(lambda f: f.coulomb, 0.0), F_s=friction_scale * b(lambda f: f.stiction, 0.0),
            w_s=b(lambda f: f.stribeck_velocity, 1.0), sigma0=b(lambda f: f.sigma0, 1.0),
            sigma1=b(lambda f: f.sigma1, 0.0), sigma2=friction_scale * b(lambda f: f.viscous, 0.0),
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
        self.implicit_damping = bool(np.any(self.c > 0))
        """some joint has linear damping c > 0 (the plant folds it into its stepping model)"""
        # constants of the hot path (tiny arrays: every numpy call counts)
        self._ktN = p.k_t * p.N
        self._inv_ktN = 1.0 / self._ktN
        self._emf_R = self._ktN / p.R
        self._Vs_R = p.V_s / p.R
        self._F_c = np.maximum(p.F_c, 1e-12)  # g(w) > 0 even for a frictionless joint
        self._dF = p.F_s - p.F_c
        self._inv_ws = 1.0 / p.w_s
        self.P = np.zeros((N_PARAMS, n))
        """the kernels' per-joint constants (rows P_*); row P_ALPHA depends on the substep"""
        for row, v in ((P_INV_KTN, self._inv_ktN), (P_EMF_R, self._emf_R), (P_VS_R, self._Vs_R),
                       (P_I_MAX, p.I_max), (P_ETA_KTN, p.eta * self._ktN), (P_KTN, self._ktN), (P_N, p.N),
                       (P_F_C, self._F_c), (P_DF, self._dF), (P_INV_WS, self._inv_ws), (P_SIGMA0, p.sigma0),
                       (P_INV_S0, 1.0 / p.sigma0), (P_N_S0, p.N * p.sigma0), (P_N_S1, p.N * p.sigma1),
                       (P_C, self.c)):
            self.P[row] = v
        self._h = None

    def _prepare(self, h: float) -> None:
        """The current loop's discrete gain for substep h [s]: alpha = 1 - exp(-2 pi f_c h)."""
        self._h = h
        self.P[P_ALPHA] = 1.0 - np.exp(-2 * np.pi * self.p.f_c * h)

    def step_current(self, tau_cmd: np.ndarray, dq: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Advance the current loop by h; returns (joint torque from the motor,
        measured current-derived torque) [N m]."""
        if h != self._h:
            self._prepare(h)
        tau, meas = np.empty_like(self.i), np.empty_like(self.i)
        _current_step(self.P, self.i, np.asarray(tau_cmd, float), np.asarray(dq, float), tau, meas)
        return tau, meas

    def warm(self, n: int) -> None:
        """Compile (or load from the cache) the kernels without touching this drive's state."""
        i, z, P = self.i.copy(), self.z.copy(), self.P.copy()
        drive_substep(P, i, z, np.zeros(n), np.zeros(n), 1e-4, self.has_friction, np.empty(n), np.empty(n))
        _current_step(P, i, np.zeros(n), np.zeros(n), np.empty(n), np.empty(n))
        _limited(P, np.zeros(n), np.zeros(n), np.empty(n, dtype=np.bool_))
        self.friction_torque(np.zeros(n))

    def substep(self, tau_cmd: np.ndarray, dq: np.ndarray, h: float, tau_out: np.ndarray,
                meas_out: np.ndarray) -> None:
        """One plant substep of the whole drive train: ``tau_out`` = motor torque at the joint
        - explicit friction - c dq (the plant adds c dq_new implicitly), ``meas_out`` = the
        current-derived torque [N m]. (The plant's loop calls ``drive_substep`` directly
        with the same arguments.)"""
        if h != self._h:
            self._prepare(h)
        drive_substep(self.P, self.i, self.z, tau_cmd, dq, h, self.has_friction, tau_out, meas_out)

    def limited(self, tau_cmd: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Joints whose commanded torque exceeds what the drive can deliver now: a current
        outside what the supply can push against the back-EMF or beyond the current limit."""
        out = np.empty(self.i.size, dtype=np.bool_)
        _limited(self.P, np.asarray(tau_cmd, float), np.asarray(dq, float), out)
        return out

    def friction_torque(self, dq: np.ndarray) -> np.ndarray:
        """tau_f at the current state (joint side) [N m], for logging / energy checks."""
        p = self.p
        return _friction_torque(p.N, p.sigma0, p.sigma1, p.sigma2, p.b_j, self._F_c, self._dF, self._inv_ws, self.z,
                                np.asarray(dq, dtype=float))

    def stored_energy(self) -> float:
        """Potential energy in the LuGre bristles, 1/2 sigma0 z^2 (motor side) [J]."""
        return float(0.5 * np.sum(self.p.sigma0 * self.z ** 2))
