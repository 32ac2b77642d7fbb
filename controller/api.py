"""What a controller exchanges with the daemon's loop, and the loop's per-cycle records.

A controller is an object with one method, ``compute(measured, period_s) -> (Command,
Internals | None)``: the loop owns time and the robot (read: SYNC and collect the TPDOs;
tare the F/T sensor; update: the controller, then the safety chain; write: RPDOs and one
log record). The time comes in (``Measured.t_s``, ``period_s``), never from a clock; a
controller ends the motion with ``Command(..., finished=True)``. Subclass
:class:`Controller` and pass a factory to ``controller.launch.run(..., controller=...)``
to run your own law against the simulated arm (docs/examples/joint_pd.py). Every field is
in SI units, joint order, base frame.

The records' field names are the log's field names (``logformat``): ``Command`` ->
``/arm/command``, ``Wrench`` -> ``/ee/wrench``, ``Internals.nominal`` -> ``/arm/nominal``,
``Internals.pose`` -> ``/ee/pose``, ``Internals.pose_nominal`` -> ``/ee/pose_nominal``,
``LoopTiming`` -> ``/loop/timing``; the measured joints come from the driver's ``ArmState``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Measured:
    """What the controller gets from the arm each cycle (SI, joint order, base frame)."""

    q: np.ndarray
    """joint positions q_R [rad]"""
    dq: np.ndarray
    """joint velocities dq_R [rad/s]"""
    force: np.ndarray
    """tared external force on the end effector, base frame [N] (3 components)"""
    age_s: np.ndarray | None = None
    """per joint, how old its q and dq are at this cycle's SYNC [s]: 0 for a fresh sample;
    for a stale one (its TPDO missed the receive deadline, ``ArmState.missing``: the master
    re-used the last values) the time since the SYNC it was sampled at. None: all fresh."""
    t_s: float = 0.0
    """this cycle's time since the run's first cycle [s] (its SYNC; lock-step: cycle x
    period): the controller's clock, given, never read (a trajectory's time)"""

    def stale(self) -> np.ndarray:
        """The joints whose sample is not this cycle's (bool per joint)."""
        if self.age_s is None:
            return np.zeros(np.shape(self.q), dtype=bool)
        return np.asarray(self.age_s, float) > 0.0


@dataclass(frozen=True)
class Command:
    tau: np.ndarray
    """total joint torque tau_c + tau_a [N m] (in the log: what the safety chain sent)"""
    tau_c: np.ndarray
    """impedance torque, from the nominal state with NRIC on [N m]"""
    tau_a: np.ndarray
    """NRIC auxiliary torque (24) [N m] (zero with NRIC off)"""
    finished: bool = False
    """the motion is finished (libfranka's MotionFinished): the loop sends this command
    and then stops the run cleanly (hold, brakes, disable), exit 0"""


@dataclass(frozen=True)
class JointState:
    q: np.ndarray
    """joint positions [rad]"""
    dq: np.ndarray
    """joint velocities [rad/s]"""


@dataclass(frozen=True)
class EePose:
    position: np.ndarray
    """end-effector position p, FK [m] (3)"""
    velocity: np.ndarray
    """end-effector velocity pdot [m/s] (3)"""
    position_desired: np.ndarray
    """p_D [m] (3)"""


@dataclass(frozen=True)
class Internals:
    """What the controller computed besides the command (logged when it is not None)."""

    nominal: JointState
    """nominal plant state q_N, dq_N (the measured state with NRIC off)"""
    pose: EePose
    """end effector of the measured state"""
    pose_nominal: EePose
    """end effector of the nominal state"""
    e_rn: np.ndarray
    """e_RN = q_R - q_N (14) [rad]"""
    resyncs: int
    """times the nominal state was reset to the measured one"""


@dataclass(frozen=True)
class Wrench:
    """The F/T measurement after the tare step: offset removed, rotated to the base frame."""

    force: np.ndarray
    """external force on the end effector [N] (3)"""
    torque: np.ndarray
    """external torque on the end effector [N m] (3)"""


@dataclass(frozen=True)
class LoopTiming:
    """How one cycle of the loop went (``/loop/timing``)."""

    wake_late_ns: int
    """wake-up lateness after the cycle's deadline [ns] (0 in lock-step)"""
    compute_ns: int
    """tare + controller + safety chain + RPDO send [ns]"""
    rx_ns: int
    """SYNC sent to the last TPDO received [ns]"""
    deadline_missed: bool
    """deadlines were skipped just before this cycle (real time only)"""
    stale_nodes: int
    """nodes whose TPDO missed this cycle's receive deadline (their last value reused)"""
    late_frames: int
    """TPDOs of earlier cycles that arrived late, taken at this cycle's SYNC"""


class Controller(ABC):
    """A control law the daemon's loop runs every cycle. Time and period come in as
    arguments: never read a clock inside."""

    @abstractmethod
    def compute(self, measured: Measured, period_s: float) -> tuple[Command, Internals | None]:
        """The command for this cycle (applied by the drives from the next SYNC on), and
        what to log of the controller's own state (None: nothing).

        ``period_s``: the time since the previous cycle's SYNC [s], i.e. how long the
        command of the cycle before last acted on the arm: the nominal period in lock-step;
        in real time longer after a late cycle (a late wake-up, skipped deadlines), while
        the arm kept moving under the last command. ``measured.age_s`` says which joints'
        values are stale (repeated from an earlier cycle)."""

    def restart(self) -> None:
        """Forget any state: the next :meth:`compute` starts from the measured state
        (called after the loop's warm-up calls). Stateless controllers need nothing."""

    def commit(self, tau_sent: np.ndarray) -> None:
        """The torque the safety chain actually sent this cycle [N m] (for anti-windup)."""
