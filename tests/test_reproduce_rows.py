"""docs/RESULTS.md is generated from committed rows (docs/results/rows.json, hil reproduce):
the document regenerates from them byte for byte, a changed input file is said, and a rows
file that is not hil reproduce's is refused with its name and what is wrong."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hil import reproduce as rp

ROOT = Path(__file__).resolve().parents[1]
ROWS = ROOT / rp.RESULTS_ROWS


def test_results_md_is_its_committed_rows_byte_for_byte():
    data, prov = rp.read_rows(ROWS)
    assert rp.results_text(data, prov) == (ROOT / "docs" / "RESULTS.md").read_text(), \
        "docs/RESULTS.md is not what its rows give: `hil reproduce --report-only` (or rerun hil reproduce)"
    assert len(prov["commit"]) == 40 and "uncommitted" not in prov["commit"], prov["commit"]


def test_every_scenario_and_the_acceptance_come_from_the_rows():
    """The rows hold every scenario's table rows and its checks; the document's PASS/MISS
    lines are those checks (plus the CAN FD one, judged from the FD rows)."""
    data, prov = rp.read_rows(ROWS)
    assert {r[0] for r in data["main"]} == set(rp.SCENARIOS)
    text = rp.results_text(data, prov)
    judged = [line for line in text.splitlines() if line.startswith("- PASS ") or line.startswith("- **MISS** ")]
    assert len(judged) == sum(len(cs) for _, cs in data["checks"]) + bool(data["fd"]["axes"])
    assert set(prov["files"]) == {str(p.relative_to(ROOT)) for p in rp.provenance_files()}


def _as_collected(x):
    """The committed rows as collect() returns them: tuples, numpy's floats and booleans."""
    if isinstance(x, list):
        return tuple(_as_collected(v) for v in x)
    if isinstance(x, dict):
        return {k: _as_collected(v) for k, v in x.items()}
    if isinstance(x, bool):
        return np.bool_(x)
    if isinstance(x, float):
        return np.float64(x)
    return x


def test_rows_written_and_read_back_give_the_same_document(tmp_path):
    """What collect() returns (tuples, numpy scalars) is written as JSON and read back into
    the document the rows in memory give."""
    data, prov = rp.read_rows(ROWS)
    collected = {k: (_as_collected(v) if k in ("main", "checks", "baselines", "seed_rows") else v)
                 for k, v in data.items()}
    assert isinstance(collected["main"][0], tuple)
    path = tmp_path / "rows.json"
    new_prov = rp.write_rows(path, collected, prov["commit"], prov["date"])
    again, prov2 = rp.read_rows(path)
    assert prov2 == new_prov
    assert rp.results_text(again, prov2) == rp.results_text(data, prov2)
    with pytest.raises(TypeError, match="a row holds a set"):
        rp.write_rows(tmp_path / "bad.json", {**data, "main": {1, 2}}, prov["commit"], prov["date"])


def test_a_changed_input_file_is_said_stale(monkeypatch):
    data, prov = rp.read_rows(ROWS)
    name = next(iter(prov["files"]))
    prov = {**prov, "files": {**prov["files"], name: "0" * 64}}
    text = rp.results_text(data, prov)
    assert f"**Stale: {name} (SHA-256 now " in text and "rerun hil reproduce" in text


def _rows_text(**changes) -> str:
    doc = json.loads(ROWS.read_text())
    doc.update(changes)
    return json.dumps(doc)


@pytest.mark.parametrize("content,said", [
    ("{not json", "not the rows of hil reproduce"),
    ("[1, 2]", "a list, expected an object"),
    ('{"provenance": {}, "main": []}', "no format, seeds, checks"),
    (_rows_text(format=99), "rows of format 99, expected 1: rerun hil reproduce"),
    (_rows_text(provenance={"commit": "a" * 40}), "its provenance has no date, files"),
])
def test_a_rows_file_that_is_not_hil_reproduces_is_refused(tmp_path, content, said):
    path = tmp_path / "rows.json"
    path.write_text(content)
    with pytest.raises(rp.RowsError, match=str(path)) as exc:
        rp.read_rows(path)
    assert said in str(exc.value)


def test_report_only_without_rows_exits_2_and_writes_nothing(tmp_path):
    r = subprocess.run([sys.executable, "-m", "hil", "reproduce", "--report-only", "--out-dir", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2, r.stderr
    assert "no rows: run `hil reproduce`" in r.stderr and str(tmp_path / "results" / "rows.json") in r.stderr
    assert not (tmp_path / "RESULTS.md").exists()


def test_report_only_writes_the_document_from_the_rows(tmp_path):
    (tmp_path / "results").mkdir()
    (tmp_path / "results" / "rows.json").write_text(ROWS.read_text())
    r = subprocess.run([sys.executable, "-m", "hil", "reproduce", "--report-only", "--out-dir", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == (1 if json.loads(ROWS.read_text())["failed_runs"] else 0), r.stderr
    assert (tmp_path / "RESULTS.md").read_text() == (ROOT / "docs" / "RESULTS.md").read_text()
