"""What the master reports, in SI units: :class:`ArmState` (one cycle's measurements),
:class:`JointInfo` (what bring-up read from each joint), :class:`DriverStats` (counters)."""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class JointInfo:
    """What the master read from one joint at bring-up (SI units)."""

    node_id: int
    gear_ratio: float
    """motor revolutions per joint revolution (0x6091:1 / 0x6091:2)"""
    torque_scale: float
    """PDO torque scale [N m/count] (0x2000)"""
    rated_torque: float
    """joint torque limit [N m] (0x6076)"""
    position_min: float
    """software position limit [rad] (0x607D:1)"""
    position_max: float
    """software position limit [rad] (0x607D:2)"""
    velocity_max: float
    """joint velocity limit [rad/s] (0x607F)"""
    name: str = ""
    fault_at_start: int | None = None
    """0x603F of a fault the joint was in at bring-up (left from the last run; the bring-up
    cleared it by a fault reset); None: none"""


@dataclass(frozen=True, init=False)
class ArmState:
    """One cycle's measurements of the whole arm, decoded (SI units, joint order).

    Frozen; built once per cycle, by an ``__init__`` that fills the instance's dict at
    once (a frozen dataclass's own sets each field through ``object.__setattr__``, ~1 us
    of a compiled cycle's ~20)."""

    cycle: int
    """global cycle index (0 = first SYNC after bring-up)"""
    q: np.ndarray
    """joint positions [rad]"""
    dq: np.ndarray
    """joint velocities [rad/s]"""
    tau: np.ndarray
    """current-derived joint torques k_t * i * N [N m]"""
    force: np.ndarray
    """F/T sensor force, sensor frame, raw (not tared) [N]"""
    torque: np.ndarray
    """F/T sensor torque, sensor frame, raw [N m] (updated every 4th cycle)"""
    statuswords: tuple[int, ...]
    """last CiA 402 statusword of each joint"""
    rx_ns: int
    """time from sending SYNC to the last TPDO of this cycle [ns]"""
    missing: tuple[int, ...] = ()
    """node ids whose TPDO1 did not arrive by the deadline (their values are the last ones;
    the CAN FD arm hub's id: every joint's values are the last ones)"""

    def __init__(self, cycle: int, q: np.ndarray, dq: np.ndarray, tau: np.ndarray, force: np.ndarray,
                 torque: np.ndarray, statuswords: tuple[int, ...], rx_ns: int, missing: tuple[int, ...] = ()):
        self.__dict__.update(cycle=cycle, q=q, dq=dq, tau=tau, force=force, torque=torque, statuswords=statuswords,
                             rx_ns=rx_ns, missing=missing)


@dataclass
class DriverStats:
    """The master's counters over its life (cycles, frames, every anomaly met)."""

    cycles: int = 0
    deadline_misses: int = 0
    stale_uses: int = 0
    """cycles x nodes whose TPDO was missing at the receive deadline (the last value reused)"""
    late_frames: int = 0
    """TPDOs that arrived after their cycle's receive deadline (taken before the next SYNC)"""
    send_failures: int = 0
    """cyclic frames the interface refused (counted and dropped)"""
    frames_tx: list = field(default_factory=lambda: [0] * 65)
    """frames sent, by data length 0..64 (classic CAN: 0..8; CAN FD up to 64)"""
    frames_rx: list = field(default_factory=lambda: [0] * 65)
    """frames received from other nodes (own echoes excluded), by data length 0..64"""
    echo_ignored: int = 0
    foreign_ignored: int = 0
    malformed: int = 0
    emcy: int = 0
    error_passive: int = 0
    """error-passive events: a node's EMCY 0x8120, the master's own controller's error frame
    (or its interface's ``BusState.PASSIVE``); counted and logged, never a fault"""
    error_frame_kinds: Counter = field(default_factory=Counter)
    """the error frames received, by what they said (``drivers.bus.describe_error_frame``)"""
    counters: Counter = field(default_factory=Counter)
