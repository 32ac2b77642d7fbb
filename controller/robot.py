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

from drivers.bus import bus_error_frame, fault_cycle, restart_s
from drivers.errors import BusError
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

    # ------------------------------------------------------------------ CAN error states
    def master_faults(self, view) -> "MasterFaults | None":
        """The scenario's ``bus.faults`` of the master's own controller (``master: true``,
        and the whole bus's error passive and bus-off), None if there are none; BusError
        if the bus cannot be put into an error state (only the project's in-process buses
        can: on socketcan the kernel's error frames are taken as they come)."""
        mine = [f for f in view.bus.faults if f.master or (f.node is None and f.state != "error_frame")]
        if not mine:
            return None
        bus = self.driver.bus
        if not hasattr(bus, "set_error_state"):
            raise BusError(f"bus.faults of the master's own controller need one of the project's in-process buses "
                           f"(virtual, udp_multicast), whose error state can be set; {type(bus).__name__} cannot "
                           "be put into error passive or bus-off from here: expected no master: true fault (and "
                           "every whole-bus error_passive / bus_off given a node) on this bus")
        return MasterFaults(mine, bus, view.run.period_ns, view.bus.bitrate)

    def frame_loss(self) -> dict[str, str] | None:
        """The frames the bus's ``bus.loss`` took (the log's ``frame_loss`` metadata): per
        kind its rate, the frames lost and passed; None on a bus without loss (all but the
        lock-step in-process bus of a scenario with ``bus.loss``)."""
        loss = getattr(self.driver.bus, "frame_loss", None)
        if loss is None:
            return None
        out = {}
        for kind, rate in loss.rates.items():
            out.update({f"{kind}_rate": f"{rate:g}", f"{kind}_lost": str(loss.lost_count[kind]),
                        f"{kind}_passed": str(loss.passed[kind])})
        return out

    def can_errors(self) -> dict[str, str]:
        """What the master saw of CAN error states (the log's ``can_errors`` metadata): error
        passive events, bus-off (its own, the nodes'), the error frames by what they said."""
        st, link = self.driver.stats, self.driver.link
        out = {"error_passive": str(st.error_passive), "error_frames": str(st.counters.get("error_frames", 0)),
               "bus_off": link.bus_off, "bus_off_nodes": ", ".join(map(str, sorted(link.bus_off_nodes)))}
        out.update({f"error frame: {said}": str(n) for said, n in st.error_frame_kinds.items()})
        return out


class MasterFaults:
    """``bus.faults`` on the master's side: its own controller put into error passive or
    bus-off, or told of a bus error, from cycle ``round(at_s / period)`` on, before that
    cycle's SYNC (the master then reacts as to its interface's own report)."""

    def __init__(self, faults, bus: can.BusABC, period_ns: int, bitrate: int):
        self._events = []
        for f in faults:
            k = fault_cycle(f.at_s, period_ns)
            if f.state == "bus_off":
                restart = restart_s(f.restart_ms, bitrate)
                self._events.append((k, f"bus-off (restart after {restart * 1e3:g} ms)",
                                     lambda r=restart: bus.set_error_state(can.BusState.ERROR, restart_s=r)))
            elif f.state == "error_passive":
                self._events.append((k, "error passive", lambda: bus.set_error_state(can.BusState.PASSIVE)))
            else:
                self._events.append((k, "a bus error (error frame)", lambda: bus.report_error(bus_error_frame())))
        self._events.sort(key=lambda e: e[0])

    @property
    def next_cycle(self) -> int | None:
        """The cycle of the next event (None: none left)."""
        return self._events[0][0] if self._events else None

    def step(self, k: int) -> str:
        """Act on every event due by cycle ``k``; what was done, for the log."""
        said = []
        while self._events and self._events[0][0] <= k:
            _, what, act = self._events.pop(0)
            act()
            said.append(what)
        return f"bus.faults: the master's CAN controller: {', '.join(said)} at cycle {k}"
