"""``/sim/truth``: what really happened in the simulated arm, one message per cycle, in the
sim target's own MCAP file (``python -m sim_target --out TRUTH.mcap``); ``hil run`` merges
it into the run's log. JSON messages with a JSON Schema (DESIGN 3.7), log time = the
cycle's simulated time in integer ns. Chunks of 64 KiB, so a killed sim loses little. With a
``logformat.split.Split`` the file is rotated like the controller's log (``STEM_00000.mcap``,
...; the parts carry the role ``truth`` and the run's id). The topic's schema, field names
and the rule for non-finite values (null) are ``logformat.SIM_TRUTH``'s.

The encoding and the file are a child process's, through the log pipe the controller's
recorder uses too (``logformat.pipe``): per cycle the sim frames one fixed-size record
(cycle, time and the float64 values); the child encodes and writes. JSON and MCAP in the
sim's own thread would cost many times that per cycle, which in lock-step is the loop's
time (docs/BENCHMARKS.md, "Writing the log"). In lock-step (``blocking=True``) the pipe blocks when full, so nothing
is lost. In real time (``blocking=False``) the sim's loop never waits for the child: the
pipe is non-blocking, the records go in batches of whole records of at most ``PIPE_BUF``
bytes (so a write is all or nothing), and a batch that finds the pipe full (a child
starved of CPU for the seconds the pipe holds) is dropped and counted in
:attr:`TruthWriter.dropped`; ``close`` hands the count to the child, which writes it into
the file as the ``truth_writer`` metadata (``records_dropped``). ``close`` flushes and
waits for the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

import logformat as lf
from logformat import pipe
from logformat.split import Split, SplitWriter, remove_probe, run_files

REC_TRUTH = 1
"""the truth writer's one record kind: f_ext (3), tau_friction, q, dq (n each) as float64"""
CHUNK_SIZE = 64 * 1024


def _write(recs, path: str, n: int, metadata: dict | None, split: Split | None = None,
           run_id: str | None = None) -> None:
    """The child's work: the records of ``recs`` (``logformat.pipe.records``) into the MCAP."""
    f_ext, fric, q = slice(0, 3), slice(3, 3 + n), slice(3 + n, 3 + 2 * n)
    dq = slice(3 + 2 * n, 3 + 3 * n)
    # one MCAP at ``path``, or its split parts (logformat.split)
    with SplitWriter(path, split, chunk_size=CHUNK_SIZE, role="truth", run_id=run_id) as w:
        w.start(profile="", library="lwa3-hil sim_target")
        ch = lf.SIM_TRUTH.register(w)
        if metadata:
            w.add_metadata("sim_config", metadata)
        seq = 0
        for kind, cycle, t_ns, payload in recs:
            if kind == pipe.REC_META:  # the parent's count of the records it dropped
                w.add_metadata(*pipe.meta_of(payload))
                continue
            if kind != REC_TRUTH:
                raise ValueError(f"truth writer: record of unknown kind {kind} at cycle {cycle}")
            v = np.frombuffer(payload, np.float64).tolist()
            w.add_message(ch, log_time=t_ns, publish_time=t_ns, sequence=seq, data=lf.SIM_TRUTH.encode(
                cycle, {"f_ext": v[f_ext], "tau_friction": v[fric], "q": v[q], "dq": v[dq]}))
            seq += 1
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
        """records handed to the pipe (the dropped ones included: :attr:`dropped` counts those)"""
        self._n: int | None = None
        self._metadata = metadata
        self._blocking = blocking
        self._pipe: pipe.PipeWriter | None = None
        if n_joints is not None:
            self._start(n_joints)

    def _start(self, n: int) -> None:
        """The child, for records of ``n`` joints."""
        self._n = n
        self._size = 8 * (3 + 3 * n)
        args = (str(self.path), n, self._metadata, self._split, self._run_id)
        self._pipe = pipe.PipeWriter(lambda recs: _write(recs, *args), who="sim_target: truth writer",
                                     path=str(self.path), blocking=self._blocking, dropped_meta="truth_writer",
                                     batch_realtime=True)

    def write(self, cycle: int, t_ns: int, f_ext, tau_friction, q, dq) -> None:
        """One cycle's truth: f_ext (3 values), tau_friction, q, dq (one per joint)."""
        if self._pipe is None:
            self._start(len(q))
        payload = b"".join(np.asarray(v, dtype=np.float64).tobytes() for v in (f_ext, tau_friction, q, dq))
        if len(payload) != self._size:
            raise ValueError(f"/sim/truth record of cycle {cycle}: expected f_ext of 3 values and tau_friction, "
                             f"q, dq of {self._n} each, got {np.size(f_ext)}, {np.size(tau_friction)}, "
                             f"{np.size(q)}, {np.size(dq)}")
        self.count += 1
        self._pipe.send(REC_TRUTH, cycle, int(t_ns), payload)

    @property
    def dropped(self) -> int:
        """records dropped because the pipe was full (real time only: the child fell behind)"""
        return self._pipe.dropped if self._pipe is not None else 0

    @property
    def failed(self) -> bool:
        """the child stopped writing or did not finish (it said why on stderr): the rest of the truth is lost"""
        return self._pipe is not None and self._pipe.failed

    @property
    def child_pid(self) -> int | None:
        """the writer child's pid (None before the first record and after close)"""
        return self._pipe.child_pid if self._pipe is not None else None

    @property
    def paths(self) -> list[Path]:
        """the files written (one, or the split parts in order)"""
        return run_files(self.path)

    def close(self, timeout_s: float = 30.0) -> bool:
        """Flush, let the child finish the file and wait for it (an empty run: a log without
        messages); True if it finished."""
        if self._pipe is None:
            self._start(0)
        return self._pipe.close(timeout_s)
