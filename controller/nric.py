"""The whole control law of one cycle: impedance on the nominal plant + NRIC (paper III).

``ImpedanceController.compute(measured, period_s) -> (Command, Internals)`` is pure: it
reads no clock and does no I/O; the period is an argument. With NRIC on (Fig. 1):

1. The nominal plant (18), M_N ddq_N + C_N dq_N + g_N = tau_ext + tau_c, is integrated over
   the last period inside the controller, driven by the impedance torque and by the
   measured external torque tau_ext = J(q_N)^T f (tared F/T force), both held over the
   period as sampled at its start (zero-order hold, as the real arm sees them).
   J(q_N), not J(q_R): (18) is written entirely in the nominal coordinates, and with
   J(q_N) the nominal plant realizes the impedance (5) in its own task space exactly; the
   auxiliary input then makes the real arm follow it. (tests/test_control_law.py checks
   that the nominal plant alone realizes (5) with this choice.)
2. tau_c is computed from the nominal state with the configured law (5), (7) or (10).
3. tau_a = -(K_a + I/gamma^2)(de_RN + K_P e_RN), e_RN = q_R - q_N (24); tau = tau_c + tau_a.

Delay matching: over the bus the torque computed from the state sampled at SYNC k acts on
the real arm from SYNC k+1 on. With ``delay_matched`` the nominal plant is integrated over
[k, k+1] with the impedance torque the real arm actually receives in that interval (the
one computed at k-1), so e_RN compares like with like; otherwise the nominal plant gets
tau_c(k) at once and leads the real arm by one period.

Anti-windup: the safety chain reports the torque it actually sent (``commit``). The
nominal plant is then driven by the impedance part the arm received, tau_sent - tau_a,
instead of tau_c: when the drives saturate, the nominal plant does not run away from the
real arm. As a last resort, if |e_RN| exceeds ``resync_rad`` on any joint the nominal
state is reset to the measured one (counted in ``resyncs``).

Late and stale cycles (real time): ``period_s`` is the real time since the last SYNC
(``controller.daemon.SampleClock``), so after a late cycle the nominal plant is integrated
over as long as the arm moved, with the command the drives held all that time. A joint
whose sample is stale (``Measured.age_s`` > 0: the master re-used its last TPDO) takes the
tau_a of its last fresh sample, decaying with the loop's time constant M_N,ii / (K_a +
1/gamma^2) over the sample's age: compared with the nominal state of now, a repeated sample
is an e_RN of -dq_R x age that grows every cycle, and (24) would push the arm along its
motion harder every cycle (docs/TUNING.md, "Late and stale cycles").

With NRIC off, tau = tau_c computed from the real (measured) state.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numba import njit

from controller.api import Command, Controller, EePose, Internals, JointState, Measured
from controller.impedance import (
    ImpedanceGains, NullspaceBasis, law5_kernel, law7_kernel, law10_kernel, law_nonredundant,
    law_parameterization, law_projection,
)
from controller.nominal_model import NominalModel, chain_dynamics
from scenario.chain import chain_kinematics


@dataclass(frozen=True)
class NricGains:
    gamma: float
    K_a: np.ndarray
    """K of (24), diagonal, per joint [N m s/rad]"""
    K_P: np.ndarray
    """K_P of s = de_RN + K_P e_RN, diagonal [1/s]"""

    def __post_init__(self):
        object.__setattr__(self, "gain", self.K_a + 1.0 / self.gamma ** 2)

    gain: np.ndarray = field(init=False, repr=False)
    """K_a + I/gamma^2, diagonal [N m s/rad] (computed once)"""


@njit(cache=True)
def _aux_input(q_r, dq_r, q_n, dq_n, K_P, gain):
    """(e_RN, tau_a) of (24): e_RN = q_R - q_N, s = de_RN + K_P e_RN (19),
    tau_a = -(K_a + I/gamma^2) s."""
    e_rn = q_r - q_n
    return e_rn, -gain * ((dq_r - dq_n) + K_P * e_rn)


LAWS = ("nonredundant", "projection", "parameterization")
"""The laws (5), (7), (10), in the order of the compiled step's ``law`` index."""


@njit(cache=True)
def _law_step(R0, p0, axis, mass, lever, inertia, armature, a0, ee_joint, ee_R, ee_p, k,
              law, p_desired, K, D, passive, D_n, K_n, q_rest, posture, a_idx, b_idx,
              K_P, gain, resync_rad, check, q_r, dq_r, age, q_n, dq_n, tau_a_fresh, e_rn_fresh):
    """The compiled path of :meth:`ImpedanceController.compute` after the nominal plant's
    step, in one call (the reference is the Python below it, term for term): the resync
    check (with ``check``; q_n, dq_n reset in place), the nominal model's terms at (q_N,
    dq_N), tau_c by the law, e_RN and tau_a of (19), (24) with the stale joints' decayed
    hold (tau_a_fresh, e_rn_fresh updated in place), the measured pose.

    Returns (out, J(q_N), resynced): out holds tau, tau_c, tau_a, e_RN (n each), then p_N,
    pdot_N, p_R, pdot_R (3 each, task rows padded with zeros)."""
    n = q_r.shape[0]
    resynced = False
    if check:
        for j in range(n):  # a stale joint's old sample against the nominal state says nothing
            if not age[j] > 0.0 and not abs(q_r[j] - q_n[j]) <= resync_rad:  # also true for NaN
                resynced = True
        if resynced:
            q_n[:] = q_r
            dq_n[:] = dq_r
    M, C, Cdq, g, J, Jdot, Jdot_dq, p, pdot, M_inv, Lam = chain_dynamics(
        R0, p0, axis, mass, lever, inertia, armature, a0, ee_joint, ee_R, ee_p, q_n, dq_n, k)
    if law == 0:
        tau_c = law5_kernel(Lam, J, M_inv, g, Cdq, Jdot_dq, p, pdot, p_desired, K, D, passive)
    elif law == 1:
        tau_c = law7_kernel(Lam, J, M_inv, g, Cdq, Jdot_dq, p, pdot, p_desired, K, D, passive, q_n, dq_n, D_n,
                            K_n, q_rest, posture)
    else:
        tau_c = law10_kernel(Lam, J, M_inv, g, Cdq, Jdot_dq, p, pdot, p_desired, K, D, passive, M, C, Jdot, dq_n,
                             D_n, a_idx, b_idx)
    out = np.zeros(4 * n + 12)
    for j in range(n):
        e = q_r[j] - q_n[j]  # (19), (24)
        ta = -gain[j] * ((dq_r[j] - dq_n[j]) + K_P[j] * e)
        if age[j] > 0.0:  # the last fresh sample's tau_a, decayed over the sample's age
            ta = tau_a_fresh[j] * np.exp(-age[j] / (M[j, j] / gain[j]))
            e = e_rn_fresh[j]
        else:
            tau_a_fresh[j] = ta
            e_rn_fresh[j] = e
        out[j] = tau_c[j] + ta
        out[n + j] = tau_c[j]
        out[2 * n + j] = ta
        out[3 * n + j] = e
    _, p_r, J6 = chain_kinematics(R0, p0, axis, ee_joint, ee_R, ee_p, q_r)
    b = 4 * n
    for r in range(3):
        out[b + r] = p[r]
        out[b + 6 + r] = p_r[r]
    for r in range(k):
        out[b + 3 + r] = pdot[r]
        acc = 0.0
        for j in range(n):
            acc += J6[r, j] * dq_r[j]
        out[b + 9 + r] = acc
    return out, J, resynced


def pad3(v: np.ndarray) -> np.ndarray:
    """A task vector (2 components for the planar arm, 3 for the LWA3) as 3 components, z = 0 where absent."""
    out = np.zeros(3)
    out[:v.size] = v
    return out


class ImpedanceController(Controller):
    def __init__(self, model: NominalModel, law: str, gains: ImpedanceGains, nric: NricGains | None, *,
                 delay_matched: bool = True, p_desired: np.ndarray | None = None,
                 resync_rad: float = 0.3, max_substep_s: float = 1e-3):
        if law not in LAWS:
            raise ValueError(f"unknown law {law!r}: expected nonredundant, projection or parameterization")
        if gains.K_n and law != "projection":
            raise ValueError(f"a null-space posture stiffness K_n needs law projection (7), not {law}")
        self.model = model
        self.law = law
        self.gains = gains
        self.nric = nric
        self.delay_matched = delay_matched
        self.p_desired_cfg = None if p_desired is None else np.asarray(p_desired, float)
        self.resync_rad = resync_rad
        self.max_substep_s = max_substep_s
        self.basis = NullspaceBasis(model.nq, model.task_dim) if law == "parameterization" else None
        self.p_desired: np.ndarray | None = None
        self.q_n = self.dq_n = None
        self._J_n: np.ndarray | None = None
        self.q_rest: np.ndarray | None = None
        self.resyncs = 0
        self._tau_a_fresh = np.zeros(model.nq)
        """tau_a (24) of each joint's last fresh sample [N m] (held while its sample is stale)"""
        self._e_rn_fresh = np.zeros(model.nq)
        self._u_hist: list[np.ndarray] = []  # committed impedance torques, oldest first
        self._last: Command | None = None
        # the compiled step's constant arguments
        self._law = LAWS.index(law)
        self._posture = bool(gains.K_n)  # K_n of (7) towards q_rest (set at reset)
        self._no_age = np.zeros(model.nq)
        self._basis_idx = (np.zeros(0, np.int64), np.zeros(0, np.int64))
        """(a, b) of law (10)'s joint partition (chosen at reset)"""

    @classmethod
    def from_config(cls, cfg, model: NominalModel, *, nric: bool | None = None) -> "ImpedanceController":
        """From a scenario's ``controller`` section (``nric`` overrides ``nric.enabled``)."""
        imp = cfg.impedance
        gains = ImpedanceGains(K=np.array(imp.stiffness), D=np.array(imp.damping),
                               D_n=imp.nullspace_damping, passive=cfg.passive,
                               K_n=imp.nullspace_stiffness)
        on = cfg.nric.enabled if nric is None else nric
        ng = NricGains(cfg.nric.gamma, np.array(cfg.nric.k_aux), np.array(cfg.nric.k_p)) if on else None
        return cls(model, cfg.law, gains, ng, delay_matched=cfg.nric.delay_matched,
                   p_desired=imp.position_desired)

    # ------------------------------------------------------------------
    def reset(self, meas: Measured) -> None:
        """Start: the nominal plant at the measured state; p_D = FK(q) unless configured."""
        self.q_n = np.array(meas.q, float)
        self.dq_n = np.array(meas.dq, float)
        self._J_n = None
        self.q_rest = self.q_n.copy()  # the null-space posture K_n of (7) holds
        self.p_desired = (self.p_desired_cfg.copy() if self.p_desired_cfg is not None
                          else self.model.ee_position(self.q_n))
        if self.law == "parameterization":  # the null-space basis of (10), well posed at the start pose
            self.basis = NullspaceBasis.best_for(self.model.jacobian(self.q_n))
            self._basis_idx = (self.basis.a_idx, self.basis.b_idx)
        self._u_hist = [np.zeros(self.model.nq)]  # what acted before the first command
        self._tau_a_fresh = np.zeros(self.model.nq)
        self._e_rn_fresh = np.zeros(self.model.nq)
        self._f_prev = np.asarray(meas.force, float)
        self._last = None
        self.resyncs = 0

    def restart(self) -> None:
        """Forget the nominal plant: the next :meth:`compute` starts from the measured state
        (after a warm-up, or when control resumes)."""
        self.q_n = self.dq_n = None
        self._J_n = None

    def _tau_c(self, q, dq) -> tuple[np.ndarray, object]:
        dyn = self.model.compute(q, dq)
        if self.law == "projection":
            return law_projection(dyn, self.p_desired, self.gains, self.q_rest), dyn
        if self.law == "parameterization":
            return law_parameterization(dyn, self.p_desired, self.gains, self.basis), dyn
        return law_nonredundant(dyn, self.p_desired, self.gains), dyn

    def _advance_nominal(self, u: np.ndarray, force: np.ndarray, period_s: float) -> None:
        """Integrate (18) over one period with the impedance torque u held (semi-implicit
        Euler, :meth:`NominalModel.integrate`)."""
        n = max(1, math.ceil(period_s / self.max_substep_s - 1e-9))
        h = period_s / n
        # tau_ext = J(q_N)^T f, held over the period like the force sample itself; J(q_N) at
        # the interval's start is the one the law used there (cached), else computed
        J = self._J_n if self._J_n is not None else self.model.jacobian(self.q_n)
        tau = u + J.T @ force[:self.model.task_dim]
        self.q_n, self.dq_n = self.model.integrate(self.q_n, self.dq_n, tau, h, n)

    def compute(self, meas: Measured, period_s: float) -> tuple[Command, Internals]:
        if self.q_n is None:
            self.reset(meas)
        q_r, dq_r = np.asarray(meas.q, float), np.asarray(meas.dq, float)
        if self.nric is not None and self.model.compiled:
            return self._compute_compiled(meas, q_r, dq_r, period_s)
        if self.nric is None:
            tau_c, dyn = self._tau_c(q_r, dq_r)
            cmd = Command(tau_c, tau_c, np.zeros_like(tau_c))
            pose = EePose(dyn.p, pad3(dyn.pdot), self.p_desired)
            self._last = cmd
            return cmd, Internals(JointState(q_r, dq_r), pose, pose, np.zeros_like(q_r), 0)
        stale = meas.stale()
        if self._last is not None:
            # the interval [k-1, k] just ended: what did the nominal plant receive in it?
            # (the drives latch at SYNC: whatever its length, the command latched at SYNC
            # k-1, i.e. computed at k-2, acted over all of it)
            u = self._u_hist[-2] if self.delay_matched and len(self._u_hist) >= 2 else self._u_hist[-1]
            # the force sampled at k-1, held over [k-1, k] like the torque (zero-order hold),
            # for the interval's real length period_s: after a late cycle the real arm moved
            # for longer than one period, and so must the nominal plant (18), or it lags the
            # arm by the lost time and e_RN reads the arm's motion as an error
            self._advance_nominal(u, self._f_prev, period_s)
            # a stale joint's old sample against the nominal state of now says nothing
            gap = np.where(stale, 0.0, q_r - self.q_n)
            if not np.abs(gap).max() <= self.resync_rad:  # also true for NaN
                self.q_n, self.dq_n = q_r.copy(), dq_r.copy()
                self._J_n = None
                self.resyncs += 1
        self._f_prev = np.asarray(meas.force, float)
        tau_c, dyn_n = self._tau_c(self.q_n, self.dq_n)
        self._J_n = dyn_n.J  # J(q_N(k)): the start of the next interval
        e_rn, tau_a = _aux_input(q_r, dq_r, self.q_n, self.dq_n, self.nric.K_P, self.nric.gain)  # (19), (24)
        if stale.any():
            # a stale joint's q_R, dq_R are the values of an earlier SYNC: against the
            # nominal state of now they read as e_RN = -dq_R x age, a lag that grows every
            # cycle, and (24) would push the real arm along its motion harder every cycle
            # (energy in, the one-sided ramp of a stale stretch). No new measurement, no
            # new feedback: the joint takes the tau_a of its last fresh sample ((24) at the
            # sample's time, e_RN compared like with like), decayed as s would have decayed
            # under it, ds/dt = -(G/M_ii) s: held at full size for the whole stretch (up to
            # the stale-TPDO time, many times M/G), the correction of one period would be
            # applied many times over and overshoot. M_N,ii (without the rotor inertia the
            # controller does not know) makes the decay fast rather than slow. The nominal
            # plant runs on.
            tau_ms = np.diag(dyn_n.M) / self.nric.gain  # M_N,ii / (K_a + 1/gamma^2) [s]
            age = np.asarray(meas.age_s, float)
            tau_a[stale] = self._tau_a_fresh[stale] * np.exp(-age[stale] / tau_ms[stale])
            e_rn[stale] = self._e_rn_fresh[stale]
        fresh = ~stale
        self._tau_a_fresh[fresh], self._e_rn_fresh[fresh] = tau_a[fresh], e_rn[fresh]
        cmd = Command(tau_c + tau_a, tau_c, tau_a)
        self._last = cmd
        self._u_hist = [self._u_hist[-1], tau_c]
        p_r, J_r = self.model.kinematics(q_r)
        return cmd, Internals(JointState(self.q_n.copy(), self.dq_n.copy()),
                              EePose(p_r, pad3(J_r @ dq_r), self.p_desired),
                              EePose(dyn_n.p, pad3(dyn_n.pdot), self.p_desired), e_rn, self.resyncs)

    def _compute_compiled(self, meas: Measured, q_r: np.ndarray, dq_r: np.ndarray,
                          period_s: float) -> tuple[Command, Internals]:
        """:meth:`compute` with NRIC on a compiled nominal model: the nominal plant's step
        (:meth:`_advance_nominal`, one call) and :func:`_law_step` (one call)."""
        m, nric = self.model, self.nric
        n = m.nq
        check = self._last is not None
        if check:  # the interval [k-1, k] that just ended, as in the reference below
            u = self._u_hist[-2] if self.delay_matched and len(self._u_hist) >= 2 else self._u_hist[-1]
            self._advance_nominal(u, self._f_prev, period_s)
        self._f_prev = np.asarray(meas.force, float)
        if self._law == 0 and m.task_dim != n:
            raise ValueError(f"law (5) needs a square Jacobian, got {(m.task_dim, n)}: use (7) or (10)")
        age = self._no_age if meas.age_s is None else np.asarray(meas.age_s, float)
        g, basis = self.gains, self._basis_idx
        out, self._J_n, resynced = _law_step(
            *m.kernel_args, m.task_dim, self._law, self.p_desired, g.K, g.D, g.passive, float(g.D_n), float(g.K_n),
            self.q_rest, self._posture, basis[0], basis[1], nric.K_P, nric.gain, self.resync_rad, check,
            q_r, dq_r, age, self.q_n, self.dq_n, self._tau_a_fresh, self._e_rn_fresh)
        if resynced:
            self.resyncs += 1
        tau_c = out[n:2 * n]
        cmd = Command(out[:n], tau_c, out[2 * n:3 * n])
        self._last = cmd
        self._u_hist = [self._u_hist[-1], tau_c]
        b = 4 * n
        return cmd, Internals(JointState(self.q_n.copy(), self.dq_n.copy()),
                              EePose(out[b + 6:b + 9], out[b + 9:b + 12], self.p_desired),
                              EePose(out[b:b + 3], out[b + 3:b + 6], self.p_desired), out[3 * n:b], self.resyncs)

    def commit(self, tau_sent: np.ndarray) -> None:
        """Anti-windup: the safety chain tells what it actually sent this cycle."""
        if self.nric is None or self._last is None:
            return
        self._u_hist[-1] = np.asarray(tau_sent, float) - self._last.tau_a
