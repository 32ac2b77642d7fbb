"""The CLI habits users of ros2 bag, mcap, can-utils and python-can expect (issue 18):
--version, help on every flag, results on stdout and diagnostics/progress on stderr, no
log file when a run cannot start, a non-MCAP file refused with exit 2 and one line,
--json as one stable shape with real booleans and numbers, plot legends that name the
compensation with the ideal beneath the measured curve. Real subprocesses and files."""
from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from test_hil_cli import ROOT, hil, synthetic_log


def _flags(parser: argparse.ArgumentParser):
    """(parser prog, option strings, help) of every optional argument, subcommands included."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                yield from _flags(sub)
        elif action.option_strings:
            yield parser.prog, action.option_strings, action.help


def test_version_prints_the_package_version_and_exits_0():
    import tomllib
    want = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    r = hil("--version")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"hil {want}"


def test_every_flag_of_hil_and_the_daemon_has_help_text():
    from controller.__main__ import build_parser as daemon_parser
    from hil.cli import build_parser
    missing = [(prog, opts) for p in (build_parser(), daemon_parser()) for prog, opts, h in _flags(p)
               if not h or h == argparse.SUPPRESS]
    assert missing == []
    r = hil("run", "--help")
    assert r.returncode == 0 and "--lockstep" in r.stdout and "deterministic" in r.stdout


def test_run_puts_results_on_stdout_and_progress_and_diagnostics_on_stderr(tmp_path):
    out = tmp_path / "run.mcap"
    r = hil("run", "planar-ideal", "--duration", "1.2", "--lockstep", "--out", str(out), "--bus", "virtual:streams")
    assert r.returncode == 0, r.stderr
    so, se = r.stdout.splitlines(), r.stderr.splitlines()
    assert so[0] == next(ln for ln in so if ln.startswith(f"hil: wrote {out}"))
    assert so[1].startswith("hil: 1200 cycles, ")  # the summary is the result
    # the bus-load warning, the daemon's bring-up lines and the progress are diagnostics
    assert not any("warning" in ln or ln.startswith("controller:") or "t = " in ln for ln in so)
    assert any("warning: bus load" in ln for ln in se)
    assert any("operation enabled" in ln for ln in se)
    prog = [ln for ln in se if "s simulated" in ln]
    assert prog and "t =    1.0 / 1.2 s simulated" in prog[0] and "ETA" in prog[0]
    assert "\r" not in r.stderr  # not a terminal: plain lines, no bar redrawn in place


def test_progress_is_a_bar_with_eta_on_a_terminal_and_plain_lines_otherwise(monkeypatch):
    from hil.run import _progress_printer
    for tty in (True, False):
        err, lines = io.StringIO(), []
        monkeypatch.setattr(sys, "stderr", err)
        progress = _progress_printer(lines.append, 0.001, 3.0, tty=tty)
        for k in range(3000):
            progress(k, 0)
        if tty:
            text = err.getvalue()
            assert lines == [] and text.count("\r") == 2 and text.endswith("\n")
            assert "[" + "#" * 10 + "-" * 20 + "]  33%" in text and "ETA" in text
        else:
            assert err.getvalue() == ""
            assert [ln.split(",")[0] for ln in lines] == ["hil: t =    1.0 / 3 s simulated",
                                                          "hil: t =    2.0 / 3 s simulated"]
            assert all("ETA" in ln for ln in lines)


def test_a_run_that_cannot_start_leaves_no_log_file(tmp_path):
    out = tmp_path / "never.mcap"
    r = hil("run", "planar-ideal", "--bus", "socketcan:vcan9", "--duration", "1", "--out", str(out), timeout=120)
    assert r.returncode == 2
    assert "vcan9" in r.stderr and "no log written" in r.stderr
    assert not out.exists() and r.stdout == ""
    # the daemon alone: the bus is opened before the log, so nothing is left either
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "controller", "--scenario", "planar-ideal", "--bus", "socketcan:vcan9",
                        "--out", str(out), "--lockstep"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot open bus socketcan:vcan9" in r.stderr
    assert not out.exists()


@pytest.mark.parametrize("content", [None, b"", b"root:x:0:0:root:/root:/bin/bash\n"])
def test_inspect_refuses_a_file_that_is_not_mcap_with_exit_2_and_one_line(tmp_path, content):
    path = Path("/etc/passwd") if content is None else tmp_path / "not.mcap"
    if content is not None:
        path.write_bytes(content)
    r = hil("inspect", str(path))
    assert r.returncode == 2 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{path} is not an MCAP file" in lines[0], r.stderr


def test_inspect_json_is_a_list_with_real_booleans_and_numbers(tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    synthetic_log(a, T=4.0, nric=True)
    synthetic_log(b, T=4.0, nric=False)
    one = hil("inspect", str(a), "--json", "--plot", str(tmp_path / "p.png"))
    assert one.returncode == 0, one.stderr
    res = json.loads(one.stdout)  # the plot's note went to stderr: stdout is JSON alone
    assert isinstance(res, list) and len(res) == 1 and "plot written" in one.stderr
    two = json.loads(hil("inspect", str(a), str(b), "--json").stdout)
    assert [type(x) for x in two] == [dict, dict]
    assert set(two[0]) == set(res[0])  # the same shape for one file and for two
    assert two[0]["impedance"]["nric"] is True and two[1]["impedance"]["nric"] is False
    assert res[0]["complete"] is True and isinstance(res[0]["cycles"], int)
    ax = res[0]["impedance"]["axes"]["x"]
    assert all(isinstance(ax[k], float) for k in ("k", "d", "m", "k_desired", "rms_error_vs_ideal_m"))
    text = hil("inspect", str(a), str(b)).stdout
    assert "impedance (with NRIC)" in text and "impedance (impedance control alone)" in text


def test_plot_legends_name_the_compensation_and_the_ideal_lies_beneath_dashed(tmp_path):
    from logformat.reader import read_log
    from hil.plot import IDEAL_Z, MEASURED_Z, plot_logs
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    synthetic_log(a, T=4.0, nric=True)
    synthetic_log(b, T=4.0, nric=False)
    _, axes = plot_logs([read_log(a), read_log(b)], tmp_path / "overlay.png")
    for *_, lines in axes:
        labels = [lab for lab, _, _ in lines]
        assert labels[0] == "measured, with NRIC" and labels[-1] == "measured, impedance control alone"
        assert not any("True" in lab or "False" in lab for lab in labels)
        ideal = [x for x in lines if x[0].startswith("ideal")]
        measured = [x for x in lines if x[0].startswith("measured")]
        assert len(ideal) == 1 and ideal[0][1] == "--"
        assert all(z == MEASURED_Z for _, _, z in measured) and ideal[0][2] == IDEAL_Z < MEASURED_Z
    # two runs of the same kind are told apart by their file names
    _, axes = plot_logs([read_log(a), read_log(a)], tmp_path / "same.png")
    assert [lab for lab, _, _ in axes[0][3] if lab.startswith("measured")] == ["measured, with NRIC (a)"] * 2
