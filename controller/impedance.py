"""Impedance control laws of the paper, pure functions of the nominal model terms.

Notation (paper section II): task position p (x, y for the planar arm; x, y, z for the
LWA3), e_p = p - p_D, operational-space inertia Lambda = (J M^-1 J^T)^-1, the dynamically
consistent inverse Jbar = M^-1 J^T Lambda (W = M), and the operational-space Coriolis and
gravity terms of (4):

    Gamma pdot = Jbar^T C dq - Lambda Jdot dq          zeta = Jbar^T g

- (5) non-redundant:  f_c = -(D pdot + K e_p) + Gamma pdot + zeta,   tau_c = J^T f_c
- (7) null-space projection:  tau_c = J^T f_c + (I - J^T Jbar^T) xi_c
  The printed projector I - J^T J_W^+ has mismatched dimensions; the dynamically
  consistent one is I - J^T Jbar^T = I - J^T Lambda J M^-1. xi_c = -D_n dq + g + C dq:
  -D_n dq damps the null-space motion (the paper's "xi_c = D dq" with the sign that
  damps); g and C dq complete, in the null space, the gravity and Coriolis compensation
  that zeta and Gamma pdot make in the task space (without them a redundant arm under
  gravity sags along its null space). Optionally -K_n (q - q_rest) holds the posture in
  the null space (K_n = 0 by default, the paper's law; damping alone lets a 7-DOF arm
  drift along its self-motion, which the usual posture task stops). The task-space closed
  loop is (5) either way, because Jbar^T (I - J^T Jbar^T) = 0.
- (10) null-space parameterization: ndot = Z M dq with a null-space basis Z (J Z^T = 0),
  Lambda_nn = (Z M Z^T)^-1, Z# = Z^T Lambda_nn, and tau_c = J^T f_c + M Z^T eta_c with
  velocity suppression  eta_c = -Lambda_nn k_nv ndot + Gamma_np pdot + Gamma_nn ndot + zeta_n,
  where (Gamma_np pdot + Gamma_nn ndot) = Z#^T C dq - Lambda_nn d(ZM)/dt dq and
  zeta_n = Z#^T g. The paper's eta_c also has a position term k_np e_n, but a null-space
  coordinate n with ndot = Z M dq does not exist in general (Z M is not integrable: its
  rows are not gradients), so e_n is undefined; only the velocity is suppressed.
- passive variants: the Coriolis terms (Gamma pdot, C dq, Gamma_n) are not cancelled, which
  keeps the skew-symmetry of Mdot - 2C and with it passivity (paper II-D). Tested for (10)
  with NRIC by the storage function (38)-(39) (tests/test_control_law.py, on a closed-loop
  log in tests/test_paper_claims.py). (7)'s null-space damping -D_n (I - J^T Jbar^T) dq is
  not dissipative in general: the symmetric part of (I - J^T Jbar^T) is indefinite
  (smallest eigenvalue -8.97 on the LWA3, -2.80 on the planar arm over 300 random poses),
  so (7)'s passive variant has no storage function of this form; where passivity matters,
  use (10).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from controller.nominal_model import Dynamics
from controller.smallmat import inv, mm, mm_t, mtv, mv


@dataclass(frozen=True)
class ImpedanceGains:
    """Desired impedance (5) and the null-space gain."""

    K: np.ndarray
    """task stiffness, diagonal [N/m]"""
    D: np.ndarray
    """task damping, diagonal [N s/m]"""
    D_n: float
    """null-space damping: D_n of (7) [N m s/rad], k_nv of (10) [1/s]"""
    passive: bool = False
    K_n: float = 0.0
    """null-space posture stiffness of (7) [N m/rad], towards q_rest"""


# The laws are written once, as compiled kernels on the model's arrays (numba, see
# controller.smallmat: numpy's per-call cost on these 2x2-7x7 products was most of the
# law's time); the functions below them take the model terms as a Dynamics.

@njit(cache=True)
def _task_terms(Lam, J, M_inv, g, Cdq, Jdot_dq, passive):
    """(Jbar^T, Gamma pdot + zeta) of (4): Jbar^T = Lambda J M^-1."""
    JbarT = mm(mm(Lam, J), M_inv)
    if passive:
        return JbarT, mv(JbarT, g)
    return JbarT, mv(JbarT, g + Cdq) - mv(Lam, Jdot_dq)


@njit(cache=True)
def _f_c(p, p_desired, pdot, K, D, comp):
    """f_c of (5): -(D pdot + K e_p) + Gamma pdot + zeta, e_p = p - p_D (task rows)."""
    k = pdot.size
    return -(D * pdot + K * (p[:k] - p_desired[:k])) + comp


@njit(cache=True)
def law5_kernel(Lam, J, M_inv, g, Cdq, Jdot_dq, p, pdot, p_desired, K, D, passive):
    _, comp = _task_terms(Lam, J, M_inv, g, Cdq, Jdot_dq, passive)
    return mtv(J, _f_c(p, p_desired, pdot, K, D, comp))


@njit(cache=True)
def law7_kernel(Lam, J, M_inv, g, Cdq, Jdot_dq, p, pdot, p_desired, K, D, passive, q, dq, D_n, K_n, q_rest, posture):
    JbarT, comp = _task_terms(Lam, J, M_inv, g, Cdq, Jdot_dq, passive)
    f_c = _f_c(p, p_desired, pdot, K, D, comp)
    xi = -D_n * dq + g
    if posture:
        xi = xi - K_n * (q - q_rest)
    if not passive:
        xi = xi + Cdq
    # (I - J^T Jbar^T) xi = xi - J^T (Jbar^T xi)
    return mtv(J, f_c) + (xi - mtv(J, mv(JbarT, xi)))


@njit(cache=True)
def _columns(A, idx):
    out = np.empty((A.shape[0], idx.size))
    for i in range(A.shape[0]):
        for j in range(idx.size):
            out[i, j] = A[i, idx[j]]
    return out


@njit(cache=True)
def law10_kernel(Lam, J, M_inv, g, Cdq, Jdot_dq, p, pdot, p_desired, K, D, passive, M, C, Jdot, dq, k_nv, a, b):
    _, comp = _task_terms(Lam, J, M_inv, g, Cdq, Jdot_dq, passive)
    f_c = _f_c(p, p_desired, pdot, K, D, comp)
    # Z = [-X^T | I_r], X = J_a^-1 J_b; dX/dt = J_a^-1 (Jdot_b - Jdot_a X); dZ_a/dt = -(dX/dt)^T
    Ja_inv = inv(_columns(J, a))
    X = mm(Ja_inv, _columns(J, b))
    dX = mm(Ja_inv, _columns(Jdot, b) - mm(_columns(Jdot, a), X))
    n, r = dq.size, b.size
    Z = np.zeros((r, n))
    for i in range(r):
        for j in range(a.size):
            Z[i, a[j]] = -X[j, i]
        Z[i, b[i]] = 1.0
    Mdq = mv(M, dq)
    ndot = mv(Z, Mdq)  # ndot = Z M dq
    L_nn = inv(mm_t(mm(Z, M), Z))
    if passive:
        w = mv(Z, g) - k_nv * ndot
    else:
        Mdq_a = np.empty(a.size)
        for j in range(a.size):
            Mdq_a[j] = Mdq[a[j]]
        # - dZ_a/dt (M dq)_a = + (dX/dt)^T (M dq)_a
        w = mv(Z, g - mtv(C, dq)) - k_nv * ndot + mtv(dX, Mdq_a)
    return mtv(J, f_c) + mv(M, mtv(Z, mv(L_nn, w)))


def law_nonredundant(dyn: Dynamics, p_desired: np.ndarray, gains: ImpedanceGains) -> np.ndarray:
    """Eq. (5): tau_c = J^T f_c (J square)."""
    if dyn.J.shape[0] != dyn.J.shape[1]:
        raise ValueError(f"law (5) needs a square Jacobian, got {dyn.J.shape}: use (7) or (10)")
    return law5_kernel(dyn.Lambda, dyn.J, dyn.M_inv, dyn.g, dyn.Cdq, dyn.Jdot_dq, dyn.p, dyn.pdot,
                       np.asarray(p_desired, float), gains.K, gains.D, gains.passive)


def law_projection(dyn: Dynamics, p_desired: np.ndarray, gains: ImpedanceGains,
                   q_rest: np.ndarray | None = None) -> np.ndarray:
    """Eq. (7): tau_c = J^T f_c + (I - J^T Jbar^T) xi_c, xi_c = -D_n dq [- K_n (q - q_rest)] + g [+ C dq]."""
    posture = bool(gains.K_n) and q_rest is not None
    return law7_kernel(dyn.Lambda, dyn.J, dyn.M_inv, dyn.g, dyn.Cdq, dyn.Jdot_dq, dyn.p, dyn.pdot,
                       np.asarray(p_desired, float), gains.K, gains.D, gains.passive, dyn.q, dyn.dq,
                       float(gains.D_n), float(gains.K_n), q_rest if posture else dyn.q, posture)


class NullspaceBasis:
    """Z(q) = [-(J_a^-1 J_b)^T | I_r] in the columns (a, b) of a fixed joint partition.

    Smooth in q wherever J_a is invertible (no SVD sign flips), so d(ZM)/dt exists and is
    taken analytically (in law (10)'s kernel: dZ_a/dt = -(dX/dt)^T,
    dX/dt = J_a^-1 (Jdot_b - Jdot_a X)). ``free`` are the r = n - m joints of block b
    (default: the last r joints).
    """

    def __init__(self, n: int, m: int, free: tuple[int, ...] | None = None):
        self.n, self.m = n, m
        b = list(free) if free is not None else list(range(m, n))
        a = [i for i in range(n) if i not in b]
        if len(b) != n - m:
            raise ValueError(f"need {n - m} free joints for the null-space basis, got {b}")
        # contiguous blocks as slices (views, no fancy-index copies); the default is a | b
        self.a = slice(0, m) if a == list(range(m)) else a
        self.b = slice(m, n) if b == list(range(m, n)) else b
        self.a_idx, self.b_idx = np.array(a, dtype=np.int64), np.array(b, dtype=np.int64)
        """the partition as index arrays (the compiled law (10))"""
        self._I = np.eye(n - m)

    @classmethod
    def best_for(cls, J: np.ndarray) -> "NullspaceBasis":
        """The partition whose block J_a is best conditioned (largest smallest singular
        value) at this Jacobian: the default one can be singular by design, e.g. the LWA3's
        spherical shoulder (joints 1-3 move the end effector in two directions only)."""
        import itertools
        m, n = J.shape
        best = max(itertools.combinations(range(n), m),
                   key=lambda a: np.linalg.svd(J[:, list(a)], compute_uv=False)[-1])
        return cls(n, m, tuple(i for i in range(n) if i not in best))

    def X(self, J: np.ndarray) -> np.ndarray:
        """X = J_a^-1 J_b (m x r)."""
        Ja, Jb = J[:, self.a], J[:, self.b]
        return mm(inv(np.ascontiguousarray(Ja)), np.ascontiguousarray(Jb))  # the same inverse as law (10)'s

    def Z(self, X: np.ndarray) -> np.ndarray:
        Z = np.empty((self.n - self.m, self.n))
        Z[:, self.a] = -X.T
        Z[:, self.b] = self._I
        return Z

    def __call__(self, J: np.ndarray) -> np.ndarray:
        return self.Z(self.X(J))


def law_parameterization(dyn: Dynamics, p_desired: np.ndarray, gains: ImpedanceGains,
                         basis: NullspaceBasis) -> np.ndarray:
    """Eq. (10): tau_c = J^T f_c + M Z^T eta_c with velocity suppression (see module doc).

    With Z#^T = Lambda_nn Z the terms of eta_c share one Lambda_nn:
        eta_c = Lambda_nn (-k_nv ndot + Z g + Z C dq - d(ZM)/dt dq),
    and d(ZM)/dt dq = dZ/dt M dq + Z Mdot dq with Mdot = C + C^T (Pinocchio's C makes
    Mdot - 2C skew), so Z C dq - Z Mdot dq = -Z C^T dq. dZ/dt is analytic, from Jdot
    (in the kernel, law10_kernel); the tests check the closed loop against a finite difference."""
    return law10_kernel(dyn.Lambda, dyn.J, dyn.M_inv, dyn.g, dyn.Cdq, dyn.Jdot_dq, dyn.p, dyn.pdot,
                        np.asarray(p_desired, float), gains.K, gains.D, gains.passive, dyn.M, dyn.C, dyn.Jdot,
                        dyn.dq, float(gains.D_n), basis.a_idx, basis.b_idx)
