"""The MCAP recorder, in a child process fed through a non-blocking pipe.

The control process never serializes JSON, compresses or writes a chunk: per cycle it
packs one fixed-layout record of float64 (numpy ``tobytes``, ~1 us) and writes it to a
pipe opened non-blocking. A record is smaller than PIPE_BUF, so the write is atomic:
either all of it goes in or the pipe is full and the record is dropped and counted (the
loop never waits for the disk). A larger record (a long event text, metadata) is sent as
pieces of at most PIPE_BUF bytes, each atomic, that the child reassembles; if one piece
is dropped the rest of that record is not sent and the child discards what it has of it. The child decodes the records and writes the DESIGN 3.7
topics as JSON messages with JSON Schemas. Chunks of 256 KiB (about 0.3-1 s of data at
the shipped rates), so a SIGKILL of the whole process group loses at most about a second;
a SIGKILL of the daemon alone loses nothing: the child sees end-of-file and finishes the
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

import numpy as np

REC_CYCLE, REC_EVENT, REC_FRAME, REC_META, REC_PIECE = 1, 2, 3, 4, 5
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


def _arr(desc: str, n: int | None = None) -> dict:
    d = {"type": "array", "items": {"type": "number"}, "description": desc}
    if n is not None:
        d["minItems"] = d["maxItems"] = n
    return d


_CYCLE = {"type": "integer", "description": "global cycle index"}


def _schema(title: str, props: dict) -> dict:
    return {"title": title, "type": "object", "properties": {"cycle": _CYCLE, **props},
            "required": ["cycle", *props]}


SCHEMAS = {
    "/arm/measured": _schema("lwa3_hil.ArmMeasured", {
        "q": _arr("joint positions (decoded TPDO) [rad]"), "dq": _arr("joint velocities [rad/s]"),
        "tau": _arr("current-derived joint torques [N m]")}),
    "/arm/command": _schema("lwa3_hil.ArmCommand", {
        "tau": _arr("torque sent, after the safety chain [N m]"), "tau_c": _arr("impedance torque [N m]"),
        "tau_a": _arr("NRIC auxiliary torque (24) [N m]")}),
    "/arm/nominal": _schema("lwa3_hil.ArmNominal", {
        "q": _arr("nominal plant joint positions q_N [rad]"), "dq": _arr("nominal joint velocities [rad/s]")}),
    "/ee/wrench": _schema("lwa3_hil.Wrench", {
        "force": _arr("external force, tared, base frame [N]", 3), "torque": _arr("external torque, base frame [N m]", 3)}),
    "/ee/pose": _schema("lwa3_hil.EePose", {
        "position": _arr("FK of the measured q [m]", 3), "position_desired": _arr("p_D [m]", 3),
        "velocity": _arr("end-effector velocity [m/s]", 3)}),
    "/ee/pose_nominal": _schema("lwa3_hil.EePoseNominal", {
        "position": _arr("FK of the nominal state [m]", 3), "velocity": _arr("nominal end-effector velocity [m/s]", 3)}),
    "/loop/timing": _schema("lwa3_hil.LoopTiming", {
        "wake_late_ns": {"type": "integer", "description": "wake-up lateness after the deadline [ns]"},
        "compute_ns": {"type": "integer", "description": "control-law + safety chain time [ns]"},
        "rx_ns": {"type": "integer", "description": "SYNC to last TPDO [ns]"},
        "deadline_missed": {"type": "boolean", "description": "deadlines skipped just before this cycle"}}),
    "/can/frames": _schema("lwa3_hil.CanFrame", {
        "id": {"type": "integer", "description": "11-bit COB-ID"},
        "data": {"type": "string", "description": "data bytes, hex"},
        "timestamp_ns": {"type": "integer", "description": "monotonic time since the run started [ns]"},
        "direction": {"type": "string", "description": "tx (sent by the controller) or rx"}}),
    "/loop/events": _schema("lwa3_hil.Event", {
        "level": {"type": "string", "description": "info, warning or fault"},
        "text": {"type": "string", "description": "what happened"}}),
}


class Layout:
    """Field order of a cycle record (float64 each)."""

    def __init__(self, n: int):
        self.n = n
        fields = [("q", n), ("dq", n), ("tau_meas", n), ("tau", n), ("tau_c", n), ("tau_a", n),
                  ("q_n", n), ("dq_n", n), ("force", 3), ("torque", 3), ("p", 3), ("p_d", 3), ("v", 3),
                  ("p_n", 3), ("v_n", 3), ("wake_late", 1), ("compute", 1), ("rx", 1), ("missed", 1)]
        self.slices, pos = {}, 0
        for name, k in fields:
            self.slices[name] = slice(pos, pos + k)
            pos += k
        self.size = pos
        self.nbytes = pos * 8


def _messages(rec: np.ndarray, L: Layout, cycle: int) -> dict[str, dict]:
    g = lambda k: [float(x) if np.isfinite(x) else None for x in rec[L.slices[k]]]  # noqa: E731
    s = lambda k: float(rec[L.slices[k]][0])  # noqa: E731
    return {
        "/arm/measured": {"cycle": cycle, "q": g("q"), "dq": g("dq"), "tau": g("tau_meas")},
        "/arm/command": {"cycle": cycle, "tau": g("tau"), "tau_c": g("tau_c"), "tau_a": g("tau_a")},
        "/arm/nominal": {"cycle": cycle, "q": g("q_n"), "dq": g("dq_n")},
        "/ee/wrench": {"cycle": cycle, "force": g("force"), "torque": g("torque")},
        "/ee/pose": {"cycle": cycle, "position": g("p"), "position_desired": g("p_d"), "velocity": g("v")},
        "/ee/pose_nominal": {"cycle": cycle, "position": g("p_n"), "velocity": g("v_n")},
        "/loop/timing": {"cycle": cycle, "wake_late_ns": int(s("wake_late")), "compute_ns": int(s("compute")),
                         "rx_ns": int(s("rx")), "deadline_missed": bool(s("missed"))},
    }


def _child(fd_r: int, fd_w: int, path: str, n: int, metadata: dict, attachments: dict, topics: list[str],
           background_cpu: int | None = None) -> None:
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
        _write_log(fd_r, path, n, metadata, attachments, topics)
    except Exception as exc:  # noqa: BLE001 - any failure ends the log, never the control
        # disk full, file size limit, file system gone, an undecodable record: say so and
        # exit; the parent sees the pipe break, reports it and keeps controlling (the log is
        # cut at the last chunk)
        import sys
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
        print(f"controller: recorder: writing {path} failed: {why}; the log ends at its "
              "last complete chunk", file=sys.stderr, flush=True)
        os._exit(3)


def _write_log(fd_r: int, path: str, n: int, metadata: dict, attachments: dict, topics: list[str]) -> None:
    from mcap.writer import CompressionType, Writer

    L = Layout(n)
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        w.start(profile="", library="lwa3-hil controller recorder")
        ch = {}
        for topic in topics:
            sid = w.register_schema(SCHEMAS[topic]["title"], "jsonschema", json.dumps(SCHEMAS[topic]).encode())
            ch[topic] = w.register_channel(topic, "json", sid)
        w.add_metadata("config", metadata)
        now = time.time_ns()
        for name, data in attachments.items():
            w.add_attachment(create_time=now, log_time=0, name=name, media_type="application/xml", data=data)
        buf = b""
        seq = 0
        pieces: list[bytes] = []  # the pieces so far of a record larger than PIPE_BUF
        while True:
            chunk = os.read(fd_r, 1 << 16)
            if not chunk:
                break
            buf += chunk
            while len(buf) >= _HDR.size:
                kind, ln, cycle, t_ns = _HDR.unpack_from(buf)
                if len(buf) < _HDR.size + ln:
                    break
                payload = buf[_HDR.size:_HDR.size + ln]
                buf = buf[_HDR.size + ln:]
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
                if kind == REC_CYCLE:
                    rec = np.frombuffer(payload, dtype=np.float64)
                    for topic, msg in _messages(rec, L, cycle).items():
                        if topic in ch:
                            w.add_message(ch[topic], log_time=t_ns, publish_time=t_ns, sequence=seq,
                                          data=json.dumps(msg, separators=(",", ":")).encode())
                elif kind == REC_FRAME and "/can/frames" in ch:
                    cob, flags, n, data = _FRAME.unpack(payload)
                    w.add_message(ch["/can/frames"], log_time=t_ns, publish_time=t_ns, sequence=seq,
                                  data=json.dumps({"cycle": cycle, "id": cob, "data": data[:n].hex(),
                                                   "timestamp_ns": t_ns,
                                                   "direction": "tx" if flags & 1 else "rx"}).encode())
                elif kind == REC_META:
                    meta = json.loads(payload)
                    w.add_metadata(meta["name"], meta["data"])
                elif kind == REC_EVENT and "/loop/events" in ch:
                    ev = json.loads(payload)
                    w.add_message(ch["/loop/events"], log_time=t_ns, publish_time=t_ns, sequence=seq,
                                  data=json.dumps({"cycle": cycle, **ev}).encode())
                seq += 1
        w.finish()


class RecorderError(OSError):
    def __str__(self) -> str:  # the message alone, not "[Errno 28] ..."
        return self.strerror or super().__str__()


class Recorder:
    """Parent side. ``record(...)`` never blocks; ``close()`` waits for the file to finish."""

    def __init__(self, path: str | Path, n_joints: int, metadata: dict[str, str],
                 attachments: dict[str, bytes] | None = None, *, record_own: bool = True,
                 blocking: bool = False, frames: bool = False, background_cpu: int | None = None):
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
        self.layout = Layout(n_joints)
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
        topics = [t for t in SCHEMAS if (record_own or t in ("/arm/measured", "/ee/wrench", "/loop/timing",
                                                             "/loop/events")) and (frames or t != "/can/frames")]
        ctx = mp.get_context("fork")
        self._proc = ctx.Process(target=_child, args=(r, w, str(self.path), n_joints, metadata,
                                                      attachments or {}, topics, background_cpu), daemon=False,
                                 name="lwa3-recorder")
        self._proc.start()
        os.close(r)
        if not blocking:  # real time: drop and count rather than wait; lock-step: wait, lose nothing
            fl = fcntl.fcntl(w, fcntl.F_GETFL)
            fcntl.fcntl(w, fcntl.F_SETFL, fl | os.O_NONBLOCK)
        self._w = w
        self._buf = np.zeros(self.layout.size)

    @property
    def child_pid(self) -> int:
        return self._proc.pid

    def _write(self, data: bytes) -> bool:
        """One atomic write (at most PIPE_BUF bytes); False if dropped (pipe full or child gone)."""
        try:
            os.write(self._w, data)
            return True
        except BlockingIOError:
            return False
        except BrokenPipeError:  # the child died (it said why on stderr): count, never raise
            if not self.failed:
                self.failed = True
                self.failed_at = self.sent
            return False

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

    def record(self, cycle: int, t_ns: int, **fields) -> bool:
        """One cycle (fields named as in :class:`Layout`); False if it had to be dropped."""
        b = self._buf
        sl = self.layout.slices
        for k, v in fields.items():
            b[sl[k]] = v
        return self._send(REC_CYCLE, cycle, t_ns, b.tobytes())

    def frame(self, cycle: int, t_ns: int, cob_id: int, data: bytes, transmitted: bool) -> bool:
        """One raw CAN frame for /can/frames (only recorded when enabled)."""
        payload = _FRAME.pack(cob_id & 0xFFFF, int(transmitted), len(data), bytes(data[:8]))
        return self._send(REC_FRAME, cycle, t_ns, payload)

    def event(self, cycle: int, t_ns: int, level: str, text: str) -> bool:
        """One /loop/events message, whole whatever its length."""
        return self._send(REC_EVENT, cycle, t_ns, json.dumps({"level": level, "text": text}).encode())

    def metadata(self, name: str, data: dict[str, str]) -> bool:
        """One MCAP metadata record (e.g. the measured bus load at the end of the run)."""
        return self._send(REC_META, 0, 0, json.dumps({"name": name, "data": data}).encode())

    def close(self, timeout_s: float = 30.0) -> bool:
        """Close the pipe and wait for the child to finish the MCAP; True if it did."""
        if self._w >= 0:
            os.close(self._w)
            self._w = -1
        self._proc.join(timeout_s)
        return self._proc.exitcode == 0
