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
  friction model of the controller's own (``controller.friction_ff``, joint side, per
  joint: Coulomb F_c and viscous F_v, optionally breakaway F_s and Stribeck velocity v_s,
  e.g. identified by ``hil friction-fit``), with its own error against the truth, times
  ``scale``: tau = tau_c + scale [tanh(dq / v_eps) (F_c + (F_s - F_c) exp(-(dq / v_s)^2))
  + F_v dq] (the tanh keeps the Coulomb term from chattering at rest; a feed-forward of
  the velocity cannot supply the breakaway torque at rest, which is the point).

``FrictionExcitation`` is no compensation: the joint-space run that friction is identified
from (``hil.friction_fit``), slow constant-velocity sweeps of every joint at once.

The compensation torque is logged as ``tau_a`` of ``/arm/command`` (tau = tau_c + tau_a), so
that the same tools read it for every compensation.
"""
from __future__ import annotations

import math

import numpy as np

from controller.api import Command, Controller, EePose, Internals, JointState, Measured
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
    def __init__(self, model: NominalModel, law: str, gains, *, coulomb, viscous, velocity_eps: float,
                 stiction=None, stribeck_velocity=None, scale: float = 1.0, **kw):
        super().__init__(model, law, gains, **kw)
        n = model.nq
        self.coulomb, self.viscous = np.asarray(coulomb, float), np.asarray(viscous, float)
        self.stiction = self.coulomb if stiction is None else np.asarray(stiction, float)
        self.stribeck_velocity = np.ones(n) if stribeck_velocity is None else np.asarray(stribeck_velocity, float)
        for name, v in (("coulomb", self.coulomb), ("viscous", self.viscous), ("stiction", self.stiction)):
            if v.shape != (n,) or not np.all(v >= 0):
                raise ValueError(f"friction feedforward {name}: expected {n} values >= 0 (one per joint), got {v}")
        if self.stribeck_velocity.shape != (n,) or not np.all(self.stribeck_velocity > 0):
            raise ValueError(f"friction feedforward stribeck_velocity: expected {n} values > 0 rad/s (one per joint), "
                             f"got {self.stribeck_velocity}")
        if not velocity_eps > 0:
            raise ValueError(f"friction feedforward velocity_eps must be > 0 rad/s, got {velocity_eps}")
        if not scale >= 0:
            raise ValueError(f"friction feedforward scale must be >= 0, got {scale}")
        self.velocity_eps = float(velocity_eps)
        self.scale = float(scale)

    @classmethod
    def from_config(cls, cfg, model: NominalModel, **_) -> "FrictionFeedforward":
        ff = cfg.friction_ff
        if ff.coulomb is None or ff.viscous is None:
            raise ValueError("compensation friction_ff needs the controller's nominal friction model: "
                             "controller.friction_ff.coulomb and .viscous (one per joint, joint side) are not set")
        return cls(model, cfg.law, _gains(cfg), coulomb=ff.coulomb, viscous=ff.viscous,
                   velocity_eps=ff.velocity_eps, stiction=ff.stiction, stribeck_velocity=ff.stribeck_velocity,
                   scale=ff.scale, p_desired=cfg.impedance.position_desired)

    def _compensation(self, q, dq, force, dyn, period_s, stale=None):
        level = self.coulomb + (self.stiction - self.coulomb) * np.exp(-(dq / self.stribeck_velocity) ** 2)
        return self.scale * (level * np.tanh(dq / self.velocity_eps) + self.viscous * dq)


class FrictionExcitation(Controller):
    """The friction identification run (``hil.friction_fit``): every joint follows, from
    its start pose, a velocity of +v for ``half_s`` then -v back, for each v of ``speeds``
    in turn (a slow constant-velocity sweep both ways, back at the start pose after each),
    after ``hold_s`` at rest; then the run finishes. Each change of velocity is a ramp of
    ``ramp_s`` (a step would overshoot the joints' velocity limits at the reversals). The
    tracking law is the joint-space velocity loop of NRIC's gains from the scenario (per
    joint G = K_a + 1/gamma^2, the delay rule of docs/TUNING.md, and its K_P) with the
    nominal gravity and Coriolis terms: tau = g_N + C_N dq + G ((dq_ref - dq) + K_P (q_ref
    - q)), q_ref the integral of dq_ref. Friction is whatever the drives' torque does beyond
    that, which is what the fit reads from the log."""

    def __init__(self, model: NominalModel, gain, k_p, *, speeds=(0.01, 0.02, 0.05, 0.1, 0.2, 0.5),
                 half_s: float = 0.8, hold_s: float = 1.0, ramp_s: float = 0.1):
        self.model = model
        self.gain, self.k_p = np.asarray(gain, float), np.asarray(k_p, float)
        self.speeds = tuple(float(v) for v in speeds)
        if not self.speeds or not all(v > 0 for v in self.speeds):
            raise ValueError(f"friction excitation: expected speeds > 0 rad/s, got {speeds}")
        if not half_s > 0 or not hold_s >= 0 or not 0 < ramp_s <= half_s / 2:
            raise ValueError(f"friction excitation: expected half_s > 0, hold_s >= 0 and 0 < ramp_s <= half_s / 2 "
                             f"[s], got {half_s}, {hold_s}, {ramp_s}")
        self.half_s, self.hold_s, self.ramp_s = float(half_s), float(hold_s), float(ramp_s)
        self.q0: np.ndarray | None = None
        self.q_ref: np.ndarray | None = None
        self.t = 0.0

    @classmethod
    def from_config(cls, cfg, model: NominalModel, **kw) -> "FrictionExcitation":
        return cls(model, np.array(cfg.nric.k_aux) + 1.0 / cfg.nric.gamma ** 2, np.array(cfg.nric.k_p), **kw)

    @property
    def duration_s(self) -> float:
        """The excitation's length after the start [s]."""
        return self.hold_s + 2 * self.half_s * len(self.speeds)

    def velocity(self, t: float) -> float:
        """dq_ref at ``t`` [s] after the start [rad/s], the same for every joint: per speed v
        a trapezoid, 0 -> +v -> -v -> 0, whose integral is 0 (back at the start pose)."""
        k, r = divmod(t - self.hold_s, 2 * self.half_s)
        if t < self.hold_s or k >= len(self.speeds):
            return 0.0
        v, h, ramp = self.speeds[int(k)], self.half_s, self.ramp_s
        shape = np.interp(r, [0.0, ramp, h - ramp, h + ramp, 2 * h - ramp, 2 * h], [0.0, 1.0, 1.0, -1.0, -1.0, 0.0])
        return float(v * shape)

    def restart(self) -> None:
        self.q0 = None

    def compute(self, meas: Measured, period_s: float) -> tuple[Command, None]:
        if self.q0 is None:
            self.q0, self.t = np.array(meas.q, float), 0.0
            self.q_ref = self.q0.copy()
        else:  # the reference moves on by the interval just ended (trapezoidal rule)
            v0 = self.velocity(self.t)
            self.t += period_s
            self.q_ref = self.q_ref + 0.5 * (v0 + self.velocity(self.t)) * period_s
        q, dq = np.asarray(meas.q, float), np.asarray(meas.dq, float)
        dyn = self.model.compute(q, dq)
        tau = dyn.g + dyn.Cdq + self.gain * ((self.velocity(self.t) - dq) + self.k_p * (self.q_ref - q))
        return Command(tau, tau, np.zeros_like(tau), finished=self.t >= self.duration_s), None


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
