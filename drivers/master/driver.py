"""The master of one arm: :class:`ArmDriver`, composed of the bring-up
(:mod:`drivers.master.bringup`: SDO, NMT, CiA 402, PDO configuration, shutdown) and the
cyclic exchange (:mod:`drivers.master.cyclic`: SYNC -> TPDO -> RPDO, heartbeats, the
stale-TPDO rule) on any python-can bus.

The driver owns no clock policy: the controller's loop decides when to call
:meth:`ArmDriver.sync`; the driver only measures (SYNC to last TPDO) and enforces the
receive deadline (real-time) or the >= 1 s watchdog (lock-step). Every time it measures
or waits for comes from its injected ``clock`` (ns).
"""
from __future__ import annotations

import os
import time
from collections import deque
from typing import Callable, Sequence

import can
import numpy as np

from drivers.bus import echoes_own_frames, fast_recv
from drivers.errors import DriverError
from drivers.master.bringup import BringUp
from drivers.master.cyclic import CyclicExchange
from drivers.master.state import DriverStats, JointInfo
from drivers.protocol.constants import FD_ARM_RPDO_COB_ID, FT_NODE_ID, PACKED_RPDO_COB_IDS

REFERENCE_PATH_ENV = "HIL_REFERENCE_PATH"
"""set to 1: every ArmDriver built without ``compiled=`` takes the reference path"""


class ArmDriver(BringUp, CyclicExchange):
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

    ``compiled`` (default: yes, unless the environment has ``HIL_REFERENCE_PATH=1``): the
    cyclic TPDOs are decoded and the RPDOs encoded by the compiled kernels of
    :mod:`drivers.protocol.master_kernels` (loaded here, never in a cycle); ``False``: by
    the reference path, interpreted Python through the codec, frame for frame the same.
    """

    def __init__(self, bus: can.BusABC, joint_ids: Sequence[int], ft_id: int | None = FT_NODE_ID, *,
                 period_ns: int = 1_000_000, lockstep: bool = True, heartbeat_ms: int = 100,
                 rx_deadline_ns: int | None = None, watchdog_s: float = 2.0, sdo_timeout_s: float = 0.5,
                 boot_timeout_s: float = 3.0, max_stale_ms: float = 20.0, rpdo_timeout_ms: int = 20,
                 sync_watchdog_ms: int = 20, heartbeat_consumer_ms: int | None = None, packed_rpdo: bool = False,
                 packed_cob_ids: Sequence[int] = PACKED_RPDO_COB_IDS, fd: bool = False,
                 fd_rpdo_cob_id: int = FD_ARM_RPDO_COB_ID, fd_hub_id: int | None = None, poll_rx: bool = False,
                 clock: Callable[[], int] = time.monotonic_ns, compiled: bool | None = None):
        self.bus = bus
        self.compiled = compiled if compiled is not None else os.environ.get(REFERENCE_PATH_ENV) != "1"
        """the cyclic PDOs by the compiled kernels, else by the reference path (the class docstring)"""
        self._params: np.ndarray | None = None
        """compiled path: the torque scales, jump limits and the codec's fixed scales, typed"""
        self.joint_ids = tuple(joint_ids)
        self.ft_id = ft_id
        self.hub_id = fd_hub_id
        """the CAN FD arm hub's node id (``fd_hub_id``, needs ``fd``): every joint's q, dq, tau
        come in its one TPDO (its TPDO1), the joints' own TPDO1 are switched off at bring-up;
        None: one TPDO1 per joint"""
        if fd_hub_id is not None and not fd:
            raise DriverError(f"the CAN FD arm hub (node {fd_hub_id}) sends a CAN FD frame of up to 64 bytes: it "
                              "needs fd=True (on classic CAN every joint sends its own TPDO1)")
        self.node_ids = (self.joint_ids + ((ft_id,) if ft_id is not None else ())
                         + ((fd_hub_id,) if fd_hub_id is not None else ()))
        """every node of the arm: the joints in order, then the F/T sensor, then the CAN FD arm hub"""
        if len(set(self.node_ids)) != len(self.node_ids):
            raise DriverError(f"node ids must be unique, got {self.node_ids}")
        self.period_ns = int(period_ns)
        self.lockstep = lockstep
        self.poll_rx = bool(poll_rx) and not lockstep
        """real time: the receive window after SYNC is polled (recv without blocking), not
        slept in; for a master with a CPU of its own (the daemon's process passes it; in a
        thread beside an in-process sim target a poll would hold the GIL the sim needs to
        answer, so off by default). A blocked wait lets the loop's CPU halt, and the wake-up when
        the first TPDO lands costs the halted CPU's exit (on this KVM guest ~90 us per
        wake-up, several per cycle); the window is at most the receive deadline
        (``rx_deadline_ns``). Measured (docs/BENCHMARKS.md): planar-friction at 1 kHz,
        SYNC-to-last-TPDO p50/p99 352-372/735-861 us blocked, 200/428-509 us polled, with
        the sim target's pre-SYNC spin"""
        self.heartbeat_ms = heartbeat_ms
        self.rx_deadline_ns = rx_deadline_ns if rx_deadline_ns is not None else self.period_ns // 2
        self.watchdog_s = max(1.0, watchdog_s)
        self.sdo_timeout_s = sdo_timeout_s
        self.boot_timeout_s = boot_timeout_s
        self.max_stale_ns = int(max_stale_ms * 1e6)
        self.rpdo_timeout_ms = int(rpdo_timeout_ms)
        self.sync_watchdog_ms = int(sync_watchdog_ms)
        self.heartbeat_consumer_ms = int(heartbeat_consumer_ms if heartbeat_consumer_ms is not None
                                         else 2.5 * heartbeat_ms)
        if self.heartbeat_consumer_ms < 2 * heartbeat_ms:
            raise DriverError(f"heartbeat consumer time {self.heartbeat_consumer_ms} ms is shorter than twice the "
                              f"producer time {heartbeat_ms} ms: one late heartbeat would be a fault")
        self.packed_rpdo = packed_rpdo
        n_packed = -(-len(self.joint_ids) // 4)
        if packed_rpdo and len(packed_cob_ids) < n_packed:
            raise DriverError(f"packed RPDO: {len(self.joint_ids)} joints need {n_packed} COB-IDs, "
                              f"got {len(packed_cob_ids)}")
        self.packed_cob_ids = tuple(packed_cob_ids[:n_packed]) if packed_rpdo else ()
        self.fd = fd
        """CAN FD profile: every frame sent as an FD frame with bit-rate switch, the torques in
        one CAN FD arm RPDO on ``fd_rpdo_cob_id`` (each joint's RPDO1 maps its slot)"""
        if fd and packed_rpdo:
            raise DriverError("packed RPDOs are the classic-CAN packing: with fd=True every joint's torque goes "
                              "in the one CAN FD arm RPDO (give packed_rpdo=False)")
        if fd and len(self.joint_ids) > 7:  # n - 1 dummy entries + 2 in the 8 of 0x1600
            raise DriverError(f"the CAN FD arm RPDO maps into each joint's RPDO1 (8 mapping entries): at most "
                              f"7 joints, got {len(self.joint_ids)}")
        self.fd_rpdo_cob_id = fd_rpdo_cob_id if fd else None
        self.clock = clock
        self.stats = DriverStats()
        self.joints: list[JointInfo] = []
        self.emcy_events: list[tuple[int, int, int]] = []  # (node, code, error register)
        n = len(self.joint_ids)
        self._state = np.zeros(3 * n + 6)
        """q [rad], dq [rad/s], tau [N m] of every joint, then the F/T force [N] and torque
        [N m]: one array, which the compiled decode writes (the names below are its views)"""
        self._state_fields = (slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n), slice(3 * n, 3 * n + 3),
                              slice(3 * n + 3, 3 * n + 6))
        """where q, dq, tau, force and torque are in ``_state`` (and in each ArmState's one array)"""
        self._q, self._dq, self._tau, self._force, self._torque = (self._state[f] for f in self._state_fields)
        self._sw = [0] * n
        n_nodes = len(self.node_ids)
        self._stale = [0] * n_nodes
        """consecutive cycles each node's TPDO1 was missing (in the order of ``node_ids``: the
        joints, the F/T sensor, the CAN FD arm hub; a joint's stays 0 with the hub)"""
        self._missing_ns = [0] * n_nodes
        """how long each node's current run of missing TPDOs has lasted up to this cycle's
        SYNC [ns, driver clock]: from the first SYNC it left unanswered, at most one period
        per SYNC, so that a stall of the master itself (no SYNC sent) is not held against it"""
        self._scales = [0.01] * n
        self._last_seen_ns: dict[int, int] = {}
        self._booted: set[int] = set()
        self._lost: dict[int, int] = {}
        self._anomalies: dict[int, deque] = {}
        """(cycle, kind) of the last duplicate and implausible TPDOs, by COB-ID"""
        """nodes a NodeTimeout named, with when [ns, driver clock]: the stop sends them no SDO
        unless they were heard again since"""
        self._sdo_pending: dict[int, list[bytes]] = {}
        self._sync_counter = 0
        self._cycle = -1
        self._t_sync = 0
        self._t_sync_prev = 0
        self._last_hb_sent = 0
        self._enabled = False
        self._recv = fast_recv(bus)
        self._echoes = echoes_own_frames(bus)
        """the bus gives back what we send (udp_multicast): those frames are not received ones"""
        self._seen: set[int] = set()
        """reference path: the slots taken since the last SYNC (the compiled path: epochs)"""
        self._fill = 0
        """compiled path: bytes of received TPDOs kept, not yet decoded (:meth:`_decode_pending`)"""
        self._jump_limit = [float("inf")] * n  # set from the velocity limits at bring-up
        self._send_failed_this_cycle = False
        self._send_fail_cycles = 0
        self._last_send_error = ""
        self.frame_tap: Callable[[int, int, bytes, bool], None] | None = None
        """optional (t_ns, cob_id, data, transmitted) callback for every frame sent and received"""
        self._build_dispatch()
        if self.compiled:
            self._build_kernels()

    def __enter__(self) -> "ArmDriver":
        return self

    def __exit__(self, *exc) -> None:
        if self._enabled:
            self.shutdown()
