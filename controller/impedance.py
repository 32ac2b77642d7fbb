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
  keeps the skew-symmetry of Mdot - 2C and with it passivity (paper II-D).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.nominal_model import Dynamics, inv_small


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


def task_terms(dyn: Dynamics, passive: bool) -> tuple[np.ndarray, np.ndarray]:
    """(Jbar^T, Gamma pdot + zeta) of (4) at the nominal state."""
    JbarT = dyn.Lambda @ dyn.J @ dyn.M_inv  # Jbar^T = Lambda J M^-1
    if passive:
        return JbarT, JbarT @ dyn.g
    return JbarT, JbarT @ (dyn.g + dyn.Cdq) - dyn.Lambda @ dyn.Jdot_dq


def impedance_force(dyn: Dynamics, p_desired: np.ndarray, gains: ImpedanceGains) -> np.ndarray:
    """-(D pdot + K e_p): the desired impedance part of f_c in (5)."""
    k = dyn.J.shape[0]
    e_p = dyn.p[:k] - p_desired[:k]
    return -(gains.D * dyn.pdot + gains.K * e_p)


def law_nonredundant(dyn: Dynamics, p_desired: np.ndarray, gains: ImpedanceGains) -> np.ndarray:
    """Eq. (5): tau_c = J^T f_c (J square)."""
    if dyn.J.shape[0] != dyn.J.shape[1]:
        raise ValueError(f"law (5) needs a square Jacobian, got {dyn.J.shape}: use (7) or (10)")
    _, comp = task_terms(dyn, gains.passive)
    return dyn.J.T @ (impedance_force(dyn, p_desired, gains) + comp)


def law_projection(dyn: Dynamics, p_desired: np.ndarray, gains: ImpedanceGains,
                   q_rest: np.ndarray | None = None) -> np.ndarray:
    """Eq. (7): tau_c = J^T f_c + (I - J^T Jbar^T) xi_c, xi_c = -D_n dq [- K_n (q - q_rest)] + g [+ C dq]."""
    JbarT, comp = task_terms(dyn, gains.passive)
    f_c = impedance_force(dyn, p_desired, gains) + comp
    xi = -gains.D_n * dyn.dq + dyn.g
    if gains.K_n and q_rest is not None:
        xi = xi - gains.K_n * (dyn.q - q_rest)
    if not gains.passive:
        xi = xi + dyn.Cdq
    NT = np.eye(dyn.M.shape[0]) - dyn.J.T @ JbarT
    return dyn.J.T @ f_c + NT @ xi


class NullspaceBasis:
    """Z(q) = [-(J_a^-1 J_b)^T | I_r] in the columns (a, b) of a fixed joint partition.

    Smooth in q wherever J_a is invertible (no SVD sign flips), so d(ZM)/dt exists and is
    taken analytically (see :meth:`with_rate`). ``free`` are the r = n - m joints of block b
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
        return inv_small(Ja) @ Jb if self.m <= 2 else np.linalg.solve(Ja, Jb)

    def Z(self, X: np.ndarray) -> np.ndarray:
        Z = np.empty((self.n - self.m, self.n))
        Z[:, self.a] = -X.T
        Z[:, self.b] = self._I
        return Z

    def __call__(self, J: np.ndarray) -> np.ndarray:
        return self.Z(self.X(J))

    def with_rate(self, J: np.ndarray, Jdot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(Z, dZ_a/dt): the a-block of dZ/dt is -(dX/dt)^T with
        dX/dt = J_a^-1 (Jdot_b - Jdot_a X); the b-block (I) is constant."""
        Ja_inv = inv_small(J[:, self.a]) if self.m <= 2 else np.linalg.inv(J[:, self.a])
        X = Ja_inv @ J[:, self.b]
        dX = Ja_inv @ (Jdot[:, self.b] - Jdot[:, self.a] @ X)
        return self.Z(X), -dX.T


def law_parameterization(dyn: Dynamics, p_desired: np.ndarray, gains: ImpedanceGains,
                         basis: NullspaceBasis) -> np.ndarray:
    """Eq. (10): tau_c = J^T f_c + M Z^T eta_c with velocity suppression (see module doc).

    With Z#^T = Lambda_nn Z the terms of eta_c share one Lambda_nn:
        eta_c = Lambda_nn (-k_nv ndot + Z g + Z C dq - d(ZM)/dt dq),
    and d(ZM)/dt dq = dZ/dt M dq + Z Mdot dq with Mdot = C + C^T (Pinocchio's C makes
    Mdot - 2C skew), so Z C dq - Z Mdot dq = -Z C^T dq. dZ/dt is analytic, from Jdot
    (NullspaceBasis.with_rate); the tests check it against a finite difference."""
    _, comp = task_terms(dyn, gains.passive)
    f_c = impedance_force(dyn, p_desired, gains) + comp
    Z, dZ_a = basis.with_rate(dyn.J, dyn.Jdot)
    Mdq = dyn.M @ dyn.dq
    ndot = Z @ Mdq  # ndot = Z M dq
    L_nn = inv_small(Z @ dyn.M @ Z.T)
    if gains.passive:
        w = Z @ dyn.g - gains.D_n * ndot
    else:
        w = Z @ (dyn.g - dyn.C.T @ dyn.dq) - gains.D_n * ndot - dZ_a @ Mdq[basis.a]
    return dyn.J.T @ f_c + dyn.M @ (Z.T @ (L_nn @ w))
