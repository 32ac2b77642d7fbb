"""CiA 301 static data types and one object value's wire form (little-endian).

What an object dictionary entry's type is (:class:`DataType`, also the dummy-mapping
object index) and how one value of it is written on the wire (:func:`pack_value`,
:func:`unpack_value`: what an SDO transfer carries and a PDO maps). Every error is a
:class:`drivers.errors.ProtocolError` naming the type and what was expected.
"""
from __future__ import annotations

import enum
import struct

from drivers.errors import ProtocolError


class DataType(enum.IntEnum):
    """CiA 301 static data types (their index is also the dummy-mapping object index)."""

    BOOLEAN = 0x0001
    INTEGER8 = 0x0002
    INTEGER16 = 0x0003
    INTEGER32 = 0x0004
    UNSIGNED8 = 0x0005
    UNSIGNED16 = 0x0006
    UNSIGNED32 = 0x0007
    REAL32 = 0x0008
    VISIBLE_STRING = 0x0009
    INTEGER64 = 0x0015
    UNSIGNED64 = 0x001B

    @property
    def size(self) -> int | None:
        """Size in bytes (None for VISIBLE_STRING, which is variable)."""
        return _SIZE[self]

    @property
    def bits(self) -> int:
        return 8 * (_SIZE[self] or 0)

    @property
    def is_integer(self) -> bool:
        return self in _INT_RANGE

    @property
    def int_range(self) -> tuple[int, int]:
        """(min, max) representable by an integer type."""
        return _INT_RANGE[self]


_SIZE = {
    DataType.BOOLEAN: 1, DataType.INTEGER8: 1, DataType.INTEGER16: 2, DataType.INTEGER32: 4,
    DataType.UNSIGNED8: 1, DataType.UNSIGNED16: 2, DataType.UNSIGNED32: 4, DataType.REAL32: 4,
    DataType.VISIBLE_STRING: None, DataType.INTEGER64: 8, DataType.UNSIGNED64: 8,
}
STRUCT_CODE = {
    DataType.BOOLEAN: "B", DataType.INTEGER8: "b", DataType.INTEGER16: "h", DataType.INTEGER32: "i",
    DataType.UNSIGNED8: "B", DataType.UNSIGNED16: "H", DataType.UNSIGNED32: "I", DataType.REAL32: "f",
    DataType.INTEGER64: "q", DataType.UNSIGNED64: "Q",
}
"""the ``struct`` format character of each fixed-size type (little-endian with ``<``): a PDO
layout is its mapped types' characters in mapping order"""
_FORMAT = {dt: "<" + ch for dt, ch in STRUCT_CODE.items()}
_INT_RANGE = {
    DataType.BOOLEAN: (0, 1), DataType.INTEGER8: (-0x80, 0x7F),
    DataType.INTEGER16: (-0x8000, 0x7FFF), DataType.INTEGER32: (-0x8000_0000, 0x7FFF_FFFF),
    DataType.UNSIGNED8: (0, 0xFF), DataType.UNSIGNED16: (0, 0xFFFF),
    DataType.UNSIGNED32: (0, 0xFFFF_FFFF),
    DataType.INTEGER64: (-0x8000_0000_0000_0000, 0x7FFF_FFFF_FFFF_FFFF), DataType.UNSIGNED64: (0, 0xFFFF_FFFF_FFFF_FFFF),
}


def pack_value(dtype: DataType, value: int | float | str) -> bytes:
    """Encode one object value in its CiA 301 little-endian wire form."""
    if dtype is DataType.VISIBLE_STRING:
        if not isinstance(value, str):
            raise ProtocolError(f"VISIBLE_STRING needs a str, got {type(value).__name__}")
        try:
            return value.encode("ascii")
        except UnicodeEncodeError as exc:
            raise ProtocolError(f"VISIBLE_STRING must be ASCII: {value!r}") from exc
    if dtype is DataType.REAL32:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise ProtocolError(f"REAL32 needs a number, got {value!r}")
        return struct.pack("<f", value)
    if not isinstance(value, int) or isinstance(value, bool) and dtype is not DataType.BOOLEAN:
        raise ProtocolError(f"{dtype.name} needs an int, got {value!r}")
    lo, hi = dtype.int_range
    if not lo <= value <= hi:
        raise ProtocolError(f"{value} does not fit {dtype.name} (expected {lo}..{hi})")
    return struct.pack(_FORMAT[dtype], value)


def unpack_value(dtype: DataType, data: bytes) -> int | float | str:
    """Decode one object value; the length must be exactly the type's size."""
    if dtype is DataType.VISIBLE_STRING:
        try:
            return bytes(data).decode("ascii")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"VISIBLE_STRING is not ASCII: {bytes(data)!r}") from exc
    if len(data) != dtype.size:
        raise ProtocolError(f"{dtype.name} needs {dtype.size} bytes, got {len(data)}")
    value = struct.unpack(_FORMAT[dtype], data)[0]
    if dtype is DataType.BOOLEAN and value > 1:
        raise ProtocolError(f"BOOLEAN must be 0 or 1, got {value}")
    return value

