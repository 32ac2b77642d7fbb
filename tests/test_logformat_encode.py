"""The log's JSON messages: ``Topic.encode`` (orjson) writes the same JSON values as the
standard ``json`` with the NaN rule, bit for bit after decoding, and the recorder's
records read back with every value, null for the non-finite ones."""
from __future__ import annotations

import json
import math
import struct

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

import logformat as lf
from controller.api import Command, EePose, Internals, JointState, LoopTiming, Wrench
from controller.log_records import cycle_record, internals_record
from logformat.recorder import Recorder
from logformat.reader import read_log


def _reference(topic: lf.Topic, cycle: int, values: dict) -> bytes:
    """How messages were written before orjson: ``json.dumps`` of the converted values."""
    msg = {"cycle": int(cycle)}
    for f in topic.fields:
        v = values[f.name]
        msg[f.name] = {"vector": lf.finite_or_null, "integer": int, "boolean": bool, "string": str}[f.kind](v)
    return json.dumps(msg, separators=(",", ":")).encode()


def _exact(data: bytes):
    """The decoded message with every float as its bits and every value's type kept (so
    that -0.0 differs from 0.0, 1 from 1.0 and true from 1)."""
    def walk(x):
        if isinstance(x, float):
            return ("f", struct.pack("<d", x))
        if isinstance(x, list):
            return [walk(y) for y in x]
        if isinstance(x, dict):
            return {k: walk(v) for k, v in x.items()}
        return (type(x).__name__, x)
    return walk(json.loads(data))


SPECIAL = [0.0, -0.0, 1.0, -1.5, 0.1 + 0.2, 1e-5, 1e16, 1e22, 5e-324, 2.2250738585072014e-308,
           1.7976931348623157e308, 123456789.123456789, math.nan, math.inf, -math.inf]


def test_special_floats_decode_to_the_same_bits_and_non_finite_ones_are_null():
    with np.errstate(over="ignore"):  # float32: the largest become inf, the smallest 0
        f32 = np.array(SPECIAL, dtype=np.float32)
    values = {"f_ext": SPECIAL[:3], "tau_friction": np.array(SPECIAL), "q": tuple(SPECIAL[3:]), "dq": f32}
    new = lf.SIM_TRUTH.encode(7, values)
    assert _exact(new) == _exact(_reference(lf.SIM_TRUTH, 7, values))
    msg = json.loads(new)
    assert msg["tau_friction"][-3:] == [None, None, None]
    assert msg["cycle"] == 7 and type(msg["cycle"]) is int


def test_integers_booleans_and_strings_keep_their_json_types():
    timing = {"wake_late_ns": np.float64(1234.0), "compute_ns": 56_000, "rx_ns": np.int64(7),
              "deadline_missed": np.float64(1.0), "stale_nodes": 0.0, "late_frames": np.int32(2)}
    new = lf.LOOP_TIMING.encode(np.int64(3), timing)
    assert _exact(new) == _exact(_reference(lf.LOOP_TIMING, 3, timing))
    assert json.loads(new)["deadline_missed"] is True
    ints = {"q": np.arange(3), "dq": [1, 2, 3], "tau": np.zeros(3, dtype=np.int8)}  # integers as floats
    assert _exact(lf.ARM_MEASURED.encode(0, ints)) == _exact(_reference(lf.ARM_MEASURED, 0, ints))
    text = "joint 3: \u00e9\u4e2d \U0001F600 \"quoted\"\n\ttab \x01"
    ev = json.loads(lf.encode_log(9, 1_765_870_000_123_456_789, "fault", text))
    assert ev == {"timestamp": {"sec": 1_765_870_000, "nsec": 123_456_789}, "level": 4, "message": text,
                  "name": "controller", "file": "", "line": 0, "cycle": 9}
    assert lf.event_of(ev) == ("fault", text) and lf.event_of({"level": "info", "text": "old"}) == ("info", "old")


def test_what_orjson_refuses_is_written_by_json_as_before():
    big = {"wake_late_ns": 2**70, "compute_ns": 1, "rx_ns": 1, "deadline_missed": False, "stale_nodes": 0,
           "late_frames": 0}
    assert lf.LOOP_TIMING.encode(1, big) == _reference(lf.LOOP_TIMING, 1, big)
    assert json.loads(lf.encode_log(1, 0, "info", "a lone \udc80 surrogate"))["message"] == "a lone \udc80 surrogate"
    # the fallback keeps the NaN rule for the vectors of the same message
    mixed = lf.Topic("/test/mixed", "test.Mixed", (lf.Field("v", "vector", "x", 3), lf.Field("i", "integer", "y")))
    values = {"v": np.array([math.nan, -0.0, math.inf]), "i": -(2**70)}
    assert mixed.encode(2, values) == _reference(mixed, 2, values) == b'{"cycle":2,"v":[null,-0.0,null],"i":%d}' % -(2**70)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=3, max_size=3),
       st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=1, max_size=8),
       st.integers(min_value=0, max_value=2**63 - 1))
def test_any_float_decodes_to_the_same_bits_as_with_json(f3, vec, cycle):
    values = {"f_ext": np.array(f3), "tau_friction": np.array(vec, dtype=np.float32), "q": vec, "dq": f3}
    assert _exact(lf.SIM_TRUTH.encode(cycle, values)) == _exact(_reference(lf.SIM_TRUTH, cycle, values))


def test_a_recorded_cycle_reads_back_every_value_with_null_for_non_finite(tmp_path):
    rng = np.random.default_rng(3)
    n = 7
    q = rng.standard_normal(n)
    q[2] = np.nan
    q[5] = -np.inf
    dq = rng.standard_normal(n) * 1e-9

    class State:
        pass

    state = State()
    state.q, state.dq, state.tau = q, dq, np.full(n, -0.0)
    cmd = Command(rng.standard_normal(n), rng.standard_normal(n), rng.standard_normal(n))
    wrench = Wrench(np.array([np.inf, 1.0, 2.0]), rng.standard_normal(3))
    internals = Internals(JointState(rng.standard_normal(n), rng.standard_normal(n)),
                          EePose(rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal(3)),
                          EePose(rng.standard_normal(3), rng.standard_normal(3), rng.standard_normal(3)),
                          np.zeros(n), 0)
    timing = LoopTiming(123, 45_678, 900_001, True, 2, 1)
    out = tmp_path / "r.mcap"
    rec = Recorder(out, n, {"name": "t"}, blocking=True)
    for c in range(3):
        assert rec.record(c, c * 1_000_000, cycle_record(state, wrench, cmd, timing),
                          internals_record(internals if c != 1 else None))
    assert rec.close()
    log = read_log(out)
    meas = [m for _, m in log.messages["/arm/measured"]]
    assert [m["cycle"] for m in meas] == [0, 1, 2]
    want_q = [None if not math.isfinite(x) else x for x in q.tolist()]
    assert all(m["q"] == want_q and m["dq"] == dq.tolist() for m in meas)
    assert all(struct.pack("<d", x) == struct.pack("<d", -0.0) for x in meas[0]["tau"])
    assert [m["cycle"] for _, m in log.messages["/arm/nominal"]] == [0, 2]
    assert log.messages["/ee/wrench"][0][1]["force"] == [None, 1.0, 2.0]
    assert log.messages["/ee/task"][0][1]["position_desired"] == internals.pose.position_desired.tolist()
    assert lf.pose_position(log.messages["/ee/pose"][0][1]) == internals.pose.position.tolist()
    t = log.messages["/loop/timing"][0][1]
    assert t == {"cycle": 0, "wake_late_ns": 123, "compute_ns": 45_678, "rx_ns": 900_001, "deadline_missed": True,
                 "stale_nodes": 2, "late_frames": 1}
    assert all(type(t[k]) is int for k in ("wake_late_ns", "compute_ns", "rx_ns", "stale_nodes", "late_frames"))
