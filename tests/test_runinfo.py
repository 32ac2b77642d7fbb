"""The run's configuration as a log carries it (``logformat.runinfo``): one parser per key,
one default, a clear error for a malformed value or a missing one that is needed; and the
typed records' layout takes exactly the fields it declares."""
from __future__ import annotations

import re

import numpy as np
import pytest

from scenario import controller_view, flatten, load_scenario
from logformat import records as lr
from logformat.recorder import Recorder
from logformat.runinfo import RunInfo, RunInfoError


def test_a_scenarios_flattened_config_reads_back_typed():
    view = controller_view(load_scenario("lwa3-sinusoid"))
    cfg = flatten(view) | {"run.nric": "True"}
    info = RunInfo.from_metadata({"config": cfg, "clock": {"t0_monotonic_ns": "123"}})
    assert info.rate_hz == view.run.rate_hz and info.period_s == pytest.approx(1.0 / view.run.rate_hz)
    assert info.nric is True and info.robot_model == "lwa3" and info.t0_monotonic_ns == 123
    assert info.t0_epoch_ns is None  # written by the recorder child beside the daemon's t0
    assert info.stiffness == tuple(view.controller.impedance.stiffness)
    assert info.bus_bitrate == view.bus.bitrate and info.bus_fd is view.bus.fd


def test_what_a_log_does_not_say_has_one_default_and_is_refused_where_it_is_needed():
    info = RunInfo.from_metadata({})
    assert info.rate_hz is None and info.nric is None and info.tare_s == 0.5 and info.bus_fd is False
    assert info.t0_monotonic_ns == 0 and info.bus_bitrate == 1_000_000
    with pytest.raises(RunInfoError, match=r"config\.run\.rate_hz: missing"):
        info.period_s
    with pytest.raises(RunInfoError, match=r"config\.controller\.impedance\.stiffness: missing"):
        info.need("stiffness")


@pytest.mark.parametrize("key, value, expected", [
    ("run.rate_hz", "fast", "a finite number > 0"), ("run.rate_hz", "0", "a finite number > 0"),
    ("run.rate_hz", "inf", "a finite number > 0"), ("run.tare_s", "-1", "a finite number >= 0"),
    ("run.nric", "yes", "True or False"), ("bus.bitrate", "1e6.5", "a finite number > 0"),
    ("bus.bitrate", "1000.5", "a whole number"),
    ("controller.impedance.stiffness", "[300.0, 'x']", "a list of finite numbers"),
])
def test_a_malformed_value_names_its_key_and_what_was_expected(key, value, expected):
    with pytest.raises(RunInfoError, match=re.escape(f"log metadata config.{key}: expected {expected}, got {value!r}")):
        RunInfo.from_config({key: value})


def test_can_fd_needs_its_data_bit_rate_and_the_clock_an_integer():
    with pytest.raises(RunInfoError, match=r"config\.bus\.data_bitrate: missing \(expected with bus\.fd = True\)"):
        RunInfo.from_config({"bus.fd": "True"})
    with pytest.raises(RunInfoError, match=r"clock\.t0_monotonic_ns: expected an integer \[ns\], got 'soon'"):
        RunInfo.from_metadata({"clock": {"t0_monotonic_ns": "soon"}})
    assert RunInfo.from_metadata({"clock": {"t0_epoch_ns": "17"}}).t0_epoch_ns == 17


def test_the_recorder_refuses_a_malformed_config_before_it_starts(tmp_path):
    out = tmp_path / "bad.mcap"
    with pytest.raises(RunInfoError, match=r"config\.run\.rate_hz"):
        Recorder(out, 3, {"run.rate_hz": "fast"})
    assert not out.exists()


def test_a_layout_takes_exactly_the_records_it_declares():
    layout = lr.Layout(2, lr.CYCLE_PARTS)
    v, z3 = np.array([1.0, 2.0]), np.zeros(3)
    rec = lr.CycleRecord(lr.ArmMeasured(v, v, v), lr.ArmCommand(v, v, v), lr.EeWrench(z3, z3),
                         lr.LoopTiming(1, 2, 3, True, 4, 5))
    msgs = {t.name: m for t, m in layout.messages(np.frombuffer(layout.pack(rec), np.float64))}
    assert msgs["/arm/measured"] == {"q": [1.0, 2.0], "dq": [1.0, 2.0], "tau": [1.0, 2.0]}
    assert msgs["/loop/timing"]["stale_nodes"] == 4.0
    with pytest.raises(ValueError):  # a part missing: never packed short
        layout.pack(rec[:3])
