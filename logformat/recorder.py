"""The controller's log: the MCAP recorder, in a child process fed through the log pipe.

Per cycle the control loop hands over one :class:`~logformat.records.CycleRecord` (and the
controller's :class:`~logformat.records.InternalsRecord` when it gives them), packed into
one fixed-layout record of float64 (``logformat.records.Layout``) and written down the
pipe of ``logformat.pipe`` (real time: non-blocking, a full pipe drops and counts the
record, the loop never waits for the disk; lock-step: blocking, in batches). The child
decodes the records and writes the DESIGN 3.7 topics as JSON messages with JSON Schemas
(names, fields and the NaN rule from ``logformat``), in chunks of 256 KiB (about 0.3-1 s of
data at the shipped rates), so a SIGKILL of the whole process group loses at most about a
second; a SIGKILL of the daemon alone loses nothing in real time (in lock-step, what is
still in the parent's batch of ``logformat.pipe.BATCH_BYTES``, 20-40 cycles): the child sees end-of-file
and finishes the file. Whatever stops the child, it says why in one line on stderr and
exits; the file ends at its last complete chunk and the parent's writes fail from then on
(``Recorder.failed``) without ever raising into the control loop.
"""
from __future__ import annotations

import json
import math
import os
import struct
import time
from pathlib import Path

import numpy as np

import logformat as lf
from logformat import pipe
from logformat.records import (CYCLE_PARTS, INTERNALS_PARTS, POSE, POSE_NOMINAL, CycleRecord, InternalsRecord,
                               Layout, parts_of)
from logformat.runinfo import RunInfo
from logformat.split import Split, SplitWriter, remove_probe, run_files

REC_CYCLE, REC_EVENT, REC_FRAME, REC_CYCLE_INTERNALS = 1, 2, 3, 6
"""the recorder's record kinds (``logformat.pipe`` has 4 and 5: metadata and pieces)"""
_FRAME = struct.Struct("<HBB64s")  # COB-ID, flags (bit 0: sent by us), length, data (CAN FD: up to 64 bytes)
CHUNK_SIZE = 256 * 1024
PROBE_BYTES = 64 * 1024
"""written and synced at start: an unwritable file or a full disk is refused before the run"""
MIN_FREE_BYTES = 16 * 2**20
OWN_TOPICS = {lf.ARM_COMMAND.name, lf.ARM_NOMINAL.name, lf.EE_POSE.name, lf.EE_POSE_NOMINAL.name, lf.EE_TASK.name}
"""the controller's own messages (left out with ``record_own=False``)"""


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


def _urdf_of(attachments: dict[str, bytes]) -> str | None:
    """The URDF the log is of: its ``.urdf`` attachment (None: the log has no /tf)."""
    for name, data in attachments.items():
        if name.endswith(".urdf"):
            return data.decode()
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


def _write_log(recs, path: str, n: int, metadata: dict, attachments: dict, topics: list[str],
               rate_hz: float | None, live_port: int | None = None, split: Split | None = None,
               run_id: str | None = None) -> None:
    """The child's work: the records of ``recs`` (``logformat.pipe.records``) into the MCAP."""
    layouts = {REC_CYCLE: Layout(n, CYCLE_PARTS), REC_CYCLE_INTERNALS: Layout(n, INTERNALS_PARTS)}
    urdf = _urdf_of(attachments)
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
    tf_every = max(1, round(rate_hz / lf.TF_HZ)) if rate_hz else 1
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
        for kind, cycle, t_rel, payload in recs:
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
            elif kind == pipe.REC_META:
                name, data = pipe.meta_of(payload)
                if name == "clock":
                    epoch, data = clock_metadata(data, start_epoch)
                    clock_said = True
                w.add_metadata(name, data)
            elif kind == REC_EVENT and lf.LOOP_EVENTS.name in ch:
                ev = json.loads(payload)
                data = lf.encode_log(cycle, t_ns, ev["level"], ev["text"])
                add(ch[lf.LOOP_EVENTS.name], log_time=t_ns, publish_time=t_ns, sequence=seq, data=data)
                if live is not None:  # every event, not decimated
                    live.log(lf.LOOP_EVENTS.name, data, t_ns)
            seq += 1
        if live is not None:
            live.stop()
        if not clock_said:  # no daemon (a synthetic log): the record times count from the child's start
            w.add_metadata("clock", clock_metadata({}, start_epoch)[1])
        w.finish()


class RecorderError(OSError):
    def __str__(self) -> str:  # the message alone, not "[Errno 28] ..."
        return self.strerror or super().__str__()


def _probe(p: Path) -> None:
    """Write and sync ``PROBE_BYTES`` at ``p`` (a full disk fails here, ENOSPC, not mid-run)
    and check the room left; a RecorderError naming the path."""
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        with p.open("wb") as fh:
            fh.write(b"\0" * PROBE_BYTES)
            fh.flush()
            os.fsync(fh.fileno())
        st = os.statvfs(p.parent)
        free = st.f_bavail * st.f_frsize
        if p.is_file() and free < MIN_FREE_BYTES:
            raise OSError(28, f"only {free / 2**20:.1f} MiB free on the log's file system "
                              f"(at least {MIN_FREE_BYTES / 2**20:.0f} MiB expected)")
    except OSError as exc:
        raise RecorderError(exc.errno, f"cannot write the log {p}: {exc.strerror}") from None


def check_log_path(path: str | Path) -> None:
    """Refuse (RecorderError: what, where) a log path that cannot be written or a file
    system without room, before anything starts, and leave nothing behind: the probe the
    check writes is removed again if it was not there before (the daemon checks the path,
    then opens the bus, then creates the log, so that a run that cannot start leaves no file)."""
    p = Path(path)
    existed = p.exists()
    try:
        _probe(p)
    finally:
        if not existed and p.is_file():
            p.unlink()


class Recorder:
    """Parent side. ``record(...)`` never blocks in real time; ``close()`` waits for the file
    to finish. ``sent``, ``dropped``, ``failed`` and ``failed_at`` are the pipe's
    (``logformat.pipe.PipeWriter``)."""

    def __init__(self, path: str | Path, n_joints: int, metadata: dict[str, str],
                 attachments: dict[str, bytes] | None = None, *, record_own: bool = True,
                 blocking: bool = False, frames: bool = False, background_cpu: int | None = None,
                 live_port: int | None = None, split: Split | None = None, run_id: str | None = None):
        """``metadata``: the run's configuration (the ``config`` record, read with
        ``logformat.runinfo``); ``attachments``: name -> bytes, the URDF among them (its
        ``.urdf`` attachment gives ``/tf``, the orientations and ``/robot_description``);
        ``split``: rotate the log (``logformat.split``: ``STEM_00000.mcap``, ...);
        ``run_id``: the id the parts carry (shared with the sim's truth parts)."""
        self.path = Path(path)
        info = RunInfo.from_config(metadata)  # a malformed configuration is refused here, not in the child
        _probe(self.path)  # refuse an unwritable path or a full disk before anything starts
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
        self._layouts = (Layout(n_joints, CYCLE_PARTS), Layout(n_joints, INTERNALS_PARTS))
        topics = [t.name for t in lf.CONTROLLER_TOPICS if (record_own or t.name not in OWN_TOPICS)
                  and (frames or t is not lf.CAN_FRAMES)]
        args = (str(self.path), n_joints, metadata, attachments or {}, topics, info.rate_hz, live_port, split, run_id)
        self._pipe = pipe.PipeWriter(lambda recs: _write_log(recs, *args), who="controller: recorder",
                                     path=str(self.path), blocking=blocking, dropped_meta="recorder",
                                     background_cpu=background_cpu)
        self._send = self._pipe.send

    @property
    def child_pid(self) -> int | None:
        return self._pipe.child_pid

    @property
    def sent(self) -> int:
        return self._pipe.sent

    @property
    def dropped(self) -> int:
        return self._pipe.dropped

    @property
    def failed(self) -> bool:
        """the recorder child stopped writing (disk full, ...): control goes on, the log is cut"""
        return self._pipe.failed

    @property
    def failed_at(self) -> int:
        """records sent when the failure was seen"""
        return self._pipe.failed_at

    def record(self, cycle: int, t_ns: int, rec: CycleRecord, internals: InternalsRecord | None = None) -> bool:
        """One cycle: what every cycle logs, and the controller's internals (None: the
        ``/arm/nominal`` and ``/ee/pose*`` messages of this cycle are left out). False if
        the record had to be dropped."""
        if internals is None:
            return self._send(REC_CYCLE, cycle, t_ns, self._layouts[0].pack(rec))
        return self._send(REC_CYCLE_INTERNALS, cycle, t_ns, self._layouts[1].pack(parts_of(rec, internals)))

    def frame(self, cycle: int, t_ns: int, cob_id: int, data: bytes, transmitted: bool) -> bool:
        """One raw CAN frame for /can/frames (only recorded when enabled)."""
        payload = _FRAME.pack(cob_id & 0xFFFF, int(transmitted), len(data), bytes(data[:64]))
        return self._send(REC_FRAME, cycle, t_ns, payload)

    def event(self, cycle: int, t_ns: int, level: str, text: str) -> bool:
        """One /loop/events message, whole whatever its length (written at once)."""
        return self._send(REC_EVENT, cycle, t_ns, json.dumps({"level": level, "text": text}).encode(), at_once=True)

    def metadata(self, name: str, data: dict[str, str]) -> bool:
        """One MCAP metadata record (e.g. the measured bus load at the end of the run)."""
        return self._pipe.metadata(name, data)

    def close(self, timeout_s: float = 30.0) -> bool:
        """Close the pipe and wait for the child to finish the MCAP; True if it did. Records
        dropped on a full pipe (real time) are counted in the file too: the ``recorder``
        metadata's ``records_dropped``."""
        return self._pipe.close(timeout_s)
