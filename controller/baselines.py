"""Baselines against NRIC: the usual answers to joint friction, with the same impedance law.

Both run the scenario's law (5), (7) or (10) on the measured state, as impedance control
alone does (``ImpedanceController`` with NRIC off), and add one compensation torque; like
every controller here they are pure and clock-free (the period is an argument).

- ``DisturbanceObserver`` (``dob``): a joint-space disturbance observer with the nominal
  inertia. The plant is M ddq + C dq + g = tau + J^T f + tau_d; the observer estimates the
  lumped disturbance tau_d (friction and every model error) as
  tau_d_hat = Q(s) [M_N(q) ddq + C_N(q, dq) dq + g_N(q) - tau_acted - J(q)^T f],
  Q a first-order low-pass of bandwidth ``bandwidth_hz`` (its discrete form
  z_k = z_{k-1} + alpha (u_k - z_{k-1}), alpha = 1 - exp(-2 pi f_Q T)), ddq the backward
  difference of the measured dq, and tau_acted the torque that acted over the last period
  (with the bus' one-period delay: the one computed a period before it, as NRIC's delay
  matching). The command is tau = tau_c - tau_d_hat.
- ``FrictionFeedforward`` (``friction_ff``): model-based friction compensation from a
  nominal friction model of the controller's own (``controller.friction_ff``: Coulomb and
  viscous per joint, joint side), with its own error against the truth:
  tau = tau_c + F_c tanh(dq / v_eps) + F_v dq (the tanh keeps the Coulomb term from
  chattering at rest; it cannot supply the breakaway torque, which is the point).

The compensation torque is logged as ``tau_a`` of ``/arm/command`` (tau = tau_c + tau_a), so
that the same tools read it for every compensation.
"""
from __future__ import annotations

import math

import numpy as np

from controller.api import Command, EePose, Internals, JointState, Measured
from controller.nominal_model import NominalModel
from controller.nric import ImpedanceController, pad3
from scenario import COMPENSATIONS as _COMPENSATIONS


class _CompensatedImpedance(ImpedanceController):
    """The scenario's impedance law on the measured state plus ``_compensation``."""

    def __init__(self, model: NominalModel, law: str, gains, **kw):
        super().__init__(model, law, gains, None, **kw)

    def _compensation(self, q: np.ndarray, dq: np.ndarray, force: np.ndarray, dyn, period_s: float,
                      stale: np.ndarray | None = None) -> np.ndarray:
        """``period_s``: the real time since the last SYNC [s]; ``stale``: the joints whose
        sample is an earlier cycle's (``Measured.stale``)."""
        raise NotImplementedError  # pragma: no cover - both subclasses define it

    def compute(self, meas: Measured, period_s: float) -> tuple[Command, Internals]:
        if self.q_n is None:
            self.reset(meas)
        q, dq = np.asarray(meas.q, float), np.asarray(meas.dq, float)
        tau_c, dyn = self._tau_c(q, dq)
        tau_a = self._compensation(q, dq, np.asarray(meas.force, float), dyn, period_s, meas.stale())
        cmd = Command(tau_c + tau_a, tau_c, tau_a)
        self._last = cmd
        pose = EePose(dyn.p, pad3(dyn.pdot), self.p_desired)
        return cmd, Internals(JointState(q, dq), pose, pose, np.zeros_like(q), 0)


class DisturbanceObserver(_CompensatedImpedance):
    def __init__(self, model: NominalModel, law: str, gains, *, bandwidth_hz: float, delay_matched: bool = True,
                 **kw):
        if not bandwidth_hz > 0:
            raise ValueError(f"the disturbance observer's Q-filter bandwidth must be > 0 Hz, got {bandwidth_hz}")
        super().__init__(model, law, gains, **kw)
        self.bandwidth_hz = float(bandwidth_hz)
        self.delay_matched = delay_matched
        self._dq_prev: np.ndarray | None = None
        self._f_prev: np.ndarray | None = None
        self._d_hat: np.ndarray | None = None
        self._dt_since = 0.0
        """time [s] between the last fresh sample and the cycle before this one (stale cycles)"""
        self._sent: list[np.ndarray] = []  # committed torques, oldest first (the last two)

    @classmethod
    def from_config(cls, cfg, model: NominalModel, **_) -> "DisturbanceObserver":
        return cls(model, cfg.law, _gains(cfg), bandwidth_hz=cfg.dob.bandwidth_hz,
                   delay_matched=cfg.nric.delay_matched, p_desired=cfg.impedance.position_desired)

    def reset(self, meas: Measured) -> None:
        super().reset(meas)
        n = self.model.nq
        self._dq_prev, self._f_prev = None, None
        self._dt_since = 0.0
        self._d_hat = np.zeros(n)
        self._sent = [np.zeros(n), np.zeros(n)]  # nothing acted before the first command

    def restart(self) -> None:
        super().restart()
        self._dq_prev = None
        self._dt_since = 0.0

    def _compensation(self, q, dq, force, dyn, period_s, stale=None):
        if stale is not None and stale.any():
            # a repeated sample has no acceleration in it (ddq 0, then the whole change
            # at once over one interval): the estimate is held and the next fresh sample
            # is differenced against the last fresh one over the real time between them
            self._dt_since += period_s
            return -self._d_hat
        dt = period_s + self._dt_since
        self._dt_since = 0.0
        if self._dq_prev is not None:
            # the torque that acted over [k-1, k]: computed at k-2 (one period on the bus) or at k-1
            acted = self._sent[-2] if self.delay_matched else self._sent[-1]
            ddq = (dq - self._dq_prev) / dt  # over the real time since the last fresh sample [rad/s^2]
            u = dyn.M @ ddq + dyn.Cdq + dyn.g - acted - dyn.J.T @ self._f_prev[:self.model.task_dim]
            alpha = 1.0 - math.exp(-2.0 * math.pi * self.bandwidth_hz * dt)
            self._d_hat = self._d_hat + alpha * (u - self._d_hat)
        self._dq_prev, self._f_prev = dq.copy(), force.copy()
        return -self._d_hat

    def commit(self, tau_sent: np.ndarray) -> None:
        """What the safety chain actually sent: the observer's input for the period it acts in."""
        self._sent[-1] = np.asarray(tau_sent, float).copy()

    def compute(self, meas: Measured, period_s: float) -> tuple[Command, Internals]:
        cmd, it = super().compute(meas, period_s)
        self._sent = [self._sent[-1], cmd.tau.copy()]  # until commit() says otherwise
        return cmd, it


class FrictionFeedforward(_CompensatedImpedance):
    def __init__(self, model: NominalModel, law: str, gains, *, coulomb, viscous, velocity_eps: float, **kw):
        super().__init__(model, law, gains, **kw)
        n = model.nq
        self.coulomb, self.viscous = np.asarray(coulomb, float), np.asarray(viscous, float)
        for name, v in (("coulomb", self.coulomb), ("viscous", self.viscous)):
            if v.shape != (n,) or not np.all(v >= 0):
                raise ValueError(f"friction feedforward {name}: expected {n} values >= 0 (one per joint), got {v}")
        if not velocity_eps > 0:
            raise ValueError(f"friction feedforward velocity_eps must be > 0 rad/s, got {velocity_eps}")
        self.velocity_eps = float(velocity_eps)

    @classmethod
    def from_config(cls, cfg, model: NominalModel, **_) -> "FrictionFeedforward":
        ff = cfg.friction_ff
        if ff.coulomb is None or ff.viscous is None:
            raise ValueError("compensation friction_ff needs the controller's nominal friction model: "
                             "controller.friction_ff.coulomb and .viscous (one per joint, joint side) are not set")
        return cls(model, cfg.law, _gains(cfg), coulomb=ff.coulomb, viscous=ff.viscous,
                   velocity_eps=ff.velocity_eps, p_desired=cfg.impedance.position_desired)

    def _compensation(self, q, dq, force, dyn, period_s, stale=None):
        return self.coulomb * np.tanh(dq / self.velocity_eps) + self.viscous * dq


def _gains(cfg):
    from controller.impedance import ImpedanceGains
    imp = cfg.impedance
    return ImpedanceGains(K=np.array(imp.stiffness), D=np.array(imp.damping), D_n=imp.nullspace_damping,
                          passive=cfg.passive, K_n=imp.nullspace_stiffness)


COMPENSATIONS = _COMPENSATIONS
"""The values of ``--compensation`` (DESIGN 3.5), as the scenario schema names them."""


def controller_factory(cfg, compensation: str):
    """A factory from the nominal model to the controller of ``compensation`` with the
    scenario's ``controller`` section ``cfg``: ``nric`` (ImpedanceController with NRIC),
    ``none`` (impedance control alone), ``dob``, ``friction_ff`` (this module). Bad names
    and missing parameters fail here, before a run starts."""
    if compensation not in COMPENSATIONS:
        raise ValueError(f"unknown compensation {compensation!r}: expected one of {', '.join(COMPENSATIONS)}")
    if compensation == "friction_ff" and (cfg.friction_ff.coulomb is None or cfg.friction_ff.viscous is None):
        raise ValueError("compensation friction_ff needs the controller's nominal friction model: "
                         "controller.friction_ff.coulomb and .viscous (one per joint, joint side) are not set")
    cls = {"dob": DisturbanceObserver, "friction_ff": FrictionFeedforward}.get(compensation)
    if cls is None:
        on = compensation == "nric"
        return lambda model: ImpedanceController.from_config(cfg, model, nric=on)
    return lambda model: cls.from_config(cfg, model)
