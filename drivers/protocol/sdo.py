"""SDO, sans I/O: the typed SDO frames and their codec, a server (one per node) and client
transfers (the master).

Both sides speak expedited, segmented and block upload/download through the typed frames
(:func:`encode_sdo_request` .. :func:`decode_sdo_response`, always 8 data bytes; a block's
segments, which carry no command specifier, through :func:`encode_block_segment` and
:func:`decode_block_segment`). The server answers a request with the frames it calls for
(:meth:`SdoServer.serve`: one, or none inside a block download's block, or a whole block of
a block upload); client transfers are driven by feeding them the server's responses
(:meth:`ClientTransfer.respond`). Neither side touches a bus or a clock: the caller sends
what they return and owns the time (the client's timeout; the server's
:meth:`SdoServer.expire` by the times it is given), both aborting 0x05040000.
"""
from __future__ import annotations

import abc
import binascii
import enum
import struct
from dataclasses import dataclass, field
from typing import Protocol

from drivers.errors import ProtocolError, SdoAbortError
from drivers.protocol.constants import Abort
from drivers.protocol.frame import need_length


# --------------------------------------------------------------------------- frames

class SdoMessage:
    """Base of the typed SDO frames (one frame each, both directions)."""


@dataclass(frozen=True)
class SdoInitiateDownload(SdoMessage):
    """Client -> server. Expedited when ``data`` is given (1..4 bytes), else segmented
    with the total ``size`` (None = size not indicated). ``unsized``: an expedited frame
    without size indication (command 0x22, CiA 301): ``data`` is the 4 bytes of the frame,
    the object's own length says how many count."""

    index: int
    subindex: int
    data: bytes | None = None
    size: int | None = None
    unsized: bool = False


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
    """Server -> client. Expedited with ``data`` (1..4 bytes), else segmented with ``size``.
    ``unsized``: expedited without size indication (command 0x42, CiA 301): ``data`` is the
    4 bytes of the frame, the reader's type says how many count."""

    index: int
    subindex: int
    data: bytes | None = None
    size: int | None = None
    unsized: bool = False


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


@dataclass(frozen=True)
class SdoBlockDownloadInitiate(SdoMessage):
    """Client -> server: block download initiate (ccs 6, cs 0). ``size``: the total size
    (None = not indicated); ``crc``: the client gives a CRC in its end frame."""

    index: int
    subindex: int
    size: int | None = None
    crc: bool = True


@dataclass(frozen=True)
class SdoBlockDownloadResponse(SdoMessage):
    """Server -> client: block download initiate confirmed (scs 5, ss 0), with the segments
    of the first block (``blksize``, 1..127); ``crc``: the server checks a CRC."""

    index: int
    subindex: int
    blksize: int
    crc: bool = True


@dataclass(frozen=True)
class SdoBlockUploadInitiate(SdoMessage):
    """Client -> server: block upload initiate (ccs 5, cs 0), with the segments of a block
    (``blksize``, 1..127) and the protocol switch threshold ``pst`` (0: no switch; else the
    server may answer an object of at most ``pst`` bytes by an expedited or segmented upload);
    ``crc``: the client checks a CRC."""

    index: int
    subindex: int
    blksize: int
    pst: int = 0
    crc: bool = True


@dataclass(frozen=True)
class SdoBlockUploadResponse(SdoMessage):
    """Server -> client: block upload initiate confirmed (scs 6, ss 0), with the ``size``
    (None = not indicated); ``crc``: the server gives a CRC in its end frame."""

    index: int
    subindex: int
    size: int | None = None
    crc: bool = True


@dataclass(frozen=True)
class SdoBlockUploadStart(SdoMessage):
    """Client -> server: start the blocks of an upload (ccs 5, cs 3)."""


@dataclass(frozen=True)
class SdoBlockAck(SdoMessage):
    """The receiver of a block -> its sender (server in a download, client in an upload; cs 5,
    sub-command 2 both ways): ``ackseq`` the last segment received in sequence (0: none),
    ``blksize`` the segments of the next block."""

    ackseq: int
    blksize: int


@dataclass(frozen=True)
class SdoBlockEnd(SdoMessage):
    """The sender of the data -> its receiver after the last block (cs 6, sub-command 1 both
    ways): ``unused`` bytes of the last segment that carry no data, the ``crc`` of all the data
    (0 unless both sides support it)."""

    unused: int
    crc: int


@dataclass(frozen=True)
class SdoBlockEndResponse(SdoMessage):
    """The receiver of the data -> its sender: the block transfer is complete (cs 5,
    sub-command 1 both ways)."""


@dataclass(frozen=True)
class SdoBlockSegment(SdoMessage):
    """One segment of a block, either direction: sequence number ``seqno`` (1..127), up to 7
    data bytes, ``last`` (the c bit) on the one that carries the last data. Its frame has no
    command specifier (only the transfer's state tells it): :func:`encode_block_segment`,
    :func:`decode_block_segment`."""

    seqno: int
    data: bytes
    last: bool


class ClientCommand(enum.IntEnum):
    """SDO client command specifier: bits 5..7 of byte 0 of a request (CiA 301)."""

    DOWNLOAD_SEGMENT = 0
    INITIATE_DOWNLOAD = 1
    INITIATE_UPLOAD = 2
    UPLOAD_SEGMENT = 3
    ABORT = 4
    BLOCK_UPLOAD = 5
    BLOCK_DOWNLOAD = 6


class ServerCommand(enum.IntEnum):
    """SDO server command specifier: bits 5..7 of byte 0 of a response (CiA 301)."""

    UPLOAD_SEGMENT = 0
    DOWNLOAD_SEGMENT = 1
    INITIATE_UPLOAD = 2
    INITIATE_DOWNLOAD = 3
    ABORT = 4
    BLOCK_DOWNLOAD = 5
    BLOCK_UPLOAD = 6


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


def _expedited(cs: int, index: int, sub: int, data: bytes, unsized: bool = False) -> bytes:
    if not 1 <= len(data) <= 4:
        raise ProtocolError(f"SDO: expedited data must be 1..4 bytes, got {len(data)}")
    if unsized:  # e = 1, s = 0: no size indication
        return bytes((cs << _CS_SHIFT | 0x02,)) + _MUX.pack(index, sub) + bytes(data).ljust(4, b"\0")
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


BLOCK_SIZE_MAX = 127
"""the most segments of one block (CiA 301: blksize 1..127)"""
_SUB_INITIATE, _SUB_END, _SUB_ACK, _SUB_START = 0, 1, 2, 3
"""block transfer sub-commands (bits 0..1 of byte 0; the end and the initiate of the side
that sends the data have bit 0 only)"""
_CRC_BIT, _SIZE_BIT, _LAST_BIT = 0x04, 0x02, 0x80


def block_crc(data: bytes) -> int:
    """The CRC of an SDO block transfer: CRC-16-CCITT as CiA 301 gives it (polynomial 0x1021,
    initial value 0, neither reflected nor inverted; also called CRC-16/XMODEM)."""
    return binascii.crc_hqx(bytes(data), 0)


def _check_blksize(blksize: int) -> None:
    if not 1 <= blksize <= BLOCK_SIZE_MAX:
        raise ProtocolError(f"SDO block: blksize must be 1..{BLOCK_SIZE_MAX}, got {blksize}")


def _block_initiate_size(cs: int, index: int, sub: int, size: int | None, crc: bool) -> bytes:
    """The initiate of the side that will send the data: ccs 6 / scs 6 with the size."""
    _check_mux(index, sub)
    if size is not None and not 0 <= size <= 0xFFFF_FFFF:
        raise ProtocolError(f"SDO block: size {size} out of range")
    b0 = cs << _CS_SHIFT | crc * _CRC_BIT | (size is not None) * _SIZE_BIT
    return _SIZE.pack(b0, index, sub, size or 0)


def _block_initiate_blksize(cs: int, index: int, sub: int, blksize: int, pst: int, crc: bool) -> bytes:
    """The initiate of the side that will receive the data: ccs 5 / scs 5 with its blksize."""
    _check_mux(index, sub)
    _check_blksize(blksize)
    if not 0 <= pst <= 0xFF:
        raise ProtocolError(f"SDO block: protocol switch threshold must be 0..255, got {pst}")
    return bytes((cs << _CS_SHIFT | crc * _CRC_BIT,)) + _MUX.pack(index, sub) + bytes((blksize, pst, 0, 0))


def _encode_block_common(m: SdoMessage, receive_cs: int, send_cs: int) -> bytes | None:
    """The block frames of the same layout both ways (acknowledge, end, end response)."""
    if isinstance(m, SdoBlockAck):
        if not 0 <= m.ackseq <= BLOCK_SIZE_MAX:
            raise ProtocolError(f"SDO block: ackseq must be 0..{BLOCK_SIZE_MAX}, got {m.ackseq}")
        _check_blksize(m.blksize)
        return bytes((receive_cs << _CS_SHIFT | _SUB_ACK, m.ackseq, m.blksize)) + b"\0" * 5
    if isinstance(m, SdoBlockEndResponse):
        return bytes((receive_cs << _CS_SHIFT | _SUB_END,)) + b"\0" * 7
    if isinstance(m, SdoBlockEnd):
        if not 0 <= m.unused <= 7:
            raise ProtocolError(f"SDO block: unused bytes of the last segment must be 0..7, got {m.unused}")
        if not 0 <= m.crc <= 0xFFFF:
            raise ProtocolError(f"SDO block: CRC {m.crc} out of range 0..0xFFFF")
        return struct.pack("<BH", send_cs << _CS_SHIFT | m.unused << 2 | _SUB_END, m.crc) + b"\0" * 5
    return None


def encode_block_segment(m: SdoBlockSegment) -> bytes:
    """A block's segment (either direction; 8 bytes): byte 0 the c bit and the sequence number."""
    if not 1 <= m.seqno <= BLOCK_SIZE_MAX:
        raise ProtocolError(f"SDO block: sequence number must be 1..{BLOCK_SIZE_MAX}, got {m.seqno}")
    if len(m.data) > 7:
        raise ProtocolError(f"SDO block: a segment carries at most 7 bytes, got {len(m.data)}")
    return bytes((m.last * _LAST_BIT | m.seqno,)) + bytes(m.data).ljust(7, b"\0")


def decode_block_segment(data: bytes) -> SdoBlockSegment:
    """A block's segment: all 7 data bytes (the end frame says how many of the last count);
    the sequence number as sent (0..127: the receiver judges it)."""
    need_length(data, 8, "SDO block segment")
    return SdoBlockSegment(data[0] & 0x7F, bytes(data[1:8]), bool(data[0] & _LAST_BIT))


def block_of(data: bytes, pos: int, blksize: int) -> list[bytes]:
    """The segment frames of one block of ``data`` from byte ``pos`` on: ``blksize`` of them,
    fewer if the data ends first (its last segment with the c bit; empty data: one empty
    segment)."""
    out = []
    for seqno in range(1, blksize + 1):
        start = pos + 7 * (seqno - 1)
        last = start + 7 >= len(data)
        out.append(encode_block_segment(SdoBlockSegment(seqno, data[start:start + 7], last)))
        if last:
            break
    return out


def _is_last_block(frames: list[bytes]) -> bool:
    return frames[-1][0] & _LAST_BIT != 0


def block_end(data: bytes, crc: bool) -> SdoBlockEnd:
    """The end frame after the last block of ``data``: the bytes of its last segment that carry
    none, the CRC (0 when not both sides support it)."""
    return SdoBlockEnd(-len(data) % 7 if data else 7, block_crc(data) if crc else 0)


def encode_sdo_request(m: SdoMessage) -> bytes:
    """Client -> server SDO frame data (always 8 bytes)."""
    if isinstance(m, SdoInitiateDownload):
        _check_mux(m.index, m.subindex)
        if m.data is not None:
            return _expedited(ClientCommand.INITIATE_DOWNLOAD, m.index, m.subindex, m.data, m.unsized)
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
    if isinstance(m, SdoBlockDownloadInitiate):
        return _block_initiate_size(ClientCommand.BLOCK_DOWNLOAD, m.index, m.subindex, m.size, m.crc)
    if isinstance(m, SdoBlockUploadInitiate):
        return _block_initiate_blksize(ClientCommand.BLOCK_UPLOAD, m.index, m.subindex, m.blksize, m.pst, m.crc)
    if isinstance(m, SdoBlockUploadStart):
        return bytes((ClientCommand.BLOCK_UPLOAD << _CS_SHIFT | _SUB_START,)) + b"\0" * 7
    common = _encode_block_common(m, ClientCommand.BLOCK_UPLOAD, ClientCommand.BLOCK_DOWNLOAD)
    if common is not None:
        return common
    raise ProtocolError(f"SDO: {type(m).__name__} is not a client request")


def encode_sdo_response(m: SdoMessage) -> bytes:
    """Server -> client SDO frame data (always 8 bytes)."""
    if isinstance(m, SdoUploadResponse):
        _check_mux(m.index, m.subindex)
        if m.data is not None:
            return _expedited(ServerCommand.INITIATE_UPLOAD, m.index, m.subindex, m.data, m.unsized)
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
    if isinstance(m, SdoBlockUploadResponse):
        return _block_initiate_size(ServerCommand.BLOCK_UPLOAD, m.index, m.subindex, m.size, m.crc)
    if isinstance(m, SdoBlockDownloadResponse):
        return _block_initiate_blksize(ServerCommand.BLOCK_DOWNLOAD, m.index, m.subindex, m.blksize, 0, m.crc)
    common = _encode_block_common(m, ServerCommand.BLOCK_DOWNLOAD, ServerCommand.BLOCK_UPLOAD)
    if common is not None:
        return common
    raise ProtocolError(f"SDO: {type(m).__name__} is not a server response")


def _decode_initiate(b0: int, data: bytes, expedited_cls, segmented_cls):
    index, sub = _MUX.unpack_from(data, 1)
    e, s = b0 >> 1 & 1, b0 & 1
    if e:
        if not s:  # no size indication: the 4 data bytes, the object's length decides
            return expedited_cls(index, sub, data=bytes(data[4:8]), unsized=True)
        return expedited_cls(index, sub, data=bytes(data[4:8 - (b0 >> 2 & 3)]))
    size = struct.unpack_from("<I", data, 4)[0] if s else None
    return segmented_cls(index, sub, size=size)


def _decode_block_initiate_size(data: bytes, cls):
    b0 = data[0]
    index, sub = _MUX.unpack_from(data, 1)
    size = struct.unpack_from("<I", data, 4)[0] if b0 & _SIZE_BIT else None
    return cls(index, sub, size, bool(b0 & _CRC_BIT))


def _decode_block_common(data: bytes, sub_cmd: int, end: bool = False) -> SdoMessage:
    """An acknowledge or end response (cs 5: ``sub_cmd`` 2 / 1), or (``end``) an end (cs 6)."""
    if end:
        return SdoBlockEnd(data[0] >> 2 & 7, struct.unpack_from("<H", data, 1)[0])
    if sub_cmd == _SUB_ACK:
        return SdoBlockAck(data[1], data[2])
    return SdoBlockEndResponse()


def decode_sdo_request(data: bytes) -> SdoMessage:
    """Client -> server frame; raises ProtocolError for a bad length or command specifier."""
    need_length(data, 8, "SDO request")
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
    if ccs == ClientCommand.BLOCK_UPLOAD:
        sub_cmd = b0 & 0x03
        if sub_cmd == _SUB_INITIATE:
            index, sub = _MUX.unpack_from(data, 1)
            return SdoBlockUploadInitiate(index, sub, data[4], data[5], bool(b0 & _CRC_BIT))
        if sub_cmd == _SUB_START:
            return SdoBlockUploadStart()
        return _decode_block_common(data, sub_cmd)
    if ccs == ClientCommand.BLOCK_DOWNLOAD:
        if b0 & 0x01:
            return _decode_block_common(data, _SUB_END, end=True)
        return _decode_block_initiate_size(data, SdoBlockDownloadInitiate)
    raise ProtocolError(f"SDO request: client command specifier {ccs} not supported (0x{b0:02X})")


def decode_sdo_response(data: bytes) -> SdoMessage:
    """Server -> client frame; raises ProtocolError for a bad length or command specifier."""
    need_length(data, 8, "SDO response")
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
    if scs == ServerCommand.BLOCK_DOWNLOAD:
        sub_cmd = b0 & 0x03
        if sub_cmd == _SUB_INITIATE:
            index, sub = _MUX.unpack_from(data, 1)
            return SdoBlockDownloadResponse(index, sub, data[4], bool(b0 & _CRC_BIT))
        if sub_cmd == _SUB_START:
            raise ProtocolError(f"SDO response: block download sub-command 3 not defined (0x{b0:02X})")
        return _decode_block_common(data, sub_cmd)
    if scs == ServerCommand.BLOCK_UPLOAD:
        if b0 & 0x01:
            return _decode_block_common(data, _SUB_END, end=True)
        return _decode_block_initiate_size(data, SdoBlockUploadResponse)
    raise ProtocolError(f"SDO response: server command specifier {scs} not supported (0x{b0:02X})")


def sdo_mux(data: bytes) -> tuple[int, int] | None:
    """(index, subindex) of an 8-byte SDO request that carries them, else None (for error
    replies): an initiate, an abort, a block download initiate (sub-command bit 0 clear) or a
    block upload initiate (bits 0..1 clear)."""
    if len(data) != 8:
        return None
    cs = data[0] >> _CS_SHIFT
    if cs in _CS_WITH_MUX or (cs == ClientCommand.BLOCK_DOWNLOAD and not data[0] & 0x01) or (
            cs == ClientCommand.BLOCK_UPLOAD and not data[0] & 0x03):
        return _MUX.unpack_from(data, 1)
    return None


# --------------------------------------------------------------------------- server and client

class ObjectAccess(Protocol):
    """What a server needs of a node's objects (``drivers.protocol.od.ObjectStore`` fits)."""

    def read(self, index: int, subindex: int) -> bytes: ...
    def write(self, index: int, subindex: int, data: bytes) -> None: ...
    def check_writable(self, index: int, subindex: int) -> int | None:
        """The abort a write to the object would get for what it is (missing, read-only),
        else the object's length in bytes (None: variable, e.g. a string)."""


def _abort(index: int, subindex: int, code: int) -> bytes:
    return encode_sdo_response(SdoAbortMessage(index, subindex, int(code)))


@dataclass
class _Segmented:
    index: int
    subindex: int
    upload: bool
    toggle: int = 0
    buffer: bytearray = field(default_factory=bytearray)
    size: int | None = None


@dataclass
class _BlockDownload:
    """A block download the server receives: the segments taken in sequence so far."""

    index: int
    subindex: int
    size: int | None
    crc: bool
    blksize: int
    buffer: bytearray = field(default_factory=bytearray)
    received: int = 0
    """segments of the current block taken in sequence"""
    last: bool = False
    """the segment with the c bit was taken: the end frame comes next"""


@dataclass
class _BlockUpload:
    """A block upload the server sends: ``pos`` bytes acknowledged, ``sent`` segments in flight."""

    index: int
    subindex: int
    data: bytes
    blksize: int
    started: bool = False
    pos: int = 0
    sent: int = 0
    sent_last: bool = False
    """the block in flight carries the last data"""
    ended: bool = False
    """the end frame is sent: the client's end response comes next"""


SERVER_TIMEOUT_NS = 1_000_000_000
"""how long a server waits for the client's next frame of a transfer in progress before it
aborts it 0x05040000 (:meth:`SdoServer.expire`)"""


class SdoServer:
    """Server side of one node: ``serve(request) -> [responses]`` (8 bytes each); expedited,
    segmented and block transfers. ``block_size``: the segments of a block it asks for in a
    block download (1..127)."""

    def __init__(self, objects: ObjectAccess, block_size: int = BLOCK_SIZE_MAX,
                 timeout_ns: int = SERVER_TIMEOUT_NS):
        _check_blksize(block_size)
        self.objects = objects
        self.block_size = block_size
        self.timeout_ns = timeout_ns
        self._seg: _Segmented | _BlockDownload | _BlockUpload | None = None
        self._last_ns: int | None = None
        """when the last request came (the time :meth:`serve` was given)"""
        self.aborts_sent = 0

    def abort_transfer(self, code: int = Abort.TIMEOUT) -> bytes | None:
        """Abort a transfer in progress (e.g. on timeout); None if idle."""
        if self._seg is None:
            return None
        seg, self._seg = self._seg, None
        self.aborts_sent += 1
        return _abort(seg.index, seg.subindex, code)

    def expire(self, now_ns: int) -> bytes | None:
        """The abort 0x05040000 of a transfer whose client has been silent for
        :attr:`timeout_ns` (the server is then idle again), else None."""
        if self._seg is None or self._last_ns is None or now_ns - self._last_ns < self.timeout_ns:
            return None
        return self.abort_transfer(Abort.TIMEOUT)

    def handle(self, data: bytes) -> bytes | None:
        """Answer a request that has at most one answer (every one but a block upload's start
        and acknowledge, which send a block: :meth:`serve`). None: no answer (a received abort,
        a segment inside a block of a block download)."""
        out = self.serve(data)
        if len(out) > 1:
            raise ProtocolError(f"SDO server: the request 0x{data[0]:02X} is answered by {len(out)} frames "
                                "(a block of a block upload): serve() gives them")
        return out[0] if out else None

    def serve(self, data: bytes, now_ns: int | None = None) -> list[bytes]:
        """Answer one client request: the frames to send, in order (none for a received abort,
        a segment inside a block of a block download, the end response of a block upload; a
        whole block for a block upload's start or acknowledge). ``now_ns``: when it came (the
        timeout of :meth:`expire` counts from it)."""
        if now_ns is not None:
            self._last_ns = now_ns
        try:
            try:
                req = self._decode(data)
            except SdoAbortError:
                raise
            except ProtocolError:
                raise SdoAbortError(Abort.BAD_COMMAND, None, *(sdo_mux(data) or (0, 0))) from None
            return self._dispatch(req)
        except SdoAbortError as exc:
            self._seg = None
            self.aborts_sent += 1
            return [_abort(exc.index, exc.subindex, exc.code)]

    def _decode(self, data: bytes) -> SdoMessage:
        t = self._seg
        # inside the blocks of a block download every frame is a segment but an abort (its
        # byte 0, 0x80, would be sequence number 0 with the c bit: not a valid segment)
        if isinstance(t, _BlockDownload) and not t.last and data[:1] != b"\x80":
            if len(data) != 8:
                raise SdoAbortError(Abort.BAD_COMMAND, index=t.index, subindex=t.subindex)
            return decode_block_segment(data)
        return decode_sdo_request(data)

    def _upload_initiate(self, index: int, subindex: int, value: bytes) -> bytes:
        """The answer to an upload: expedited for 1..4 bytes, else segmented (a transfer begins)."""
        if len(value) <= 4 and len(value) > 0:
            return encode_sdo_response(SdoUploadResponse(index, subindex, data=value))
        self._seg = _Segmented(index, subindex, upload=True, buffer=bytearray(value))
        return encode_sdo_response(SdoUploadResponse(index, subindex, size=len(value)))

    def _dispatch(self, req: SdoMessage) -> list[bytes]:
        seg = self._seg
        if isinstance(req, SdoAbortMessage):
            self._seg = None
            return []
        if isinstance(req, SdoInitiateUpload):
            self._seg = None
            return [self._upload_initiate(req.index, req.subindex, self.objects.read(req.index, req.subindex))]
        if isinstance(req, SdoInitiateDownload):
            self._seg = None
            size = self.objects.check_writable(req.index, req.subindex)  # refused at the initiate
            if req.data is not None:
                # without size indication (0x22) the object's own length counts (CiA 301)
                data = req.data[:size] if req.unsized and size is not None else req.data
                self.objects.write(req.index, req.subindex, data)
            else:
                self._seg = _Segmented(req.index, req.subindex, upload=False, size=req.size)
            return [encode_sdo_response(SdoDownloadResponse(req.index, req.subindex))]
        if isinstance(req, SdoUploadSegmentRequest):
            if not isinstance(seg, _Segmented) or not seg.upload:
                raise SdoAbortError(Abort.BAD_COMMAND)
            if req.toggle != seg.toggle:
                raise SdoAbortError(Abort.TOGGLE, index=seg.index, subindex=seg.subindex)
            chunk, seg.buffer = bytes(seg.buffer[:7]), seg.buffer[7:]
            last = not seg.buffer
            resp = SdoUploadSegment(seg.toggle, chunk, last)
            seg.toggle ^= 1
            if last:
                self._seg = None
            return [encode_sdo_response(resp)]
        if isinstance(req, SdoDownloadSegment):
            if not isinstance(seg, _Segmented) or seg.upload:
                raise SdoAbortError(Abort.BAD_COMMAND)
            if req.toggle != seg.toggle:
                raise SdoAbortError(Abort.TOGGLE, index=seg.index, subindex=seg.subindex)
            seg.buffer += req.data
            if seg.size is not None and len(seg.buffer) > seg.size:
                raise SdoAbortError(Abort.LENGTH_MISMATCH, index=seg.index, subindex=seg.subindex)
            resp = SdoDownloadSegmentResponse(seg.toggle)
            seg.toggle ^= 1
            if req.last:
                self._seg = None
                if seg.size is not None and len(seg.buffer) != seg.size:
                    raise SdoAbortError(Abort.LENGTH_MISMATCH, index=seg.index, subindex=seg.subindex)
                self.objects.write(seg.index, seg.subindex, bytes(seg.buffer))
            return [encode_sdo_response(resp)]
        if isinstance(req, SdoBlockDownloadInitiate):
            self._seg = None
            self.objects.check_writable(req.index, req.subindex)  # refused at the initiate
            self._seg = _BlockDownload(req.index, req.subindex, req.size, req.crc, self.block_size)
            return [encode_sdo_response(SdoBlockDownloadResponse(req.index, req.subindex, self.block_size))]
        if isinstance(req, SdoBlockSegment):  # decoded as one only inside a block download's blocks
            return self._block_segment(seg, req)
        if isinstance(req, SdoBlockEnd) and isinstance(seg, _BlockDownload):  # after the c bit
            return self._block_download_end(seg, req)
        if isinstance(req, SdoBlockUploadInitiate):
            self._seg = None
            if not 1 <= req.blksize <= BLOCK_SIZE_MAX:
                raise SdoAbortError(Abort.BLOCK_SIZE, index=req.index, subindex=req.subindex)
            value = self.objects.read(req.index, req.subindex)
            if req.pst and len(value) <= req.pst:  # protocol switch: small enough for expedited or segmented
                return [self._upload_initiate(req.index, req.subindex, value)]
            self._seg = _BlockUpload(req.index, req.subindex, value, req.blksize)
            return [encode_sdo_response(SdoBlockUploadResponse(req.index, req.subindex, size=len(value)))]
        if isinstance(seg, _BlockUpload):
            if isinstance(req, SdoBlockUploadStart) and not seg.started:
                seg.started = True
                return self._upload_block(seg)
            if isinstance(req, SdoBlockAck) and seg.started and not seg.ended:
                return self._block_upload_ack(seg, req)
            if isinstance(req, SdoBlockEndResponse) and seg.ended:
                self._seg = None
                return []
        if seg is not None and not isinstance(seg, _Segmented):
            raise SdoAbortError(Abort.BAD_COMMAND, index=seg.index, subindex=seg.subindex)
        raise SdoAbortError(Abort.BAD_COMMAND)

    def _block_segment(self, t: _BlockDownload, req: SdoBlockSegment) -> list[bytes]:
        """A block download's segment: taken if it is the next in sequence, else ignored (lost
        one before it); the block is acknowledged at its last sequence number or the c bit,
        with the last segment taken in sequence (the client re-sends from the one after)."""
        if not 1 <= req.seqno <= t.blksize:
            raise SdoAbortError(Abort.SEQUENCE, index=t.index, subindex=t.subindex)
        if req.seqno == t.received + 1:
            t.received += 1
            t.buffer += req.data
            t.last = req.last
            if t.size is not None and len(t.buffer) > 7 * max(1, -(-t.size // 7)):  # more segments than the size needs
                raise SdoAbortError(Abort.LENGTH_TOO_HIGH, index=t.index, subindex=t.subindex)
        if req.seqno < t.blksize and not req.last:
            return []
        ack = SdoBlockAck(t.received, self.block_size)
        t.received, t.blksize = 0, self.block_size
        return [encode_sdo_response(ack)]

    def _block_download_end(self, t: _BlockDownload, req: SdoBlockEnd) -> list[bytes]:
        if req.unused > len(t.buffer):
            raise SdoAbortError(Abort.BAD_COMMAND, index=t.index, subindex=t.subindex)
        data = bytes(t.buffer[:len(t.buffer) - req.unused])
        if t.size is not None and len(data) != t.size:
            raise SdoAbortError(Abort.LENGTH_MISMATCH, index=t.index, subindex=t.subindex)
        if t.crc and req.crc != block_crc(data):
            raise SdoAbortError(Abort.CRC, index=t.index, subindex=t.subindex)
        self._seg = None
        self.objects.write(t.index, t.subindex, data)
        return [encode_sdo_response(SdoBlockEndResponse())]

    def _upload_block(self, t: _BlockUpload) -> list[bytes]:
        """The next block of a block upload, from the first byte not acknowledged."""
        out = block_of(t.data, t.pos, t.blksize)
        t.sent, t.sent_last = len(out), _is_last_block(out)
        return out

    def _block_upload_ack(self, t: _BlockUpload, req: SdoBlockAck) -> list[bytes]:
        if not 0 <= req.ackseq <= t.sent:
            raise SdoAbortError(Abort.SEQUENCE, index=t.index, subindex=t.subindex)
        if not 1 <= req.blksize <= BLOCK_SIZE_MAX:
            raise SdoAbortError(Abort.BLOCK_SIZE, index=t.index, subindex=t.subindex)
        t.pos = min(len(t.data), t.pos + 7 * req.ackseq)
        t.blksize = req.blksize
        if req.ackseq == t.sent and t.sent_last:
            t.ended = True  # the CRC given whether asked or not (canopen checks it whenever sc is set)
            return [encode_sdo_response(block_end(t.data, True))]
        return self._upload_block(t)


class ClientTransfer(abc.ABC):
    """Base of a client transfer: ``first()`` gives the first request; feed each response to
    ``respond(response)``, which returns the requests to send next (none: wait for more, or
    ``done``, with ``result`` set). Raises SdoAbortError on a server abort or a protocol
    violation; for a violation (``local_abort`` set) the caller sends ``abort_request``."""

    def __init__(self, index: int, subindex: int, node_id: int | None = None):
        self.index, self.subindex, self.node_id = index, subindex, node_id
        self.done = False
        self.result: bytes | None = None
        self.local_abort: int | None = None
        """the abort code of the violation this side found (None: none, or the server aborted)"""

    @abc.abstractmethod
    def first(self) -> bytes:
        """The first request."""

    @abc.abstractmethod
    def respond(self, data: bytes) -> list[bytes]:
        """The requests to send for one response (none: wait for more, or done)."""

    def abort_request(self, code: int) -> bytes:
        return encode_sdo_request(SdoAbortMessage(self.index, self.subindex, int(code)))

    def _fail(self, code: int) -> SdoAbortError:
        self.local_abort = int(code)
        return SdoAbortError(code, node_id=self.node_id, index=self.index, subindex=self.subindex)

    def _decode(self, data: bytes) -> SdoMessage:
        try:
            resp = decode_sdo_response(data)
        except ProtocolError:
            raise self._fail(Abort.BAD_COMMAND) from None
        if isinstance(resp, SdoAbortMessage):
            raise SdoAbortError(resp.code, node_id=self.node_id, index=resp.index,
                                subindex=resp.subindex)
        return resp


class _OneByOne(ClientTransfer):
    """An expedited or segmented transfer: one request for each response (``step``)."""

    @abc.abstractmethod
    def step(self, data: bytes) -> bytes | None:
        """The next request for a response; None when done."""

    def respond(self, data: bytes) -> list[bytes]:
        req = self.step(data)
        return [] if req is None else [req]


class UploadTransfer(_OneByOne):
    """Read one object (expedited or segmented, whatever the server chooses)."""

    def __init__(self, index: int, subindex: int, node_id: int | None = None):
        super().__init__(index, subindex, node_id)
        self._toggle = 0
        self._size: int | None = None
        self._buf = bytearray()
        self._segmented = False
        self.unsized = False
        """the server answered expedited without size indication (0x42): ``result`` is the
        frame's 4 bytes, of which the object's type says how many count"""

    def first(self) -> bytes:
        return encode_sdo_request(SdoInitiateUpload(self.index, self.subindex))

    def step(self, data: bytes) -> bytes | None:
        resp = self._decode(data)
        if not self._segmented:
            if not isinstance(resp, SdoUploadResponse) or (resp.index, resp.subindex) != (
                    self.index, self.subindex):
                raise self._fail(Abort.BAD_COMMAND)
            if resp.data is not None:
                self.result, self.done, self.unsized = resp.data, True, resp.unsized
                return None
            self._segmented, self._size = True, resp.size
            return encode_sdo_request(SdoUploadSegmentRequest(0))
        if not isinstance(resp, SdoUploadSegment):
            raise self._fail(Abort.BAD_COMMAND)
        if resp.toggle != self._toggle:
            raise self._fail(Abort.TOGGLE)
        self._buf += resp.data
        if resp.last:
            if self._size is not None and len(self._buf) != self._size:
                raise self._fail(Abort.LENGTH_MISMATCH)
            self.result, self.done = bytes(self._buf), True
            return None
        self._toggle ^= 1
        return encode_sdo_request(SdoUploadSegmentRequest(self._toggle))


class DownloadTransfer(_OneByOne):
    """Write one object: expedited for 1..4 bytes, segmented otherwise."""

    def __init__(self, index: int, subindex: int, value: bytes, node_id: int | None = None):
        super().__init__(index, subindex, node_id)
        self.value = bytes(value)
        self._pos = 0
        self._toggle = 0
        self._initiated = False

    def first(self) -> bytes:
        if 1 <= len(self.value) <= 4:
            return encode_sdo_request(SdoInitiateDownload(self.index, self.subindex, data=self.value))
        return encode_sdo_request(SdoInitiateDownload(self.index, self.subindex, size=len(self.value)))

    def _next_segment(self) -> bytes:
        chunk = self.value[self._pos:self._pos + 7]
        self._pos += len(chunk)
        last = self._pos >= len(self.value)
        return encode_sdo_request(SdoDownloadSegment(self._toggle, chunk, last))

    def step(self, data: bytes) -> bytes | None:
        resp = self._decode(data)
        if not self._initiated:
            if not isinstance(resp, SdoDownloadResponse) or (resp.index, resp.subindex) != (
                    self.index, self.subindex):
                raise self._fail(Abort.BAD_COMMAND)
            self._initiated = True
            if 1 <= len(self.value) <= 4:
                self.done = True
                return None
            return self._next_segment()
        if not isinstance(resp, SdoDownloadSegmentResponse):
            raise self._fail(Abort.BAD_COMMAND)
        if resp.toggle != self._toggle:
            raise self._fail(Abort.TOGGLE)
        if self._pos >= len(self.value):
            self.done = True
            return None
        self._toggle ^= 1
        return self._next_segment()


class BlockUploadTransfer(ClientTransfer):
    """Read one object by a block upload (CiA 301): blocks of ``blksize`` segments, a CRC
    checked when both sides support it (``crc``), the server free to switch to an expedited or
    segmented upload for an object of at most ``pst`` bytes (0: no switch asked; a server
    without block transfer may switch anyway). A lost segment: the block is acknowledged with
    the last one received in sequence and the server re-sends from the one after."""

    def __init__(self, index: int, subindex: int, node_id: int | None = None, *,
                 blksize: int = BLOCK_SIZE_MAX, pst: int = 0, crc: bool = True):
        super().__init__(index, subindex, node_id)
        _check_blksize(blksize)
        self.blksize, self.pst, self.crc = blksize, pst, crc
        self._switched: UploadTransfer | None = None
        """the expedited or segmented upload the server switched to"""
        self._started = False
        self._ending = False
        """the last segment was taken: the end frame comes next"""
        self._ackseq = 0
        self._size: int | None = None
        self._crc = False
        self._buf = bytearray()
        self.unsized = False
        """the server switched to an expedited upload without size indication (see
        :attr:`UploadTransfer.unsized`)"""

    def first(self) -> bytes:
        return encode_sdo_request(SdoBlockUploadInitiate(self.index, self.subindex, self.blksize, self.pst, self.crc))

    def respond(self, data: bytes) -> list[bytes]:
        if self._switched is not None:
            return self._switched_step(data)
        if not self._started:
            resp = self._decode(data)
            if isinstance(resp, SdoUploadResponse):  # protocol switch
                self._switched = UploadTransfer(self.index, self.subindex, self.node_id)
                return self._switched_step(data)
            if not isinstance(resp, SdoBlockUploadResponse) or (resp.index, resp.subindex) != (
                    self.index, self.subindex):
                raise self._fail(Abort.BAD_COMMAND)
            self._started, self._size, self._crc = True, resp.size, self.crc and resp.crc
            return [encode_sdo_request(SdoBlockUploadStart())]
        if self._ending:
            resp = self._decode(data)
            if not isinstance(resp, SdoBlockEnd) or resp.unused > len(self._buf):
                raise self._fail(Abort.BAD_COMMAND)
            value = bytes(self._buf[:len(self._buf) - resp.unused])
            if self._size is not None and len(value) != self._size:
                raise self._fail(Abort.LENGTH_MISMATCH)
            if self._crc and resp.crc != block_crc(value):
                raise self._fail(Abort.CRC)
            self.result, self.done = value, True
            return [encode_sdo_request(SdoBlockEndResponse())]
        if data[:1] == b"\x80":  # an abort (it would be segment 0 with the c bit)
            self._decode(data)
        try:
            seg = decode_block_segment(data)
        except ProtocolError:
            raise self._fail(Abort.BAD_COMMAND) from None
        if not 1 <= seg.seqno <= self.blksize:
            raise self._fail(Abort.SEQUENCE)
        if seg.seqno == self._ackseq + 1:
            self._ackseq += 1
            self._buf += seg.data
            self._ending = seg.last
        if seg.seqno < self.blksize and not seg.last:
            return []
        ack, self._ackseq = SdoBlockAck(self._ackseq, self.blksize), 0
        return [encode_sdo_request(ack)]

    def _switched_step(self, data: bytes) -> list[bytes]:
        t = self._switched
        try:
            out = t.respond(data)
        finally:
            self.local_abort = t.local_abort
        self.done, self.result, self.unsized = t.done, t.result, t.unsized
        return out


class BlockDownloadTransfer(ClientTransfer):
    """Write one object by a block download (CiA 301): the size indicated, blocks of the
    size the server asks for, a CRC when both sides support it (``crc``). A block
    acknowledged short of its last segment is re-sent from the one after the acknowledged."""

    def __init__(self, index: int, subindex: int, value: bytes, node_id: int | None = None, *, crc: bool = True):
        super().__init__(index, subindex, node_id)
        self.value = bytes(value)
        self.crc = crc
        self._initiated = False
        self._ending = False
        """the end frame is sent: the server's end response comes next"""
        self._blksize = 0
        self._pos = 0
        """bytes acknowledged"""
        self._sent = 0
        self._sent_last = False
        self._crc = False

    def first(self) -> bytes:
        return encode_sdo_request(SdoBlockDownloadInitiate(self.index, self.subindex, len(self.value), self.crc))

    def _block(self) -> list[bytes]:
        out = block_of(self.value, self._pos, self._blksize)
        self._sent, self._sent_last = len(out), _is_last_block(out)
        return out

    def respond(self, data: bytes) -> list[bytes]:
        resp = self._decode(data)
        if not self._initiated:
            if not isinstance(resp, SdoBlockDownloadResponse) or (resp.index, resp.subindex) != (
                    self.index, self.subindex):
                raise self._fail(Abort.BAD_COMMAND)
            if not 1 <= resp.blksize <= BLOCK_SIZE_MAX:
                raise self._fail(Abort.BLOCK_SIZE)
            self._initiated, self._blksize, self._crc = True, resp.blksize, self.crc and resp.crc
            return self._block()
        if self._ending:
            if not isinstance(resp, SdoBlockEndResponse):
                raise self._fail(Abort.BAD_COMMAND)
            self.done = True
            return []
        if not isinstance(resp, SdoBlockAck):
            raise self._fail(Abort.BAD_COMMAND)
        if not 0 <= resp.ackseq <= self._sent:
            raise self._fail(Abort.SEQUENCE)
        if not 1 <= resp.blksize <= BLOCK_SIZE_MAX:
            raise self._fail(Abort.BLOCK_SIZE)
        self._pos = min(len(self.value), self._pos + 7 * resp.ackseq)
        self._blksize = resp.blksize
        if resp.ackseq == self._sent and self._sent_last:
            self._ending = True
            return [encode_sdo_request(block_end(self.value, self._crc))]
        return self._block()
