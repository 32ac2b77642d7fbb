"""The error tree of the drivers package.

Every error carries what a user needs to act: which node, which object, which code.
Where a builtin fits, the error also inherits it (``NodeTimeout`` is a ``TimeoutError``).
"""
from __future__ import annotations


class DriverError(Exception):
    """Base of every error raised by :mod:`drivers`."""


class BusError(DriverError):
    """The bus could not be opened, or a send/receive failed at the interface."""


class BusBusyError(BusError):
    """Another master already drives this bus (one controller per bus)."""


class BusSpecError(BusError, ValueError):
    """A ``--bus INTERFACE:CHANNEL`` spec is malformed or refused for this process."""


class ProtocolError(DriverError, ValueError):
    """A frame or value does not fit the protocol (wrong length, bad field, unknown code)."""


class NodeTimeout(DriverError, TimeoutError):
    """A node did not answer in time. ``node_ids`` names the silent nodes."""

    def __init__(self, message: str, node_ids: tuple[int, ...] = ()):
        super().__init__(message)
        self.node_ids = tuple(node_ids)


class NodeFault(DriverError):
    """A node reported a fault (EMCY or DS402 fault state). ``code`` is the EMCY error code."""

    def __init__(self, message: str, node_id: int | None = None, code: int | None = None):
        super().__init__(message)
        self.node_id = node_id
        self.code = code


class SdoAbortError(ProtocolError):
    """An SDO transfer was aborted (by the server or by us), with its CiA 301 abort code."""

    def __init__(self, code: int, node_id: int | None = None, index: int = 0, subindex: int = 0):
        from drivers.protocol.constants import abort_meaning

        self.code = code
        self.node_id = node_id
        self.index = index
        self.subindex = subindex
        who = f"node {node_id} " if node_id is not None else ""
        super().__init__(
            f"SDO abort from {who}at 0x{index:04X}:{subindex:02X}: "
            f"0x{code:08X} ({abort_meaning(code)})"
        )
