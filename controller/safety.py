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
from numba import njit

# what the compiled check found (its first return value)
_OK, _NONFINITE_Q, _NONFINITE_DQ, _NONFINITE_TAU, _Q_LIMIT, _DQ_LIMIT = range(6)


@njit(cache=True)
def _check_and_limit(q, dq, tau, q_min, q_max, dq_max, tau_max, prev, has_prev, step, out):
    """Steps (1)-(4) in one compiled pass (on 3-7 joints numpy's per-call cost was most of
    the chain's): (what stopped it or _OK, on which joint, joints saturated, joints rate
    limited); ``out`` receives the torque to send when nothing stopped it."""
    n = tau.size
    for j in range(n):  # (1) finite, in the order measured position, velocity, command
        if not np.isfinite(q[j]):
            return _NONFINITE_Q, j, 0, 0
    for j in range(n):
        if not np.isfinite(dq[j]):
            return _NONFINITE_DQ, j, 0, 0
    for j in range(n):
        if not np.isfinite(tau[j]):
            return _NONFINITE_TAU, j, 0, 0
    for j in range(n):  # (2) limits
        if q[j] < q_min[j] or q[j] > q_max[j]:
            return _Q_LIMIT, j, 0, 0
    for j in range(n):
        if abs(dq[j]) > dq_max[j]:
            return _DQ_LIMIT, j, 0, 0
    n_sat = 0
    n_rate = 0
    for j in range(n):
        t = min(max(tau[j], -tau_max[j]), tau_max[j])  # (3) saturation
        if t != tau[j]:
            n_sat += 1
        if has_prev:  # (4) rate limit against what was sent last
            r = min(max(t, prev[j] - step), prev[j] + step)
            if r != t:
                n_rate += 1
            t = r
        out[j] = t
    return _OK, 0, n_sat, n_rate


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


def warm_kernels(n: int) -> None:
    """Compile (or load from numba's cache) the chain's kernel for ``n`` joints: the first
    call costs up to a second, which must fall before bring-up, not on a cycle."""
    z = np.zeros(n)
    _check_and_limit(z, z, z, z - 1.0, z + 1.0, z + 1.0, z + 1.0, z, False, 0.0, np.empty(n))


class SafetyChain:
    def __init__(self, limits: JointLimits, rate_limit_nm_s: float):
        self.limits = limits
        self.rate = float(rate_limit_nm_s)
        self.prev: np.ndarray | None = None
        self.counters = SafetyCounters()
        warm_kernels(len(limits.node_ids))  # compiled or loaded before the first cycle, not on it

    def _stop(self, reason: str, n: int) -> SafetyResult:
        self.counters.stops.append(reason)
        return SafetyResult(np.zeros(n), 0, 0, reason)

    def apply(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, period_s: float) -> SafetyResult:
        L = self.limits
        n = tau.size
        out_tau = np.empty(n)
        prev = self.prev if self.prev is not None else out_tau
        what, i, n_sat, n_rate = _check_and_limit(
            np.asarray(q, float), np.asarray(dq, float), np.asarray(tau, float), L.q_min, L.q_max, L.dq_max,
            L.tau_max, prev, self.prev is not None, self.rate * period_s, out_tau)
        if what != _OK:
            if what in (_NONFINITE_Q, _NONFINITE_DQ, _NONFINITE_TAU):
                name, v = {_NONFINITE_Q: ("measured position", q), _NONFINITE_DQ: ("measured velocity", dq),
                           _NONFINITE_TAU: ("torque command", tau)}[what]
                return self._stop(f"non-finite {name} on joint {L.node_ids[i]} ({v[i]})", n)
            if what == _Q_LIMIT:
                return self._stop(f"joint {L.node_ids[i]} position {q[i]:.4f} rad outside its limits "
                                  f"[{L.q_min[i]:.4f}, {L.q_max[i]:.4f}] rad", n)
            return self._stop(f"joint {L.node_ids[i]} velocity {dq[i]:.3f} rad/s beyond its limit "
                              f"{L.dq_max[i]:.3f} rad/s", n)
        self.prev = out_tau
        self.counters.saturated += n_sat
        self.counters.rate_limited += n_rate
        return SafetyResult(out_tau, n_sat, n_rate, None)
