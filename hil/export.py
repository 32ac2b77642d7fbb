"""``hil export LOG.mcap --format candump|asc|blf|trc [--out PATH]``: a run's raw CAN frames
(``/can/frames``, recorded with ``hil run --record-frames`` or ``bus.record_frames``) as
a CAN log file that can-utils (``canplayer``, ``log2asc``), Vector tools, SavvyCAN,
PCAN-View and python-can read, written by python-can's own writers.

Frames are written in the log's order (the order they were sent and received); each
frame's time is the system-wide monotonic clock of the run: the log's start
(``clock.t0_monotonic_ns`` metadata) plus the frame's ``timestamp_ns`` (lock-step: cycle x
period; real time: time since the first deadline; bring-up frames before cycle 0 their
real, earlier times). ``direction`` becomes python-can's ``is_rx`` (tx = sent by the
controller), which ASC, BLF and TRC keep; candump's ``-L`` format keeps it as the
trailing T/R that python-can writes and reads. Decode the exported frames with
``drivers/dbc/<robot>.dbc``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterator

import can
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader

import logformat as lf
from drivers.bus import to_message
from drivers.protocol.frame import Frame
from logformat.runinfo import RunInfo

WRITERS = {"candump": (can.CanutilsLogWriter, ".log"), "asc": (can.ASCWriter, ".asc"),
           "blf": (can.BLFWriter, ".blf"), "trc": (can.TRCWriter, ".trc")}
"""--format -> (python-can writer, the suffix of the default output file)"""
READERS = {"candump": can.CanutilsLogReader, "asc": can.ASCReader, "blf": can.BLFReader, "trc": can.TRCReader}
"""the python-can reader of each format (for reading an export back)"""


class ExportError(ValueError):
    """The log cannot be exported (no such file, not an MCAP, no /can/frames)."""


def read_frames(path: str | Path, what: str = "export") -> tuple[list[can.Message], dict[str, dict[str, str]], bool]:
    """The /can/frames of a log as python-can messages, in the log's order; the log's
    metadata; and whether the file was complete (a killed run's file is read as far as it
    goes). ``what`` starts the errors (the command reading: export, replay)."""
    path = Path(path)
    if not path.is_file():
        raise ExportError(f"{what}: no such log file: {path}")
    metadata: dict[str, dict[str, str]] = {}
    raw: list[dict] = []
    complete = True
    frames_channel: int | None = None
    with path.open("rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise ExportError(f"{what}: {path} is not an MCAP file (expected the MCAP magic at its start)")
        fh.seek(0)
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Channel) and rec.topic == lf.CAN_FRAMES.name:
                    frames_channel = rec.id
                elif isinstance(rec, Message) and rec.channel_id == frames_channel:
                    raw.append(lf.decode(rec.data))
                elif isinstance(rec, Metadata):
                    metadata[rec.name] = dict(rec.metadata)
        except Exception:  # noqa: BLE001 - the end of a killed run's file
            complete = False
    if frames_channel is None:
        raise ExportError(f"{what}: {path} has no {lf.CAN_FRAMES.name} topic: its run had bus.record_frames off "
                          f"(the default); record the frames with 'hil run --record-frames' (or bus.record_frames: "
                          f"true in the scenario)")
    info = RunInfo.from_metadata(metadata)  # the CAN FD profile (bus.fd): every frame FD, with BRS
    return [_message(m, info.t0_monotonic_ns, path, i, info.bus_fd, what) for i, m in enumerate(raw)], metadata, complete


def _message(m: dict, t0_ns: int, path: Path, i: int, fd: bool = False, what: str = "export") -> can.Message:
    try:
        data = bytes.fromhex(m["data"])
        return to_message(Frame(int(m["id"]), data), fd, timestamp=(t0_ns + int(m["timestamp_ns"])) * 1e-9,
                          is_rx=m["direction"] != "tx")
    except (KeyError, ValueError, TypeError) as exc:
        raise ExportError(f"{what}: {path}: /can/frames message {i} is malformed ({type(exc).__name__}: {exc}); "
                          f"expected id, data (hex), timestamp_ns and direction") from None


def _channel(fmt: str, metadata: dict[str, dict[str, str]]):
    """candump names an interface: the run's socketcan interface, else can0; the other
    formats number channels from 1."""
    if fmt != "candump":
        return 1
    iface, _, chan = RunInfo.from_metadata(metadata).bus_spec.partition(":")
    return chan if iface == "socketcan" and chan else "can0"


def export(log: str | Path, fmt: str, out: str | Path | None = None) -> tuple[Path, int, bool]:
    """Write ``log``'s frames as ``fmt``; returns (the file written, the frame count,
    whether the log was complete)."""
    if fmt not in WRITERS:
        raise ExportError(f"export: unknown --format {fmt!r}: expected one of {', '.join(WRITERS)}")
    frames, metadata, complete = read_frames(log)
    writer_cls, suffix = WRITERS[fmt]
    out_path = Path(out) if out else Path(log).with_suffix(suffix)
    if out_path.resolve() == Path(log).resolve():
        raise ExportError(f"export: --out {out_path} is the log itself")
    out_path.parent.mkdir(parents=True, exist_ok=True)
    channel = _channel(fmt, metadata)
    with writer_cls(str(out_path), channel=channel) as w:
        for msg in frames:
            msg.channel = channel
            w.on_message_received(msg)
    return out_path, len(frames), complete


def read_back(path: str | Path, fmt: str) -> Iterator[can.Message]:
    """The frames of an exported file, through python-can's reader of that format."""
    with READERS[fmt](str(path)) as r:
        yield from r
