"""The run log (DESIGN 3.7): its format here, every MCAP topic's name, its JSON Schema, its
field names, and the one rule for values JSON cannot hold; and in the package's modules
everything else of the log:

- ``records``: the typed records the writers take, one per topic, whose fields are the
  topic's (checked at import), and the fixed layout a cycle crosses the pipe in;
- ``pipe``: the one hand-off of both writers, a pipe to a forked child that writes the
  file (real time: non-blocking, a full pipe drops and counts; lock-step: blocking, in
  batches);
- ``recorder``: the controller's log (``Recorder``); ``truth``: the sim's ``/sim/truth``
  (``TruthWriter``);
- ``split``: rotation, a run as complete MCAP files; ``reader``: reading (a killed run's
  file too, a split run as one) and merging;
- ``runinfo``: the run's configuration as the log's metadata carries it, parsed in one
  place (``RunInfo``).

A top-level package that imports nothing else of the project (the standard library,
``numpy``, ``orjson``, ``mcap``; ``pinocchio`` and ``foxglove`` in the recorder child),
because both ``controller`` and ``sim_target`` write logs and neither may import the other
or ``hil``. The controller turns its own types into the records in one place
(``controller.log_records``).

Non-finite numbers (NaN, +-inf: a lost sensor value, a diverged law) are written as JSON
``null``; JSON has no NaN, and a substitute number such as 0.0 would be indistinguishable
from a real zero. Every number schema says so (``"type": ["number", "null"]``).

Where a Foxglove well-known schema fits, the topic uses it, so that Foxglove's 3D, Plot and
Log panels work on the file as it is (:class:`FoxgloveTopic`): ``/ee/pose`` and
``/ee/pose_nominal`` are ``foxglove.PoseInFrame``, ``/tf`` is ``foxglove.FrameTransforms``
(every link of the URDF in its parent link's frame, the URDF's tree as
robot_state_publisher publishes it, from the measured q, decimated to ``TF_HZ``), ``/loop/events`` is
``foxglove.Log``; the URDF itself goes on ``/robot_description`` (``std_msgs/String``,
``{"data": URDF}``, once, where Foxglove's URDF layer reads it from a topic) besides the
attachment. They are JSON messages with Foxglove's own JSON Schemas
(``foxglove_schemas.json``, taken unchanged from ``@foxglove/schemas`` 2.1.0, MIT, the
foxglove-sdk repository's ``schemas/jsonschema``) plus one property of ours, ``cycle``, so
that every message of the log carries the global cycle index; number properties admit null
(the NaN rule). JSON rather than the SDK's protobuf: orjson measured cheaper per message in
the recorder child (``benchmarks/bench_foxglove_encode.py``, docs/BENCHMARKS.md), and
protobuf has no place for the extra ``cycle``. The desired position and the velocities
that ``/ee/pose`` used to carry are on ``/ee/task`` (our schema).

Files written before (``lwa3_hil.EePose`` on ``/ee/pose`` with ``position``,
``position_desired`` and ``velocity``; ``lwa3_hil.Event`` with ``level``/``text`` strings)
still read: :func:`pose_position`, :func:`task_values` and :func:`event_of` take either.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import orjson

JSON_SCHEMA, JSON = "jsonschema", "json"
"""schema encoding and message encoding of every channel"""

JOINTS = -1
"""size of a per-joint vector (the robot's number of joints)"""


@dataclass(frozen=True)
class Field:
    name: str
    kind: str
    """``vector`` (numbers), ``integer``, ``boolean`` or ``string``"""
    description: str
    size: int | None = None
    """vector length: 3 (task space, wrench), ``JOINTS``, or None (any)"""

    def schema(self) -> dict:
        if self.kind == "vector":
            d = {"type": "array", "items": {"type": ["number", "null"]},
                 "description": f"{self.description}; null where not finite"}
            if self.size is not None and self.size > 0:
                d["minItems"] = d["maxItems"] = self.size
            return d
        return {"type": self.kind, "description": self.description}


@dataclass(frozen=True, eq=False)  # compared and hashed by identity: one object per topic
class Topic:
    name: str
    title: str
    """the JSON Schema's title (the MCAP schema name)"""
    fields: tuple[Field, ...]
    cycle_description: str = "global cycle index"

    def schema(self) -> dict:
        props = {"cycle": {"type": "integer", "description": self.cycle_description}}
        props |= {f.name: f.schema() for f in self.fields}
        return {"title": self.title, "type": "object", "properties": props, "required": list(props)}

    def register(self, writer) -> int:
        """Register this topic's schema and channel with an ``mcap.writer.Writer``; the channel id."""
        sid = writer.register_schema(self.title, JSON_SCHEMA, json.dumps(self.schema()).encode())
        return writer.register_channel(self.name, JSON, sid)

    def __post_init__(self) -> None:
        # (name, conversion) per field, looked up once: encode() runs 7-8 times a cycle
        object.__setattr__(self, "_convert", tuple((f.name, _CONVERT[f.kind]) for f in self.fields))

    def encode(self, cycle: int, values: dict) -> bytes:
        """One message as JSON bytes; ``values`` maps every field name to its value (a
        vector: a sequence or array of numbers, written as float64; non-finite ones null).

        Serialized by orjson: the same JSON values as ``json.dumps`` (floats printed as the
        shortest repr that round-trips, so they decode to the same bits; NaN and +-inf as
        null, the rule above), several times faster (docs/BENCHMARKS.md). What orjson refuses (an integer beyond 64 bits,
        a string with a lone surrogate) is written by ``json`` instead, as before."""
        msg = {"cycle": int(cycle)}
        for name, convert in self._convert:
            msg[name] = convert(values[name])
        try:
            return orjson.dumps(msg)
        except orjson.JSONEncodeError:
            for f in self.fields:
                if f.kind == "vector":
                    msg[f.name] = finite_or_null(msg[f.name])
            return json.dumps(msg, separators=(",", ":")).encode()


def finite_or_null(values) -> list[float | None]:
    """The NaN rule: floats, non-finite ones as None (JSON null)."""
    return [x if math.isfinite(x) else None for x in map(float, values)]


def _floats(values) -> list[float]:
    """A vector as Python floats (non-finite ones kept: orjson writes them as null);
    ``tolist`` first, so that an array is converted in one call, not value by value."""
    tolist = getattr(values, "tolist", None)
    return list(map(float, values if tolist is None else tolist()))


_CONVERT = {"vector": _floats, "integer": int, "boolean": bool, "string": str}


def decode(data: bytes) -> dict:
    """One message back from its JSON bytes (null stays None). orjson: faster than
    ``json.loads`` on these messages (reading a log is mostly this); files written before
    the NaN rule may hold the literals NaN/Infinity, which only ``json`` reads."""
    try:
        return orjson.loads(data)
    except orjson.JSONDecodeError:
        return json.loads(data)


def _v(name: str, desc: str, size: int | None = JOINTS) -> Field:
    return Field(name, "vector", desc, size)


ARM_MEASURED = Topic("/arm/measured", "lwa3_hil.ArmMeasured", (
    _v("q", "joint positions (decoded TPDO) [rad]"), _v("dq", "joint velocities [rad/s]"),
    _v("tau", "current-derived joint torques [N m]")))
ARM_COMMAND = Topic("/arm/command", "lwa3_hil.ArmCommand", (
    _v("tau", "torque sent, after the safety chain [N m]"), _v("tau_c", "impedance torque [N m]"),
    _v("tau_a", "NRIC auxiliary torque (24) [N m]")))
ARM_NOMINAL = Topic("/arm/nominal", "lwa3_hil.ArmNominal", (
    _v("q", "nominal plant joint positions q_N [rad]"), _v("dq", "nominal joint velocities [rad/s]"),
    Field("resyncs", "integer", "times so far the nominal state was reset to the measured one (NRIC's resync "
                                "count; 0 without NRIC); absent in logs written before it existed")))
EE_WRENCH = Topic("/ee/wrench", "lwa3_hil.Wrench", (
    _v("force", "external force, tared, base frame [N]", 3), _v("torque", "external torque, base frame [N m]", 3)))
EE_TASK = Topic("/ee/task", "lwa3_hil.EeTask", (
    _v("position_desired", "p_D [m]", 3), _v("velocity", "end-effector velocity, from the measured q, dq [m/s]", 3),
    _v("velocity_nominal", "nominal end-effector velocity [m/s]", 3)))
LOOP_TIMING = Topic("/loop/timing", "lwa3_hil.LoopTiming", (
    Field("wake_late_ns", "integer", "wake-up lateness after the deadline [ns]"),
    Field("compute_ns", "integer", "control-law + safety chain time [ns]"),
    Field("rx_ns", "integer", "SYNC to last TPDO [ns]"),
    Field("deadline_missed", "boolean", "deadlines skipped just before this cycle"),
    Field("stale_nodes", "integer", "nodes whose TPDO missed this cycle's receive deadline (last value reused); "
                                    "absent in logs written before it existed"),
    Field("late_frames", "integer", "TPDOs of earlier cycles that arrived late, taken at this cycle's SYNC; "
                                    "absent in logs written before it existed")))
CAN_FRAMES = Topic("/can/frames", "lwa3_hil.CanFrame", (
    Field("id", "integer", "11-bit COB-ID"), Field("data", "string", "data bytes, hex"),
    Field("timestamp_ns", "integer", "the frame's time on the log's clock [ns]: lock-step cycle x period, real "
                                     "time since the first deadline; frames before cycle 0 (bring-up) negative, their "
                                     "real time before it (logged at the run's start + that negative time)"),
    Field("direction", "string", "tx (sent by the controller) or rx")))
SIM_TRUTH = Topic("/sim/truth", "lwa3_hil.SimTruth", (
    _v("f_ext", "external force applied on the end effector over the cycle, world frame [N]", 3),
    _v("tau_friction", "true joint friction torque per joint, joint side [N m]"),
    _v("q", "true joint positions at the SYNC [rad]"), _v("dq", "true joint velocities at the SYNC [rad/s]")),
    cycle_description="global cycle index (SYNC count since bring-up)")



# --------------------------------------------------------------- Foxglove well-known schemas
_FOXGLOVE = json.loads((Path(__file__).with_name("foxglove_schemas.json")).read_text())
"""Foxglove's JSON Schemas, as published (``@foxglove/schemas`` 2.1.0)"""

TF_HZ = 50.0
"""``/tf`` rate [Hz]: enough for a smooth 3D view, a fraction of the file at 1 kHz"""

FRAME_BASE = "base"
"""the frame ``/ee/pose*`` are in and ``/tf``'s tree hangs from: the URDFs' root link"""

LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "fault": 4}
"""our event levels -> foxglove.LogLevel (a fault is ERROR: the run stops on it)"""
_LEVEL_NAMES = {v: k for k, v in LOG_LEVELS.items()}


def _nullable_numbers(schema):
    """The schema with every ``"type": "number"`` admitting null (the NaN rule)."""
    if isinstance(schema, dict):
        out = {k: _nullable_numbers(v) for k, v in schema.items()}
        if out.get("type") == "number":
            out["type"] = ["number", "null"]
        return out
    if isinstance(schema, list):
        return [_nullable_numbers(x) for x in schema]
    return schema


class FoxgloveTopic:
    """A topic with a Foxglove well-known schema (JSON encoding), ``cycle`` added."""

    def __init__(self, name: str, title: str, cycle_description: str = "global cycle index"):
        self.name, self.title = name, title
        schema = _nullable_numbers(_FOXGLOVE[title]) if title in _FOXGLOVE else None
        if schema is None:
            raise KeyError(f"logformat: no Foxglove schema {title!r} in foxglove_schemas.json")
        schema["properties"] = {**schema["properties"], "cycle": {"type": "integer", "description": cycle_description}}
        schema["required"] = [*schema["required"], "cycle"]
        self._schema = schema

    def schema(self) -> dict:
        return self._schema

    def register(self, writer) -> int:
        sid = writer.register_schema(self.title, JSON_SCHEMA, json.dumps(self._schema).encode())
        return writer.register_channel(self.name, JSON, sid)


def stamp(t_ns: int) -> dict:
    """A log time [ns since the epoch] as Foxglove's ``time``: {sec, nsec}."""
    sec, nsec = divmod(int(t_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _xyz(v) -> dict:
    return {"x": v[0], "y": v[1], "z": v[2]}


def _xyzw(q) -> dict:
    return {"x": q[0], "y": q[1], "z": q[2], "w": q[3]}


def encode_pose(cycle: int, t_ns: int, position, orientation, frame_id: str = FRAME_BASE) -> bytes:
    """One ``foxglove.PoseInFrame`` (+ ``cycle``): ``position`` [m] (3 floats), ``orientation``
    a unit quaternion (x, y, z, w), both in ``frame_id``; non-finite values null."""
    return orjson.dumps({"timestamp": stamp(t_ns), "frame_id": frame_id,
                         "pose": {"position": _xyz(position), "orientation": _xyzw(orientation)}, "cycle": int(cycle)})


def encode_transforms(cycle: int, t_ns: int, transforms) -> bytes:
    """One ``foxglove.FrameTransforms`` (+ ``cycle``) from (parent, child, translation [m],
    rotation quaternion x, y, z, w) per frame."""
    ts = stamp(t_ns)
    return orjson.dumps({"transforms": [
        {"timestamp": ts, "parent_frame_id": parent, "child_frame_id": child, "translation": _xyz(tr),
         "rotation": _xyzw(rot)} for parent, child, tr, rot in transforms], "cycle": int(cycle)})


def encode_log(cycle: int, t_ns: int, level: str, text: str, name: str = "controller") -> bytes:
    """One ``foxglove.Log`` (+ ``cycle``); ``level`` one of ``LOG_LEVELS``."""
    if level not in LOG_LEVELS:
        raise ValueError(f"logformat: event level {level!r}: expected one of {', '.join(LOG_LEVELS)}")
    msg = {"timestamp": stamp(t_ns), "level": LOG_LEVELS[level], "message": text, "name": name, "file": "",
           "line": 0, "cycle": int(cycle)}
    try:
        return orjson.dumps(msg)
    except orjson.JSONEncodeError:  # a lone surrogate in the text: json escapes it
        return json.dumps(msg, separators=(",", ":")).encode()


def event_of(msg: dict) -> tuple[str, str]:
    """(level, text) of a ``/loop/events`` message, ``foxglove.Log`` or the older ``lwa3_hil.Event``."""
    if "message" in msg:
        return _LEVEL_NAMES.get(msg["level"], str(msg["level"])), msg["message"]
    return msg["level"], msg["text"]


def pose_position(msg: dict) -> list:
    """[x, y, z] of an ``/ee/pose*`` message, ``foxglove.PoseInFrame`` or the older ``lwa3_hil.EePose``."""
    if "pose" in msg:
        p = msg["pose"]["position"]
        return [p["x"], p["y"], p["z"]]
    return msg["position"]


def pose_orientation(msg: dict) -> list | None:
    """[x, y, z, w] of a ``foxglove.PoseInFrame`` (None for the older files, which had none)."""
    if "pose" not in msg:
        return None
    o = msg["pose"]["orientation"]
    return [o["x"], o["y"], o["z"], o["w"]]


class RobotDescription:
    """``/robot_description``: the URDF as ``std_msgs/String`` ({"data": URDF}), once at the
    start, so that Foxglove's URDF layer (source: topic) draws the arm on ``/tf``."""

    name, title = "/robot_description", "std_msgs/String"

    def schema(self) -> dict:
        return {"title": self.title, "type": "object", "description": "the robot's URDF (XML)",
                "properties": {"data": {"type": "string", "description": "URDF XML"}}, "required": ["data"]}

    def register(self, writer) -> int:
        sid = writer.register_schema(self.title, JSON_SCHEMA, json.dumps(self.schema()).encode())
        return writer.register_channel(self.name, JSON, sid)

    @staticmethod
    def encode(urdf: str) -> bytes:
        return orjson.dumps({"data": urdf})


EE_POSE = FoxgloveTopic("/ee/pose", "foxglove.PoseInFrame")
"""FK of the measured q: position and orientation of the end effector (= F/T frame) in ``base``"""
EE_POSE_NOMINAL = FoxgloveTopic("/ee/pose_nominal", "foxglove.PoseInFrame")
"""FK of the nominal state"""
TF = FoxgloveTopic("/tf", "foxglove.FrameTransforms")
"""every URDF link in its parent link's frame (the tree hangs from ``base``) from the measured q, at ``TF_HZ``"""
LOOP_EVENTS = FoxgloveTopic("/loop/events", "foxglove.Log")
ROBOT_DESCRIPTION = RobotDescription()


def task_values(pose_msgs: list, task_msgs: list) -> tuple[list, list, list]:
    """(position, position_desired, velocity) per cycle from ``/ee/pose`` and ``/ee/task``
    messages (new files), or from ``/ee/pose`` alone (older files, no ``/ee/task``), as many
    cycles as both have; each a list of [x, y, z]."""
    if task_msgs:
        n = min(len(pose_msgs), len(task_msgs))
        return ([pose_position(m) for m in pose_msgs[:n]], [m["position_desired"] for m in task_msgs[:n]],
                [m["velocity"] for m in task_msgs[:n]])
    return ([m["position"] for m in pose_msgs], [m["position_desired"] for m in pose_msgs],
            [m["velocity"] for m in pose_msgs])


CONTROLLER_TOPICS = (ARM_MEASURED, ARM_COMMAND, ARM_NOMINAL, EE_WRENCH, EE_POSE, EE_POSE_NOMINAL, EE_TASK, TF,
                     LOOP_TIMING, CAN_FRAMES, LOOP_EVENTS, ROBOT_DESCRIPTION)
"""what the controller's recorder writes, in this order"""
FOXGLOVE_TOPICS = (EE_POSE, EE_POSE_NOMINAL, TF, LOOP_EVENTS)
"""the topics with Foxglove well-known schemas"""
TOPICS = {t.name: t for t in (*CONTROLLER_TOPICS, SIM_TRUTH)}
