"""The safety chain, applied to every command before it is sent (libfranka style).

Order: (1) finite check of the measured state and the command, (2) joint position and
velocity limits (read from the nodes at bring-up) -> a stop reason (the caller quick-stops
and logs it); (3) saturation to the joint torque limits and (4) rate limiting clip the
command and are counted; what was actually sent goes back to the NRIC anti-windup
(``ImpedanceController.commit``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class JointLimits:
    node_ids: tuple[int, ...]
    tau_max: np.ndarray
    """torque limit per joint [N m] (rated torque x the configured fraction)"""
    q_min: np.ndarray
    """software position limits [rad]"""
    q_max: np.ndarray
    dq_max: np.ndarray
    """velocity limits [rad/s]"""

    @classmethod
    def from_joints(cls, joints, torque_fraction: float = 1.0) -> "JointLimits":
        return cls(tuple(j.node_id for j in joints),
                   np.array([j.rated_torque for j in joints]) * torque_fraction,
                   np.array([j.position_min for j in joints]), np.array([j.position_max for j in joints]),
                   np.array([j.velocity_max for j in joints]))


@dataclass(frozen=True)
class SafetyResult:
    tau: np.ndarray
    """the torque to send [N m]"""
    saturated: int
    """joints clipped to their torque limit this cycle"""
    rate_limited: int
    """joints clipped by the rate limit this cycle"""
    stop: str | None
    """why the arm must stop now (None: fine)"""


@dataclass
class SafetyCounters:
    saturated: int = 0
    rate_limited: int = 0
    stops: list[str] = field(default_factory=list)


class SafetyChain:
    def __init__(self, limits: JointLimits, rate_limit_nm_s: float):
        self.limits = limits
        self.rate = float(rate_limit_nm_s)
        self.prev: np.ndarray | None = None
        self.counters = SafetyCounters()

    def _stop(self, reason: str, n: int) -> SafetyResult:
        self.counters.stops.append(reason)
        return SafetyResult(np.zeros(n), 0, 0, reason)

    def apply(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, period_s: float) -> SafetyResult:
        L = self.limits
        n = tau.size
        for name, v in (("measured position", q), ("measured velocity", dq), ("torque command", tau)):
            bad = ~np.isfinite(v)
            if bad.any():
                i = int(np.argmax(bad))
                return self._stop(f"non-finite {name} on joint {L.node_ids[i]} ({v[i]})", n)
        out = (q < L.q_min) | (q > L.q_max)
        if out.any():
            i = int(np.argmax(out))
            return self._stop(f"joint {L.node_ids[i]} position {q[i]:.4f} rad outside its limits "
                              f"[{L.q_min[i]:.4f}, {L.q_max[i]:.4f}] rad", n)
        fast = np.abs(dq) > L.dq_max
        if fast.any():
            i = int(np.argmax(fast))
            return self._stop(f"joint {L.node_ids[i]} velocity {dq[i]:.3f} rad/s beyond its limit "
                              f"{L.dq_max[i]:.3f} rad/s", n)
        sat = np.clip(tau, -L.tau_max, L.tau_max)
        n_sat = int(np.count_nonzero(sat != tau))
        out_tau = sat
        n_rate = 0
        if self.prev is not None:
            step = self.rate * period_s
            lim = np.clip(sat, self.prev - step, self.prev + step)
            n_rate = int(np.count_nonzero(lim != sat))
            out_tau = lim
        self.prev = out_tau
        self.counters.saturated += n_sat
        self.counters.rate_limited += n_rate
        return SafetyResult(out_tau, n_sat, n_rate, None)
