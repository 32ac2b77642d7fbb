"""The CAN data frame as the protocol sees it, and what every service's codec shares.

A :class:`Frame` is an 11-bit COB-ID and its data; the services' codecs (:mod:`.nmt`,
:mod:`.sync_emcy`, :mod:`.sdo`, :mod:`.pdo`) make and read them, and the one place a frame
becomes a python-can message is ``drivers.bus.to_message``. The CAN FD data lengths and
padding are here because every service's frame may be an FD frame on the FD profile.
"""
from __future__ import annotations

from typing import NamedTuple

from drivers.errors import ProtocolError
from drivers.protocol.constants import MAX_NODE_ID


class Frame(NamedTuple):
    """A CAN data frame as the codec sees it: 11-bit COB-ID and 0..8 data bytes (classic
    CAN), or one of :data:`FD_DATA_LENGTHS` on the CAN FD profile; whether it goes out
    as an FD frame is the bus profile's, not the frame's."""

    cob_id: int
    data: bytes


FD_DATA_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
"""The data lengths a CAN FD frame can have (DLC 0..15, ISO 11898-1:2015 table 5) [bytes]."""


def fd_frame_length(n_bytes: int) -> int:
    """The shortest CAN FD data length that holds ``n_bytes`` (e.g. 28 -> 32) [bytes]."""
    if 0 <= n_bytes <= 64:
        return next(n for n in FD_DATA_LENGTHS if n >= n_bytes)
    raise ProtocolError(f"CAN FD frames carry 0..64 data bytes, got {n_bytes}")


def fd_padded(data: bytes) -> bytes:
    """``data`` zero-padded to the next valid CAN FD data length (unchanged if it is one)."""
    n = fd_frame_length(len(data))
    return data if n == len(data) else bytes(data).ljust(n, b"\0")


def need_length(data: bytes, n: int | tuple[int, ...], what: str) -> None:
    """ProtocolError unless ``data`` has ``n`` bytes (or one of the lengths ``n``) for ``what``."""
    ok = len(data) in n if isinstance(n, tuple) else len(data) == n
    if not ok:
        raise ProtocolError(f"{what}: expected {n} data bytes, got {len(data)}")


def check_node_id(node_id: int, allow_broadcast: bool = False) -> None:
    """ProtocolError unless ``node_id`` is 1..127 (0..127 with ``allow_broadcast``)."""
    lo = 0 if allow_broadcast else 1
    if not lo <= node_id <= MAX_NODE_ID:
        raise ProtocolError(f"node id {node_id} out of range {lo}..{MAX_NODE_ID}")
