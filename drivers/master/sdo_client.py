"""The master's SDO client: :class:`SdoClient`, the transfers of
:mod:`drivers.protocol.sdo` driven over the bus, one per node at a time and every node's
at once. The answers come from the receive side of
:class:`~drivers.master.cyclic.CyclicExchange` (:meth:`SdoClient.on_response`); while a
transfer waits, the master's ``wait`` (the driver's pump: frames handled, its heartbeat
going on) runs. Every wait is timed by the link's clock (ns).
"""
from __future__ import annotations

from typing import Callable

from drivers.errors import DriverError, NodeTimeout, ProtocolError, SdoAbortError
from drivers.master.link import Link
from drivers.protocol import codec as c
from drivers.protocol.codec import DataType, Frame
from drivers.protocol.constants import Abort, sdo_rx_cob
from drivers.protocol.sdo import (
    BlockDownloadTransfer, BlockUploadTransfer, ClientTransfer, DownloadTransfer, UploadTransfer,
)

U32 = DataType.UNSIGNED32


class SdoClient:
    """Expedited, segmented and block SDO uploads and downloads to the arm's nodes over one :class:`Link`."""

    def __init__(self, link: Link, wait: Callable[[float], None], timeout_s: float):
        self._link = link
        self._wait = wait
        """handle the frames that arrive within the given time [s] (the driver's pump)"""
        self.timeout_s = timeout_s
        """the time a node has to answer each step of a transfer [s]"""
        self._pending: dict[int, list[bytes]] = {}
        """the SDO answers received, by node, not yet taken by its transfer"""

    def on_response(self, node: int, data: bytes) -> None:
        """An SDO answer of ``node`` (0x580 + node), kept for its transfer."""
        self._pending.setdefault(node, []).append(data)

    def transfer(self, node: int, transfer: ClientTransfer) -> bytes | None:
        """Run one transfer; its result (an upload's data). SdoAbortError, NodeTimeout, BusError."""
        error = self.each({node: transfer}).get(node)
        if error is not None:
            raise error
        return transfer.result

    def each(self, transfers: dict[int, ClientTransfer], timeout_s: float | None = None) -> dict[int, DriverError]:
        """Run one SDO transfer per node, all at once (each node's server answers only its
        own): the wait is that of the slowest node, at most the SDO timeout (``timeout_s``,
        else :attr:`timeout_s`) per step, not the sum over the nodes. Returns the error of
        each node that failed (a node that timed out is marked lost on the link); a refused
        send raises BusError."""
        link, pending = self._link, self._pending
        timeout_s = self.timeout_s if timeout_s is None else timeout_s
        timeout_ns = int(timeout_s * 1e9)
        errors: dict[int, DriverError] = {}
        deadline: dict[int, int] = {}
        for node, transfer in transfers.items():
            pending.pop(node, None)
            link.send(Frame(sdo_rx_cob(node), transfer.first()))
            deadline[node] = link.clock() + timeout_ns
        while deadline:
            for node in list(deadline):
                transfer = transfers[node]
                answers = pending.get(node)
                while answers and node in deadline:  # a block upload's block: every segment at once
                    try:
                        requests = transfer.respond(answers.pop(0))
                    except SdoAbortError as exc:
                        if transfer.local_abort is not None:  # our finding: the server is told
                            link.send(Frame(sdo_rx_cob(node), transfer.abort_request(transfer.local_abort)))
                        if exc.node_id is None:
                            exc.node_id = node
                        errors[node] = exc
                        del deadline[node]
                        break
                    for req in requests:
                        link.send(Frame(sdo_rx_cob(node), req))
                    if transfer.done:
                        del deadline[node]
                    else:
                        deadline[node] = link.clock() + timeout_ns
                if node in deadline and not answers and link.clock() >= deadline[node]:
                    del deadline[node]
                    link.send(Frame(sdo_rx_cob(node), transfer.abort_request(Abort.TIMEOUT)))
                    errors[node] = NodeTimeout(
                        f"node {node}: no SDO answer within {timeout_s * 1000:.0f} ms for "
                        f"0x{transfer.index:04X}:{transfer.subindex:02X} (is the node powered and "
                        "on this bus, with this node id?)", link.lose((node,)))
            if deadline:
                self._wait(min(0.05, max(0, min(deadline.values()) - link.clock()) * 1e-9))
        return errors

    def read(self, node: int, index: int, subindex: int = 0, *, block: bool = False, pst: int = 0) -> bytes:
        """Upload one object's value (raw bytes); ``block``: by a block upload (CRC checked),
        which the node may switch to an expedited or segmented one for at most ``pst`` bytes."""
        if block:
            return self.transfer(node, BlockUploadTransfer(index, subindex, node_id=node, pst=pst))
        return self.transfer(node, UploadTransfer(index, subindex, node_id=node))

    def write(self, node: int, index: int, subindex: int, data: bytes, *, block: bool = False) -> None:
        """Download one object's value (raw bytes); ``block``: by a block download (with a CRC)."""
        transfer = (BlockDownloadTransfer(index, subindex, data, node_id=node) if block
                    else DownloadTransfer(index, subindex, data, node_id=node))
        self.transfer(node, transfer)

    def read_value(self, node: int, index: int, sub: int = 0, dtype: DataType = U32) -> int:
        """Upload one object's value as an integer of ``dtype``; ProtocolError naming the object if it is not one."""
        transfer = UploadTransfer(index, sub, node_id=node)
        raw = self.transfer(node, transfer)
        if transfer.unsized and dtype.size is not None:
            raw = raw[:dtype.size]  # expedited without size indication (0x42): the type's length counts
        try:
            return c.unpack_value(dtype, raw)
        except ProtocolError as exc:
            raise ProtocolError(f"node {node}: 0x{index:04X}:{sub:02X}: {exc}") from None

    def write_value(self, node: int, index: int, sub: int, dtype: DataType, value: int) -> None:
        """Download an integer of ``dtype`` to one object."""
        self.write(node, index, sub, c.pack_value(dtype, value))
