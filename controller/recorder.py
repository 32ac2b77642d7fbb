"""The MCAP recorder, in a child process fed through a non-blocking pipe.

The control process never serializes JSON, compresses or writes a chunk: per cycle it
packs one fixed-layout record of float64 (numpy ``tobytes``, ~1 us) and writes it to a
pipe opened non-blocking. A record is smaller than PIPE_BUF, so the write is atomic:
either all of it goes in or the pipe is full and the record is dropped and counted (the
loop never waits for the disk). A larger record (a long event text, metadata) is sent as
pieces of at most PIPE_BUF bytes, each atomic, that the child reassembles; if one piece
is dropped the rest of that record is not sent and the child discards what it has of it. The child decodes the records and writes the DESIGN 3.7
topics as JSON messages with JSON Schemas (names, fields and the NaN rule from ``logformat``). Chunks of 256 KiB (about 0.3-1 s of data at
the shipped rates), so a SIGKILL of the whole process group loses at most about a second;
a SIGKILL of the daemon alone loses nothing in real time (in lock-step, where the pipe
blocks instead of dropping, the records go in batches of ``BATCH_BYTES``, 20-40 cycles,
and that batch is what it loses): the child sees end-of-file and finishes the
file. The child ignores SIGINT/SIGTERM so that Ctrl-C in a terminal does not cut the log.
Whatever stops the child (disk full, a bad record, a bug), it says why in one line on
stderr and exits; the file ends at its last complete chunk and the parent's writes fail
from then on (``Recorder.failed``) without ever raising into the control loop.
"""
from __future__ import annotations

import fcntl
import json
import multiprocessing as mp
import os
import select
import signal
import struct
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import logformat as lf
from logformat.split import Split, SplitWriter, remove_probe, run_files

if TYPE_CHECKING:
    from controller.api import Command, Internals, LoopTiming, Wrench

REC_CYCLE, REC_EVENT, REC_FRAME, REC_META, REC_PIECE, REC_CYCLE_INTERNALS = 1, 2, 3, 4, 5, 6
_FRAME = struct.Struct("<HBB8s")  # COB-ID, flags (bit 0: sent by us), length, data
_HDR = struct.Struct("<BIqq")  # type, payload length, cycle, log time [ns]
_PIECE = struct.Struct("<BHH")  # a piece of a larger record: its type, piece index, piece count
PIECE_BYTES = select.PIPE_BUF - _HDR.size - _PIECE.size
"""payload bytes per piece: header + piece header + payload = PIPE_BUF, one atomic write"""
F_SETPIPE_SZ = 1031
CHUNK_SIZE = 256 * 1024
PROBE_BYTES = 64 * 1024
"""written and synced at start: an unwritable file or a full disk is refused before the run"""
MIN_FREE_BYTES = 16 * 2**20
BATCH_BYTES = 16 * 1024
"""lock-step (blocking) only: records are handed to the child in batches of about this
size, one write and one wake-up of the child per ~20-40 cycles instead of per cycle"""


CYCLE_TOPICS = (lf.ARM_MEASURED, lf.ARM_COMMAND, lf.EE_WRENCH, lf.LOOP_TIMING)
"""logged every cycle, whatever the controller"""
INTERNALS_TOPICS = (lf.ARM_NOMINAL, lf.EE_POSE, lf.EE_POSE_NOMINAL)
"""logged when the controller returns its ``Internals``"""
OWN_TOPICS = {lf.ARM_COMMAND.name, *(t.name for t in INTERNALS_TOPICS)}
"""the controller's own messages (left out with ``record_own=False``)"""


class Layout:
    """Where each topic's fields sit in a cycle record (float64 each, a per-joint vector
    ``n`` values, integers and booleans one value), in the given topics' order."""

    def __init__(self, n: int, topics: tuple[lf.Topic, ...]):
        self.n = n
        self.topics = tuple(t for t in lf.CONTROLLER_TOPICS if t in topics)
        self.slots: list[tuple[int, lf.Field, slice]] = []
        """(topic index, field, slice) in record order"""
        pos = 0
        for i, topic in enumerate(self.topics):
            for f in topic.fields:
                k = (n if f.size == lf.JOINTS else f.size) if f.kind == "vector" else 1
                self.slots.append((i, f, slice(pos, pos + k)))
                pos += k
        self.buf = np.zeros(pos)

    def pack(self, sources: dict[lf.Topic, object]) -> bytes:
        """``sources[topic]`` carries the topic's fields as attributes of the same names."""
        objs = [sources[t] for t in self.topics]
        buf = self.buf
        for i, f, sl in self.slots:
            buf[sl] = getattr(objs[i], f.name)
        return buf.tobytes()

    def messages(self, rec: np.ndarray) -> list[tuple[lf.Topic, dict]]:
        """The record back as (topic, field name -> value) in the topics' order (vectors
        as lists of Python floats: one ``tolist`` for the whole record)."""
        flat = rec.tolist()
        values: list[dict] = [{} for _ in self.topics]
        for i, f, sl in self.slots:
            values[i][f.name] = flat[sl] if f.kind == "vector" else flat[sl.start]
        return list(zip(self.topics, values))


def _child(fd_r: int, fd_w: int, path: str, n: int, metadata: dict, attachments: dict, topics: list[str],
           background_cpu: int | None = None, split: Split | None = None, run_id: str | None = None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    os.close(fd_w)
    if background_cpu is not None:
        # out of the loop's way: on the other CPU, and only when nothing else wants it
        # (SCHED_IDLE); the pipe buffers what it has not written yet
        try:
            os.sched_setaffinity(0, {background_cpu})
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except OSError:
            pass
    try:
        _write_log(fd_r, path, n, metadata, attachments, topics, split, run_id)
    except Exception as exc:  # noqa: BLE001 - any failure ends the log, never the control
        # disk full, file size limit, file system gone, an undecodable record: say so and
        # exit; the parent sees the pipe break, reports it and keeps controlling (the log is
        # cut at the last chunk)
        import sys
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
        print(f"controller: recorder: writing {path} failed: {why}; the log ends at its "
              "last complete chunk", file=sys.stderr, flush=True)
        os._exit(3)


def _write_log(fd_r: int, path: str, n: int, metadata: dict, attachments: dict, topics: list[str],
              split: Split | None = None, run_id: str | None = None) -> None:
    layouts = {REC_CYCLE: Layout(n, CYCLE_TOPICS), REC_CYCLE_INTERNALS: Layout(n, CYCLE_TOPICS + INTERNALS_TOPICS)}
    # one MCAP at ``path``, or its split parts (logformat.split)
    with SplitWriter(path, split, chunk_size=CHUNK_SIZE, role="controller", run_id=run_id) as w:
        w.start(profile="", library="lwa3-hil controller recorder")
        ch = {}
        for topic in topics:
            ch[topic] = lf.TOPICS[topic].register(w)
        w.add_metadata("config", metadata)
        now = time.time_ns()
        for name, data in attachments.items():
            w.add_attachment(create_time=now, log_time=0, name=name, media_type="application/xml", data=data)
        add = w.add_message
        buf = b""
        seq = 0
        pieces: list[bytes] = []  # the pieces so far of a record larger than PIPE_BUF
        while True:
            chunk = os.read(fd_r, 1 << 16)
            if not chunk:
                break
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
                if kind in layouts:
                    rec = np.frombuffer(payload, dtype=np.float64)
                    for topic, values in layouts[kind].messages(rec):
                        cid = ch.get(topic.name)
                        if cid is not None:
                            add(cid, log_time=t_ns, publish_time=t_ns, sequence=seq, data=topic.encode(cycle, values))
                elif kind == REC_FRAME and lf.CAN_FRAMES.name in ch:
                    cob, flags, n, data = _FRAME.unpack(payload)
                    msg = {"id": cob, "data": data[:n].hex(), "timestamp_ns": t_ns, "direction": "tx" if flags & 1 else "rx"}
                    w.add_message(ch[lf.CAN_FRAMES.name], log_time=t_ns, publish_time=t_ns, sequence=seq,
                                  data=lf.CAN_FRAMES.encode(cycle, msg))
                elif kind == REC_META:
                    meta = json.loads(payload)
                    w.add_metadata(meta["name"], meta["data"])
                elif kind == REC_EVENT and lf.LOOP_EVENTS.name in ch:
                    w.add_message(ch[lf.LOOP_EVENTS.name], log_time=t_ns, publish_time=t_ns, sequence=seq,
                                  data=lf.LOOP_EVENTS.encode(cycle, json.loads(payload)))
                seq += 1
            buf = buf[pos:]
        w.finish()


class RecorderError(OSError):
    def __str__(self) -> str:  # the message alone, not "[Errno 28] ..."
        return self.strerror or super().__str__()


class Recorder:
    """Parent side. ``record(...)`` never blocks; ``close()`` waits for the file to finish."""

    def __init__(self, path: str | Path, n_joints: int, metadata: dict[str, str],
                 attachments: dict[str, bytes] | None = None, *, record_own: bool = True,
                 blocking: bool = False, frames: bool = False, background_cpu: int | None = None,
                 split: Split | None = None, run_id: str | None = None):
        """``split``: rotate the log (``logformat.split``: ``STEM_00000.mcap``, ...);
        ``run_id``: the id the parts carry (shared with the sim's truth parts)."""
        self.path = Path(path)
        try:  # refuse an unwritable path or a full disk before anything starts
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("wb") as fh:
                fh.write(b"\0" * PROBE_BYTES)  # a full disk fails here (ENOSPC), not mid-run
                fh.flush()
                os.fsync(fh.fileno())
            st = os.statvfs(self.path.parent)
            free = st.f_bavail * st.f_frsize
            if self.path.is_file() and free < MIN_FREE_BYTES:
                raise OSError(28, f"only {free / 2**20:.1f} MiB free on the log's file system "
                                  f"(at least {MIN_FREE_BYTES / 2**20:.0f} MiB expected)")
        except OSError as exc:
            raise RecorderError(exc.errno, f"cannot write the log {self.path}: {exc.strerror}") from None
        if split is not None and split.active:
            remove_probe(self.path)  # the parts carry the log
            old = run_files(self.path)
            if old:  # never mix two runs' parts under one name
                raise RecorderError(17, f"cannot write the split log {self.path}: {len(old)} parts of an earlier "
                                        f"run exist ({old[0]} ...); choose another --out or remove them")
        self._layouts = (Layout(n_joints, CYCLE_TOPICS), Layout(n_joints, CYCLE_TOPICS + INTERNALS_TOPICS))
        self.dropped = 0
        self.sent = 0
        self.failed = False
        """the recorder child stopped writing (disk full, ...): control goes on, the log is cut"""
        self.failed_at = 0
        r, w = os.pipe()
        try:
            fcntl.fcntl(w, F_SETPIPE_SZ, 1 << 20)
        except OSError:
            pass
        topics = [t.name for t in lf.CONTROLLER_TOPICS if (record_own or t.name not in OWN_TOPICS)
                  and (frames or t is not lf.CAN_FRAMES)]
        ctx = mp.get_context("fork")
        self._proc = ctx.Process(target=_child, args=(r, w, str(self.path), n_joints, metadata,
                                                      attachments or {}, topics, background_cpu, split, run_id),
                                 daemon=False,
                                 name="lwa3-recorder")
        self._proc.start()
        os.close(r)
        if not blocking:  # real time: drop and count rather than wait; lock-step: wait, lose nothing
            fl = fcntl.fcntl(w, fcntl.F_GETFL)
            fcntl.fcntl(w, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        self._w = w
        self._batch: bytearray | None = bytearray() if blocking else None
        """lock-step: records not yet written (at most BATCH_BYTES; events and metadata are
        written at once, so a SIGKILL of the daemon loses at most this batch of cycles)"""

    @property
    def child_pid(self) -> int:
        return self._proc.pid

    def _write(self, data: bytes) -> bool:
        """One atomic write (at most PIPE_BUF bytes); False if dropped (pipe full or child
        gone). Lock-step: appended to the batch, written when it is full."""
        if self._batch is not None:
            self._batch += data
            return self._flush() if len(self._batch) >= BATCH_BYTES else not self.failed
        try:
            os.write(self._w, data)
            return True
        except BlockingIOError:
            return False
        except BrokenPipeError:  # the child died (it said why on stderr): count, never raise
            self._child_gone()
            return False

    def _child_gone(self) -> None:
        if not self.failed:
            self.failed = True
            self.failed_at = self.sent

    def _flush(self) -> bool:
        """Lock-step: write the batch (blocking until the child has room: nothing is lost)."""
        batch = self._batch
        if not batch or self._w < 0:
            return not self.failed
        view = memoryview(batch)
        try:
            while view:
                view = view[os.write(self._w, view):]
        except BrokenPipeError:
            self._child_gone()
        finally:
            view.release()
            batch.clear()
        return not self.failed

    def _send(self, kind: int, cycle: int, t_ns: int, payload: bytes) -> bool:
        """One record, in atomic pieces when larger than PIPE_BUF; False (and counted as
        dropped) if any of it could not go in."""
        if _HDR.size + len(payload) <= select.PIPE_BUF:
            ok = self._write(_HDR.pack(kind, len(payload), cycle, t_ns) + payload)
        else:
            count = -(-len(payload) // PIECE_BYTES)
            if count > 0xFFFF:
                raise ValueError(f"record of {len(payload)} bytes too large for the recorder pipe "
                                 f"(at most {0xFFFF * PIECE_BYTES} bytes)")
            ok = True
            for i in range(count):
                piece = _PIECE.pack(kind, i, count) + payload[i * PIECE_BYTES:(i + 1) * PIECE_BYTES]
                if not self._write(_HDR.pack(REC_PIECE, len(piece), cycle, t_ns) + piece):
                    ok = False  # the child discards the pieces it got of this record
                    break
        if ok:
            self.sent += 1
        else:
            self.dropped += 1
        return ok

    def record(self, cycle: int, t_ns: int, state, wrench: Wrench, command: Command, internals: Internals | None,
               timing: LoopTiming) -> bool:
        """One cycle: the measured state (``q``, ``dq``, ``tau``: the driver's ``ArmState``),
        the tared wrench, the command as sent, the controller's internals (None: the
        ``/arm/nominal`` and ``/ee/pose*`` messages of this cycle are left out) and the
        loop's timing. False if the record had to be dropped."""
        src = {lf.ARM_MEASURED: state, lf.ARM_COMMAND: command, lf.EE_WRENCH: wrench, lf.LOOP_TIMING: timing}
        if internals is None:
            return self._send(REC_CYCLE, cycle, t_ns, self._layouts[0].pack(src))
        src |= {lf.ARM_NOMINAL: internals.nominal, lf.EE_POSE: internals.pose, lf.EE_POSE_NOMINAL: internals.pose_nominal}
        return self._send(REC_CYCLE_INTERNALS, cycle, t_ns, self._layouts[1].pack(src))

    def frame(self, cycle: int, t_ns: int, cob_id: int, data: bytes, transmitted: bool) -> bool:
        """One raw CAN frame for /can/frames (only recorded when enabled)."""
        payload = _FRAME.pack(cob_id & 0xFFFF, int(transmitted), len(data), bytes(data[:8]))
        return self._send(REC_FRAME, cycle, t_ns, payload)

    def event(self, cycle: int, t_ns: int, level: str, text: str) -> bool:
        """One /loop/events message, whole whatever its length (written at once)."""
        ok = self._send(REC_EVENT, cycle, t_ns, json.dumps({"level": level, "text": text}).encode())
        return self._flush() and ok if self._batch is not None else ok

    def metadata(self, name: str, data: dict[str, str]) -> bool:
        """One MCAP metadata record (e.g. the measured bus load at the end of the run)."""
        ok = self._send(REC_META, 0, 0, json.dumps({"name": name, "data": data}).encode())
        return self._flush() and ok if self._batch is not None else ok

    def close(self, timeout_s: float = 30.0) -> bool:
        """Close the pipe and wait for the child to finish the MCAP; True if it did."""
        if self._w >= 0:
            if self._batch is not None:
                self._flush()
            os.close(self._w)
            self._w = -1
        self._proc.join(timeout_s)
        return self._proc.exitcode == 0
