"""``/sim/truth``: what really happened in the simulated arm, one message per cycle, in the
sim target's own MCAP file (``python -m sim_target --out TRUTH.mcap``); ``hil run`` merges
it into the run's log. JSON messages with a JSON Schema (DESIGN 3.7), log time = the
cycle's simulated time in integer ns. Chunks of 64 KiB, so a killed sim loses little. With a
``logformat.split.Split`` the file is rotated like the controller's log (its parts carry
the role ``truth`` and the run's id).
The topic's schema, field names and the rule for non-finite values (null) are
``logformat.SIM_TRUTH``'s.
"""
from __future__ import annotations

from pathlib import Path

import logformat as lf
from logformat.split import Split, SplitWriter


class TruthWriter:
    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None, *, split: Split | None = None,
                 run_id: str | None = None):
        self.path = Path(path)
        self._w = SplitWriter(self.path, split, chunk_size=64 * 1024, role="truth", run_id=run_id)
        self._closed = False
        self._w.start(profile="", library="lwa3-hil sim_target")
        self._ch = lf.SIM_TRUTH.register(self._w)
        if metadata:
            self._w.add_metadata("sim_config", metadata)
        self.count = 0

    def write(self, cycle: int, t_ns: int, f_ext, tau_friction, q, dq) -> None:
        data = lf.SIM_TRUTH.encode(cycle, {"f_ext": f_ext, "tau_friction": tau_friction, "q": q, "dq": dq})
        self._w.add_message(self._ch, log_time=int(t_ns), publish_time=int(t_ns), sequence=self.count, data=data)
        self.count += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.finish()

    @property
    def paths(self) -> list[Path]:
        """the files written (one, or the split parts in order)"""
        return list(self._w.paths)
