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


ABORT_CODES: dict[int, str] = {
    0x05030000: "toggle bit not alternated",
    0x05040000: "SDO protocol timed out",
    0x05040001: "client/server command specifier not valid or unknown",
    0x05040002: "invalid block size (block mode only)",
    0x05040003: "invalid sequence number (block mode only)",
    0x05040004: "CRC error (block mode only)",
    0x05040005: "out of memory",
    0x06010000: "unsupported access to an object",
    0x06010001: "attempt to read a write only object",
    0x06010002: "attempt to write a read only object",
    0x06020000: "object does not exist in the object dictionary",
    0x06040041: "object cannot be mapped to the PDO",
    0x06040042: "the number and length of the objects to be mapped would exceed PDO length",
    0x06040043: "general parameter incompatibility",
    0x06060000: "access failed due to a hardware error",
    0x06070010: "data type does not match, length of service parameter does not match",
    0x06070012: "data type does not match, length of service parameter too high",
    0x06070013: "data type does not match, length of service parameter too low",
    0x06090011: "sub-index does not exist",
    0x06090030: "invalid value for parameter (download only)",
    0x06090031: "value of parameter written too high (download only)",
    0x06090032: "value of parameter written too low (download only)",
    0x08000000: "general error",
    0x08000020: "data cannot be transferred or stored to the application",
    0x08000021: "data cannot be transferred because of local control",
    0x08000022: "data cannot be transferred because of the present device state",
}
"""CiA 301 SDO abort codes and their meanings (the words an SdoAbortError says;
``drivers.protocol.constants.Abort`` names the ones this stack produces)"""


def abort_meaning(code: int) -> str:
    """Human-readable meaning of a CiA 301 SDO abort code ("unknown abort code" if unlisted)."""
    return ABORT_CODES.get(code, "unknown abort code")


class SdoAbortError(ProtocolError):
    """An SDO transfer was aborted (by the server or by us), with its CiA 301 abort code."""

    def __init__(self, code: int, node_id: int | None = None, index: int = 0, subindex: int = 0):
        self.code = code
        self.node_id = node_id
        self.index = index
        self.subindex = subindex
        who = f"node {node_id} " if node_id is not None else ""
        super().__init__(
            f"SDO abort from {who}at 0x{index:04X}:{subindex:02X}: "
            f"0x{code:08X} ({abort_meaning(code)})"
        )
