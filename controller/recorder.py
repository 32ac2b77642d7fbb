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
import math
import multiprocessing as mp
import os
import select
import signal
import struct
import time
import types
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

import logformat as lf
from logformat.split import Split, SplitWriter, remove_probe, run_files

if TYPE_CHECKING:
    from controller.api import Command, Internals, LoopTiming, Wrench

REC_CYCLE, REC_EVENT, REC_FRAME, REC_META, REC_PIECE, REC_CYCLE_INTERNALS = 1, 2, 3, 4, 5, 6
_FRAME = struct.Struct("<HBB64s")  # COB-ID, flags (bit 0: sent by us), length, data (CAN FD: up to 64 bytes)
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


@dataclass(frozen=True, eq=False)
class Part:
    """A part of the cycle record that is not one topic's message as it is (the end-effector
    poses: the child turns them into ``/ee/pose*`` and ``/ee/task``)."""
    name: str
    fields: tuple[lf.Field, ...]


POSE = Part("pose", (lf.Field("position", "vector", "FK of the measured q [m]", 3),
                     lf.Field("position_desired", "vector", "p_D [m]", 3),
                     lf.Field("velocity", "vector", "end-effector velocity [m/s]", 3)))
POSE_NOMINAL = Part("pose_nominal", (lf.Field("position", "vector", "FK of the nominal state [m]", 3),
                                     lf.Field("velocity", "vector", "nominal end-effector velocity [m/s]", 3)))
RECORD_ORDER = (lf.ARM_MEASURED, lf.ARM_COMMAND, lf.ARM_NOMINAL, lf.EE_WRENCH, POSE, POSE_NOMINAL, lf.LOOP_TIMING)
"""the parts of a cycle record, in record order"""
CYCLE_TOPICS = (lf.ARM_MEASURED, lf.ARM_COMMAND, lf.EE_WRENCH, lf.LOOP_TIMING)
"""logged every cycle, whatever the controller"""
INTERNALS_TOPICS = (lf.ARM_NOMINAL, POSE, POSE_NOMINAL)
"""logged when the controller returns its ``Internals``"""
OWN_TOPICS = {lf.ARM_COMMAND.name, lf.ARM_NOMINAL.name, lf.EE_POSE.name, lf.EE_POSE_NOMINAL.name, lf.EE_TASK.name}
"""the controller's own messages (left out with ``record_own=False``)"""


class Layout:
    """Where each topic's fields sit in a cycle record (float64 each, a per-joint vector
    ``n`` values, integers and booleans one value), in the given topics' order."""

    def __init__(self, n: int, topics: tuple[lf.Topic, ...]):
        self.n = n
        self.topics = tuple(t for t in RECORD_ORDER if t in topics)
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
           background_cpu: int | None = None, live_port: int | None = None, split: Split | None = None,
           run_id: str | None = None) -> None:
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
        _write_log(fd_r, path, n, metadata, attachments, topics, live_port, split, run_id)
    except Exception as exc:  # noqa: BLE001 - any failure ends the log, never the control
        # disk full, file size limit, file system gone, an undecodable record: say so and
        # exit; the parent sees the pipe break, reports it and keeps controlling (the log is
        # cut at the last chunk)
        import sys
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
        print(f"controller: recorder: writing {path} failed: {why}; the log ends at its "
              "last complete chunk", file=sys.stderr, flush=True)
        os._exit(3)


class Kinematics:
    """Forward kinematics of the logged URDF in the child (Pinocchio): the end effector's
    orientation for ``/ee/pose*`` and every link's placement for ``/tf``, from a q of the
    record. Non-finite q give non-finite values (written as null)."""

    def __init__(self, urdf_xml: str, ee_frame: str = "ee"):
        import pinocchio as pin
        self._pin = pin
        self.model = pin.buildModelFromXML(urdf_xml)
        self.data = self.model.createData()
        if not self.model.existFrame(ee_frame):
            raise ValueError(f"recorder: the URDF has no frame {ee_frame!r} (the end effector)")
        self.ee = self.model.getFrameId(ee_frame)
        frames = self.model.frames
        self.links = []
        """(frame index, its parent link's frame index, parent link name, link name) of every
        link below the root: the URDF's tree, as robot_state_publisher has it on /tf"""
        for i, f in enumerate(frames):
            if f.type != pin.FrameType.BODY or f.name == lf.FRAME_BASE or i == 0:
                continue
            j = f.parentFrame
            while frames[j].type != pin.FrameType.BODY and j != 0:
                j = frames[j].parentFrame
            if j == 0:  # a link hung from the universe, not the root link: from the base frame
                j = self.model.getFrameId(lf.FRAME_BASE) if self.model.existFrame(lf.FRAME_BASE) else 0
            self.links.append((i, j, frames[j].name if j else lf.FRAME_BASE, f.name))

    def update(self, q) -> None:
        self._pin.framesForwardKinematics(self.model, self.data, np.asarray(q, dtype=float))

    def ee_orientation(self) -> list[float]:
        """(x, y, z, w) of the end effector in the base frame, after ``update``."""
        return self._pin.Quaternion(self.data.oMf[self.ee].rotation).coeffs().tolist()

    def transforms(self) -> list[tuple[str, str, list[float], list[float]]]:
        """(parent link, link, translation, quaternion) of every link in its parent link's
        frame (the URDF's tree), after ``update``."""
        out = []
        quat, oMf = self._pin.Quaternion, self.data.oMf
        for i, j, parent, name in self.links:
            M = oMf[j].actInv(oMf[i])
            out.append((parent, name, M.translation.tolist(), quat(M.rotation).coeffs().tolist()))
        return out


def _urdf_of(metadata: dict, attachments: dict) -> str | None:
    """The URDF the log is of: its attachment, else the configured or the model's default one."""
    for name, data in attachments.items():
        if name.endswith(".urdf"):
            return data.decode()
    try:
        from scenario import default_urdf
        path = metadata.get("robot.urdf", "null")
        if path == "null":
            path = default_urdf(metadata["robot.model"])
        return Path(path).read_text()
    except (KeyError, OSError, ValueError):
        return None


def clock_metadata(data: dict, child_epoch_ns: int) -> tuple[int, dict]:
    """The run's epoch start and the ``clock`` metadata completed with it: the daemon gives
    ``t0_monotonic_ns`` (CLOCK_MONOTONIC, system-wide), the epoch is the wall clock at that
    instant (wall - monotonic now, + t0). Without it, the child's own start."""
    if "t0_monotonic_ns" in data:
        t0 = int(data["t0_monotonic_ns"]) + time.time_ns() - time.monotonic_ns()
    else:
        t0 = child_epoch_ns
    import datetime as dt
    utc = dt.datetime.fromtimestamp(t0 / 1e9, dt.timezone.utc).isoformat(timespec="microseconds")
    return t0, {**data, "t0_epoch_ns": str(t0), "t0_utc": utc,
                "log_time_epoch": "log time = t0_epoch_ns + the record's time since the start"}


class LiveView:
    """The live view (``--live [PORT]``): the Foxglove SDK's WebSocket server
    (foxglove.websocket.v1) on localhost, in the recorder child, serving the log's own
    channels with the same message bytes, one cycle in every ``1 / hz`` seconds of wall
    time (events all, ``/robot_description`` once a second for viewers that connect late).
    The loop does nothing for it: the child decodes the records it gets anyway."""

    def __init__(self, port: int, topics: dict, urdf: str | None, hz: float = 0.0):
        import foxglove
        hz = hz or LIVE_HZ
        self.server = foxglove.start_server(name="lwa3-hil", host="127.0.0.1", port=port)
        self.channels = {name: foxglove.Channel(name, message_encoding=lf.JSON, schema=foxglove.Schema(
            name=t.title, encoding=lf.JSON_SCHEMA, data=json.dumps(t.schema()).encode())) for name, t in topics.items()}
        self.every_ns = int(1e9 / hz)
        self.next_ns = 0
        self.urdf = lf.ROBOT_DESCRIPTION.encode(urdf) if urdf is not None else None
        self.next_urdf_ns = 0
        import sys
        print(f"controller: live view on ws://127.0.0.1:{self.server.port} (foxglove.websocket.v1, {hz:g} Hz)",
              file=sys.stderr, flush=True)

    def due(self) -> bool:
        """True once every ``1 / hz`` s of wall time (a cycle to publish)."""
        now = time.monotonic_ns()
        if now < self.next_ns:
            return False
        self.next_ns = now + self.every_ns
        if self.urdf is not None and now >= self.next_urdf_ns and lf.ROBOT_DESCRIPTION.name in self.channels:
            self.next_urdf_ns = now + 1_000_000_000
            self.channels[lf.ROBOT_DESCRIPTION.name].log(self.urdf, log_time=time.time_ns())
        return True

    def log(self, name: str, data: bytes, t_ns: int) -> None:
        ch = self.channels.get(name)
        if ch is not None:
            ch.log(data, log_time=t_ns)

    def stop(self) -> None:
        self.server.stop()


LIVE_HZ = 50.0
"""default live-view rate [Hz of wall time]: what a viewer needs, a twentieth of a 1 kHz loop"""


def check_live_port(port: int) -> None:
    """Refuse (OSError with what and where) a live-view port that cannot be bound on localhost."""
    import socket
    if not 0 <= port <= 65535:
        raise OSError(22, f"--live port must be 0-65535, got {port}")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise OSError(exc.errno, f"live view: cannot listen on 127.0.0.1:{port}: {exc.strerror}") from None


def _write_log(fd_r: int, path: str, n: int, metadata: dict, attachments: dict, topics: list[str],
               live_port: int | None = None, split: Split | None = None, run_id: str | None = None) -> None:
    layouts = {REC_CYCLE: Layout(n, CYCLE_TOPICS), REC_CYCLE_INTERNALS: Layout(n, CYCLE_TOPICS + INTERNALS_TOPICS)}
    urdf = _urdf_of(metadata, attachments)
    kin = None
    if urdf is not None:
        try:
            kin = Kinematics(urdf)
        except ValueError as exc:  # the log goes on without orientations and /tf, never stops for them
            import sys
            print(f"controller: recorder: {exc}; /ee/pose orientations and /tf are not logged", file=sys.stderr,
                  flush=True)
    if kin is None:
        topics = [t for t in topics if t not in (lf.TF.name, lf.ROBOT_DESCRIPTION.name)]
    rate = float(metadata.get("run.rate_hz", "0") or 0)
    tf_every = max(1, round(rate / lf.TF_HZ)) if rate > 0 else 1
    unknown = [math.nan] * 4
    epoch = start_epoch = time.time_ns()  # until the daemon's clock metadata says when the run started
    clock_said = False
    # one MCAP at ``path``, or its split parts (logformat.split)
    with SplitWriter(path, split, chunk_size=CHUNK_SIZE, role="controller", run_id=run_id) as w:
        w.start(profile="", library="lwa3-hil controller recorder")
        ch = {}
        for topic in topics:
            ch[topic] = lf.TOPICS[topic].register(w)
        w.add_metadata("config", metadata)
        now = time.time_ns()
        for name, data in attachments.items():
            w.add_attachment(create_time=now, log_time=start_epoch, name=name, media_type="application/xml", data=data)
        add = w.add_message
        seq = 0
        if lf.ROBOT_DESCRIPTION.name in ch:
            add(ch[lf.ROBOT_DESCRIPTION.name], log_time=start_epoch, publish_time=start_epoch, sequence=seq,
                data=lf.ROBOT_DESCRIPTION.encode(urdf))
            seq += 1
        c_pose, c_pose_n, c_task, c_tf = (ch.get(t.name) for t in (lf.EE_POSE, lf.EE_POSE_NOMINAL, lf.EE_TASK, lf.TF))
        live = None
        if live_port is not None:
            try:
                live = LiveView(live_port, {t: lf.TOPICS[t] for t in topics}, urdf)
            except Exception as exc:  # noqa: BLE001 - a viewer's server must not cost the run its log
                import sys
                print(f"controller: live view on port {live_port} could not start ({type(exc).__name__}: {exc}); "
                      "the log is written without it", file=sys.stderr, flush=True)
        live_now = False

        def put(cid: int, name: str, t: int, data: bytes) -> None:
            """One message into the file, and to the live view in a cycle it publishes."""
            add(cid, log_time=t, publish_time=t, sequence=seq, data=data)
            if live_now:
                live.log(name, data, t)
        buf = b""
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
                kind, ln, cycle, t_rel = _HDR.unpack_from(buf, pos)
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
                t_ns = epoch + t_rel
                if kind in layouts:
                    rec = np.frombuffer(payload, dtype=np.float64)
                    live_now = live is not None and live.due()
                    pose = pose_n = None
                    for topic, values in layouts[kind].messages(rec):
                        if topic is POSE:
                            pose = values
                            continue
                        if topic is POSE_NOMINAL:
                            pose_n = values
                            continue
                        if topic is lf.ARM_MEASURED:
                            q = values["q"]
                        elif topic is lf.ARM_NOMINAL:
                            q_n = values["q"]
                        cid = ch.get(topic.name)
                        if cid is not None:
                            put(cid, topic.name, t_ns, topic.encode(cycle, values))
                    tf_file = c_tf is not None and cycle % tf_every == 0
                    tf_live = live_now and c_tf is not None
                    if kin is not None and (pose is not None or tf_file or tf_live):
                        kin.update(q)
                    if tf_file or tf_live:
                        data = lf.encode_transforms(cycle, t_ns, kin.transforms())
                        if tf_file:
                            add(c_tf, log_time=t_ns, publish_time=t_ns, sequence=seq, data=data)
                        if tf_live:
                            live.log(lf.TF.name, data, t_ns)
                    if pose is not None:
                        if c_pose is not None:
                            put(c_pose, lf.EE_POSE.name, t_ns, lf.encode_pose(
                                cycle, t_ns, pose["position"], kin.ee_orientation() if kin is not None else unknown))
                        if c_task is not None:
                            put(c_task, lf.EE_TASK.name, t_ns, lf.EE_TASK.encode(
                                cycle, {"position_desired": pose["position_desired"], "velocity": pose["velocity"],
                                        "velocity_nominal": pose_n["velocity"]}))
                        if c_pose_n is not None:
                            if kin is not None:
                                kin.update(q_n)
                            put(c_pose_n, lf.EE_POSE_NOMINAL.name, t_ns, lf.encode_pose(
                                cycle, t_ns, pose_n["position"], kin.ee_orientation() if kin is not None else unknown))
                    live_now = False
                elif kind == REC_FRAME and lf.CAN_FRAMES.name in ch:
                    cob, flags, n, data = _FRAME.unpack(payload)
                    # timestamp_ns: since the start of the cycles (bring-up frames, held until the
                    # clock starts, have negative ones); log time: the run's epoch + that
                    msg = {"id": cob, "data": data[:n].hex(), "timestamp_ns": t_rel, "direction": "tx" if flags & 1 else "rx"}
                    add(ch[lf.CAN_FRAMES.name], log_time=t_ns, publish_time=t_ns, sequence=seq,
                        data=lf.CAN_FRAMES.encode(cycle, msg))
                elif kind == REC_META:
                    meta = json.loads(payload)
                    if meta["name"] == "clock":
                        epoch, meta["data"] = clock_metadata(meta["data"], start_epoch)
                        clock_said = True
                    w.add_metadata(meta["name"], meta["data"])
                elif kind == REC_EVENT and lf.LOOP_EVENTS.name in ch:
                    ev = json.loads(payload)
                    data = lf.encode_log(cycle, t_ns, ev["level"], ev["text"])
                    add(ch[lf.LOOP_EVENTS.name], log_time=t_ns, publish_time=t_ns, sequence=seq, data=data)
                    if live is not None:  # every event, not decimated
                        live.log(lf.LOOP_EVENTS.name, data, t_ns)
                seq += 1
            buf = buf[pos:]
        if live is not None:
            live.stop()
        if not clock_said:  # no daemon (a synthetic log): the record times count from the child's start
            w.add_metadata("clock", clock_metadata({}, start_epoch)[1])
        w.finish()


class RecorderError(OSError):
    def __str__(self) -> str:  # the message alone, not "[Errno 28] ..."
        return self.strerror or super().__str__()


def check_log_path(path: str | Path) -> None:
    """Refuse (RecorderError: what, where) a log path that cannot be written or a file
    system without room, before anything starts, and leave nothing behind: the probe the
    check writes is removed again if it was not there before (the daemon checks the path,
    then opens the bus, then creates the log, so that a run that cannot start leaves no file)."""
    p = Path(path)
    existed = p.exists()
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("wb") as fh:
            fh.write(b"\0" * PROBE_BYTES)  # a full disk fails here (ENOSPC), not mid-run
            fh.flush()
            os.fsync(fh.fileno())
        st = os.statvfs(p.parent)
        free = st.f_bavail * st.f_frsize
        if p.is_file() and free < MIN_FREE_BYTES:
            raise OSError(28, f"only {free / 2**20:.1f} MiB free on the log's file system "
                              f"(at least {MIN_FREE_BYTES / 2**20:.0f} MiB expected)")
    except OSError as exc:
        raise RecorderError(exc.errno, f"cannot write the log {p}: {exc.strerror}") from None
    finally:
        if not existed and p.is_file():
            p.unlink()


class Recorder:
    """Parent side. ``record(...)`` never blocks; ``close()`` waits for the file to finish."""

    def __init__(self, path: str | Path, n_joints: int, metadata: dict[str, str],
                 attachments: dict[str, bytes] | None = None, *, record_own: bool = True,
                 blocking: bool = False, frames: bool = False, background_cpu: int | None = None,
                 live_port: int | None = None, split: Split | None = None, run_id: str | None = None):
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
        if live_port is not None:
            try:
                check_live_port(live_port)
            except OSError as exc:
                self.path.unlink(missing_ok=True)
                raise RecorderError(exc.errno, exc.strerror) from None
        if split is not None and split.active:
            remove_probe(self.path)  # the parts carry the log
            old = run_files(self.path)
            if old:  # never mix two runs' parts under one name
                raise RecorderError(17, f"cannot write the split log {self.path}: {len(old)} parts of an earlier "
                                        f"run exist ({old[0]} ...); choose another --out or remove them")
        self._layouts = (Layout(n_joints, CYCLE_TOPICS), Layout(n_joints, CYCLE_TOPICS + INTERNALS_TOPICS))
        self._nominal = types.SimpleNamespace(q=None, dq=None, resyncs=0)  # the /arm/nominal source of record()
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
                                                      attachments or {}, topics, background_cpu, live_port, split,
                                                      run_id), daemon=False,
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
        nom = self._nominal  # /arm/nominal: the nominal state and the resync count (one reused holder)
        nom.q, nom.dq, nom.resyncs = internals.nominal.q, internals.nominal.dq, internals.resyncs
        src |= {lf.ARM_NOMINAL: nom, POSE: internals.pose, POSE_NOMINAL: internals.pose_nominal}
        return self._send(REC_CYCLE_INTERNALS, cycle, t_ns, self._layouts[1].pack(src))

    def frame(self, cycle: int, t_ns: int, cob_id: int, data: bytes, transmitted: bool) -> bool:
        """One raw CAN frame for /can/frames (only recorded when enabled)."""
        payload = _FRAME.pack(cob_id & 0xFFFF, int(transmitted), len(data), bytes(data[:64]))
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
        """Close the pipe and wait for the child to finish the MCAP; True if it did. Records
        dropped on a full pipe (real time) are counted in the file too: the ``recorder``
        metadata's ``records_dropped``, sent blocking (the run is over)."""
        if self._w >= 0:
            if self._batch is not None:
                self._flush()
            if self.dropped:
                os.set_blocking(self._w, True)
                self.metadata("recorder", {"records_dropped": str(self.dropped)})
            os.close(self._w)
            self._w = -1
        self._proc.join(timeout_s)
        return self._proc.exitcode == 0
