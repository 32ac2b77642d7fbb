"""``/sim/truth``: what really happened in the simulated arm, one message per cycle, in the
sim target's own MCAP file (``python -m sim_target --out TRUTH.mcap``); ``hil run`` merges
it into the run's log. JSON messages with a JSON Schema (DESIGN 3.7), log time = the
cycle's simulated time in integer ns. Chunks of 64 KiB, so a killed sim loses little.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from mcap.writer import CompressionType, Writer

TRUTH_SCHEMA = {
    "title": "lwa3_hil.SimTruth",
    "type": "object",
    "properties": {
        "cycle": {"type": "integer", "description": "global cycle index (SYNC count since bring-up)"},
        "f_ext": {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3,
                  "description": "external force applied on the end effector over the cycle, world frame [N]"},
        "tau_friction": {"type": "array", "items": {"type": "number"},
                         "description": "true joint friction torque per joint, joint side [N m]"},
        "q": {"type": "array", "items": {"type": "number"}, "description": "true joint positions at the SYNC [rad]"},
        "dq": {"type": "array", "items": {"type": "number"}, "description": "true joint velocities at the SYNC [rad/s]"},
    },
    "required": ["cycle", "f_ext", "tau_friction", "q", "dq"],
}


def _finite(a) -> list[float]:
    return [float(x) if np.isfinite(x) else 0.0 for x in np.asarray(a, dtype=float)]


class TruthWriter:
    def __init__(self, path: str | Path, metadata: dict[str, str] | None = None):
        self.path = Path(path)
        self._fh = self.path.open("wb")
        self._w = Writer(self._fh, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="lwa3-hil sim_target")
        sid = self._w.register_schema("lwa3_hil.SimTruth", "jsonschema", json.dumps(TRUTH_SCHEMA).encode())
        self._ch = self._w.register_channel("/sim/truth", "json", sid)
        if metadata:
            self._w.add_metadata("sim_config", metadata)
        self.count = 0

    def write(self, cycle: int, t_ns: int, f_ext, tau_friction, q, dq) -> None:
        msg = {"cycle": int(cycle), "f_ext": _finite(f_ext), "tau_friction": _finite(tau_friction),
               "q": _finite(q), "dq": _finite(dq)}
        self._w.add_message(self._ch, log_time=int(t_ns), publish_time=int(t_ns), sequence=self.count,
                            data=json.dumps(msg, separators=(",", ":")).encode())
        self.count += 1

    def close(self) -> None:
        if self._fh.closed:
            return
        self._w.finish()
        self._fh.close()
