"""SDO transfers, sans I/O: a server (one per node) and client transfers (the master).

Both sides speak expedited and segmented upload/download through the codec's typed SDO
frames. The server answers every request with exactly one response (possibly an abort);
client transfers are driven by feeding them the server's responses. Neither side touches
a bus or a clock: the caller sends what they return and owns the timeout (0x05040000).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

from drivers.protocol import codec as c
from drivers.errors import ProtocolError, SdoAbortError
from drivers.protocol.constants import Abort


class ObjectAccess(Protocol):
    """What a server needs of a node's objects (``drivers.od.ObjectStore`` fits)."""

    def read(self, index: int, subindex: int) -> bytes: ...
    def write(self, index: int, subindex: int, data: bytes) -> None: ...


def _abort(index: int, subindex: int, code: int) -> bytes:
    return c.encode_sdo_response(c.SdoAbortMessage(index, subindex, int(code)))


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
            req = c.decode_sdo_request(data)
        except ProtocolError:
            mux = c.sdo_mux(data) or (0, 0)
            self._seg = None
            self.aborts_sent += 1
            return _abort(*mux, Abort.BAD_COMMAND)
        try:
            return self._dispatch(req)
        except SdoAbortError as exc:
            self._seg = None
            self.aborts_sent += 1
            return _abort(exc.index, exc.subindex, exc.code)

    def _dispatch(self, req: c.SdoMessage) -> bytes | None:
        seg = self._seg
        if isinstance(req, c.SdoAbortMessage):
            self._seg = None
            return None
        if isinstance(req, c.SdoInitiateUpload):
            self._seg = None
            value = self.objects.read(req.index, req.subindex)
            if len(value) <= 4 and len(value) > 0:
                return c.encode_sdo_response(c.SdoUploadResponse(req.index, req.subindex, data=value))
            self._seg = _Segmented(req.index, req.subindex, upload=True, buffer=bytearray(value))
            return c.encode_sdo_response(c.SdoUploadResponse(req.index, req.subindex, size=len(value)))
        if isinstance(req, c.SdoInitiateDownload):
            self._seg = None
            if req.data is not None:
                self.objects.write(req.index, req.subindex, req.data)
            else:
                self._seg = _Segmented(req.index, req.subindex, upload=False, size=req.size)
            return c.encode_sdo_response(c.SdoDownloadResponse(req.index, req.subindex))
        if isinstance(req, c.SdoUploadSegmentRequest):
            if seg is None or not seg.upload:
                raise SdoAbortError(Abort.BAD_COMMAND)
            if req.toggle != seg.toggle:
                raise SdoAbortError(Abort.TOGGLE, index=seg.index, subindex=seg.subindex)
            chunk, seg.buffer = bytes(seg.buffer[:7]), seg.buffer[7:]
            last = not seg.buffer
            resp = c.SdoUploadSegment(seg.toggle, chunk, last)
            seg.toggle ^= 1
            if last:
                self._seg = None
            return c.encode_sdo_response(resp)
        if isinstance(req, c.SdoDownloadSegment):
            if seg is None or seg.upload:
                raise SdoAbortError(Abort.BAD_COMMAND)
            if req.toggle != seg.toggle:
                raise SdoAbortError(Abort.TOGGLE, index=seg.index, subindex=seg.subindex)
            seg.buffer += req.data
            if seg.size is not None and len(seg.buffer) > seg.size:
                raise SdoAbortError(Abort.LENGTH_MISMATCH, index=seg.index, subindex=seg.subindex)
            resp = c.SdoDownloadSegmentResponse(seg.toggle)
            seg.toggle ^= 1
            if req.last:
                self._seg = None
                if seg.size is not None and len(seg.buffer) != seg.size:
                    raise SdoAbortError(Abort.LENGTH_MISMATCH, index=seg.index, subindex=seg.subindex)
                self.objects.write(seg.index, seg.subindex, bytes(seg.buffer))
            return c.encode_sdo_response(resp)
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
        return c.encode_sdo_request(c.SdoAbortMessage(self.index, self.subindex, int(code)))

    def _fail(self, code: int) -> SdoAbortError:
        return SdoAbortError(code, node_id=self.node_id, index=self.index, subindex=self.subindex)

    def _decode(self, data: bytes) -> c.SdoMessage:
        try:
            resp = c.decode_sdo_response(data)
        except ProtocolError:
            raise self._fail(Abort.BAD_COMMAND) from None
        if isinstance(resp, c.SdoAbortMessage):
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

    def first(self) -> bytes:
        return c.encode_sdo_request(c.SdoInitiateUpload(self.index, self.subindex))

    def step(self, data: bytes) -> bytes | None:
        resp = self._decode(data)
        if not self._segmented:
            if not isinstance(resp, c.SdoUploadResponse) or (resp.index, resp.subindex) != (
                    self.index, self.subindex):
                raise self._fail(Abort.BAD_COMMAND)
            if resp.data is not None:
                self.result, self.done = resp.data, True
                return None
            self._segmented, self._size = True, resp.size
            return c.encode_sdo_request(c.SdoUploadSegmentRequest(0))
        if not isinstance(resp, c.SdoUploadSegment):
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
        return c.encode_sdo_request(c.SdoUploadSegmentRequest(self._toggle))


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
            return c.encode_sdo_request(c.SdoInitiateDownload(self.index, self.subindex, data=self.value))
        return c.encode_sdo_request(c.SdoInitiateDownload(self.index, self.subindex, size=len(self.value)))

    def _next_segment(self) -> bytes:
        chunk = self.value[self._pos:self._pos + 7]
        self._pos += len(chunk)
        last = self._pos >= len(self.value)
        return c.encode_sdo_request(c.SdoDownloadSegment(self._toggle, chunk, last))

    def step(self, data: bytes) -> bytes | None:
        resp = self._decode(data)
        if not self._initiated:
            if not isinstance(resp, c.SdoDownloadResponse) or (resp.index, resp.subindex) != (
                    self.index, self.subindex):
                raise self._fail(Abort.BAD_COMMAND)
            self._initiated = True
            if 1 <= len(self.value) <= 4:
                self.done = True
                return None
            return self._next_segment()
        if not isinstance(resp, c.SdoDownloadSegmentResponse):
            raise self._fail(Abort.BAD_COMMAND)
        if resp.toggle != self._toggle:
            raise self._fail(Abort.TOGGLE)
        if self._pos >= len(self.value):
            self.done = True
            return None
        self._toggle ^= 1
        return self._next_segment()
