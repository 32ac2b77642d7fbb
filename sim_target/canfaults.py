"""The scenario's CAN error states on the sim target's side (``bus.faults``): the arm's
nodes put into error passive and bus-off, error frames signalled (docs/RELIABILITY.md,
CAN error states).

Time is counted in SYNCs (the master's cycles): a fault ``at_s`` acts from cycle
``round(at_s / period)`` on, i.e. once the sim has received that many SYNCs, so a node
that goes bus-off misses the SYNC of that cycle; it is back after its restart time
(``restart_ms``, default the bus-off recovery of 128 x 11 recessive bits at the bit rate),
rounded up to whole periods, at least one. Lock-step runs are so exactly repeatable; in
real time the SYNCs are the wall clock's periods. A fault of the master alone is the
controller's (``controller.daemon``); a fault of the whole bus (no node, not the master)
acts on every node here, and on the master there.

The scenario's frame loss (``bus.loss``) is built here too (:func:`frame_loss`): which
frames are the cyclic TPDOs and torque RPDOs of this arm, and their seed; the in-process
lock-step bus (``sim_target.inline``) draws it on the frames it carries.
"""
from __future__ import annotations

import math

from drivers.bus import FrameLoss, bus_error_frame, fault_cycle, restart_s
from drivers.protocol.constants import FD_ARM_RPDO_COB_ID, PACKED_RPDO_COB_IDS, rpdo_cob, tpdo_cob

LOSS_STREAM = 2
"""The second word of bus.loss's seeds ([run.seed, LOSS_STREAM, k], k = 0 for the TPDOs, 1
for the RPDOs; the world's phase draws are stream 1, the sensor noise run.seed alone)."""


def frame_loss(scenario) -> FrameLoss | None:
    """The scenario's ``bus.loss`` on this arm's cyclic frames (None: no loss): ``tpdo`` on
    every TPDO a cycle's wait counts (each joint's TPDO1, the F/T sensor's TPDO1 and TPDO2,
    the CAN FD arm hub's TPDO1), ``rpdo`` on every frame that carries a torque (each
    joint's RPDO1, the packed RPDOs, the CAN FD arm RPDO), seeded [run.seed, LOSS_STREAM]."""
    loss = scenario.bus.loss
    if not loss.any:
        return None
    r, b = scenario.robot, scenario.bus
    tpdos = {tpdo_cob(1, nid) for nid in r.joint_ids} | {tpdo_cob(1, r.ft_node_id), tpdo_cob(2, r.ft_node_id)}
    if b.hub_node_id is not None:
        tpdos.add(tpdo_cob(1, b.hub_node_id))
    rpdos = {rpdo_cob(1, nid) for nid in r.joint_ids}
    if b.packed_rpdo:
        rpdos |= set(PACKED_RPDO_COB_IDS)
    if b.fd:
        rpdos.add(FD_ARM_RPDO_COB_ID)
    return FrameLoss({"tpdo": loss.tpdo, "rpdo": loss.rpdo}, {"tpdo": tpdos, "rpdo": rpdos},
                     (scenario.run.seed, LOSS_STREAM))


class NodeFaults:
    """The sim's part of ``bus.faults`` for one :class:`~sim_target.arm.SimArm`, stepped
    by the runner between frames (:meth:`step`); what it did is in :attr:`done`."""

    def __init__(self, arm, faults, *, bitrate: int):
        period = arm.period_ns
        self._arm = arm
        events = []
        for f in faults:
            if f.master:
                continue  # the master's own controller: the controller's side
            nodes = (f.node,) if f.node is not None else tuple(n.node_id for n in arm.nodes)
            k = fault_cycle(f.at_s, period)
            if f.state == "bus_off":
                back = k + max(1, math.ceil(restart_s(f.restart_ms, bitrate) * 1e9 / period))
                events += [(k, "bus_off", nodes), (back, "back_on_bus", nodes)]
            else:
                events.append((k, f.state, nodes))
        self._events = sorted(events, key=lambda e: e[0])
        self.done: list[tuple[int, str, tuple[int, ...]]] = []
        """(cycle, what, nodes) of every event so far, in order"""

    @property
    def next_cycle(self) -> int | None:
        """The cycle of the next event (None: none left)."""
        return self._events[0][0] if self._events else None

    def step(self, now_ns: int, send_error_frame) -> None:
        """Act on every event due by the SYNCs received so far (``arm.cycles``);
        ``send_error_frame(msg)`` puts an error frame on the bus."""
        arm = self._arm
        while self._events and self._events[0][0] <= arm.cycles:
            k, what, nodes = self._events.pop(0)
            for nid in nodes:
                if what == "bus_off":
                    arm.bus_off(nid, now_ns)
                elif what == "back_on_bus":
                    arm.back_on_bus(nid, now_ns)
                elif what == "error_passive":
                    arm.node(nid).can_error_passive(now_ns)
            if what == "error_frame":  # one bus error, seen by every station (one frame for the whole bus)
                send_error_frame(bus_error_frame())
            self.done.append((k, what, nodes))
