"""Log rotation: one run as a series of complete MCAP files (``--split-size``, ``--split-duration``).

:class:`SplitWriter` has the ``mcap.writer.Writer`` methods the log writers use
(``start``, ``register_schema``, ``register_channel``, ``add_metadata``,
``add_attachment``, ``add_message``, ``finish``). Without a limit it writes exactly one file
at the given path, as a plain ``Writer``. With a limit (``Split``) it writes
``STEM_00000.mcap``, ``STEM_00001.mcap``, ... (lexical order = the run's order) and starts
the next file before a message that would carry the current one past ``max_bytes`` (at a
chunk's end: a file is at most about one chunk larger) or whose log time is ``max_ns`` or
more after the file's first message. Every file is a complete MCAP on its own: the
schemas and channels (same ids), every metadata record and attachment added so far (the
run's configuration, the URDF, the clock), a ``split`` metadata record (the run's id, the
file's index, its role, so that ``hil inspect`` reads a set of files as one run), and its
own summary; the file before is finished first. A SIGKILL loses at most the chunk being
built in memory: the output is unbuffered, so every finished chunk is on disk.

Memory is bounded by the split: the ``mcap`` writer keeps one chunk index per chunk of the
file being written (the summary needs it) and nothing else that grows.
"""
from __future__ import annotations

import os
import uuid
from dataclasses import dataclass
from pathlib import Path

from mcap.writer import CompressionType, Writer

SPLIT_META = "split"
"""the metadata record naming a file's run, index and role"""


@dataclass(frozen=True)
class Split:
    max_bytes: int | None = None
    """start a new file once this many bytes are written (None: no size limit)"""
    max_ns: int | None = None
    """start a new file for a message this much log time after the file's first (None: no limit)"""

    def __post_init__(self) -> None:
        for name, v in (("max_bytes", self.max_bytes), ("max_ns", self.max_ns)):
            if v is not None and not v > 0:
                raise ValueError(f"split {name} must be > 0, got {v}")

    @property
    def active(self) -> bool:
        return self.max_bytes is not None or self.max_ns is not None

    @classmethod
    def from_cli(cls, size_mb: float | None, duration_s: float | None) -> "Split | None":
        """From ``--split-size MB`` and ``--split-duration S``; None when neither is given.
        Raises ValueError naming the flag for a value that is not > 0 and finite."""
        for flag, v in (("--split-size", size_mb), ("--split-duration", duration_s)):
            if v is not None and not (0 < v < float("inf")):
                raise ValueError(f"{flag} must be a finite number > 0, got {v}")
        if size_mb is None and duration_s is None:
            return None
        return cls(None if size_mb is None else max(1, round(size_mb * 1e6)),
                   None if duration_s is None else max(1, round(duration_s * 1e9)))


def part_path(path: str | Path, index: int) -> Path:
    """The ``index``-th file of a split log written at ``path``: ``STEM_00000.mcap``, ..."""
    p = Path(path)
    return p.with_name(f"{p.stem}_{index:05d}{p.suffix or '.mcap'}")


def run_files(path: str | Path) -> list[Path]:
    """The files a run written at ``path`` consists of: ``path`` itself if it exists, else its
    split parts in order."""
    p = Path(path)
    if p.is_file():
        return [p]
    return sorted(p.parent.glob(f"{p.stem}_[0-9][0-9][0-9][0-9][0-9]{p.suffix or '.mcap'}"))


class _CountingFile:
    """An unbuffered file that counts the bytes written (every finished chunk is on disk)."""

    def __init__(self, path: Path):
        self._raw = open(path, "wb", buffering=0)  # noqa: SIM115 - closed in close()
        self.written = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:  # a raw write may be partial
            n = self._raw.write(view)
            view = view[n:]
            self.written += n
        return len(data)

    def tell(self) -> int:
        return self.written

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self._raw.close()


class SplitWriter:
    def __init__(self, path: str | Path, split: Split | None = None, *, chunk_size: int,
                 compression: CompressionType = CompressionType.ZSTD, role: str = "log", run_id: str | None = None):
        self.path = Path(path)
        self.split = split if split is not None and split.active else None
        self.chunk_size, self.compression, self.role = chunk_size, compression, role
        self.run_id = run_id or uuid.uuid4().hex
        self.paths: list[Path] = []
        """the files written so far, in order"""
        self._schemas: list[tuple[str, str, bytes]] = []
        self._channels: list[tuple[str, str, int, dict]] = []
        self._metadata: list[tuple[str, dict]] = []
        self._attachments: list[tuple[int, int, str, str, bytes]] = []
        self._start_args: tuple[str, str] = ("", "")
        self._w: Writer | None = None
        self._fh: _CountingFile | None = None
        self._t_first: int | None = None

    # ------------------------------------------------------------------ files
    def _open(self) -> None:
        index = len(self.paths)
        path = part_path(self.path, index) if self.split else self.path
        self._fh = _CountingFile(path)
        self.paths.append(path)
        self._w = w = Writer(self._fh, chunk_size=self.chunk_size, compression=self.compression)
        w.start(profile=self._start_args[0], library=self._start_args[1])
        for name, enc, data in self._schemas:  # ids 1, 2, ... as in the first file
            w.register_schema(name, enc, data)
        for topic, enc, sid, meta in self._channels:
            w.register_channel(topic, enc, sid, meta)
        if self.split:
            w.add_metadata(SPLIT_META, {"run_id": self.run_id, "index": str(index), "role": self.role})
        for name, data in self._metadata:
            w.add_metadata(name, data)
        for att in self._attachments:
            w.add_attachment(*att)
        self._t_first = None

    def _close_file(self) -> None:
        if self._w is not None:
            self._w.finish()
            self._fh.close()
            self._w = self._fh = None

    def rotate(self) -> None:
        """Finish the current file and start the next."""
        self._close_file()
        self._open()

    # ------------------------------------------------------------------ the Writer's API
    def start(self, profile: str = "", library: str = "lwa3-hil") -> None:
        self._start_args = (profile, library)
        self._open()

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        self._schemas.append((name, encoding, data))
        return self._w.register_schema(name, encoding, data)

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict | None = None) -> int:
        self._channels.append((topic, message_encoding, schema_id, dict(metadata or {})))
        return self._w.register_channel(topic, message_encoding, schema_id, dict(metadata or {}))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """Into this file and every later one."""
        self._metadata.append((name, dict(data)))
        self._w.add_metadata(name, data)

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        """Into this file and every later one."""
        self._attachments.append((create_time, log_time, name, media_type, data))
        self._w.add_attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type,
                               data=data)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        sp = self.split
        if sp is not None:
            if self._t_first is None:
                self._t_first = log_time
            elif ((sp.max_bytes is not None and self._fh.written >= sp.max_bytes)
                  or (sp.max_ns is not None and log_time - self._t_first >= sp.max_ns)):
                self.rotate()
                self._t_first = log_time
        self._w.add_message(channel_id, log_time=log_time, data=data, publish_time=publish_time, sequence=sequence)

    def finish(self) -> None:
        self._close_file()

    def __enter__(self) -> "SplitWriter":
        return self

    def __exit__(self, *exc) -> None:
        """Close the file; after an error it ends at its last complete chunk (not finished)."""
        if self._fh is not None:
            self._fh.close()
            self._w = self._fh = None


def remove_probe(path: str | Path) -> None:
    """A split log's parts carry the data: drop the probe file written at the plain path."""
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
