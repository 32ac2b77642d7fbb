"""``/sim/truth``: what really happened in the simulated arm, one message per cycle, in the
sim target's own MCAP file (``python -m sim_target --out TRUTH.mcap``); ``hil run`` merges
it into the run's log. JSON messages with a JSON Schema (DESIGN 3.7), log time = the
cycle's simulated time in integer ns. Chunks of 64 KiB, so a killed sim loses little. With a
``logformat.split.Split`` the file is rotated like the controller's log (``STEM_00000.mcap``,
...; the parts carry the role ``truth`` and the run's id). The topic's schema, field names and the rule for non-finite values (null) are
``logformat.SIM_TRUTH``'s.

The encoding and the file are a child process's: per cycle the sim packs one fixed-size
record (cycle, time and the float64 values, ~1 us) into a batch that goes down a pipe
every ``BATCH_BYTES``; the child encodes and writes. JSON and MCAP in the sim's own thread
cost ~20 us a cycle, which in lock-step is the loop's time (docs/BENCHMARKS.md). In lock-step
(``blocking=True``) the pipe blocks when full, so nothing is lost. In real time
(``blocking=False``) the sim's loop never waits for the child: the pipe is non-blocking,
each batch at most ``PIPE_BUF`` bytes of whole records (so a write is all or nothing), and
a batch that finds the pipe full (a child starved of CPU for the ~10 s the pipe holds) is
dropped and counted in :attr:`TruthWriter.dropped`; ``close`` hands the count to the child,
which writes it into the file as the ``truth_writer`` metadata (``records_dropped``).
``close`` flushes and waits for the file.
"""
from __future__ import annotations

import os
import signal
import struct
import sys
import time
from pathlib import Path

import numpy as np

import logformat as lf
from logformat.split import Split, SplitWriter, remove_probe, run_files

_HDR = struct.Struct("<qq")  # cycle, log time [ns]
_TRAILER_CYCLE = -1
"""a record with this cycle is the parent's last word: its time field is the records dropped"""
BATCH_BYTES = 16 * 1024


def record_size(n: int) -> int:
    """Bytes of one record of ``n`` joints: cycle and time, f_ext (3), tau_friction, q, dq (n each)."""
    return _HDR.size + 8 * (3 + 3 * n)
CHUNK_SIZE = 64 * 1024


def _child(fd_r: int, path: str, n: int, metadata: dict | None, split: Split | None = None,
           run_id: str | None = None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C stops the sim; the file still finishes
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    # keep nothing of the parent's but our pipe and stdio: a write end of another pipe held
    # here (the controller recorder's, in one process) would keep its reader from ever
    # seeing end-of-file
    os.closerange(3, fd_r)
    os.closerange(fd_r + 1, 1 << 16)
    try:
        # the parent may be SCHED_FIFO by now in real time; the writer never needs to be
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        _write(fd_r, path, n, metadata, split, run_id)
    except Exception as exc:  # noqa: BLE001 - say why in one line; the parent sees the pipe break
        why = exc.strerror if isinstance(exc, OSError) and exc.strerror else f"{type(exc).__name__}: {exc}"
        print(f"sim_target: truth writer: writing {path} failed: {why}", file=sys.stderr, flush=True)
        os._exit(3)
    os._exit(0)


def _write(fd_r: int, path: str, n: int, metadata: dict | None, split: Split | None = None,
           run_id: str | None = None) -> None:
    size = record_size(n)
    f_ext, fric, q = slice(0, 3), slice(3, 3 + n), slice(3 + n, 3 + 2 * n)
    dq = slice(3 + 2 * n, 3 + 3 * n)
    # one MCAP at ``path``, or its split parts (logformat.split)
    with SplitWriter(path, split, chunk_size=CHUNK_SIZE, role="truth", run_id=run_id) as w:
        w.start(profile="", library="lwa3-hil sim_target")
        ch = lf.SIM_TRUTH.register(w)
        if metadata:
            w.add_metadata("sim_config", metadata)
        buf = b""
        seq = 0
        while True:
            data = os.read(fd_r, 1 << 16)
            if not data:
                break
            buf += data
            whole = len(buf) - len(buf) % size
            for pos in range(0, whole, size):
                cycle, t_ns = _HDR.unpack_from(buf, pos)
                if cycle == _TRAILER_CYCLE:  # the parent's count of the records it dropped
                    w.add_metadata("truth_writer", {"records_dropped": str(t_ns)})
                    continue
                v = np.frombuffer(buf, np.float64, 3 + 3 * n, pos + _HDR.size).tolist()
                w.add_message(ch, log_time=t_ns, publish_time=t_ns, sequence=seq, data=lf.SIM_TRUTH.encode(
                    cycle, {"f_ext": v[f_ext], "tau_friction": v[fric], "q": v[q], "dq": v[dq]}))
                seq += 1
            buf = buf[whole:]
        w.finish()


class TruthWriter:
    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, *, split: Split | None = None,
                 run_id: str | None = None, n_joints: int | None = None, blocking: bool = True):
        """``split``: rotate the file (``logformat.split``); ``run_id``: the id its parts carry.
        ``blocking``: wait for the child when the pipe is full (lock-step: nothing lost);
        False (real time): drop the batch and count it in :attr:`dropped`.
        ``n_joints``: start the child now (a fork of a large process costs milliseconds: in
        real time it must come before the real-time set-up and the first SYNC, not on a
        cycle); without it, at the first record."""
        self.path = Path(path)
        self._split = split if split is not None and split.active else None
        if self._split is not None:
            old = run_files(self.path)
            if old:  # never mix two runs' parts under one name
                raise FileExistsError(17, f"cannot write the split truth log {self.path}: {len(old)} parts of an "
                                          f"earlier run exist ({old[0]} ...); choose another --out or remove them")
        self.path.open("wb").close()  # an unwritable path fails here, in the caller
        self._run_id = run_id
        if self._split is not None:
            remove_probe(self.path)  # the parts carry the truth
        self.count = 0
        self._n: int | None = None
        self._metadata = metadata
        self._batch = bytearray()
        self._w = -1
        self._pid: int | None = None
        self.blocking = blocking
        self.dropped = 0
        """records dropped because the pipe was full (real time only: the child fell behind)"""
        self._batch_bytes = BATCH_BYTES
        """when a batch goes down the pipe (real time: the whole records that fit in PIPE_BUF)"""
        self.failed = False
        """the child stopped writing (it said why on stderr): the rest of the truth is lost"""
        if n_joints is not None:
            self._start(n_joints)

    def _start(self, n: int) -> None:
        """The child, for records of ``n`` joints."""
        import fcntl
        import select
        self._n = n
        self._size = record_size(n)
        r, w = os.pipe()
        try:
            fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, 1 << 20)  # ~10 s of records before it is full
        except OSError:
            pass
        if not self.blocking:
            fcntl.fcntl(w, fcntl.F_SETFL, fcntl.fcntl(w, fcntl.F_GETFL) | os.O_NONBLOCK)
            self._batch_bytes = max(self._size, select.PIPE_BUF // self._size * self._size)  # one atomic write
        pid = os.fork()
        if pid == 0:  # the child: never returns
            try:
                _child(r, str(self.path), n, self._metadata, self._split, self._run_id)
            finally:
                os._exit(3)
        os.close(r)
        self._pid, self._w = pid, w

    def write(self, cycle: int, t_ns: int, f_ext, tau_friction, q, dq) -> None:
        if self._pid is None and self._n is None:
            self._start(len(q))
        b = self._batch
        start = len(b)
        b += _HDR.pack(cycle, int(t_ns))
        for v in (f_ext, tau_friction, q, dq):
            b += np.asarray(v, dtype=np.float64).tobytes()
        if len(b) - start != self._size:
            del b[start:]
            raise ValueError(f"/sim/truth record of cycle {cycle}: expected f_ext of 3 values and tau_friction, "
                             f"q, dq of {self._n} each, got {np.size(f_ext)}, {np.size(tau_friction)}, "
                             f"{np.size(q)}, {np.size(dq)}")
        self.count += 1
        if len(b) >= self._batch_bytes:
            self._flush()

    def _flush(self) -> None:
        if not self._batch or self._w < 0 or self.failed:
            self._batch.clear()
            return
        if not self.blocking:  # at most PIPE_BUF: all of it goes in, or none (pipe full)
            try:
                os.write(self._w, self._batch)
            except BlockingIOError:
                self.dropped += len(self._batch) // self._size
            except BrokenPipeError:
                self.failed = True
            self._batch.clear()
            return
        try:
            self._write_all(self._batch)
        finally:
            self._batch.clear()

    def _write_all(self, data) -> None:
        """Write all of ``data`` into the blocking pipe (a broken pipe: ``failed``)."""
        view = memoryview(data)
        try:
            while view:
                view = view[os.write(self._w, view):]
        except BrokenPipeError:
            self.failed = True
        finally:
            view.release()

    @property
    def child_pid(self) -> int | None:
        """the writer child's pid (None before the first record and after close)"""
        return self._pid

    @property
    def paths(self) -> list[Path]:
        """the files written (one, or the split parts in order)"""
        return run_files(self.path)

    def close(self, timeout_s: float = 30.0) -> bool:
        """Flush, let the child finish the file and wait for it (an empty run: a log without
        messages); True if it finished."""
        if self._n is None:
            self._start(0)
        if self._w >= 0:
            self._flush()
            if self.dropped and not self.failed:  # the count, as the last record (blocking: the run is over)
                os.set_blocking(self._w, True)
                self._write_all(_HDR.pack(_TRAILER_CYCLE, self.dropped) + bytes(self._size - _HDR.size))
            os.close(self._w)
            self._w = -1
        deadline = time.monotonic() + timeout_s
        while self._pid is not None:
            pid, status = os.waitpid(self._pid, os.WNOHANG)
            if pid:
                self._pid = None
                self.failed = self.failed or os.waitstatus_to_exitcode(status) != 0
                break
            if time.monotonic() > deadline:  # a child that cannot finish: stopped, the file cut
                os.kill(self._pid, signal.SIGKILL)
                os.waitpid(self._pid, 0)
                self._pid = None
                self.failed = True
                break
            time.sleep(0.005)
        return not self.failed
