"""The robot interface between the daemon's loop and the bus: a lifecycle and the cyclic exchange.

The loop (``controller.daemon``) never builds or names a driver: its caller hands it a
:class:`RobotInterface`, as ros2_control hands a controller manager its hardware
interfaces and libfranka's ``Robot`` hides the FCI behind ``control()``. The lifecycle:

    configure()  -> the nodes found, checked and configured, PDOs mapped, NMT operational;
                    the drives not enabled (brakes closed, no torque)
    activate()   -> the drives enabled: the brakes open last; the first read() must follow
    read()       -> per cycle: SYNC, then this cycle's measured state
    write(tau)   -> per cycle: the joint torques, latched by the drives at the next SYNC
    deactivate(hold_torque) -> the clean stop: hold, brakes closed, drives disabled, nodes stopped
    fault_stop() -> the safe stop from any state: quick stop to all, then shut down what is heard

:class:`CanArm` is the CANopen arm over one python-can bus (``drivers.master.driver.ArmDriver``);
a test or another transport may give the loop any other implementation.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Callable, NamedTuple, Sequence

import can
import numpy as np

from drivers.master.driver import ArmDriver
from drivers.master.state import ArmState, DriverStats, JointInfo


class Reading(NamedTuple):
    """One cycle's :meth:`RobotInterface.read`."""

    state: ArmState
    """the measured state (stale joints' values repeated, ``state.missing`` names them)"""
    stale_nodes: int
    """nodes whose answer missed this cycle's receive deadline"""
    late_frames: int
    """answers of earlier cycles that arrived late, taken at this cycle's SYNC"""


class RobotInterface(ABC):
    """What the loop needs of an arm; see the module doc for the lifecycle's order."""

    joints: list[JointInfo]
    """the joints found by :meth:`configure` (their limits feed the safety chain)"""
    stats: DriverStats
    """the exchange's counters the loop reports: frames each way (the measured bus load),
    stale uses, late frames (``drivers.master.state.DriverStats``)"""
    frame_tap: Callable[[int, int, bytes, bool], None] | None = None
    """set by the loop when the log records frames: called with (monotonic ns, COB-ID,
    data, sent) for every frame the interface sends or takes (an interface without
    frames never calls it)"""

    @abstractmethod
    def configure(self) -> list[JointInfo]:
        """Find, check and configure every node; drives not enabled (brakes closed)."""

    @abstractmethod
    def activate(self) -> None:
        """Enable the drives (the brakes open last); the cycles start right after."""

    @abstractmethod
    def read(self) -> Reading:
        """Start a cycle (SYNC) and return its measured state."""

    @abstractmethod
    def write(self, tau: np.ndarray) -> None:
        """This cycle's joint torques [N m], applied from the next SYNC on."""

    @abstractmethod
    def deactivate(self, hold_torque: Sequence[float] | None = None) -> list[str]:
        """The clean stop (hold ``hold_torque`` one cycle, brakes, disable, stop);
        returns what did not answer (empty: all did)."""

    @abstractmethod
    def fault_stop(self) -> list[str]:
        """The safe stop on a fault, from any state; returns the problems it met."""

    def anomalies(self) -> str:
        """What the interface saw that may explain a fault (e.g. a second station on a
        node's COB-ID); empty when nothing."""
        return ""


class CanArm(RobotInterface):
    """The CANopen arm (CiA 301/402 joints, an F/T node, the CAN FD hub) on a python-can
    bus, through the master :class:`ArmDriver`. Built from a scenario's controller view
    (``scenario.controller_view``): node ids, period, watchdogs, PDO profile."""

    def __init__(self, view, bus: can.BusABC, *, lockstep: bool, poll_rx: bool = False,
                 boot_timeout_s: float = 60.0, sdo_timeout_s: float = 2.0):
        r, b = view.robot, view.bus
        period_ns = view.run.period_ns
        self.driver = ArmDriver(
            bus, r.joint_ids, r.ft_node_id, period_ns=period_ns, lockstep=lockstep,
            heartbeat_ms=b.heartbeat_ms, heartbeat_consumer_ms=b.heartbeat_consumer_ms,
            rx_deadline_ns=int(b.rx_deadline_fraction * period_ns), max_stale_ms=view.controller.safety.max_stale_ms,
            rpdo_timeout_ms=b.rpdo_timeout_ms, sync_watchdog_ms=b.sync_watchdog_ms, boot_timeout_s=boot_timeout_s,
            sdo_timeout_s=sdo_timeout_s, packed_rpdo=b.packed_rpdo, fd=b.fd, poll_rx=poll_rx, fd_hub_id=b.hub_node_id)
        self.joints: list[JointInfo] = []
        self.stats = self.driver.stats
        """the master's counters (frames, stale uses, late frames; ``drivers.master.state``)"""

    @property
    def frame_tap(self) -> Callable[[int, int, bytes, bool], None] | None:
        """Called with (monotonic ns, COB-ID, data, sent) for every frame (the log's /can/frames)."""
        return self.driver.frame_tap

    @frame_tap.setter
    def frame_tap(self, tap) -> None:
        self.driver.frame_tap = tap

    def configure(self) -> list[JointInfo]:
        self.joints = self.driver.bring_up(enable=False)
        return self.joints

    def activate(self) -> None:
        self.driver.enable()

    def read(self) -> Reading:
        drv, stats = self.driver, self.stats
        late0, stale0 = stats.late_frames, stats.stale_uses
        drv.sync()
        late = stats.late_frames - late0
        st = drv.collect()
        return Reading(st, stats.stale_uses - stale0, late)

    def write(self, tau: np.ndarray) -> None:
        self.driver.send_torques(tau)

    def deactivate(self, hold_torque: Sequence[float] | None = None) -> list[str]:
        return self.driver.shutdown(hold_torque=hold_torque)

    def fault_stop(self) -> list[str]:
        # quick stop and NMT stop go once to all; SDO only to the nodes still heard, all at
        # once: a dead arm does not hold the stop one SDO timeout per node
        self.driver.quick_stop()
        return self.driver.shutdown(sdo_timeout_s=0.1)

    def anomalies(self) -> str:
        return self.driver.tpdo_anomalies()
