"""Reading and merging MCAP logs (the mcap package), tolerant of a killed run's file; messages
decoded by ``logformat`` (non-finite values are null, read as None)."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

import logformat as lf


@dataclass
class Log:
    path: Path
    messages: dict[str, list[tuple[int, dict]]] = field(default_factory=dict)
    """topic -> [(log time ns, decoded JSON message)]"""
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: list[str] = field(default_factory=list)
    complete: bool = True
    """False when the file had no summary (a killed run): read as far as it goes"""
    note: str = ""


MAGIC = b"\x89MCAP0\r\n"
"""the 8 bytes every MCAP file starts with (MCAP spec, "Magic")"""


def check_mcap(path: str | Path, what: str = "log") -> Path:
    """``path`` as a Path if it is a readable file that starts with the MCAP magic; else a
    ValueError of one line (what, where, what was expected)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{what}: no such log file: {path}")
    with path.open("rb") as fh:
        head = fh.read(len(MAGIC))
    if head != MAGIC:
        found = "an empty file" if not head else f"starts with {head!r}"
        raise ValueError(f"{what}: {path} is not an MCAP file ({found}; an MCAP file starts with {MAGIC!r})")
    return path


def read_log(path: str | Path) -> Log:
    path = check_mcap(path, "read")
    log = Log(path)
    with path.open("rb") as fh:
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError("no summary")
            for _, ch, m in reader.iter_messages():
                log.messages.setdefault(ch.topic, []).append((m.log_time, lf.decode(m.data)))
            log.metadata = {r.name: dict(r.metadata) for r in reader.iter_metadata()}
            log.attachments = [a.name for a in reader.iter_attachments()]
            return log
        except Exception:  # noqa: BLE001 - fall back to the stream reader below
            pass
    log.complete = False
    channels: dict[int, str] = {}
    with path.open("rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec.topic
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    log.messages.setdefault(channels[rec.channel_id], []).append(
                        (rec.log_time, lf.decode(rec.data)))
                elif isinstance(rec, Metadata):
                    log.metadata[rec.name] = dict(rec.metadata)
                elif isinstance(rec, Attachment):
                    log.attachments.append(rec.name)
        except Exception as exc:  # noqa: BLE001 - the end of a truncated file
            log.note = f"file ends early ({type(exc).__name__}); read up to the last complete record"
    if not log.note:
        log.note = "file has no summary section (the run was killed); read as far as it goes"
    return log


def epoch_start_ns(path: str | Path) -> int | None:
    """The run's wall-clock start [ns since the epoch] from a log's ``clock`` metadata
    (``t0_epoch_ns``); None for files written before log times were wall-clock."""
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Metadata) and rec.name == "clock" and "t0_epoch_ns" in rec.metadata:
                    return int(rec.metadata["t0_epoch_ns"])
        except Exception:  # noqa: BLE001 - a truncated file: what was read
            pass
    return None


def merge(out: str | Path, *inputs: str | Path, extra_metadata: dict[str, dict[str, str]] | None = None,
          time_offset_ns: dict | None = None) -> int:
    """Write one MCAP with every schema, channel, message, metadata record and attachment
    of the inputs (messages in log-time order), plus ``extra_metadata``. Returns the
    message count. ``time_offset_ns[input]`` is added to that input's log and publish
    times (the sim's truth, in simulated time since the start, onto the run's wall clock)."""
    offsets = {str(k): int(v) for k, v in (time_offset_ns or {}).items() if v is not None}
    items = []
    with open(out, "wb") as fo:
        w = Writer(fo, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="lwa3-hil hil run")
        for src in inputs:
            dt = offsets.get(str(src), 0)
            with open(src, "rb") as fh:
                sch: dict[int, int] = {}
                chs: dict[int, int] = {}
                for rec in StreamReader(fh, skip_magic=False).records:
                    # schemas and channels repeat in the summary section: register each once
                    if isinstance(rec, Schema):
                        if rec.id not in sch:
                            sch[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
                    elif isinstance(rec, Channel):
                        if rec.id in chs:
                            continue
                        chs[rec.id] = w.register_channel(rec.topic, rec.message_encoding, sch.get(rec.schema_id, 0),
                                                         dict(rec.metadata))
                    elif isinstance(rec, Message) and rec.channel_id in chs:
                        items.append((rec.log_time + dt, chs[rec.channel_id], rec, dt))
                    elif isinstance(rec, Metadata):
                        w.add_metadata(rec.name, dict(rec.metadata))
                    elif isinstance(rec, Attachment):
                        w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        for name, md in (extra_metadata or {}).items():
            w.add_metadata(name, md)
        items.sort(key=lambda x: x[0])
        for t, ch, rec, dt in items:
            w.add_message(ch, log_time=t, publish_time=rec.publish_time + dt, data=rec.data, sequence=rec.sequence)
        w.finish()
    return len(items)
