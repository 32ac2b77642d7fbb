"""The master's NMT and error-control service: :class:`NodeMonitor`.

NMT commands, the master's heartbeat (producer), the nodes' heartbeats (consumer) and
boot-ups, their EMCYs. It is handed the frames it serves by the receive side of
:class:`~drivers.master.cyclic.CyclicExchange` (:meth:`NodeMonitor.on_heartbeat`,
:meth:`NodeMonitor.on_emcy`), and runs once a cycle as the last step of ``collect``
(:meth:`NodeMonitor.cycle_step`): what it detects is raised there.
"""
from __future__ import annotations

from drivers.errors import NodeFault, NodeTimeout
from drivers.master.link import Link
from drivers.protocol import codec as c
from drivers.protocol.constants import (EMCY_BUS_OFF_RECOVERED, EMCY_ERROR_PASSIVE, MASTER_NODE_ID, HeartbeatState,
                                        NmtCommand, emcy_meaning)


class NodeMonitor:
    """NMT master, heartbeat producer and consumer, boot-up and EMCY consumer over one :class:`Link`."""

    def __init__(self, link: Link):
        self._link = link
        self.emcy_events: list[tuple[int, int, int]] = []
        """(node, code, error register) of every EMCY since the last cycle step (cleared
        when only error resets came; a fault's stay until the caller clears them)"""
        self._booted: set[int] = set()
        """nodes whose boot-up message came since :meth:`forget_boot_ups`"""
        self._last_hb_sent = 0
        """when the master's heartbeat last went out [ns, driver clock]"""
        self._heartbeat = c.encode_heartbeat(MASTER_NODE_ID, HeartbeatState.OPERATIONAL)

    # ------------------------------------------------------------------ NMT
    def command(self, cmd: NmtCommand, node: int = 0) -> None:
        """An NMT command to ``node`` (0: every node); a refused send raises BusError."""
        self._link.send(c.encode_nmt(cmd, node))

    def forget_boot_ups(self) -> None:
        """Forget the boot-ups seen so far (before an NMT reset, whose boot-ups are awaited)."""
        self._booted.clear()

    def heard(self, *, bootup_only: bool = False) -> set[int]:
        """The nodes that sent a boot-up since :meth:`forget_boot_ups` (``bootup_only``), or
        that were heard at all (boot-up, heartbeat, TPDO)."""
        return set(self._booted) if bootup_only else self._booted | set(self._link.last_seen_ns)

    # ------------------------------------------------------------------ received
    def on_heartbeat(self, node: int, data: bytes, now: int) -> None:
        """A node's heartbeat or boot-up (0x700 + node): heard now. ProtocolError if malformed."""
        st = c.decode_heartbeat(data)
        self._link.last_seen_ns[node] = now
        if st is HeartbeatState.BOOTUP:
            self._booted.add(node)

    def on_emcy(self, node: int, data: bytes) -> None:
        """A node's EMCY (0x080 + node): kept for the cycle step. ProtocolError if malformed."""
        e = c.decode_emcy(data)
        link = self._link
        link.stats.emcy += 1
        if e.code == EMCY_ERROR_PASSIVE:
            link.stats.error_passive += 1
        elif e.code == EMCY_BUS_OFF_RECOVERED:
            link.bus_off_nodes[node] = link.clock()
        self.emcy_events.append((node, e.code, e.error_register))

    # ------------------------------------------------------------------ each cycle
    def cycle_step(self) -> None:
        """The cycle's error control, after its TPDOs are in: NodeFault for the EMCYs of
        faults received (:meth:`raise_emcy_faults`), then what :meth:`service` does
        (written out here: the cycle makes the calls it made before, no more)."""
        if self.emcy_events:
            self.raise_emcy_faults()
        link = self._link
        now = link.clock()
        self.produce_heartbeat(now)
        if not link.lockstep:
            self.check_heartbeats(now)

    def service(self, now: int | None = None) -> None:
        """The master's heartbeat when due, and (real time) the heartbeat consumer's check."""
        link = self._link
        now = link.clock() if now is None else now
        self.produce_heartbeat(now)
        if not link.lockstep:
            self.check_heartbeats(now)

    def produce_heartbeat(self, now: int) -> None:
        """The master's heartbeat, when one heartbeat time has passed since the last (a refusal is counted)."""
        if now - self._last_hb_sent >= self._link.heartbeat_ms * 1_000_000:
            self._last_hb_sent = now
            self._link.send_raw(self._heartbeat.cob_id, self._heartbeat.data, now)

    def check_heartbeats(self, now: int | None = None) -> None:
        """NodeTimeout naming every node silent for longer than the heartbeat consumer time."""
        link = self._link
        now = link.clock() if now is None else now
        limit = link.heartbeat_consumer_ms * 1_000_000
        last_seen = link.last_seen_ns
        silent = [n for n in link.node_ids if now - last_seen.get(n, now) > limit]
        if silent:
            raise NodeTimeout(f"node{'s' if len(silent) > 1 else ''} {', '.join(map(str, silent))} "
                              f"silent for more than {link.heartbeat_consumer_ms} ms (heartbeat consumer time; "
                              f"producer time {link.heartbeat_ms} ms){link.hub_note(silent)}{link.bus_off_note(silent)}",
                              link.lose(silent))

    def raise_emcy_faults(self) -> None:
        """The EMCYs received since the last cycle: NodeFault naming every node whose latest
        EMCY is a fault (not 0x0000, error reset, and with the generic error bit 0 of the error
        register: an error in force, CiA 301), grouped by code, e.g. all joints' SYNC watchdogs
        at once after a stall. ``node_id``/``code``: the last such EMCY. Error resets and
        events without the generic bit (an RPDO of the wrong length, 0x8210/0x8220: counted
        in ``stats.emcy``, not a fault) alone clear the list."""
        latest = {}
        for node, code, reg in self.emcy_events:
            latest[node] = (code, reg)  # a node's later EMCY replaces its earlier one
        faults = [(node, code, reg) for node, (code, reg) in latest.items() if code != 0x0000 and reg & 0x01]
        if not faults:
            self.emcy_events.clear()
            return
        by_code: dict[tuple[int, int], list[int]] = {}
        for node, code, reg in faults:
            by_code.setdefault((code, reg), []).append(node)
        said = "; ".join(f"node{'s' if len(nodes) > 1 else ''} {', '.join(map(str, sorted(nodes)))}: EMCY "
                         f"0x{code:04X} ({emcy_meaning(code)}), error register 0x{reg:02X}"
                         for (code, reg), nodes in by_code.items())
        # the last EMCY of a node whose latest is a fault (reversed: a node's first is its latest)
        node = next(n for n, _, _ in reversed(self.emcy_events) if latest[n][0] != 0x0000 and latest[n][1] & 0x01)
        raise NodeFault(said, node_id=node, code=latest[node][0])
