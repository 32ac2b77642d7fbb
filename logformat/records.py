"""The typed records the log writers take, and the fixed layout they cross the pipe in.

Each record type is the contract of one part of a cycle: its fields are, in order, the
fields of the topic it becomes (``ArmMeasured`` -> ``/arm/measured``: q, dq, tau), checked
when this module is imported, so that a writer hands over values, never objects whose
attributes are looked up by the log's field names. The controller builds them from its
own types in one place (``controller.log_records``); the sim's truth writer takes its
values as arguments.

A :class:`Layout` packs the parts of one cycle record, in its order, into float64 (a
per-joint vector ``n`` values, a task-space one 3, an integer or a boolean one value;
numpy) and turns such a record back into (topic, field name -> value) in the child.
"""
from __future__ import annotations

from dataclasses import dataclass
from itertools import chain
from typing import NamedTuple, Union

import numpy as np

import logformat as lf

Vector = Union[np.ndarray, "list[float]", "tuple[float, ...]"]
"""a sequence of numbers (written as float64)"""


@dataclass(frozen=True, eq=False)
class Part:
    """A part of the cycle record that is not one topic's message as it is (the end-effector
    poses: the recorder child turns them into ``/ee/pose*`` and ``/ee/task``)."""
    name: str
    fields: tuple[lf.Field, ...]


POSE = Part("pose", (lf.Field("position", "vector", "FK of the measured q [m]", 3),
                     lf.Field("position_desired", "vector", "p_D [m]", 3),
                     lf.Field("velocity", "vector", "end-effector velocity [m/s]", 3)))
POSE_NOMINAL = Part("pose_nominal", (lf.Field("position", "vector", "FK of the nominal state [m]", 3),
                                     lf.Field("velocity", "vector", "nominal end-effector velocity [m/s]", 3)))


class ArmMeasured(NamedTuple):
    """``/arm/measured``: the driver's decoded TPDOs"""
    q: Vector
    dq: Vector
    tau: Vector


class ArmCommand(NamedTuple):
    """``/arm/command``: the torque as sent (after the safety chain) and its two terms"""
    tau: Vector
    tau_c: Vector
    tau_a: Vector


class EeWrench(NamedTuple):
    """``/ee/wrench``: the tared F/T measurement in the base frame"""
    force: Vector
    torque: Vector


class LoopTiming(NamedTuple):
    """``/loop/timing``: how the cycle went"""
    wake_late_ns: int
    compute_ns: int
    rx_ns: int
    deadline_missed: bool
    stale_nodes: int
    late_frames: int


class ArmNominal(NamedTuple):
    """``/arm/nominal``: the controller's nominal state and its resync count"""
    q: Vector
    dq: Vector
    resyncs: int


class EePose(NamedTuple):
    """the measured end effector (-> ``/ee/pose``, ``/ee/task``)"""
    position: Vector
    position_desired: Vector
    velocity: Vector


class EePoseNominal(NamedTuple):
    """the nominal end effector (-> ``/ee/pose_nominal``, ``/ee/task``)"""
    position: Vector
    velocity: Vector


class CycleRecord(NamedTuple):
    """What every cycle logs, whatever the controller."""
    measured: ArmMeasured
    command: ArmCommand
    wrench: EeWrench
    timing: LoopTiming


class InternalsRecord(NamedTuple):
    """What a controller computed besides its command (logged when it gives it)."""
    nominal: ArmNominal
    pose: EePose
    pose_nominal: EePoseNominal


CONTRACTS: dict[type, lf.Topic | Part] = {
    ArmMeasured: lf.ARM_MEASURED, ArmCommand: lf.ARM_COMMAND, EeWrench: lf.EE_WRENCH, LoopTiming: lf.LOOP_TIMING,
    ArmNominal: lf.ARM_NOMINAL, EePose: POSE, EePoseNominal: POSE_NOMINAL}
"""record type -> the topic (or part) whose fields it carries, in the same order"""

for _rtype, _topic in CONTRACTS.items():
    if _rtype._fields != tuple(f.name for f in _topic.fields):
        raise TypeError(f"logformat.records: {_rtype.__name__} has the fields {_rtype._fields}, "
                        f"expected those of {_topic.name}: {tuple(f.name for f in _topic.fields)}")


class Layout:
    """Where each part's fields sit in a cycle record, in the given parts' order."""

    def __init__(self, n: int, parts: tuple[type, ...]):
        self.n = n
        self.parts = parts
        self.topics = tuple(CONTRACTS[p] for p in parts)
        self.slots: list[tuple[int, lf.Field, slice]] = []
        """(part index, field, slice) in record order"""
        pos = 0
        for i, topic in enumerate(self.topics):
            for f in topic.fields:
                k = (n if f.size == lf.JOINTS else f.size) if f.kind == "vector" else 1
                self.slots.append((i, f, slice(pos, pos + k)))
                pos += k
        self._slices = [sl for _, _, sl in self.slots]
        self.buf = np.zeros(pos)

    def pack(self, parts) -> bytes:
        """The record of ``parts`` (one record of each of this layout's types, in its order)."""
        buf = self.buf
        for sl, v in zip(self._slices, chain.from_iterable(parts), strict=True):
            buf[sl] = v
        return buf.tobytes()

    def messages(self, rec: np.ndarray) -> list[tuple[lf.Topic | Part, dict]]:
        """The record back as (topic, field name -> value) in the parts' order (vectors as
        lists of Python floats: one ``tolist`` for the whole record)."""
        flat = rec.tolist()
        values: list[dict] = [{} for _ in self.topics]
        for i, f, sl in self.slots:
            values[i][f.name] = flat[sl] if f.kind == "vector" else flat[sl.start]
        return list(zip(self.topics, values))


CYCLE_PARTS = (ArmMeasured, ArmCommand, EeWrench, LoopTiming)
"""the parts of a cycle record without the controller's internals, in record order"""
INTERNALS_PARTS = (ArmMeasured, ArmCommand, ArmNominal, EeWrench, EePose, EePoseNominal, LoopTiming)
"""the parts of a cycle record with them, in record order (= the order of the messages)"""


def parts_of(cycle: CycleRecord, internals: InternalsRecord | None) -> tuple:
    """The parts of a cycle record in the order of its layout (``CYCLE_PARTS`` or ``INTERNALS_PARTS``)."""
    m, c, w, t = cycle
    if internals is None:
        return m, c, w, t
    return m, c, internals.nominal, w, internals.pose, internals.pose_nominal, t
