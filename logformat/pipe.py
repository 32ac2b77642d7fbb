"""The one hand-off of both log writers: a pipe to a forked child that encodes and writes.

The writing process (the controller's loop, the sim) never serializes JSON, compresses or
writes a chunk: it frames each record (a header: kind, payload length, cycle, log time;
then the payload) and writes it to a pipe; the child (:func:`records` on the read end)
turns the records into the MCAP file. :class:`PipeWriter` is the parent side of both the
controller's recorder (``logformat.recorder``) and the sim's truth writer
(``logformat.truth``); what a record means is theirs.

Two modes. Real time (``blocking=False``): the pipe is non-blocking and every write is at
most ``PIPE_BUF`` bytes, so it is atomic: all of it goes in, or the pipe is full and the
write's records are dropped and counted (:attr:`PipeWriter.dropped`; the loop never waits
for the disk). A record is written at once, or with ``batch_realtime`` (the sim: one
write per ~20 records instead of per record) together with the records before it that
fit in one ``PIPE_BUF``. A record larger than ``PIPE_BUF`` (a long event text, big
metadata) goes as pieces of at most ``PIPE_BUF`` bytes, each atomic, that :func:`records`
reassembles; if one piece is dropped the rest of that record is not sent and the child
discards what it has of it. Lock-step (``blocking=True``): the pipe blocks when full, so
nothing is lost; records are handed over in batches of ``BATCH_BYTES`` (one write and one
wake-up of the child per ~20-40 cycles), and a record sent with ``at_once`` (an event, a
metadata record) goes at once with the batch before it, so that a SIGKILL of the writing
process loses at most one batch of cycles and never an event it logged.

The pipe holds ``PIPE_BYTES`` (1-2 s of the controller's records at 1 kHz, several
seconds of the sim's), so the child may fall that far behind. At :meth:`PipeWriter.close`
the count of dropped records goes to the child as the metadata record named by
``dropped_meta`` (``recorder``, ``truth_writer``) with ``records_dropped`` (sent blocking:
the run is over), and the parent waits for the file to be finished (a child that cannot
finish in time is killed; the file ends at its last complete chunk).

The child ignores SIGINT/SIGTERM (Ctrl-C in a terminal does not cut the log; it sees
end-of-file when the writing process ends, however it ends, and finishes the file), keeps
none of the parent's file descriptors but the pipe and stdio (a write end of another
writer's pipe held here would keep that reader from ever seeing end-of-file), runs under
SCHED_OTHER (the parent may be SCHED_FIFO by the time it forks) or, with
``background_cpu``, on that CPU under SCHED_IDLE (out of the loop's way; the pipe buffers
what it has not written yet). Whatever stops it (disk full, a bad record, a bug), it says
why in one line on stderr and exits 3; the parent's writes fail from then on
(:attr:`PipeWriter.failed`) without ever raising into the caller's loop.
"""
from __future__ import annotations

import fcntl
import json
import os
import select
import signal
import struct
import sys
import time
from collections.abc import Callable, Iterator

F_SETPIPE_SZ = fcntl.F_SETPIPE_SZ
"""fcntl command that sets a pipe's capacity (Linux)"""
PIPE_BYTES = 1 << 20
"""the pipe's capacity asked for (the default maximum, /proc/sys/fs/pipe-max-size)"""
BATCH_BYTES = 16 * 1024
"""lock-step (blocking) only: records are handed to the child in batches of about this size"""

REC_META, REC_PIECE = 4, 5
"""record kinds of the hand-off itself: a metadata record (JSON ``{"name", "data"}``) and a
piece of a record larger than ``PIPE_BUF``; the writers number their own kinds around them"""
_HDR = struct.Struct("<BIqq")  # kind, payload length, cycle, log time [ns]
_PIECE = struct.Struct("<BHH")  # a piece of a larger record: its kind, piece index, piece count
PIECE_BYTES = select.PIPE_BUF - _HDR.size - _PIECE.size
"""payload bytes per piece: header + piece header + payload = PIPE_BUF, one atomic write"""
MAX_PIECES = 0xFFFF

Record = tuple[int, int, int, bytes]
"""(kind, cycle, log time [ns], payload) as :func:`records` yields it"""


def records(fd_r: int) -> Iterator[Record]:
    """The child's side: every record read from the pipe until end-of-file, larger ones
    reassembled from their pieces (a record whose piece was dropped is skipped whole)."""
    buf = b""
    pieces: list[bytes] = []  # the pieces so far of a record larger than PIPE_BUF
    while True:
        chunk = os.read(fd_r, 1 << 16)
        if not chunk:
            return
        buf = buf + chunk if buf else chunk
        # walk the records with an offset; what is left (a partial record) is kept
        # once per read, not copied again after every record
        pos, end = 0, len(buf)
        while end - pos >= _HDR.size:
            kind, ln, cycle, t_ns = _HDR.unpack_from(buf, pos)
            start = pos + _HDR.size
            if end - start < ln:
                break
            pos = start + ln
            payload = buf[start:pos]
            if kind == REC_PIECE:
                kind, index, count = _PIECE.unpack_from(payload)
                if index != len(pieces):  # a piece of this record was dropped: discard it
                    pieces = []
                    if index != 0:
                        continue
                pieces.append(payload[_PIECE.size:])
                if len(pieces) < count:
                    continue
                payload, pieces = b"".join(pieces), []
            else:
                pieces = []  # a record between pieces: the sender gave the big one up
            yield kind, cycle, t_ns, payload
        buf = buf[pos:]


def meta_of(payload: bytes) -> tuple[str, dict[str, str]]:
    """(name, data) of a ``REC_META`` record."""
    meta = json.loads(payload)
    return meta["name"], meta["data"]


def _child_main(fd_r: int, body: Callable[[Iterator[Record]], None], who: str, path: str,
                background_cpu: int | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.closerange(3, fd_r)
    os.closerange(fd_r + 1, os.sysconf("SC_OPEN_MAX"))
    # what the child says goes to the process's own stdout and stderr (fds 1 and 2): the
    # parent's sys.stdout/sys.stderr may have been on another descriptor, closed above
    sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115 - lives as long as the child
    sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except OSError:
        pass
    if background_cpu is not None:
        try:
            os.sched_setaffinity(0, {background_cpu})
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except OSError:
            pass
    try:
        body(records(fd_r))
    except Exception as exc:  # noqa: BLE001 - any failure ends the log, never the writing process
        # disk full, file size limit, file system gone, an undecodable record: say so and
        # exit; the parent sees the pipe break and goes on (the log is cut at its last chunk)
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
        print(f"{who}: writing {path} failed: {why}; the log ends at its last complete chunk", file=sys.stderr,
              flush=True)
        os._exit(3)
    os._exit(0)


class PipeWriter:
    """The parent side: the pipe and the child that runs ``body(records(fd))``."""

    def __init__(self, body: Callable[[Iterator[Record]], None], *, who: str, path: str, blocking: bool,
                 dropped_meta: str, batch_realtime: bool = False, background_cpu: int | None = None):
        """``who``: how the child names itself on stderr; ``path``: the file it writes (for
        that message); ``dropped_meta``: the metadata record the drop count goes into."""
        self.blocking = blocking
        self._batch_rt = batch_realtime and not blocking
        self._dropped_meta = dropped_meta
        self.sent = 0
        """records that went into the pipe (or its lock-step batch)"""
        self.dropped = 0
        """records dropped because the pipe was full (real time only: the child fell behind)"""
        self.failed = False
        """the child stopped (it said why on stderr) or did not finish the file: the log is cut"""
        self.failed_at = 0
        """records sent when the failure was seen"""
        self._batch = bytearray()
        self._pending = 0
        """records in ``_batch`` (a real-time batch that finds the pipe full: all dropped)"""
        r, w = os.pipe()
        try:
            fcntl.fcntl(w, F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:
            pass
        pid = os.fork()
        if pid == 0:  # the child: never returns
            try:
                _child_main(r, body, who, path, background_cpu)
            finally:
                os._exit(3)
        os.close(r)
        if not blocking:  # real time: drop and count rather than wait; lock-step: wait, lose nothing
            os.set_blocking(w, False)
        self._pid: int | None = pid
        self._w = w

    @property
    def child_pid(self) -> int | None:
        """the child's pid (None once it has been waited for)"""
        return self._pid

    # ------------------------------------------------------------------ sending
    def send(self, kind: int, cycle: int, t_ns: int, payload: bytes, *, at_once: bool = False) -> bool:
        """One record; False if it was dropped (real time, pipe full) or the child is gone
        (a record batched in real time is counted when its batch is written).
        ``at_once``: lock-step, hand it and the batch before it over now."""
        if _HDR.size + len(payload) <= select.PIPE_BUF:
            frames = [_HDR.pack(kind, len(payload), cycle, t_ns) + payload]
        else:
            count = -(-len(payload) // PIECE_BYTES)
            if count > MAX_PIECES:
                raise ValueError(f"log record of {len(payload)} bytes too large for the log pipe "
                                 f"(at most {MAX_PIECES * PIECE_BYTES} bytes)")
            frames = []
            for i in range(count):
                piece = _PIECE.pack(kind, i, count) + payload[i * PIECE_BYTES:(i + 1) * PIECE_BYTES]
                frames.append(_HDR.pack(REC_PIECE, len(piece), cycle, t_ns) + piece)
        if self.blocking or (self._batch_rt and len(frames) == 1):
            batch = self._batch
            if self._batch_rt and len(batch) + len(frames[0]) > select.PIPE_BUF:
                self._flush()  # whole records of at most PIPE_BUF: one atomic write
            for f in frames:
                batch += f
            self._pending += 1
            if self.blocking and (at_once or len(batch) >= BATCH_BYTES):
                return self._flush()
            return not self.failed
        if self._batch_rt:
            self._flush()  # the pieces follow what was batched before them
        for f in frames:  # each atomic; one that finds the pipe full gives the rest up
            if not self._write(f):
                self.dropped += 1
                return False
        self.sent += 1
        return True

    def metadata(self, name: str, data: dict[str, str]) -> bool:
        """One MCAP metadata record (the child writes it with ``add_metadata``), at once."""
        return self.send(REC_META, 0, 0, json.dumps({"name": name, "data": data}).encode(), at_once=True)

    def _write(self, data) -> bool:
        """One atomic write (real time, at most PIPE_BUF bytes); False if the pipe is full or
        the child is gone (a broken pipe: it said why on stderr; counted, never raised)."""
        if self.failed or self._w < 0:
            return False
        try:
            os.write(self._w, data)
            return True
        except BlockingIOError:
            return False
        except BrokenPipeError:
            self._child_gone()
            return False

    def _write_all(self, data) -> bool:
        """Lock-step: all of ``data``, blocking until the child has room (nothing lost)."""
        if self.failed or self._w < 0:
            return False
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self._w, view):]
            return True
        except BrokenPipeError:
            self._child_gone()
            return False
        finally:
            view.release()

    def _flush(self) -> bool:
        """Write the batch: lock-step, all of it; real time, in one atomic write or dropped
        whole. Its records are counted as sent or dropped."""
        batch, n = self._batch, self._pending
        self._pending = 0
        if batch:
            try:
                ok = self._write_all(batch) if self.blocking else self._write(batch)
            finally:
                batch.clear()
            if ok:
                self.sent += n
            else:
                self.dropped += n
        return not self.failed

    def _child_gone(self) -> None:
        if not self.failed:
            self.failed = True
            self.failed_at = self.sent

    # ------------------------------------------------------------------ the end
    def close(self, timeout_s: float = 30.0) -> bool:
        """Hand over what is batched and the drop count (blocking: the run is over), close
        the pipe and wait for the child to finish the file; True if it did. A second close
        returns the first one's answer."""
        if self._w >= 0:
            self._flush()
            if self.dropped and not self.failed:
                os.set_blocking(self._w, True)
                self.blocking, self._batch_rt = True, False
                self.metadata(self._dropped_meta, {"records_dropped": str(self.dropped)})
            os.close(self._w)
            self._w = -1
        deadline = time.monotonic() + timeout_s
        while self._pid is not None:
            pid, status = os.waitpid(self._pid, os.WNOHANG)
            if pid:
                self._pid = None
                if os.waitstatus_to_exitcode(status) != 0:
                    self._child_gone()
                break
            if time.monotonic() > deadline:  # a child that cannot finish: stopped, the file cut
                os.kill(self._pid, signal.SIGKILL)
                os.waitpid(self._pid, 0)
                self._pid = None
                self._child_gone()
                break
            time.sleep(0.005)
        return not self.failed
