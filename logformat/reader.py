"""Reading and merging MCAP logs (the mcap package), tolerant of a killed run's file; messages
decoded by ``logformat`` (non-finite values are null, read as None). The split parts of one
run (``logformat.split``: the same run id) are read as one run (:func:`read_logs`)."""
from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from pathlib import Path

from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

import logformat as lf
from logformat.runinfo import CLOCK_META, RunInfo
from logformat.split import SPLIT_META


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
    files: list[Path] = field(default_factory=list)
    """the files read (several: the split parts of one run, in order)"""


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
    log = Log(path, files=[path])
    with path.open("rb") as fh:
        try:
            reader = make_reader(fh)
            summary = reader.get_summary()
            if summary is None:
                raise ValueError("no summary")
            # in file order (the writer's order; no merge across chunks by log time, which
            # cost most of the read), each topic then checked, and sorted only if out of order
            decode, by_topic = lf.decode, log.messages
            for _, ch, m in reader.iter_messages(log_time_order=False):
                msgs = by_topic.get(ch.topic)
                if msgs is None:
                    msgs = by_topic[ch.topic] = []
                msgs.append((m.log_time, decode(m.data)))
            for topic, msgs in by_topic.items():
                times = [t for t, _ in msgs]
                if times != sorted(times):  # linear on sorted input
                    msgs.sort(key=lambda x: x[0])  # stable: equal times keep the file's order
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
    clock = None
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Metadata) and rec.name == CLOCK_META and "t0_epoch_ns" in rec.metadata:
                    clock = dict(rec.metadata)
                    break
        except Exception:  # noqa: BLE001 - a truncated file: what was read
            pass
    return None if clock is None else RunInfo.from_metadata({CLOCK_META: clock}).t0_epoch_ns


def read_logs(paths) -> list[Log]:
    """The logs of ``paths``, the split parts of one run (same run id in their ``split``
    metadata) read as one :class:`Log` (messages per topic in the parts' order, metadata
    and attachments of all, complete only if every part is), at the place of its first part."""
    out: list[Log] = []
    runs: dict[str, list[Log]] = {}
    for p in paths:
        log = read_log(p)
        run_id = log.metadata.get(SPLIT_META, {}).get("run_id")
        if run_id is None:
            out.append(log)
            continue
        if run_id not in runs:
            runs[run_id] = []
            out.append(runs[run_id])  # placeholder, replaced below
        runs[run_id].append(log)
    return [_join(x) if isinstance(x, list) else x for x in out]


def _join(parts: list[Log]) -> Log:
    parts = sorted(parts, key=lambda g: (g.metadata[SPLIT_META].get("role", ""), int(g.metadata[SPLIT_META]["index"])))
    if len(parts) == 1:
        return parts[0]
    log = Log(parts[0].path, files=[g.path for g in parts])
    for g in parts:
        for topic, msgs in g.messages.items():
            log.messages.setdefault(topic, []).extend(msgs)
        log.metadata.update(g.metadata)  # the last part's end-of-run records (bus load, watchdogs) win
        log.attachments += [a for a in g.attachments if a not in log.attachments]
    log.metadata[SPLIT_META] = {"run_id": parts[0].metadata[SPLIT_META]["run_id"], "files": str(len(parts))}
    log.complete = all(g.complete for g in parts)
    log.note = "; ".join(f"{g.path.name}: {g.note}" for g in parts if g.note)
    return log


def _records(src, w: Writer, sch: dict, chs: dict, dt: int = 0):
    """The messages of one input, in file order, as (log time + ``dt``, output channel,
    record); schemas, channels, metadata and attachments go to ``w`` on the way."""
    with open(src, "rb") as fh:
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
                yield rec.log_time + dt, chs[rec.channel_id], rec
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, Attachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)


def merge(out: str | Path, *inputs: str | Path, extra_metadata: dict[str, dict[str, str]] | None = None,
          time_offset_ns: dict | None = None) -> int:
    """Write one MCAP with every schema, channel, message, metadata record and attachment
    of the inputs, plus ``extra_metadata``. Messages are interleaved by log time as they
    stream in, each input in its own order (memory does not grow with the run: nothing is
    held but one record per input); where an input is not in log-time order itself (the
    controller's bring-up frames, logged after the clock starts with their earlier times)
    the merged file is not either: MCAP readers sort by log time where they need to. ``time_offset_ns[input]`` is added to that input's
    log and publish times (the sim's truth, in simulated time since the start, onto the
    run's wall clock). Returns the message count."""
    offsets = {str(k): int(v) for k, v in (time_offset_ns or {}).items() if v is not None}
    n = 0
    with open(out, "wb") as fo:
        w = Writer(fo, chunk_size=256 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="lwa3-hil hil run")
        streams = [_records(src, w, {}, {}, offsets.get(str(src), 0)) for src in inputs]
        for t, ch, rec in heapq.merge(*streams, key=lambda x: x[0]):
            w.add_message(ch, log_time=t, publish_time=rec.publish_time + (t - rec.log_time), data=rec.data,
                          sequence=rec.sequence)
            n += 1
        for name, md in (extra_metadata or {}).items():
            w.add_metadata(name, md)
        w.finish()
    return n
