"""The codec: pure functions between typed values and CAN frame data. No I/O.

This is the one module of the stack where bytes exist. Every decoder raises only
:class:`drivers.errors.ProtocolError` for data that does not fit; every encoder raises it
for a value that does not fit the wire type (out of range, not finite). Values are SI
after decode (rad, rad/s, N m, N); the scaling of each PDO field is given beside it and in
docs/PROTOCOL.md.

Layouts (DESIGN 3.2):

- joint TPDO1: position INT32 @ 1 urad, velocity INT16 @ 1 mrad/s, torque INT16 @ torque scale
- joint TPDO2: statusword UINT16, error register UINT8, mode display INT8
- joint RPDO1: controlword UINT16, target torque INT16 @ torque scale
- F/T TPDO1: Fx, Fy, Fz INT16 @ 0.01 N, status UINT16
- F/T TPDO2: Tx, Ty, Tz INT16 @ 0.001 N m, counter UINT16
- CAN FD arm RPDO (``bus.fd: true``): per joint controlword UINT16 + target torque INT16
  @ its torque scale, in joint order, zero-padded to a valid CAN FD data length
- CAN FD arm TPDO (the arm hub's TPDO1, ``bus.fd_arm_tpdo``): per joint the joint TPDO1's
  8 bytes (position INT32 @ 1 urad, velocity INT16 @ 1 mrad/s, torque INT16 @ its torque
  scale), in joint order, zero-padded to a valid CAN FD data length
"""
from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass
from typing import NamedTuple, Sequence

from drivers.errors import ProtocolError
from drivers.protocol.constants import (
    COB_NMT, COB_SYNC, MAX_NODE_ID, SYNC_COUNTER_MAX, HeartbeatState, NmtCommand, emcy_cob, heartbeat_cob,
)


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


# --------------------------------------------------------------------------- data types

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

    @property
    def size(self) -> int | None:
        """Size in bytes (None for VISIBLE_STRING, which is variable)."""
        return _DT_SIZE[self]

    @property
    def bits(self) -> int:
        return 8 * (_DT_SIZE[self] or 0)

    @property
    def is_integer(self) -> bool:
        return self in _DT_INT_RANGE

    @property
    def int_range(self) -> tuple[int, int]:
        """(min, max) representable by an integer type."""
        return _DT_INT_RANGE[self]


_DT_SIZE = {
    DataType.BOOLEAN: 1, DataType.INTEGER8: 1, DataType.INTEGER16: 2, DataType.INTEGER32: 4,
    DataType.UNSIGNED8: 1, DataType.UNSIGNED16: 2, DataType.UNSIGNED32: 4, DataType.REAL32: 4,
    DataType.VISIBLE_STRING: None,
}
_DT_FMT = {
    DataType.BOOLEAN: "<B", DataType.INTEGER8: "<b", DataType.INTEGER16: "<h",
    DataType.INTEGER32: "<i", DataType.UNSIGNED8: "<B", DataType.UNSIGNED16: "<H",
    DataType.UNSIGNED32: "<I", DataType.REAL32: "<f",
}
_DT_INT_RANGE = {
    DataType.BOOLEAN: (0, 1), DataType.INTEGER8: (-0x80, 0x7F),
    DataType.INTEGER16: (-0x8000, 0x7FFF), DataType.INTEGER32: (-0x8000_0000, 0x7FFF_FFFF),
    DataType.UNSIGNED8: (0, 0xFF), DataType.UNSIGNED16: (0, 0xFFFF),
    DataType.UNSIGNED32: (0, 0xFFFF_FFFF),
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
    return struct.pack(_DT_FMT[dtype], value)


def unpack_value(dtype: DataType, data: bytes) -> int | float | str:
    """Decode one object value; the length must be exactly the type's size."""
    if dtype is DataType.VISIBLE_STRING:
        try:
            return bytes(data).decode("ascii")
        except UnicodeDecodeError as exc:
            raise ProtocolError(f"VISIBLE_STRING is not ASCII: {bytes(data)!r}") from exc
    if len(data) != dtype.size:
        raise ProtocolError(f"{dtype.name} needs {dtype.size} bytes, got {len(data)}")
    value = struct.unpack(_DT_FMT[dtype], data)[0]
    if dtype is DataType.BOOLEAN and value > 1:
        raise ProtocolError(f"BOOLEAN must be 0 or 1, got {value}")
    return value


# --------------------------------------------------------------------------- helpers

def _need_len(data: bytes, n: int | tuple[int, ...], what: str) -> None:
    ok = len(data) in n if isinstance(n, tuple) else len(data) == n
    if not ok:
        raise ProtocolError(f"{what}: expected {n} data bytes, got {len(data)}")


def _to_count(value: float, scale: float, lo: int, hi: int, what: str) -> int:
    """SI value -> integer count at ``scale`` SI units per count, rounded to nearest."""
    if not math.isfinite(value):
        raise ProtocolError(f"{what}: value is not finite ({value!r})")
    count = round(value / scale)
    if not lo <= count <= hi:
        raise ProtocolError(
            f"{what}: {value!r} is {count} counts at {scale:g}/count, expected {lo}..{hi}"
        )
    return count


def _check_node(node_id: int, allow_broadcast: bool = False) -> None:
    lo = 0 if allow_broadcast else 1
    if not lo <= node_id <= MAX_NODE_ID:
        raise ProtocolError(f"node id {node_id} out of range {lo}..{MAX_NODE_ID}")


# --------------------------------------------------------------------------- NMT

@dataclass(frozen=True)
class NmtMessage:
    """NMT node control: command for ``node_id`` (0 = all nodes)."""

    command: NmtCommand
    node_id: int


def encode_nmt(command: NmtCommand, node_id: int) -> Frame:
    """NMT command on COB-ID 0x000: [command specifier, node id]."""
    _check_node(node_id, allow_broadcast=True)
    return Frame(COB_NMT, bytes((int(NmtCommand(command)), node_id)))


def decode_nmt(data: bytes) -> NmtMessage:
    _need_len(data, 2, "NMT")
    try:
        cmd = NmtCommand(data[0])
    except ValueError:
        raise ProtocolError(f"NMT: unknown command specifier 0x{data[0]:02X}") from None
    if data[1] > MAX_NODE_ID:
        raise ProtocolError(f"NMT: node id {data[1]} out of range 0..{MAX_NODE_ID}")
    return NmtMessage(cmd, data[1])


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
    _need_len(data, (0, 1), "SYNC")  # 0 bytes, or the length error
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
    _check_node(node_id)
    if not 0 <= code <= 0xFFFF or not 0 <= error_register <= 0xFF:
        raise ProtocolError(f"EMCY: code 0x{code:X} / register 0x{error_register:X} out of range")
    if len(manufacturer) > 5:
        raise ProtocolError(f"EMCY: at most 5 manufacturer bytes, got {len(manufacturer)}")
    data = struct.pack("<HB", code, error_register) + bytes(manufacturer).ljust(5, b"\x00")
    return Frame(emcy_cob(node_id), data)


def decode_emcy(data: bytes) -> EmcyMessage:
    _need_len(data, 8, "EMCY")
    code, reg = struct.unpack_from("<HB", data)
    return EmcyMessage(code, reg, bytes(data[3:8]))


# --------------------------------------------------------------------------- heartbeat

def encode_heartbeat(node_id: int, state: HeartbeatState) -> Frame:
    """Heartbeat (or boot-up, state 0x00) on 0x700 + id."""
    _check_node(node_id)
    return Frame(heartbeat_cob(node_id), bytes((int(HeartbeatState(state)),)))


def decode_heartbeat(data: bytes) -> HeartbeatState:
    _need_len(data, 1, "heartbeat")
    try:
        return HeartbeatState(data[0] & 0x7F)
    except ValueError:
        raise ProtocolError(f"heartbeat: unknown NMT state 0x{data[0]:02X}") from None


# --------------------------------------------------------------------------- SDO

class SdoMessage:
    """Base of the typed SDO frames (one frame each, both directions)."""


@dataclass(frozen=True)
class SdoInitiateDownload(SdoMessage):
    """Client -> server. Expedited when ``data`` is given (1..4 bytes), else segmented
    with the total ``size`` (None = size not indicated)."""

    index: int
    subindex: int
    data: bytes | None = None
    size: int | None = None


@dataclass(frozen=True)
class SdoDownloadSegment(SdoMessage):
    """Client -> server: 0..7 data bytes, ``last`` set on the final segment."""

    toggle: int
    data: bytes
    last: bool


@dataclass(frozen=True)
class SdoInitiateUpload(SdoMessage):
    """Client -> server: read request."""

    index: int
    subindex: int


@dataclass(frozen=True)
class SdoUploadSegmentRequest(SdoMessage):
    """Client -> server: ask for the next segment."""

    toggle: int


@dataclass(frozen=True)
class SdoDownloadResponse(SdoMessage):
    """Server -> client: initiate download confirmed."""

    index: int
    subindex: int


@dataclass(frozen=True)
class SdoDownloadSegmentResponse(SdoMessage):
    """Server -> client: segment confirmed."""

    toggle: int


@dataclass(frozen=True)
class SdoUploadResponse(SdoMessage):
    """Server -> client. Expedited with ``data`` (1..4 bytes), else segmented with ``size``."""

    index: int
    subindex: int
    data: bytes | None = None
    size: int | None = None


@dataclass(frozen=True)
class SdoUploadSegment(SdoMessage):
    """Server -> client: 0..7 data bytes, ``last`` set on the final segment."""

    toggle: int
    data: bytes
    last: bool


@dataclass(frozen=True)
class SdoAbortMessage(SdoMessage):
    """Abort transfer, either direction, with a CiA 301 abort code."""

    index: int
    subindex: int
    code: int


class ClientCommand(enum.IntEnum):
    """SDO client command specifier: bits 5..7 of byte 0 of a request (CiA 301)."""

    DOWNLOAD_SEGMENT = 0
    INITIATE_DOWNLOAD = 1
    INITIATE_UPLOAD = 2
    UPLOAD_SEGMENT = 3
    ABORT = 4


class ServerCommand(enum.IntEnum):
    """SDO server command specifier: bits 5..7 of byte 0 of a response (CiA 301)."""

    UPLOAD_SEGMENT = 0
    DOWNLOAD_SEGMENT = 1
    INITIATE_UPLOAD = 2
    INITIATE_DOWNLOAD = 3
    ABORT = 4


_CS_SHIFT = 5
_CS_WITH_MUX = frozenset((ClientCommand.INITIATE_DOWNLOAD, ClientCommand.INITIATE_UPLOAD, ServerCommand.INITIATE_UPLOAD,
                          ServerCommand.INITIATE_DOWNLOAD, ClientCommand.ABORT))
"""Command specifiers of the SDO frames that carry index and subindex (either direction)."""
_MUX = struct.Struct("<HB")
_ABORT = struct.Struct("<BHBI")
_SIZE = struct.Struct("<BHBI")


def _check_mux(index: int, subindex: int) -> None:
    if not 0 <= index <= 0xFFFF or not 0 <= subindex <= 0xFF:
        raise ProtocolError(f"SDO: multiplexer 0x{index:X}:{subindex:X} out of range")


def _check_toggle(toggle: int) -> None:
    if toggle not in (0, 1):
        raise ProtocolError(f"SDO: toggle must be 0 or 1, got {toggle}")


def _expedited(cs: int, index: int, sub: int, data: bytes) -> bytes:
    if not 1 <= len(data) <= 4:
        raise ProtocolError(f"SDO: expedited data must be 1..4 bytes, got {len(data)}")
    n = 4 - len(data)
    return bytes((cs << _CS_SHIFT | n << 2 | 0x03,)) + _MUX.pack(index, sub) + bytes(data).ljust(4, b"\0")


def _initiate_segmented(cs: int, index: int, sub: int, size: int | None) -> bytes:
    if size is None:
        return bytes((cs << _CS_SHIFT,)) + _MUX.pack(index, sub) + b"\0" * 4
    if not 0 <= size <= 0xFFFF_FFFF:
        raise ProtocolError(f"SDO: size {size} out of range")
    return _SIZE.pack(cs << _CS_SHIFT | 0x01, index, sub, size)


def _segment(cs: int, toggle: int, data: bytes, last: bool) -> bytes:
    _check_toggle(toggle)
    if len(data) > 7:
        raise ProtocolError(f"SDO: a segment carries at most 7 bytes, got {len(data)}")
    n = 7 - len(data)
    return bytes((cs << _CS_SHIFT | toggle << 4 | n << 1 | int(last),)) + bytes(data).ljust(7, b"\0")


def _encode_abort(m: SdoAbortMessage) -> bytes:
    _check_mux(m.index, m.subindex)
    if not 0 <= m.code <= 0xFFFF_FFFF:
        raise ProtocolError(f"SDO: abort code {m.code} out of range")
    return _ABORT.pack(ClientCommand.ABORT << _CS_SHIFT, m.index, m.subindex, m.code)  # same code both ways


def encode_sdo_request(m: SdoMessage) -> bytes:
    """Client -> server SDO frame data (always 8 bytes)."""
    if isinstance(m, SdoInitiateDownload):
        _check_mux(m.index, m.subindex)
        if m.data is not None:
            return _expedited(ClientCommand.INITIATE_DOWNLOAD, m.index, m.subindex, m.data)
        return _initiate_segmented(ClientCommand.INITIATE_DOWNLOAD, m.index, m.subindex, m.size)
    if isinstance(m, SdoDownloadSegment):
        return _segment(ClientCommand.DOWNLOAD_SEGMENT, m.toggle, m.data, m.last)
    if isinstance(m, SdoInitiateUpload):
        _check_mux(m.index, m.subindex)
        return bytes((ClientCommand.INITIATE_UPLOAD << _CS_SHIFT,)) + _MUX.pack(m.index, m.subindex) + b"\0" * 4
    if isinstance(m, SdoUploadSegmentRequest):
        _check_toggle(m.toggle)
        return bytes((ClientCommand.UPLOAD_SEGMENT << _CS_SHIFT | m.toggle << 4,)) + b"\0" * 7
    if isinstance(m, SdoAbortMessage):
        return _encode_abort(m)
    raise ProtocolError(f"SDO: {type(m).__name__} is not a client request")


def encode_sdo_response(m: SdoMessage) -> bytes:
    """Server -> client SDO frame data (always 8 bytes)."""
    if isinstance(m, SdoUploadResponse):
        _check_mux(m.index, m.subindex)
        if m.data is not None:
            return _expedited(ServerCommand.INITIATE_UPLOAD, m.index, m.subindex, m.data)
        return _initiate_segmented(ServerCommand.INITIATE_UPLOAD, m.index, m.subindex, m.size)
    if isinstance(m, SdoUploadSegment):
        return _segment(ServerCommand.UPLOAD_SEGMENT, m.toggle, m.data, m.last)
    if isinstance(m, SdoDownloadResponse):
        _check_mux(m.index, m.subindex)
        return bytes((ServerCommand.INITIATE_DOWNLOAD << _CS_SHIFT,)) + _MUX.pack(m.index, m.subindex) + b"\0" * 4
    if isinstance(m, SdoDownloadSegmentResponse):
        _check_toggle(m.toggle)
        return bytes((ServerCommand.DOWNLOAD_SEGMENT << _CS_SHIFT | m.toggle << 4,)) + b"\0" * 7
    if isinstance(m, SdoAbortMessage):
        return _encode_abort(m)
    raise ProtocolError(f"SDO: {type(m).__name__} is not a server response")


def _decode_initiate(b0: int, data: bytes, expedited_cls, segmented_cls):
    index, sub = _MUX.unpack_from(data, 1)
    e, s = b0 >> 1 & 1, b0 & 1
    if e:
        n = (b0 >> 2 & 3) if s else 0
        return expedited_cls(index, sub, data=bytes(data[4:8 - n]))
    size = struct.unpack_from("<I", data, 4)[0] if s else None
    return segmented_cls(index, sub, size=size)


def decode_sdo_request(data: bytes) -> SdoMessage:
    """Client -> server frame; raises ProtocolError for a bad length or command specifier."""
    _need_len(data, 8, "SDO request")
    b0 = data[0]
    ccs = b0 >> _CS_SHIFT
    if ccs == ClientCommand.INITIATE_DOWNLOAD:
        return _decode_initiate(b0, data, SdoInitiateDownload, SdoInitiateDownload)
    if ccs == ClientCommand.DOWNLOAD_SEGMENT:
        n = b0 >> 1 & 7
        return SdoDownloadSegment(b0 >> 4 & 1, bytes(data[1:8 - n]), bool(b0 & 1))
    if ccs == ClientCommand.INITIATE_UPLOAD:
        return SdoInitiateUpload(*_MUX.unpack_from(data, 1))
    if ccs == ClientCommand.UPLOAD_SEGMENT:
        return SdoUploadSegmentRequest(b0 >> 4 & 1)
    if ccs == ClientCommand.ABORT:
        _, index, sub, code = _ABORT.unpack(data)
        return SdoAbortMessage(index, sub, code)
    raise ProtocolError(f"SDO request: client command specifier {ccs} not supported (0x{b0:02X})")


def decode_sdo_response(data: bytes) -> SdoMessage:
    """Server -> client frame; raises ProtocolError for a bad length or command specifier."""
    _need_len(data, 8, "SDO response")
    b0 = data[0]
    scs = b0 >> _CS_SHIFT
    if scs == ServerCommand.INITIATE_UPLOAD:
        return _decode_initiate(b0, data, SdoUploadResponse, SdoUploadResponse)
    if scs == ServerCommand.UPLOAD_SEGMENT:
        n = b0 >> 1 & 7
        return SdoUploadSegment(b0 >> 4 & 1, bytes(data[1:8 - n]), bool(b0 & 1))
    if scs == ServerCommand.INITIATE_DOWNLOAD:
        return SdoDownloadResponse(*_MUX.unpack_from(data, 1))
    if scs == ServerCommand.DOWNLOAD_SEGMENT:
        return SdoDownloadSegmentResponse(b0 >> 4 & 1)
    if scs == ServerCommand.ABORT:
        _, index, sub, code = _ABORT.unpack(data)
        return SdoAbortMessage(index, sub, code)
    raise ProtocolError(f"SDO response: server command specifier {scs} not supported (0x{b0:02X})")


def sdo_mux(data: bytes) -> tuple[int, int] | None:
    """(index, subindex) of an 8-byte initiate/abort SDO frame, else None (for error replies)."""
    if len(data) == 8 and data[0] >> _CS_SHIFT in _CS_WITH_MUX:
        return _MUX.unpack_from(data, 1)
    return None


# --------------------------------------------------------------------------- PDO scaling

POSITION_SCALE = 1e-6
"""rad per count of the joint TPDO1 position (INT32 at 1 urad)."""
VELOCITY_SCALE = 1e-3
"""rad/s per count of the joint TPDO1 velocity (INT16 at 1 mrad/s)."""
FORCE_SCALE = 0.01
"""N per count of the F/T TPDO1 force components (INT16 at 0.01 N)."""
FT_TORQUE_SCALE = 0.001
"""N m per count of the F/T TPDO2 torque components (INT16 at 0.001 N m)."""

_I16 = (-0x8000, 0x7FFF)
_I32 = (-0x8000_0000, 0x7FFF_FFFF)


def position_from_counts(count: int) -> float:
    """Joint position [rad] of a count at 1 urad (TPDO1, and 0x6064/0x607D over SDO)."""
    return count * POSITION_SCALE


def velocity_from_counts(count: int) -> float:
    """Joint velocity [rad/s] of a count at 1 mrad/s (TPDO1, and 0x606C/0x607F over SDO)."""
    return count * VELOCITY_SCALE


def torque_from_counts(count: int, torque_scale: float) -> float:
    """Joint torque [N m] of a count at ``torque_scale`` N m per count (0x2002, 0x2003)."""
    return count * torque_scale


def saturated_counts(value: float, scale: float, dtype: DataType) -> int:
    """A device's sample: SI ``value`` -> counts at ``scale`` SI units per count, rounded
    and saturated to the integer type's range; a non-finite value reads 0. Never raises
    (the encoders raise instead: a master must not send what does not fit)."""
    if not math.isfinite(value):
        return 0
    lo, hi = _DT_INT_RANGE[dtype]
    x = value / scale  # saturated before rounding: a huge finite value may overflow to inf here
    return lo if x <= lo else hi if x >= hi else round(x)


def joint_sample_counts(q: float, dq: float, tau: float, torque_scale: float,
                        permille_scale: float) -> tuple[int, int, int, int, int]:
    """A joint drive's sample at a SYNC, in one call (what five :func:`saturated_counts`
    give, at a fifth of the calls; the nodes answer every SYNC with it): position q [rad]
    -> INT32 at 1 urad (0x6064), velocity dq [rad/s] -> INT32 (0x606C) and INT16 (0x2001)
    at 1 mrad/s, torque tau [N m] -> INT16 at ``torque_scale`` (0x2002) and at
    ``permille_scale`` N m per count (0x6077, per mille of the rated torque). Each rounded,
    saturated to its type, a non-finite value 0."""
    isfinite = math.isfinite
    # each quotient saturated before it is rounded (as saturated_counts does)
    p = q / POSITION_SCALE if isfinite(q) else 0.0
    v = dq / VELOCITY_SCALE if isfinite(dq) else 0.0
    t, m = (tau / torque_scale, tau / permille_scale) if isfinite(tau) else (0.0, 0.0)
    return (-0x8000_0000 if p <= -0x8000_0000 else 0x7FFF_FFFF if p >= 0x7FFF_FFFF else round(p),
            -0x8000_0000 if v <= -0x8000_0000 else 0x7FFF_FFFF if v >= 0x7FFF_FFFF else round(v),
            -0x8000 if v <= -0x8000 else 0x7FFF if v >= 0x7FFF else round(v),
            -0x8000 if t <= -0x8000 else 0x7FFF if t >= 0x7FFF else round(t),
            -0x8000 if m <= -0x8000 else 0x7FFF if m >= 0x7FFF else round(m))


@dataclass(frozen=True)
class JointFeedback:
    """Joint TPDO1 decoded."""

    position: float
    """joint position q [rad]"""
    velocity: float
    """joint velocity dq [rad/s]"""
    torque: float
    """current-derived joint torque k_t * i * N [N m]"""


@dataclass(frozen=True)
class JointStatus:
    """Joint TPDO2 decoded."""

    statusword: int
    """CiA 402 statusword (0x6041)"""
    error_register: int
    """CiA 301 error register (0x1001)"""
    mode: int
    """modes of operation display (0x6061); 10 = cyclic synchronous torque"""


@dataclass(frozen=True)
class JointCommand:
    """Joint RPDO1 decoded."""

    controlword: int
    """CiA 402 controlword (0x6040)"""
    torque: float
    """target joint torque [N m]"""


@dataclass(frozen=True)
class FtForce:
    """F/T TPDO1 decoded (sensor frame = end-effector frame)."""

    force: tuple[float, float, float]
    """Fx, Fy, Fz [N]"""
    status: int
    """sensor status bits (0 = ok)"""


@dataclass(frozen=True)
class FtTorque:
    """F/T TPDO2 decoded."""

    torque: tuple[float, float, float]
    """Tx, Ty, Tz [N m]"""
    counter: int
    """sample counter (UINT16, wraps)"""


_TPDO1 = struct.Struct("<ihh")
_TPDO2 = struct.Struct("<HBb")
_RPDO1 = struct.Struct("<Hh")
_FT = struct.Struct("<hhhH")


def encode_joint_tpdo1(position: float, velocity: float, torque: float, torque_scale: float) -> bytes:
    """q [rad], dq [rad/s], tau [N m] -> 8 bytes; ``torque_scale`` in N m per count."""
    return _TPDO1.pack(
        _to_count(position, POSITION_SCALE, *_I32, "joint position"),
        _to_count(velocity, VELOCITY_SCALE, *_I16, "joint velocity"),
        _to_count(torque, torque_scale, *_I16, "joint torque"),
    )


def decode_joint_tpdo1(data: bytes, torque_scale: float) -> JointFeedback:
    return JointFeedback(*decode_joint_tpdo1_values(data, torque_scale))


def decode_joint_tpdo1_values(data: bytes, torque_scale: float) -> tuple[float, float, float]:
    """Fast path for the master's cycle: (q [rad], dq [rad/s], tau [N m]) of a joint
    TPDO1, without building a :class:`JointFeedback`; ``torque_scale`` in N m per count."""
    if len(data) != 8:
        raise ProtocolError(f"joint TPDO1: expected 8 data bytes, got {len(data)}")
    p, v, t = _TPDO1.unpack(data)
    return p * POSITION_SCALE, v * VELOCITY_SCALE, t * torque_scale


def encode_joint_tpdo2(statusword: int, error_register: int, mode: int) -> bytes:
    try:
        return _TPDO2.pack(statusword, error_register, mode)
    except struct.error as exc:
        raise ProtocolError(f"joint TPDO2: {exc}") from None


def decode_joint_tpdo2(data: bytes) -> JointStatus:
    _need_len(data, 4, "joint TPDO2")
    return JointStatus(*_TPDO2.unpack(data))


def encode_joint_rpdo1(controlword: int, torque: float, torque_scale: float) -> bytes:
    """controlword, target torque [N m] -> 4 bytes."""
    if not 0 <= controlword <= 0xFFFF:
        raise ProtocolError(f"controlword 0x{controlword:X} out of range 0..0xFFFF")
    return _RPDO1.pack(controlword, _to_count(torque, torque_scale, *_I16, "target torque"))


def encode_packed_torques(torques: Sequence[float], torque_scales: Sequence[float]) -> bytes:
    """Packed RPDO (DESIGN 3.2): up to 4 target torques [N m], INT16 each at its joint's
    torque scale, in joint order -> 2 bytes per joint. Each node maps its own slot and
    dummy entries (0x0003, INTEGER16) for the others."""
    if not 1 <= len(torques) <= 4 or len(torques) != len(torque_scales):
        raise ProtocolError(f"packed RPDO: 1..4 torques with a scale each, got {len(torques)} and "
                            f"{len(torque_scales)}")
    return struct.pack(f"<{len(torques)}h", *(_to_count(t, sc, *_I16, f"target torque {k + 1}")
                                               for k, (t, sc) in enumerate(zip(torques, torque_scales))))


def decode_packed_torques(data: bytes, torque_scales: Sequence[float]) -> tuple[float, ...]:
    _need_len(data, 2 * len(torque_scales), "packed RPDO")
    return tuple(v * sc for v, sc in zip(struct.unpack(f"<{len(torque_scales)}h", data), torque_scales))


_FD_SLOT = struct.Struct("<Hh")


def fd_arm_rpdo_length(n_joints: int) -> int:
    """Data length of the CAN FD arm RPDO for ``n_joints``: 4 bytes each, padded to a
    valid CAN FD length (7 joints: 28 -> 32 bytes; at most 16 joints in 64 bytes)."""
    if not 1 <= n_joints <= 16:
        raise ProtocolError(f"CAN FD arm RPDO: 1..16 joints (4 bytes each in at most 64), got {n_joints}")
    return fd_frame_length(4 * n_joints)


def encode_fd_arm_rpdo(controlwords: Sequence[int], torques: Sequence[float],
                       torque_scales: Sequence[float]) -> bytes:
    """CAN FD arm RPDO: per joint, in joint order, controlword UINT16 + target torque
    [N m] as INT16 at the joint's torque scale [N m/count]; zero bytes up to the FD
    length (:func:`fd_arm_rpdo_length`). Joint k maps bytes 4k..4k+3 into its RPDO1,
    with 32-bit dummy entries (0x0007) for the other joints' slots."""
    n = len(torques)
    if len(controlwords) != n or len(torque_scales) != n:
        raise ProtocolError(f"CAN FD arm RPDO: one controlword and one torque scale per torque, got "
                            f"{len(controlwords)}, {n} and {len(torque_scales)}")
    size = fd_arm_rpdo_length(n)
    out = bytearray(size)
    for k, (cw, t, sc) in enumerate(zip(controlwords, torques, torque_scales)):
        if not 0 <= cw <= 0xFFFF:
            raise ProtocolError(f"CAN FD arm RPDO: controlword 0x{cw:X} of joint {k + 1} out of range 0..0xFFFF")
        _FD_SLOT.pack_into(out, 4 * k, cw, _to_count(t, sc, *_I16, f"target torque {k + 1}"))
    return bytes(out)


def decode_fd_arm_rpdo(data: bytes, torque_scales: Sequence[float]) -> tuple[JointCommand, ...]:
    """The joints' commands of a CAN FD arm RPDO (its length must be the padded one)."""
    n = len(torque_scales)
    _need_len(data, fd_arm_rpdo_length(n), f"CAN FD arm RPDO of {n} joints")
    return tuple(JointCommand(cw, t * sc) for (cw, t), sc in
                 zip((_FD_SLOT.unpack_from(data, 4 * k) for k in range(n)), torque_scales))


def fd_arm_tpdo_length(n_joints: int) -> int:
    """Data length of the CAN FD arm TPDO (the arm hub's TPDO1) for ``n_joints``: 8 bytes
    each, padded to a valid CAN FD length (7 joints: 56 -> 64 bytes; 3 joints: 24; at
    most 8 joints in 64 bytes)."""
    if not 1 <= n_joints <= 8:
        raise ProtocolError(f"CAN FD arm TPDO: 1..8 joints (8 bytes each in at most 64), got {n_joints}")
    return fd_frame_length(8 * n_joints)


_ARM_TPDO: dict[int, struct.Struct] = {}
"""the arm TPDO's struct by joint count: ``<ihh`` per joint (the joint TPDO1's layout)"""


def _arm_tpdo_struct(n_joints: int) -> struct.Struct:
    st = _ARM_TPDO.get(n_joints)
    if st is None:
        fd_arm_tpdo_length(n_joints)  # raises for a count the frame cannot carry
        st = _ARM_TPDO[n_joints] = struct.Struct("<" + "ihh" * n_joints)
    return st


def encode_fd_arm_tpdo(positions: Sequence[float], velocities: Sequence[float], torques: Sequence[float],
                       torque_scales: Sequence[float]) -> bytes:
    """CAN FD arm TPDO: per joint, in joint order, q [rad] as INT32 @ 1 urad, dq [rad/s]
    as INT16 @ 1 mrad/s, tau [N m] as INT16 at the joint's torque scale [N m/count] (the
    joint TPDO1's 8 bytes, :func:`encode_joint_tpdo1`); zero bytes up to the FD length
    (:func:`fd_arm_tpdo_length`)."""
    n = len(positions)
    if not (len(velocities) == len(torques) == len(torque_scales) == n):
        raise ProtocolError(f"CAN FD arm TPDO: one velocity, torque and torque scale per position, got "
                            f"{n}, {len(velocities)}, {len(torques)} and {len(torque_scales)}")
    counts = []
    for k, (q, dq, tau, sc) in enumerate(zip(positions, velocities, torques, torque_scales)):
        counts += (_to_count(q, POSITION_SCALE, *_I32, f"joint {k + 1} position"),
                   _to_count(dq, VELOCITY_SCALE, *_I16, f"joint {k + 1} velocity"),
                   _to_count(tau, sc, *_I16, f"joint {k + 1} torque"))
    return _arm_tpdo_struct(n).pack(*counts).ljust(fd_arm_tpdo_length(n), b"\0")


def decode_fd_arm_tpdo(data: bytes, torque_scales: Sequence[float]) -> tuple[JointFeedback, ...]:
    """The joints' feedback of a CAN FD arm TPDO (one :class:`JointFeedback` per joint)."""
    q, dq, tau = decode_fd_arm_tpdo_values(data, torque_scales)
    return tuple(JointFeedback(*v) for v in zip(q, dq, tau))


def decode_fd_arm_tpdo_values(data: bytes, torque_scales: Sequence[float]
                              ) -> tuple[list[float], list[float], list[float]]:
    """Fast path for the master's cycle: (q [rad], dq [rad/s], tau [N m]) of every joint of
    a CAN FD arm TPDO, each a list in joint order; ``torque_scales`` [N m/count] one per
    joint. The length must be the padded one; the padding is not looked at."""
    n = len(torque_scales)
    st = _arm_tpdo_struct(n)
    if len(data) != fd_arm_tpdo_length(n):
        raise ProtocolError(f"CAN FD arm TPDO of {n} joints: expected {fd_arm_tpdo_length(n)} data bytes, "
                            f"got {len(data)}")
    v = st.unpack_from(data)
    return ([p * POSITION_SCALE for p in v[0::3]], [d * VELOCITY_SCALE for d in v[1::3]],
            [t * sc for t, sc in zip(v[2::3], torque_scales)])


def decode_joint_rpdo1(data: bytes, torque_scale: float) -> JointCommand:
    _need_len(data, 4, "joint RPDO1")
    cw, t = _RPDO1.unpack(data)
    return JointCommand(cw, t * torque_scale)


def encode_ft_tpdo1(force: Sequence[float], status: int) -> bytes:
    """Fx, Fy, Fz [N] and status -> 8 bytes."""
    if len(force) != 3 or not 0 <= status <= 0xFFFF:
        raise ProtocolError("F/T TPDO1: need 3 force components and a UINT16 status")
    return _FT.pack(*(_to_count(f, FORCE_SCALE, *_I16, "force") for f in force), status)


def decode_ft_tpdo1(data: bytes) -> FtForce:
    _need_len(data, 8, "F/T TPDO1")
    fx, fy, fz, st = _FT.unpack(data)
    return FtForce((fx * FORCE_SCALE, fy * FORCE_SCALE, fz * FORCE_SCALE), st)


def encode_ft_tpdo2(torque: Sequence[float], counter: int) -> bytes:
    """Tx, Ty, Tz [N m] and counter -> 8 bytes."""
    if len(torque) != 3 or not 0 <= counter <= 0xFFFF:
        raise ProtocolError("F/T TPDO2: need 3 torque components and a UINT16 counter")
    return _FT.pack(*(_to_count(t, FT_TORQUE_SCALE, *_I16, "torque") for t in torque), counter)


def decode_ft_tpdo2(data: bytes) -> FtTorque:
    _need_len(data, 8, "F/T TPDO2")
    tx, ty, tz, c = _FT.unpack(data)
    return FtTorque((tx * FT_TORQUE_SCALE, ty * FT_TORQUE_SCALE, tz * FT_TORQUE_SCALE), c)


# --------------------------------------------------------------------------- generic PDO mapping

class MappingEntry(NamedTuple):
    """One PDO mapping entry (0x1600/0x1A00 sub 1..8): index, subindex, length in bits."""

    index: int
    subindex: int
    bits: int

    @classmethod
    def from_u32(cls, value: int) -> "MappingEntry":
        return cls(value >> 16 & 0xFFFF, value >> 8 & 0xFF, value & 0xFF)

    def to_u32(self) -> int:
        return self.index << 16 | self.subindex << 8 | self.bits


class PdoLayout:
    """The wire layout of one PDO mapping: its byte-aligned types, in mapping order, packed
    and unpacked by one ``struct`` (a node builds it when the mapping changes, then uses
    it at every SYNC / RPDO). The same checks as :func:`pack_value`: integers only, each
    in its type's range (a BOOLEAN 0 or 1), else ProtocolError."""

    def __init__(self, dtypes: Sequence[DataType]):
        self.dtypes = tuple(dtypes)
        bad = [dt.name for dt in self.dtypes if dt not in _DT_INT_RANGE]
        if bad:
            raise ProtocolError(f"PDO layout: only integer types are mapped here, got {', '.join(bad)}")
        self._struct = struct.Struct("<" + "".join(_DT_FMT[dt][1] for dt in self.dtypes))
        self.size = self._struct.size
        """mapped length [bytes]"""
        self._bool = tuple(i for i, dt in enumerate(self.dtypes) if dt is DataType.BOOLEAN)

    def pack(self, values: Sequence[int]) -> bytes:
        try:
            data = self._struct.pack(*values)
        except struct.error:  # a wrong type or a value out of range: say which
            for dt, v in zip(self.dtypes, values):
                pack_value(dt, v)
            raise ProtocolError(f"PDO layout {[dt.name for dt in self.dtypes]}: {len(values)} values "
                                f"for {len(self.dtypes)} mapped objects") from None
        for i in self._bool:
            if values[i] not in (0, 1) or isinstance(values[i], float):
                raise ProtocolError(f"BOOLEAN must be 0 or 1, got {values[i]!r}")
        for v in values:
            if type(v) is not int and (isinstance(v, bool) or not isinstance(v, int)):  # plain ints: one test
                pack_value(DataType.INTEGER32, v)  # raises: integers only
        return data

    def unpack(self, data: bytes) -> tuple[int, ...]:
        _need_len(data, self.size, "PDO (mapped length)")
        values = self._struct.unpack(data)
        for i in self._bool:
            if values[i] > 1:
                raise ProtocolError(f"BOOLEAN must be 0 or 1, got {values[i]}")
        return values


def pack_pdo(fields: Sequence[tuple[DataType, int]]) -> bytes:
    """Pack mapped integer values (byte-aligned types only) in mapping order."""
    return PdoLayout([dt for dt, _ in fields]).pack([v for _, v in fields])


def unpack_pdo(dtypes: Sequence[DataType], data: bytes) -> list[int]:
    """Split PDO data into values of the given byte-aligned types (length must match)."""
    return list(PdoLayout(dtypes).unpack(data))
