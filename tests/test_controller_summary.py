"""python -m controller --summary PATH: the run's result as one JSON object, the same
figures as the stdout lines (which hil jitter used to parse)."""
from __future__ import annotations

import json

from controller.__main__ import SUMMARY_KEYS
from test_daemon_processes import needs_netns, orchestrate


@needs_netns
def test_summary_file_holds_the_runs_result(tmp_path):
    out, summary = tmp_path / "run.mcap", tmp_path / "summary.json"
    res = orchestrate("planar-ideal", out, 1.0, "lockstep", "none", "--summary", str(summary))
    assert res["rc"] == 0, res["stderr"]
    s = json.loads(summary.read_text())
    assert tuple(s) == SUMMARY_KEYS
    assert s["exit_code"] == 0 and s["reason"] == "duration 1 s reached" and s["cycles"] == 1000
    assert s["missed"] == 0 and s["dropped_records"] == 0
    line = next(ln for ln in res["stdout"].splitlines() if ln.startswith("controller: timing "))
    assert s["timing"] == json.loads(line[len("controller: timing "):])
    assert s["bus_load"]["cycles"] == 1000 and s["bus_load"]["frames"] > 0
