"""SDO, sans I/O: the typed SDO frames and their codec, a server (one per node) and client
transfers (the master).

Both sides speak expedited and segmented upload/download through the typed frames
(:func:`encode_sdo_request` .. :func:`decode_sdo_response`, always 8 data bytes). The
server answers every request with exactly one response (possibly an abort); client
transfers are driven by feeding them the server's responses. Neither side touches a bus
or a clock: the caller sends what they return and owns the timeout (0x05040000).
"""
from __future__ import annotations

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
    raise ProtocolError(f"SDO response: server command specifier {scs} not supported (0x{b0:02X})")


BLOCK_UPLOAD, BLOCK_DOWNLOAD = 5, 6
"""client command specifiers of the block transfer (CiA 301; not offered here, aborted)"""


def sdo_mux(data: bytes) -> tuple[int, int] | None:
    """(index, subindex) of an 8-byte initiate/abort SDO frame, else None (for error replies);
    also of a client's block download initiate (sub-command bit 0 clear) or block upload
    initiate (bits 0..1 clear), so that its abort names the object asked for."""
    if len(data) != 8:
        return None
    cs = data[0] >> _CS_SHIFT
    if cs in _CS_WITH_MUX or (cs == BLOCK_DOWNLOAD and not data[0] & 0x01) or (
            cs == BLOCK_UPLOAD and not data[0] & 0x03):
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


class SdoServer:
    """Server side of one node. ``handle(request) -> response`` (8 bytes each)."""

    def __init__(self, objects: ObjectAccess):
        self.objects = objects
        self._seg: _Segmented | None = None
        self.aborts_sent = 0

    def abort_transfer(self, code: int = Abort.TIMEOUT) -> bytes | None:
        """Abort a segmented transfer in progress (e.g. on timeout); None if idle."""
        if self._seg is None:
            return None
        seg, self._seg = self._seg, None
        self.aborts_sent += 1
        return _abort(seg.index, seg.subindex, code)

    def handle(self, data: bytes) -> bytes | None:
        """Answer one client request. Returns None only for a received abort."""
        try:
            req = decode_sdo_request(data)
        except ProtocolError:
            mux = sdo_mux(data) or (0, 0)
            self._seg = None
            self.aborts_sent += 1
            return _abort(*mux, Abort.BAD_COMMAND)
        try:
            return self._dispatch(req)
        except SdoAbortError as exc:
            self._seg = None
            self.aborts_sent += 1
            return _abort(exc.index, exc.subindex, exc.code)

    def _dispatch(self, req: SdoMessage) -> bytes | None:
        seg = self._seg
        if isinstance(req, SdoAbortMessage):
            self._seg = None
            return None
        if isinstance(req, SdoInitiateUpload):
            self._seg = None
            value = self.objects.read(req.index, req.subindex)
            if len(value) <= 4 and len(value) > 0:
                return encode_sdo_response(SdoUploadResponse(req.index, req.subindex, data=value))
            self._seg = _Segmented(req.index, req.subindex, upload=True, buffer=bytearray(value))
            return encode_sdo_response(SdoUploadResponse(req.index, req.subindex, size=len(value)))
        if isinstance(req, SdoInitiateDownload):
            self._seg = None
            size = self.objects.check_writable(req.index, req.subindex)  # refused at the initiate
            if req.data is not None:
                # without size indication (0x22) the object's own length counts (CiA 301)
                data = req.data[:size] if req.unsized and size is not None else req.data
                self.objects.write(req.index, req.subindex, data)
            else:
                self._seg = _Segmented(req.index, req.subindex, upload=False, size=req.size)
            return encode_sdo_response(SdoDownloadResponse(req.index, req.subindex))
        if isinstance(req, SdoUploadSegmentRequest):
            if seg is None or not seg.upload:
                raise SdoAbortError(Abort.BAD_COMMAND)
            if req.toggle != seg.toggle:
                raise SdoAbortError(Abort.TOGGLE, index=seg.index, subindex=seg.subindex)
            chunk, seg.buffer = bytes(seg.buffer[:7]), seg.buffer[7:]
            last = not seg.buffer
            resp = SdoUploadSegment(seg.toggle, chunk, last)
            seg.toggle ^= 1
            if last:
                self._seg = None
            return encode_sdo_response(resp)
        if isinstance(req, SdoDownloadSegment):
            if seg is None or seg.upload:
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
            return encode_sdo_response(resp)
        raise SdoAbortError(Abort.BAD_COMMAND)


class ClientTransfer:
    """Base of a client transfer: ``first()`` gives the first request; feed each response to
    ``step(response)``, which returns the next request or None when done (``result`` set).
    Raises SdoAbortError on a server abort or a protocol violation (the caller should then
    send ``abort_request(code)``)."""

    def __init__(self, index: int, subindex: int, node_id: int | None = None):
        self.index, self.subindex, self.node_id = index, subindex, node_id
        self.done = False
        self.result: bytes | None = None

    def abort_request(self, code: int) -> bytes:
        return encode_sdo_request(SdoAbortMessage(self.index, self.subindex, int(code)))

    def _fail(self, code: int) -> SdoAbortError:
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


class UploadTransfer(ClientTransfer):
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


class DownloadTransfer(ClientTransfer):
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
