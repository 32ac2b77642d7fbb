"""The NRIC claims of paper III as balances along a closed-loop trajectory, shared by the
unit test on the controller's own code (tests/test_control_law.py) and the test on a
``hil run`` log (tests/test_paper_claims.py): the L2 gain (25) and the passivity (38)-(39).

A :class:`Trajectory` holds, per control cycle k (period dt), the real arm's state at the
SYNC (the sim's truth), the controller's nominal plant state, the torques it commanded
and the force it used; both tests build one (from their own loop or from the log's
topics) and call the same functions, so that the two checks are the same code.

w is rebuilt from (19), w = M_R ds/dt + C_R s - tau_a, with the true plant's M_R, C_R and
the tau_a that acted over the interval (computed a period before: the one-cycle bus delay).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PASSIVITY_REL_TOL = 2e-3
"""Discretisation tolerance of the integrated (39), relative to its gross supply
sum_k |w^T s dt| + |tau_ext^T dq_N dt| (see :func:`passivity_39`). It covers the
discrete chain rule's residuals, measured on the unit test's run: the midpoint rule of
the difference system ~1e-7 of the gross supply, the nominal plant's semi-implicit Euler
step (kinetic energy against work: -h^2/2 ddq^T M ddq per step) ~3e-4."""


@dataclass(frozen=True)
class Trajectory:
    """One closed-loop run, row k at cycle k (all arrays N rows)."""

    dt: float
    """control period [s]"""
    q_r: np.ndarray
    """real joint positions at the SYNC (truth) [rad]"""
    dq_r: np.ndarray
    """real joint velocities (truth) [rad/s]"""
    q_n: np.ndarray
    """nominal plant q_N after the controller's step to cycle k [rad]"""
    dq_n: np.ndarray
    """nominal plant dq_N [rad/s]"""
    tau: np.ndarray
    """torque sent (after the safety chain) [N m]"""
    tau_a: np.ndarray
    """auxiliary input (24) computed at k [N m]"""
    force: np.ndarray
    """the (tared, base-frame) force the controller used at k, 3 components [N]"""
    resyncs: np.ndarray
    """the controller's resync count so far"""

    def __post_init__(self):
        n = len(self.q_r)
        for name in ("dq_r", "q_n", "dq_n", "tau", "tau_a", "force", "resyncs"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"Trajectory.{name} has {len(getattr(self, name))} rows, q_r has {n}")

    @classmethod
    def from_rows(cls, dt: float, rows) -> "Trajectory":
        """From rows (q_r, dq_r, q_n, dq_n, tau, tau_a, force, resyncs)."""
        cols = list(zip(*rows))
        return cls(dt, *(np.array(c, float) for c in cols[:7]), np.array(cols[7], int))

    def s(self, K_P: np.ndarray) -> np.ndarray:
        """s = de_RN + K_P e_RN (19), per row."""
        return (self.dq_r - self.dq_n) + K_P * (self.q_r - self.q_n)

    def x0(self) -> float:
        """max |x_RN(0)|: 0 when the nominal plant starts at the real state."""
        return float(np.abs(np.concatenate([self.q_r[0] - self.q_n[0], self.dq_r[0] - self.dq_n[0]])).max())

    def until_first_resync(self) -> "Trajectory":
        """The rows before the nominal state was first reset (a resync is a jump of x_DN and
        x_RN outside the dynamics (18), (19): no storage balance spans it)."""
        jumped = np.flatnonzero(self.resyncs > self.resyncs[0])
        end = int(jumped[0]) if jumped.size else len(self.q_r)
        return Trajectory(self.dt, *(getattr(self, f)[:end] for f in
                                     ("q_r", "dq_r", "q_n", "dq_n", "tau", "tau_a", "force", "resyncs")))


def l2_gain_25(tr: Trajectory, K_P, K_a, gamma, real, start: int = 0) -> tuple[float, float]:
    """(int x'Qx + tau_a'R tau_a dt, gamma^2 int w'w dt) of (25) from row ``start``, Q (31),
    R (28) with the given gains; w from (19) with the forward difference of s and
    ``real``'s M_R, C_R at the row, and the tau_a that acted (row k-1's; none before row 0).
    x(0) = 0 when the nominal plant starts at the measured state."""
    gain = K_a + 1.0 / gamma ** 2
    S = tr.s(K_P)
    dt = tr.dt
    lhs = rhs = 0.0
    for k in range(start, len(S) - 1):
        e, de, ta = tr.q_r[k] - tr.q_n[k], tr.dq_r[k] - tr.dq_n[k], tr.tau_a[k]
        acted = tr.tau_a[k - 1] if k > 0 else np.zeros_like(ta)
        dyn = real.compute(tr.q_r[k], tr.dq_r[k])
        w = dyn.M @ (S[k + 1] - S[k]) / dt + dyn.C @ S[k] - acted
        lhs += dt * (e @ (K_P ** 2 * K_a * e) + de @ (K_a * de) + ta @ (ta / gain))
        rhs += dt * gamma ** 2 * (w @ w)
    return lhs, rhs


def passivity_39(tr: Trajectory, K_P, real, nominal, K, p_desired) -> dict:
    """The integrated (39) along a trajectory: S_o(t) - S_o(0) <= int_0^t (w^T s + tau_ext^T
    dq_N) dt for every t, with the storage (38)

        S_o = 1/2 s^T M_R s + S_DN,   S_DN = 1/2 dq_N^T M_N(q_N) dq_N + 1/2 e^T K e,
        e = p(q_N) - p_D (task rows),

    M_R from ``real`` at the real state, M_N, p from the controller's ``nominal`` model.
    Why S_DN is the passive impedance law's storage, and the continuous-time derivation:
    see tests/test_control_law.py, test_passivity_39_of_the_controllers_own_code.

    Discrete form, interval [k, k+1]:
    - w^T s dt: w_k from (19) at the interval's midpoint, w = Mbar ds/dt + Cbar sbar -
      tau_a(acted), Mbar, Cbar the mean of M_R, C_R at the two ends, sbar the mean of s;
      then 1/2 s^T M_R s changes by (w + tau_a)^T sbar dt up to third-order terms
      (Mbar ds . sbar is exactly the change at fixed M; 1/2 sbar^T dM sbar - dt sbar^T
      Cbar sbar vanishes to first order because M_R-dot = C_R + C_R^T, the skew-symmetry).
    - tau_ext^T dq_N dt = (J(q_N(k))^T f(k))^T (q_N(k+1) - q_N(k)): the force the controller
      sampled at k and its J(q_N(k)) are what drive its nominal plant over the interval
      (zero-order hold), and its semi-implicit Euler step moves q_N by exactly dq_N dt.

    Returns lhs = S_o(end) - S_o(0), rhs = the integral to the end, gap = max_t of
    (S_o(t) - S_o(0)) - int_0^t (the integrated form at every t), tol =
    PASSIVITY_REL_TOL x gross (gross = sum |w^T s dt| + |tau_ext^T dq_N dt|), the parts
    (of 1/2 s^T M_R s, of S_DN, of the two supplies), and the measured discretisation
    residuals of the two halves (controller-independent chain-rule errors):
    res_rn = sum |d(1/2 s^T M_R s) - (w + tau_a)^T sbar dt| and res_dn = sum |dT_N -
    (tau_ext + u - g_N)^T dq_N dt| with T_N = 1/2 dq_N^T M_N dq_N and u the impedance
    torque the nominal plant received over [k, k+1] (delay-matched: tau - tau_a of cycle
    k-1, what the real arm receives in that interval)."""
    k_task = nominal.task_dim
    S = tr.s(K_P)
    n = len(S)
    if n < 3:
        raise ValueError(f"passivity_39 needs at least 3 rows, got {n}")
    dt = tr.dt
    real_dyn = [real.compute(q, dq) for q, dq in zip(tr.q_r, tr.dq_r)]
    nom_dyn = [nominal.compute(q, dq) for q, dq in zip(tr.q_n, tr.dq_n)]
    s_rn = np.array([0.5 * s @ d.M @ s for s, d in zip(S, real_dyn)])
    kin = np.array([0.5 * dq @ d.M @ dq for dq, d in zip(tr.dq_n, nom_dyn)])
    e = np.array([d.p[:k_task] - p_desired[:k_task] for d in nom_dyn])
    s_dn = kin + 0.5 * np.einsum("ij,j,ij->i", e, K, e)
    ws, ext, res_rn, res_dn = (np.zeros(n - 1) for _ in range(4))
    for k in range(n - 1):
        a, b = real_dyn[k], real_dyn[k + 1]
        acted = tr.tau_a[k - 1] if k > 0 else np.zeros_like(tr.tau_a[0])
        sbar = 0.5 * (S[k] + S[k + 1])
        w = 0.5 * (a.M + b.M) @ (S[k + 1] - S[k]) / dt + 0.5 * (a.C + b.C) @ sbar - acted
        ws[k] = dt * (w @ sbar)
        res_rn[k] = (s_rn[k + 1] - s_rn[k]) - dt * ((w + acted) @ sbar)
        dq_n = tr.q_n[k + 1] - tr.q_n[k]
        tau_ext = nom_dyn[k].J.T @ tr.force[k][:k_task]
        ext[k] = tau_ext @ dq_n
        u = tr.tau[k - 1] - tr.tau_a[k - 1] if k > 0 else np.zeros_like(tau_ext)
        res_dn[k] = (kin[k + 1] - kin[k]) - (tau_ext + u - nom_dyn[k].g) @ dq_n
    d_storage = np.diff(s_rn + s_dn)
    supply = ws + ext
    gross = float(np.abs(ws).sum() + np.abs(ext).sum())
    return dict(lhs=float(s_rn[-1] + s_dn[-1] - s_rn[0] - s_dn[0]), rhs=float(supply.sum()),
                gap=float(np.max(np.cumsum(d_storage - supply))), tol=PASSIVITY_REL_TOL * gross, gross=gross,
                s0=float(s_rn[0] + s_dn[0]), d_s_rn=float(s_rn[-1] - s_rn[0]), d_s_dn=float(s_dn[-1] - s_dn[0]),
                ws=float(ws.sum()), ext=float(ext.sum()), res_rn=float(np.abs(res_rn).sum()),
                res_dn=float(np.abs(res_dn).sum()), rows=n)
