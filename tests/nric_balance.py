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
    tau_joint: np.ndarray | None = None
    """the sim's truth: the joint torque the real arm's rigid body received over [k, k+1]
    apart from the external force (the drives' output minus the true friction) [N m]"""
    f_ext: np.ndarray | None = None
    """the sim's truth: the external force on the end effector over [k, k+1], base frame [N]"""

    _ROWS = ("q_r", "dq_r", "q_n", "dq_n", "tau", "tau_a", "force", "resyncs", "tau_joint", "f_ext")

    def __post_init__(self):
        n = len(self.q_r)
        for name in self._ROWS[1:]:
            v = getattr(self, name)
            if v is not None and len(v) != n:
                raise ValueError(f"Trajectory.{name} has {len(v)} rows, q_r has {n}")

    @classmethod
    def from_rows(cls, dt: float, rows) -> "Trajectory":
        """From rows (q_r, dq_r, q_n, dq_n, tau, tau_a, force, resyncs[, tau_joint, f_ext])."""
        cols = list(zip(*rows))
        truth = [np.array(c, float) for c in cols[8:10]]
        return cls(dt, *(np.array(c, float) for c in cols[:7]), np.array(cols[7], int), *truth)

    def rows(self, sl: slice) -> "Trajectory":
        """The rows ``sl`` of every column."""
        return Trajectory(self.dt, *(None if getattr(self, f) is None else getattr(self, f)[sl] for f in self._ROWS))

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
        return self.rows(slice(0, int(jumped[0]) if jumped.size else len(self.q_r)))


def _acted(tr: Trajectory, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(tau_a, tau_c) that acted on the real arm over [k, k+1]: computed at k-1 (the
    one-cycle bus delay), tau_c = the torque sent minus tau_a (after the safety chain: what
    the drives were asked for); zeros before row 0's command arrived."""
    if k == 0:
        z = np.zeros_like(tr.tau_a[0])
        return z, z
    return tr.tau_a[k - 1], tr.tau[k - 1] - tr.tau_a[k - 1]


def w_residual_19(tr: Trajectory, K_P, real, k: int) -> np.ndarray:
    """w of row k as the residual of (19), M_R (s_{k+1} - s_k)/dt + C_R s_k - tau_a(acted),
    with ``real``'s M_R, C_R at the real state: from the trajectory's own differences."""
    S_k, S_1 = (tr.dq_r[j] - tr.dq_n[j] + K_P * (tr.q_r[j] - tr.q_n[j]) for j in (k, k + 1))
    dyn = real.compute(tr.q_r[k], tr.dq_r[k])
    return dyn.M @ (S_1 - S_k) / tr.dt + dyn.C @ S_k - _acted(tr, k)[0]


def w_from_20(tr: Trajectory, K_P, real, nominal, k: int) -> np.ndarray:
    """w of row k from (20), with the sim's truth for the real arm and the controller's
    nominal model for the nominal plant, never the trajectory's differences:

        w = M_R (a_R - a_N) + M_R K_P de_RN + C_R s - tau_a,
        a_R = M_R^-1 (tau_joint + J(q_R)^T f_ext - C_R dq_R - g_R)      (17), the truth
        a_N = M_N^-1 (tau_c + J(q_N)^T f - C_N dq_N - g_N)              (18), the model

    ``real``: the true plant's rigid body (its M_R, C_R, g_R, J at the real state);
    ``nominal``: the controller's model (at the logged nominal state); tau_joint and f_ext
    the truth's (the drives' torque minus the true friction, the true force: tau_c + tau_a
    + d of (17) with d the friction, the drives' efficiency and the difference of the true
    force from the one the controller used); tau_c, tau_a the ones that acted (_acted), f
    the force the controller used at k. Expanding a_R and a_N gives the paper's (20), w =
    (I - M_R M_N^-1)(tau_c + tau_ext) + M_R K_P de_RN + C_R K_P e_RN + M_R M_N^-1 (C_N dq_N
    + g_N) - C_R dq_N - g_R + d (the printed (20) leaves tau_ext in d and writes dq_N as dq_D
    - de_DN). The controller's claim that its nominal plant obeys (18) with the same tau_c
    as the arm, and that tau_a is (24), is not in w: it is what (25) then tests."""
    if tr.tau_joint is None or tr.f_ext is None:
        raise ValueError("w_from_20 needs the sim's truth: a Trajectory with tau_joint and f_ext")
    k_task = nominal.task_dim
    tau_a, tau_c = _acted(tr, k)
    R = real.compute(tr.q_r[k], tr.dq_r[k])
    a_r = real.forward_dynamics(tr.q_r[k], tr.dq_r[k], tr.tau_joint[k] + R.J.T @ tr.f_ext[k][:k_task])
    J_n = nominal.jacobian(tr.q_n[k])
    a_n = nominal.forward_dynamics(tr.q_n[k], tr.dq_n[k], tau_c + J_n.T @ tr.force[k][:k_task])
    de, e = tr.dq_r[k] - tr.dq_n[k], tr.q_r[k] - tr.q_n[k]
    return R.M @ (a_r - a_n + K_P * de) + R.C @ (de + K_P * e) - tau_a


def l2_gain_25(tr: Trajectory, K_P, K_a, gamma, real, nominal, start: int = 0) -> dict:
    """(25) from row ``start``: lhs = int x'Qx + tau_a'R tau_a dt with Q (31), R (28) of the
    given gains (the configured ones: a controller that runs with others fails), rhs =
    gamma^2 int w'w dt with w from (20) (:func:`w_from_20`), and the same rhs with w the
    residual of (19) (``rhs_19``, :func:`w_residual_19`) with ``mismatch`` = int |w_20 -
    w_19|^2 / int |w_20|^2: how far the loop is from the system (18)-(19) the theorem is
    about (a few 1e-3 on a correct loop: the drives' current loop and the interval's
    friction, which the truth gives at the SYNCs only). x(0) = 0 when the nominal plant
    starts at the measured state."""
    gain = K_a + 1.0 / gamma ** 2
    dt = tr.dt
    lhs = rhs = rhs_19 = diff = 0.0
    for k in range(start, len(tr.q_r) - 1):
        e, de, ta = tr.q_r[k] - tr.q_n[k], tr.dq_r[k] - tr.dq_n[k], tr.tau_a[k]
        w20, w19 = w_from_20(tr, K_P, real, nominal, k), w_residual_19(tr, K_P, real, k)
        lhs += dt * (e @ (K_P ** 2 * K_a * e) + de @ (K_a * de) + ta @ (ta / gain))
        rhs += dt * gamma ** 2 * (w20 @ w20)
        rhs_19 += dt * gamma ** 2 * (w19 @ w19)
        diff += dt * gamma ** 2 * ((w20 - w19) @ (w20 - w19))
    return dict(lhs=lhs, rhs=rhs, rhs_19=rhs_19, mismatch=diff / rhs if rhs > 0 else float("nan"),
                rows=len(tr.q_r) - 1 - start)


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


def port_balance(q: np.ndarray, dq: np.ndarray, f: np.ndarray, arm, K, p_desired) -> dict:
    """Passivity at the physical port (f, pdot): the energy the environment supplies through
    the end effector, int f . pdot dt, against the storage of the impedance the arm is to
    realize,

        S = 1/2 dq^T M(q) dq + U_g(q) + 1/2 e^T K e,   e = p(q) - p_D (task rows),

    ``arm``'s M, potential energy U_g and p at the rows' states (q, dq at the start of each
    interval; f the force held over it, so the supply of [k, k+1] is f_k . (p(q_{k+1}) -
    p(q_k)) exactly). A passive closed loop has S(t) - S(0) <= int_0^t f . pdot for every t;
    ``gap`` is the largest excess over t (energy in the storage the environment did not
    supply), ``gross`` the sum of |supply| per interval (the scale a tolerance is relative
    to), ``supplied`` and ``stored`` the totals."""
    import pinocchio as pin
    k = arm.task_dim
    S, P = [], []
    for qi, dqi in zip(q, dq):
        d = arm.compute(qi, dqi)
        e = d.p[:k] - np.asarray(p_desired, float)[:k]
        S.append(0.5 * dqi @ d.M @ dqi + pin.computePotentialEnergy(arm.model, arm.data, qi) + 0.5 * e @ (K * e))
        P.append(d.p[:k])
    S, P = np.array(S), np.array(P)
    supply = np.einsum("ij,ij->i", np.asarray(f, float)[:-1, :k], np.diff(P, axis=0))
    excess = (S[1:] - S[0]) - np.cumsum(supply)
    return dict(gap=float(max(0.0, excess.max())), gross=float(np.abs(supply).sum()),
                supplied=float(supply.sum()), stored=float(S[-1] - S[0]), rows=len(S))
