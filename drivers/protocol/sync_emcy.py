"""SYNC and EMCY, the CiA 301 special function objects of function code 0b0001 (COB-ID
0x080 is SYNC, 0x080 + node id the node's EMCY): their frames, and the SYNC counter's rule.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from drivers.errors import ProtocolError
from drivers.protocol.constants import COB_SYNC, SYNC_COUNTER_MAX, emcy_cob
from drivers.protocol.frame import Frame, check_node_id, need_length


# --------------------------------------------------------------------------- SYNC

def encode_sync(counter: int | None) -> Frame:
    """SYNC on 0x080 with a 1-byte counter 1..240, or no data (counter None, 0x1019 = 0)."""
    if counter is None:
        return Frame(COB_SYNC, b"")
    if not 1 <= counter <= SYNC_COUNTER_MAX:
        raise ProtocolError(f"SYNC counter {counter} out of range 1..{SYNC_COUNTER_MAX}")
    return Frame(COB_SYNC, bytes((counter,)))


def decode_sync(data: bytes) -> int | None:
    """Counter of a SYNC frame, None for a 0-byte SYNC."""
    if len(data) == 1:  # every SYNC of a cycle: the common case first
        if not 1 <= data[0] <= SYNC_COUNTER_MAX:
            raise ProtocolError(f"SYNC counter {data[0]} out of range 1..{SYNC_COUNTER_MAX}")
        return data[0]
    need_length(data, (0, 1), "SYNC")  # 0 bytes, or the length error
    return None


def next_sync_counter(counter: int, overflow: int = SYNC_COUNTER_MAX) -> int:
    """Counter after ``counter`` (1..overflow, wrapping to 1)."""
    return 1 if counter >= overflow else counter + 1


# --------------------------------------------------------------------------- EMCY

@dataclass(frozen=True)
class EmcyMessage:
    """Emergency object: error code (UINT16), error register (0x1001), 5 manufacturer bytes."""

    code: int
    error_register: int
    manufacturer: bytes = b"\x00" * 5


def encode_emcy(node_id: int, code: int, error_register: int, manufacturer: bytes = b"") -> Frame:
    check_node_id(node_id)
    if not 0 <= code <= 0xFFFF or not 0 <= error_register <= 0xFF:
        raise ProtocolError(f"EMCY: code 0x{code:X} / register 0x{error_register:X} out of range")
    if len(manufacturer) > 5:
        raise ProtocolError(f"EMCY: at most 5 manufacturer bytes, got {len(manufacturer)}")
    data = struct.pack("<HB", code, error_register) + bytes(manufacturer).ljust(5, b"\x00")
    return Frame(emcy_cob(node_id), data)


def decode_emcy(data: bytes) -> EmcyMessage:
    need_length(data, 8, "EMCY")
    code, reg = struct.unpack_from("<HB", data)
    return EmcyMessage(code, reg, bytes(data[3:8]))
