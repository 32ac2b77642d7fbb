"""The master of one arm: :class:`ArmDriver`, composed of four service objects over one
:class:`~drivers.master.link.Link` (the bus, the node ids, the clock and the counters they
share), as canopen composes a node of its ``sdo``, ``nmt`` and ``pdo``:

- ``exchange`` (:mod:`drivers.master.cyclic`): SYNC -> TPDO -> RPDO, the stale-TPDO rule,
  every received frame's dispatch;
- ``sdo`` (:mod:`drivers.master.sdo_client`): the SDO client;
- ``monitor`` (:mod:`drivers.master.monitor`): NMT, the heartbeats (the master's and the
  nodes'), boot-ups, EMCYs: the cycle's error control, run as the last step of ``collect``;
- ``bringup`` (:mod:`drivers.master.bringup`): SDO, NMT, CiA 402, PDO configuration, shutdown.

Each service's state is its own; what two of them need is a field of the link. The driver
owns no clock policy: the controller's loop decides when to call :meth:`ArmDriver.sync`;
the driver only measures (SYNC to last TPDO) and enforces the receive deadline
(real-time) or the >= 1 s watchdog (lock-step). Every time it measures or waits for comes
from its injected ``clock`` (ns).
"""
from __future__ import annotations

import os
import time
from operator import attrgetter
from typing import Callable, Sequence

import can
import numpy as np

from drivers.master.bringup import BringUp
from drivers.master.cyclic import ANOMALY_WINDOW, CyclicExchange
from drivers.master.link import Link
from drivers.master.monitor import NodeMonitor
from drivers.master.sdo_client import SdoClient
from drivers.master.state import ArmState, JointInfo
from drivers.protocol.constants import FD_ARM_RPDO_COB_ID, FT_NODE_ID, PACKED_RPDO_COB_IDS
from drivers.protocol.ds402 import Ds402State

REFERENCE_PATH_ENV = "HIL_REFERENCE_PATH"
"""set to 1: every ArmDriver built without ``compiled=`` takes the reference path"""


def _of(path: str, doc: str, *, settable: bool = False) -> property:
    """A driver attribute that is a service's (``"service.name"``): read, and if
    ``settable`` assigned, there (the getter is C, no Python frame)."""
    service, name = path.split(".")
    if not settable:
        return property(attrgetter(path), doc=doc)
    owner = attrgetter(service)

    def assign(self, value) -> None:
        setattr(owner(self), name, value)
    return property(attrgetter(path), assign, doc=doc)


class ArmDriver:
    """Master of one arm (joints + F/T sensor) on a python-can bus.

    ``with ArmDriver(bus, [1, 2, 3]) as drv: drv.bring_up(); ...`` shuts the arm down
    cleanly on exit (brakes closed, drives disabled, nodes stopped).

    Watchdogs are times, as CANopen has them (real time only; lock-step has its >= 1 s
    watchdog instead): ``max_stale_ms``, the master's own rule, allows a node's TPDO to be
    missing (its last value reused, every use counted) for that long from the first SYNC it
    left unanswered, at most one period per SYNC (a stall of the master is not the node's);
    ``rpdo_timeout_ms`` (RPDO event timer, 0x1400+n sub 5) and ``sync_watchdog_ms``
    (0x2010) are written to every joint at bring-up; ``heartbeat_consumer_ms`` is both the
    nodes' time for the master's heartbeat (0x1016) and the master's for theirs, and must
    be at least twice the producer time, so that one late heartbeat is no fault.

    ``poll_rx`` (real time only): the receive window after SYNC is polled (recv without
    blocking), not slept in; for a master with a CPU of its own (the daemon's process
    passes it; in a thread beside an in-process sim target a poll would hold the GIL the
    sim needs to answer, so off by default). A blocked wait lets the loop's CPU halt, and
    the wake-up when the first TPDO lands costs the halted CPU's exit (several per cycle);
    the window is at most the receive deadline (``rx_deadline_ns``); figures in
    docs/BENCHMARKS.md.

    ``compiled`` (default: yes, unless the environment has ``HIL_REFERENCE_PATH=1``): the
    cyclic TPDOs are decoded and the RPDOs encoded by the compiled kernels of
    :mod:`drivers.protocol.master_kernels` (loaded here, never in a cycle); ``False``: by
    the reference path, interpreted Python through the codec, frame for frame the same.

    The cycle's three calls, :attr:`sync`, :attr:`collect` and :attr:`send_torques`, are
    the exchange's own methods, bound to the driver when it is built: no call in between.
    A NodeTimeout of the heartbeat consumer, a NodeFault of an EMCY come from ``collect``
    (the monitor's cycle step); ``send_torques`` raises only for a torque that does not fit.
    """

    sync: Callable[[], int]
    """Send SYNC (counter 1..240); returns the new cycle index (:meth:`CyclicExchange.sync`)."""
    collect: Callable[[], ArmState]
    """This cycle's TPDOs, then the cycle's error control (:meth:`CyclicExchange.collect`)."""
    send_torques: Callable[..., None]
    """``send_torques(tau, controlword=ENABLE_OPERATION)``: the target torques [N m], applied
    by the nodes at the next SYNC (:meth:`CyclicExchange.send_torques`)."""

    def __init__(self, bus: can.BusABC, joint_ids: Sequence[int], ft_id: int | None = FT_NODE_ID, *,
                 period_ns: int = 1_000_000, lockstep: bool = True, heartbeat_ms: int = 100,
                 rx_deadline_ns: int | None = None, watchdog_s: float = 2.0, sdo_timeout_s: float = 0.5,
                 boot_timeout_s: float = 3.0, max_stale_ms: float = 20.0, rpdo_timeout_ms: int = 20,
                 sync_watchdog_ms: int = 20, heartbeat_consumer_ms: int | None = None, packed_rpdo: bool = False,
                 packed_cob_ids: Sequence[int] = PACKED_RPDO_COB_IDS, fd: bool = False,
                 fd_rpdo_cob_id: int = FD_ARM_RPDO_COB_ID, fd_hub_id: int | None = None, poll_rx: bool = False,
                 clock: Callable[[], int] = time.monotonic_ns, compiled: bool | None = None):
        self.link = link = Link(bus, joint_ids, ft_id, fd_hub_id, fd=fd, lockstep=lockstep, period_ns=period_ns,
                                heartbeat_ms=heartbeat_ms, heartbeat_consumer_ms=heartbeat_consumer_ms,
                                packed_rpdo=packed_rpdo, packed_cob_ids=packed_cob_ids,
                                fd_rpdo_cob_id=fd_rpdo_cob_id, clock=clock)
        self.monitor = monitor = NodeMonitor(link)
        self.sdo = sdo = SdoClient(link, self._pump, sdo_timeout_s)
        self.exchange = exchange = CyclicExchange(
            link, compiled=compiled if compiled is not None else os.environ.get(REFERENCE_PATH_ENV) != "1",
            poll_rx=bool(poll_rx) and not lockstep,
            rx_deadline_ns=rx_deadline_ns if rx_deadline_ns is not None else link.period_ns // 2,
            watchdog_s=max(1.0, watchdog_s), max_stale_ms=max_stale_ms, on_sdo=sdo.on_response,
            on_heartbeat=monitor.on_heartbeat, on_emcy=monitor.on_emcy, cycle_step=monitor.cycle_step)
        self.bringup = BringUp(link, sdo, monitor, exchange, self._pump, boot_timeout_s=boot_timeout_s,
                               rpdo_timeout_ms=rpdo_timeout_ms, sync_watchdog_ms=sync_watchdog_ms)
        self.sync, self.collect, self.send_torques = exchange.sync, exchange.collect, exchange.send_torques

    def __enter__(self) -> "ArmDriver":
        return self

    def __exit__(self, *exc) -> None:
        if self.bringup.enabled:
            self.shutdown()

    # ------------------------------------------------------------------ the link's
    bus = _of("link.bus", "the python-can bus")
    fd = _of("link.fd", "CAN FD profile (every frame FD with bit-rate switch, one arm RPDO)")
    lockstep = _of("link.lockstep", "lock-step (>= 1 s watchdog), else real time")
    joint_ids = _of("link.joint_ids", "the joints' node ids, in joint order")
    ft_id = _of("link.ft_id", "the F/T sensor's node id (None: none)")
    hub_id = _of("link.hub_id", "the CAN FD arm hub's node id (None: one TPDO1 per joint)")
    node_ids = _of("link.node_ids", "every node: the joints in order, then the F/T sensor, then the hub")
    packed_rpdo = _of("link.packed_rpdo", "the torques of 4 joints a frame")
    packed_cob_ids = _of("link.packed_cob_ids", "the packed torque frames' COB-IDs (() unless packed)")
    fd_rpdo_cob_id = _of("link.fd_rpdo_cob_id", "the CAN FD arm RPDO's COB-ID (None unless fd)")
    stats = _of("link.stats", "the master's counters (DriverStats)")
    clock = _of("link.clock", "the driver's clock [ns]", settable=True)
    frame_tap = _of("link.frame_tap", "optional (t_ns, cob_id, data, transmitted) callback for every frame "
                    "sent and received", settable=True)
    period_ns = _of("link.period_ns", "the cycle period [ns] (0x1006 at bring-up; the stale rule)", settable=True)
    heartbeat_ms = _of("link.heartbeat_ms", "heartbeat producer time [ms] (the nodes' and the master's)",
                       settable=True)
    heartbeat_consumer_ms = _of("link.heartbeat_consumer_ms", "heartbeat consumer time [ms] (the nodes' and "
                                "the master's)", settable=True)
    # ------------------------------------------------------------------ the services'
    compiled = _of("exchange.compiled", "the cyclic PDOs by the compiled kernels, else the reference path")
    poll_rx = _of("exchange.poll_rx", "real time: the receive window polled, not slept in")
    rx_deadline_ns = _of("exchange.rx_deadline_ns", "real time: the receive deadline after SYNC [ns]",
                         settable=True)
    watchdog_s = _of("exchange.watchdog_s", "the lock-step (and first cycle's) watchdog [s]", settable=True)
    max_stale_ns = _of("exchange.max_stale_ns", "the stale-TPDO time [ns]", settable=True)
    sdo_timeout_s = _of("sdo.timeout_s", "the time a node has to answer each SDO step [s]", settable=True)
    boot_timeout_s = _of("bringup.boot_timeout_s", "the time the nodes have to be heard at bring-up [s]",
                         settable=True)
    rpdo_timeout_ms = _of("bringup.rpdo_timeout_ms", "the joints' RPDO event timer [ms] (real time)",
                          settable=True)
    sync_watchdog_ms = _of("bringup.sync_watchdog_ms", "the joints' SYNC watchdog [ms] (real time)",
                           settable=True)
    joints = _of("bringup.joints", "what bring-up read from each joint (JointInfo)", settable=True)
    emcy_events = _of("monitor.emcy_events", "(node, code, error register) of the EMCYs not yet raised")

    # ------------------------------------------------------------------ bring-up and stop
    def bring_up(self, *, check_master: bool = True, enable: bool = True) -> list[JointInfo]:
        """Full bring-up to "operation enabled" (:meth:`BringUp.bring_up`); ``enable=False``:
        the drives not enabled (brakes closed) until :meth:`enable`."""
        return self.bringup.bring_up(check_master=check_master, enable=enable)

    def enable(self) -> None:
        """Every joint to operation enabled after ``bring_up(enable=False)`` (:meth:`BringUp.enable`)."""
        self.bringup.enable()

    def check_no_other_master(self, listen_s: float = 0.3) -> None:
        """BusBusyError if another master is heard (:meth:`BringUp.check_no_other_master`)."""
        self.bringup.check_no_other_master(listen_s)

    def wait_for_nodes(self, timeout_s: float | None = None, *, bootup_only: bool = False) -> None:
        """Wait until every node is heard (:meth:`BringUp.wait_for_nodes`)."""
        self.bringup.wait_for_nodes(timeout_s, bootup_only=bootup_only)

    def joint_state(self, nid: int) -> Ds402State:
        """The CiA 402 state of joint ``nid``, read over SDO."""
        return self.bringup.joint_state(nid)

    def enable_joint(self, nid: int) -> None:
        """Drive one joint to operation enabled (:meth:`BringUp.enable_joint`)."""
        self.bringup.enable_joint(nid)

    def quick_stop(self) -> None:
        """CiA 402 quick stop on every joint, waiting on no node (:meth:`BringUp.quick_stop`)."""
        self.bringup.quick_stop()

    def shutdown(self, hold_torque: Sequence[float] | None = None, *, sdo_timeout_s: float | None = None) -> list[str]:
        """Clean stop; returns the problems met (:meth:`BringUp.shutdown`)."""
        return self.bringup.shutdown(hold_torque, sdo_timeout_s=sdo_timeout_s)

    # ------------------------------------------------------------------ SDO
    def sdo_read(self, node: int, index: int, subindex: int = 0, *, block: bool = False, pst: int = 0) -> bytes:
        """Upload one object's value (:meth:`SdoClient.read`; ``block``: a block upload)."""
        return self.sdo.read(node, index, subindex, block=block, pst=pst)

    def sdo_write(self, node: int, index: int, subindex: int, data: bytes, *, block: bool = False) -> None:
        """Download one object's value (:meth:`SdoClient.write`; ``block``: a block download)."""
        self.sdo.write(node, index, subindex, data, block=block)

    # ------------------------------------------------------------------ what the cycles saw
    def positions(self) -> np.ndarray:
        """The last joint positions received (after bring-up: read over SDO) [rad]."""
        return self.exchange.positions()

    def tpdo_anomalies(self, window: int = ANOMALY_WINDOW) -> str:
        """Duplicate and implausible TPDOs of the last ``window`` cycles, as one sentence
        (:meth:`CyclicExchange.tpdo_anomalies`)."""
        return self.exchange.tpdo_anomalies(window)

    # ------------------------------------------------------------------ heartbeats
    def service(self) -> None:
        """The master's heartbeat when due and (real time) the heartbeat consumer's check,
        outside the cycle (``collect`` runs them in it)."""
        self.monitor.service()

    def check_heartbeats(self, now: int | None = None) -> None:
        """NodeTimeout naming every node silent for longer than the heartbeat consumer time."""
        self.monitor.check_heartbeats(now)

    def _pump(self, timeout_s: float) -> None:
        """The master waiting (bring-up, SDO): its heartbeat when due, then every frame
        that arrives within ``timeout_s`` [s] handled."""
        self.monitor.produce_heartbeat(self.link.clock())
        self.exchange.receive(timeout_s)
