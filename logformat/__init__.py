"""The run log's format (DESIGN 3.7): every MCAP topic's name, its JSON Schema, its field
names, and the one rule for values JSON cannot hold.

The one owner of the format: the controller's recorder, the sim target's truth writer,
``hil inspect``/``plot``/``reproduce`` and the merge all take topic names and fields from
here. A top-level package that imports nothing else of the project (only the standard
library and ``orjson``), because both ``controller`` and ``sim_target`` write logs and
neither may import the other or ``hil`` (beyond ``hil.config``).

Field names are the names of the values all the way from the driver to the file: a
topic's fields are read by name from the typed object that carries them
(``ArmState.tau`` -> ``/arm/measured.tau``, ``EePose.velocity`` -> ``/ee/pose.velocity``).

Non-finite numbers (NaN, +-inf: a lost sensor value, a diverged law) are written as JSON
``null``; JSON has no NaN, and a substitute number such as 0.0 would be indistinguishable
from a real zero. Every number schema says so (``"type": ["number", "null"]``).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass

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
        null, the rule above), ~10x faster. What orjson refuses (an integer beyond 64 bits,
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
    """One message back from its JSON bytes (null stays None)."""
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
    _v("q", "nominal plant joint positions q_N [rad]"), _v("dq", "nominal joint velocities [rad/s]")))
EE_WRENCH = Topic("/ee/wrench", "lwa3_hil.Wrench", (
    _v("force", "external force, tared, base frame [N]", 3), _v("torque", "external torque, base frame [N m]", 3)))
EE_POSE = Topic("/ee/pose", "lwa3_hil.EePose", (
    _v("position", "FK of the measured q [m]", 3), _v("position_desired", "p_D [m]", 3),
    _v("velocity", "end-effector velocity [m/s]", 3)))
EE_POSE_NOMINAL = Topic("/ee/pose_nominal", "lwa3_hil.EePoseNominal", (
    _v("position", "FK of the nominal state [m]", 3), _v("velocity", "nominal end-effector velocity [m/s]", 3)))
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
                                     "real time before it (logged at log time 0)"),
    Field("direction", "string", "tx (sent by the controller) or rx")))
LOOP_EVENTS = Topic("/loop/events", "lwa3_hil.Event", (
    Field("level", "string", "info, warning or fault"), Field("text", "string", "what happened")))
SIM_TRUTH = Topic("/sim/truth", "lwa3_hil.SimTruth", (
    _v("f_ext", "external force applied on the end effector over the cycle, world frame [N]", 3),
    _v("tau_friction", "true joint friction torque per joint, joint side [N m]"),
    _v("q", "true joint positions at the SYNC [rad]"), _v("dq", "true joint velocities at the SYNC [rad/s]")),
    cycle_description="global cycle index (SYNC count since bring-up)")

CONTROLLER_TOPICS = (ARM_MEASURED, ARM_COMMAND, ARM_NOMINAL, EE_WRENCH, EE_POSE, EE_POSE_NOMINAL, LOOP_TIMING,
                     CAN_FRAMES, LOOP_EVENTS)
"""what the controller's recorder writes, in this order"""
TOPICS = {t.name: t for t in (*CONTROLLER_TOPICS, SIM_TRUTH)}
