"""The PDO codec, sans I/O: the cyclic frames between SI values and their bytes, and the
generic layout of any mapping. Values are SI after decode (rad, rad/s, N m, N); every
decoder raises only :class:`drivers.errors.ProtocolError` for data that does not fit, every
encoder raises it for a value that does not fit the wire type (out of range, not finite).

The layouts are the object dictionary's (:mod:`drivers.protocol.od`, the one source): each
fixed layout below is derived from a default mapping of the dictionary (its types, sizes,
offsets and ranges), and the objects an encoder fills, in its argument order, are checked
against that mapping when this module is imported, so that a mapping changed in od.py
either changes the bytes here or fails at once naming the difference. The compiled master
(:mod:`drivers.protocol.master_kernels`) takes its offsets from the same layouts.

- joint TPDO1 (``JOINT_TPDO1_MAP``): position INT32 @ 1 urad, velocity INT16 @ 1 mrad/s,
  torque INT16 @ torque scale
- joint TPDO2 (``JOINT_TPDO2_MAP``): statusword UINT16, error register UINT8, mode display INT8
- joint RPDO1 (``JOINT_RPDO1_MAP``): controlword UINT16, target torque INT16 @ torque scale
- F/T TPDO1 (``FT_TPDO1_MAP``): Fx, Fy, Fz INT16 @ 0.01 N, status UINT16
- F/T TPDO2 (``FT_TPDO2_MAP``): Tx, Ty, Tz INT16 @ 0.001 N m, counter UINT16
- packed RPDO: up to 4 target torques (0x2003's type) in joint order
- CAN FD arm RPDO (``bus.fd: true``): per joint the joint RPDO1's layout (controlword +
  target torque @ its torque scale), in joint order, zero-padded to a valid CAN FD data length
- CAN FD arm TPDO (the arm hub's TPDO1, ``hub_tpdo_map``, ``bus.fd_arm_tpdo``): per joint
  the joint TPDO1's layout, in joint order, then the hub's joint sample status and sample
  counter (UINT8 each), zero-padded to a valid CAN FD data length
"""
from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from typing import Sequence

from drivers.errors import ProtocolError
from drivers.protocol.datatypes import STRUCT_CODE, DataType, pack_value
from drivers.protocol.frame import fd_frame_length, need_length
from drivers.protocol.od import (
    CONTROLWORD_INDEX, ERROR_REGISTER_INDEX, FT_COUNTER_INDEX, FT_FORCE_INDEX, FT_STATUS_INDEX, FT_TORQUE_INDEX,
    FT_TPDO1_MAP, FT_TPDO2_MAP, HUB_COUNTER_INDEX, HUB_MAX_JOINTS, HUB_POSITION_INDEX, HUB_STATUS_INDEX,
    HUB_TORQUE_INDEX, HUB_VELOCITY_INDEX, JOINT_RPDO1_MAP,
    JOINT_TPDO1_MAP, JOINT_TPDO2_MAP, MODES_DISPLAY_INDEX, POSITION_ACTUAL_INDEX, STATUSWORD_INDEX,
    TARGET_TORQUE_PDO_INDEX, TORQUE_PDO_INDEX, VELOCITY_PDO_INDEX, MappingEntry, ObjectDictionary, ft_dictionary,
    hub_dictionary, hub_tpdo_map, joint_dictionary, mapped_types,
)


# --------------------------------------------------------------------------- layouts

class PdoLayout:
    """The wire layout of one PDO mapping: its byte-aligned types, in mapping order, packed
    and unpacked by one ``struct`` (a node builds it when the mapping changes, then uses
    it at every SYNC / RPDO). The same checks as :func:`pack_value`: integers only, each
    in its type's range (a BOOLEAN 0 or 1), else ProtocolError."""

    def __init__(self, dtypes: Sequence[DataType]):
        self.dtypes = tuple(dtypes)
        bad = [dt.name for dt in self.dtypes if not dt.is_integer]
        if bad:
            raise ProtocolError(f"PDO layout: only integer types are mapped here, got {', '.join(bad)}")
        self.struct = struct.Struct("<" + "".join(STRUCT_CODE[dt] for dt in self.dtypes))
        """the ``struct`` of the mapped values, in mapping order"""
        self.size = self.struct.size
        """mapped length [bytes]"""
        offsets, at = [], 0
        for dt in self.dtypes:
            offsets.append(at)
            at += dt.size
        self.offsets = tuple(offsets)
        """each mapped value's first byte [bytes from the frame's start]"""
        self._bool = tuple(i for i, dt in enumerate(self.dtypes) if dt is DataType.BOOLEAN)
        self.has_boolean = bool(self._bool)
        """a BOOLEAN is mapped (:meth:`unpack` checks it: 0 or 1)"""

    def pack(self, values: Sequence[int]) -> bytes:
        try:
            data = self.struct.pack(*values)
        except struct.error:  # a wrong type or a value out of range: say which
            for dt, v in zip(self.dtypes, values):
                pack_value(dt, v)
            raise ProtocolError(f"PDO layout {[dt.name for dt in self.dtypes]}: {len(values)} values "
                                f"for {len(self.dtypes)} mapped objects") from None
        for i in self._bool:
            if values[i] not in (0, 1) or isinstance(values[i], float):
                raise ProtocolError(f"BOOLEAN must be 0 or 1, got {values[i]!r}")
        for v in values:
            if type(v) is not int and (isinstance(v, bool) or not isinstance(v, int)):  # plain ints: one test
                pack_value(DataType.INTEGER32, v)  # raises: integers only
        return data

    def unpack(self, data: bytes) -> tuple[int, ...]:
        need_length(data, self.size, "PDO (mapped length)")
        values = self.struct.unpack(data)
        for i in self._bool:
            if values[i] > 1:
                raise ProtocolError(f"BOOLEAN must be 0 or 1, got {values[i]}")
        return values


def pack_pdo(fields: Sequence[tuple[DataType, int]]) -> bytes:
    """Pack mapped integer values (byte-aligned types only) in mapping order."""
    return PdoLayout([dt for dt, _ in fields]).pack([v for _, v in fields])


def unpack_pdo(dtypes: Sequence[DataType], data: bytes) -> list[int]:
    """Split PDO data into values of the given byte-aligned types (length must match)."""
    return list(PdoLayout(dtypes).unpack(data))


def mapped_layout(od: ObjectDictionary, mapping: Sequence[MappingEntry],
                  objects: Sequence[tuple[int, int]] | None = None) -> PdoLayout:
    """The layout of ``mapping`` with the types ``od`` gives its objects. ``objects``: the
    (index, sub-index) an encoder fills, in its order; ValueError unless the mapping maps
    exactly these (what the codec writes, what the dictionary maps)."""
    if objects is not None:
        mapped = [(me.index, me.subindex) for me in mapping]
        if mapped != list(objects):
            def keys(ks):
                return ", ".join(f"0x{i:04X}:{s}" for i, s in ks)
            raise ValueError(f"PDO layout of the {od.device} dictionary: the codec fills {keys(objects)}, "
                             f"the mapping maps {keys(mapped)}")
    return PdoLayout(mapped_types(od, mapping))


_JOINT_OD, _FT_OD = joint_dictionary(), ft_dictionary()
JOINT_TPDO1 = mapped_layout(_JOINT_OD, JOINT_TPDO1_MAP,
                            ((POSITION_ACTUAL_INDEX, 0), (VELOCITY_PDO_INDEX, 0), (TORQUE_PDO_INDEX, 0)))
"""joint TPDO1: position, velocity, torque"""
JOINT_TPDO2 = mapped_layout(_JOINT_OD, JOINT_TPDO2_MAP,
                            ((STATUSWORD_INDEX, 0), (ERROR_REGISTER_INDEX, 0), (MODES_DISPLAY_INDEX, 0)))
"""joint TPDO2: statusword, error register, modes of operation display"""
JOINT_RPDO1 = mapped_layout(_JOINT_OD, JOINT_RPDO1_MAP, ((CONTROLWORD_INDEX, 0), (TARGET_TORQUE_PDO_INDEX, 0)))
"""joint RPDO1: controlword, target torque (also each joint's slot of the CAN FD arm RPDO)"""
FT_TPDO1 = mapped_layout(_FT_OD, FT_TPDO1_MAP, [(FT_FORCE_INDEX, k) for k in (1, 2, 3)] + [(FT_STATUS_INDEX, 0)])
"""F/T TPDO1: Fx, Fy, Fz, status"""
FT_TPDO2 = mapped_layout(_FT_OD, FT_TPDO2_MAP, [(FT_TORQUE_INDEX, k) for k in (1, 2, 3)] + [(FT_COUNTER_INDEX, 0)])
"""F/T TPDO2: Tx, Ty, Tz, sample counter"""
PACKED_TORQUE = PdoLayout([_JOINT_OD.entry(TARGET_TORQUE_PDO_INDEX, 0).dtype])
"""one joint's slot of a packed RPDO: its target torque (0x2003), the other slots dummies"""
PACKED_MAX_JOINTS = 8 // PACKED_TORQUE.size
"""joints per packed RPDO (a classic frame's 8 bytes)"""

_ARM_TPDO: dict[int, PdoLayout] = {}
"""the arm TPDO's layout by joint count"""


def arm_tpdo_layout(n_joints: int) -> PdoLayout:
    """The CAN FD arm TPDO's layout (unpadded) for ``n_joints``: the hub's TPDO1 mapping
    (:func:`drivers.protocol.od.hub_tpdo_map`) as the hub's dictionary types it, per joint
    its position, velocity and torque (the joint TPDO1's objects, checked the same)."""
    st = _ARM_TPDO.get(n_joints)
    if st is None:
        fd_arm_tpdo_length(n_joints)  # raises for a count the frame cannot carry
        objects = [(index, k) for k in range(1, n_joints + 1)
                   for index in (HUB_POSITION_INDEX, HUB_VELOCITY_INDEX, HUB_TORQUE_INDEX)]
        objects += [(HUB_STATUS_INDEX, 0), (HUB_COUNTER_INDEX, 0)]
        st = _ARM_TPDO[n_joints] = mapped_layout(hub_dictionary(range(1, n_joints + 1)), hub_tpdo_map(n_joints),
                                                 objects)
    return st


_ARM_TPDO_JOINT = mapped_layout(hub_dictionary((1,)), hub_tpdo_map(1)[:3],
                                ((HUB_POSITION_INDEX, 1), (HUB_VELOCITY_INDEX, 1), (HUB_TORQUE_INDEX, 1)))
_ARM_TPDO_TAIL = mapped_layout(hub_dictionary((1,)), hub_tpdo_map(1)[3:],
                               ((HUB_STATUS_INDEX, 0), (HUB_COUNTER_INDEX, 0)))
"""the arm TPDO after the joints: the hub's joint sample status and its sample counter"""
if _ARM_TPDO_TAIL.dtypes != (DataType.UNSIGNED8, DataType.UNSIGNED8):
    raise ValueError(f"the hub's arm TPDO maps after the joints {[dt.name for dt in _ARM_TPDO_TAIL.dtypes]}, "
                     "the codec and the master's decode read UNSIGNED8 status and counter")
if _ARM_TPDO_JOINT.dtypes != JOINT_TPDO1.dtypes:
    raise ValueError(f"the hub's arm TPDO maps per joint {[dt.name for dt in _ARM_TPDO_JOINT.dtypes]}, "
                     f"the joint TPDO1 {[dt.name for dt in JOINT_TPDO1.dtypes]}: a joint's feedback must "
                     f"have one layout")


# --------------------------------------------------------------------------- scales

POSITION_SCALE = 1e-6
"""rad per count of the joint TPDO1 position (INT32 at 1 urad)."""
VELOCITY_SCALE = 1e-3
"""rad/s per count of the joint TPDO1 velocity (INT16 at 1 mrad/s)."""
FORCE_SCALE = 0.01
"""N per count of the F/T TPDO1 force components (INT16 at 0.01 N)."""
FT_TORQUE_SCALE = 0.001
"""N m per count of the F/T TPDO2 torque components (INT16 at 0.001 N m)."""


def position_from_counts(count: int) -> float:
    """Joint position [rad] of a count at 1 urad (TPDO1, and 0x6064/0x607D over SDO)."""
    return count * POSITION_SCALE


def velocity_from_counts(count: int) -> float:
    """Joint velocity [rad/s] of a count at 1 mrad/s (TPDO1, and 0x606C/0x607F over SDO)."""
    return count * VELOCITY_SCALE


def torque_from_counts(count: int, torque_scale: float) -> float:
    """Joint torque [N m] of a count at ``torque_scale`` N m per count (0x2002, 0x2003)."""
    return count * torque_scale


def saturated_counts(value: float, scale: float, dtype: DataType) -> int:
    """A device's sample: SI ``value`` -> counts at ``scale`` SI units per count, rounded
    and saturated to the integer type's range; a non-finite value reads 0. Never raises
    (the encoders raise instead: a master must not send what does not fit)."""
    if not math.isfinite(value):
        return 0
    lo, hi = dtype.int_range
    x = value / scale  # saturated before rounding: a huge finite value may overflow to inf here
    return lo if x <= lo else hi if x >= hi else round(x)


def joint_sample_counts(q: float, dq: float, tau: float, torque_scale: float,
                        permille_scale: float) -> tuple[int, int, int, int, int]:
    """A joint drive's sample at a SYNC, in one call (what five :func:`saturated_counts`
    give, at a fifth of the calls; the nodes answer every SYNC with it): position q [rad]
    -> INT32 at 1 urad (0x6064), velocity dq [rad/s] -> INT32 (0x606C) and INT16 (0x2001)
    at 1 mrad/s, torque tau [N m] -> INT16 at ``torque_scale`` (0x2002) and at
    ``permille_scale`` N m per count (0x6077, per mille of the rated torque). Each rounded,
    saturated to its type, a non-finite value 0."""
    isfinite = math.isfinite
    # each quotient saturated before it is rounded (as saturated_counts does)
    p = q / POSITION_SCALE if isfinite(q) else 0.0
    v = dq / VELOCITY_SCALE if isfinite(dq) else 0.0
    t, m = (tau / torque_scale, tau / permille_scale) if isfinite(tau) else (0.0, 0.0)
    return (-0x8000_0000 if p <= -0x8000_0000 else 0x7FFF_FFFF if p >= 0x7FFF_FFFF else round(p),
            -0x8000_0000 if v <= -0x8000_0000 else 0x7FFF_FFFF if v >= 0x7FFF_FFFF else round(v),
            -0x8000 if v <= -0x8000 else 0x7FFF if v >= 0x7FFF else round(v),
            -0x8000 if t <= -0x8000 else 0x7FFF if t >= 0x7FFF else round(t),
            -0x8000 if m <= -0x8000 else 0x7FFF if m >= 0x7FFF else round(m))


# --------------------------------------------------------------------------- decoded values

@dataclass(frozen=True)
class JointFeedback:
    """Joint TPDO1 decoded."""

    position: float
    """joint position q [rad]"""
    velocity: float
    """joint velocity dq [rad/s]"""
    torque: float
    """current-derived joint torque k_t * i * N [N m]"""


@dataclass(frozen=True)
class JointStatus:
    """Joint TPDO2 decoded."""

    statusword: int
    """CiA 402 statusword (0x6041)"""
    error_register: int
    """CiA 301 error register (0x1001)"""
    mode: int
    """modes of operation display (0x6061); 10 = cyclic synchronous torque"""


@dataclass(frozen=True)
class JointCommand:
    """Joint RPDO1 decoded."""

    controlword: int
    """CiA 402 controlword (0x6040)"""
    torque: float
    """target joint torque [N m]"""


@dataclass(frozen=True)
class FtForce:
    """F/T TPDO1 decoded (sensor frame = end-effector frame)."""

    force: tuple[float, float, float]
    """Fx, Fy, Fz [N]"""
    status: int
    """sensor status bits (0 = ok)"""


@dataclass(frozen=True)
class FtTorque:
    """F/T TPDO2 decoded."""

    torque: tuple[float, float, float]
    """Tx, Ty, Tz [N m]"""
    counter: int
    """sample counter (UINT16, wraps)"""



# --------------------------------------------------------------------------- the cyclic frames

def _to_count(value: float, scale: float, lo: int, hi: int, what: str) -> int:
    """SI value -> integer count at ``scale`` SI units per count, rounded to nearest."""
    if not math.isfinite(value):
        raise ProtocolError(f"{what}: value is not finite ({value!r})")
    count = round(value / scale)
    if not lo <= count <= hi:
        raise ProtocolError(
            f"{what}: {value!r} is {count} counts at {scale:g}/count, expected {lo}..{hi}"
        )
    return count


_TPDO1, _TPDO2, _RPDO1 = JOINT_TPDO1.struct, JOINT_TPDO2.struct, JOINT_RPDO1.struct
_FT1, _FT2 = FT_TPDO1.struct, FT_TPDO2.struct
_POS_RANGE, _VEL_RANGE, _TAU_RANGE = (dt.int_range for dt in JOINT_TPDO1.dtypes)
_CW_RANGE, _TARGET_RANGE = (dt.int_range for dt in JOINT_RPDO1.dtypes)
_FORCE_RANGE, _STATUS_RANGE = FT_TPDO1.dtypes[0].int_range, FT_TPDO1.dtypes[3].int_range
_FT_TORQUE_RANGE, _COUNTER_RANGE = FT_TPDO2.dtypes[0].int_range, FT_TPDO2.dtypes[3].int_range
_PACKED_CODE, _PACKED_RANGE = STRUCT_CODE[PACKED_TORQUE.dtypes[0]], PACKED_TORQUE.dtypes[0].int_range


def encode_joint_tpdo1(position: float, velocity: float, torque: float, torque_scale: float) -> bytes:
    """q [rad], dq [rad/s], tau [N m] -> 8 bytes; ``torque_scale`` in N m per count."""
    return _TPDO1.pack(
        _to_count(position, POSITION_SCALE, *_POS_RANGE, "joint position"),
        _to_count(velocity, VELOCITY_SCALE, *_VEL_RANGE, "joint velocity"),
        _to_count(torque, torque_scale, *_TAU_RANGE, "joint torque"),
    )


def decode_joint_tpdo1(data: bytes, torque_scale: float) -> JointFeedback:
    return JointFeedback(*decode_joint_tpdo1_values(data, torque_scale))


def decode_joint_tpdo1_values(data: bytes, torque_scale: float) -> tuple[float, float, float]:
    """Fast path for the master's cycle: (q [rad], dq [rad/s], tau [N m]) of a joint
    TPDO1, without building a :class:`JointFeedback`; ``torque_scale`` in N m per count."""
    if len(data) != _TPDO1.size:
        raise ProtocolError(f"joint TPDO1: expected {_TPDO1.size} data bytes, got {len(data)}")
    p, v, t = _TPDO1.unpack(data)
    return p * POSITION_SCALE, v * VELOCITY_SCALE, t * torque_scale


def encode_joint_tpdo2(statusword: int, error_register: int, mode: int) -> bytes:
    try:
        return _TPDO2.pack(statusword, error_register, mode)
    except struct.error as exc:
        raise ProtocolError(f"joint TPDO2: {exc}") from None


def decode_joint_tpdo2(data: bytes) -> JointStatus:
    need_length(data, _TPDO2.size, "joint TPDO2")
    return JointStatus(*_TPDO2.unpack(data))


def encode_joint_rpdo1(controlword: int, torque: float, torque_scale: float) -> bytes:
    """controlword, target torque [N m] -> 4 bytes."""
    lo, hi = _CW_RANGE
    if not lo <= controlword <= hi:
        raise ProtocolError(f"controlword 0x{controlword:X} out of range {lo}..0x{hi:X}")
    return _RPDO1.pack(controlword, _to_count(torque, torque_scale, *_TARGET_RANGE, "target torque"))


def decode_joint_rpdo1(data: bytes, torque_scale: float) -> JointCommand:
    need_length(data, _RPDO1.size, "joint RPDO1")
    cw, t = _RPDO1.unpack(data)
    return JointCommand(cw, t * torque_scale)


def encode_packed_torques(torques: Sequence[float], torque_scales: Sequence[float]) -> bytes:
    """Packed RPDO (DESIGN 3.2): up to 4 target torques [N m], INT16 each at its joint's
    torque scale, in joint order -> 2 bytes per joint. Each node maps its own slot and
    dummy entries (0x0003, INTEGER16) for the others."""
    if not 1 <= len(torques) <= PACKED_MAX_JOINTS or len(torques) != len(torque_scales):
        raise ProtocolError(f"packed RPDO: 1..{PACKED_MAX_JOINTS} torques with a scale each, got {len(torques)} "
                            f"and {len(torque_scales)}")
    return struct.pack(f"<{len(torques)}{_PACKED_CODE}",
                       *(_to_count(t, sc, *_PACKED_RANGE, f"target torque {k + 1}")
                         for k, (t, sc) in enumerate(zip(torques, torque_scales))))


def decode_packed_torques(data: bytes, torque_scales: Sequence[float]) -> tuple[float, ...]:
    need_length(data, PACKED_TORQUE.size * len(torque_scales), "packed RPDO")
    return tuple(v * sc for v, sc in zip(struct.unpack(f"<{len(torque_scales)}{_PACKED_CODE}", data),
                                         torque_scales))


FD_ARM_RPDO_MAX_JOINTS = 64 // JOINT_RPDO1.size
"""joints of one CAN FD arm RPDO (a joint RPDO1 each in at most 64 bytes)"""


def fd_arm_rpdo_length(n_joints: int) -> int:
    """Data length of the CAN FD arm RPDO for ``n_joints``: 4 bytes each, padded to a
    valid CAN FD length (7 joints: 28 -> 32 bytes; at most 16 joints in 64 bytes)."""
    if not 1 <= n_joints <= FD_ARM_RPDO_MAX_JOINTS:
        raise ProtocolError(f"CAN FD arm RPDO: 1..{FD_ARM_RPDO_MAX_JOINTS} joints ({JOINT_RPDO1.size} bytes each "
                            f"in at most 64), got {n_joints}")
    return fd_frame_length(JOINT_RPDO1.size * n_joints)


def encode_fd_arm_rpdo(controlwords: Sequence[int], torques: Sequence[float],
                       torque_scales: Sequence[float]) -> bytes:
    """CAN FD arm RPDO: per joint, in joint order, controlword UINT16 + target torque
    [N m] as INT16 at the joint's torque scale [N m/count]; zero bytes up to the FD
    length (:func:`fd_arm_rpdo_length`). Joint k maps bytes 4k..4k+3 into its RPDO1,
    with 32-bit dummy entries (0x0007) for the other joints' slots."""
    n = len(torques)
    if len(controlwords) != n or len(torque_scales) != n:
        raise ProtocolError(f"CAN FD arm RPDO: one controlword and one torque scale per torque, got "
                            f"{len(controlwords)}, {n} and {len(torque_scales)}")
    size = fd_arm_rpdo_length(n)
    out = bytearray(size)
    lo, hi = _CW_RANGE
    for k, (cw, t, sc) in enumerate(zip(controlwords, torques, torque_scales)):
        if not lo <= cw <= hi:
            raise ProtocolError(f"CAN FD arm RPDO: controlword 0x{cw:X} of joint {k + 1} out of range "
                                f"{lo}..0x{hi:X}")
        _RPDO1.pack_into(out, _RPDO1.size * k, cw, _to_count(t, sc, *_TARGET_RANGE, f"target torque {k + 1}"))
    return bytes(out)


def decode_fd_arm_rpdo(data: bytes, torque_scales: Sequence[float]) -> tuple[JointCommand, ...]:
    """The joints' commands of a CAN FD arm RPDO (its length must be the padded one)."""
    n = len(torque_scales)
    need_length(data, fd_arm_rpdo_length(n), f"CAN FD arm RPDO of {n} joints")
    return tuple(JointCommand(cw, t * sc) for (cw, t), sc in
                 zip((_RPDO1.unpack_from(data, _RPDO1.size * k) for k in range(n)), torque_scales))


def fd_arm_tpdo_length(n_joints: int) -> int:
    """Data length of the CAN FD arm TPDO (the arm hub's TPDO1) for ``n_joints``: 8 bytes
    each and the status and counter bytes, padded to a valid CAN FD length (7 joints: 58 ->
    64 bytes; 3 joints: 26 -> 32; at most 7 joints in 64 bytes)."""
    if not 1 <= n_joints <= FD_ARM_TPDO_MAX_JOINTS:
        raise ProtocolError(f"CAN FD arm TPDO: 1..{FD_ARM_TPDO_MAX_JOINTS} joints ({_ARM_TPDO_JOINT.size} bytes "
                            f"each and {_ARM_TPDO_TAIL.size} of status and counter in at most 64), got {n_joints}")
    return fd_frame_length(_ARM_TPDO_JOINT.size * n_joints + _ARM_TPDO_TAIL.size)


FD_ARM_TPDO_MAX_JOINTS = min(HUB_MAX_JOINTS, (64 - _ARM_TPDO_TAIL.size) // _ARM_TPDO_JOINT.size)
"""joints of one CAN FD arm TPDO (a joint TPDO1's layout each, then the status and the
counter, in at most 64 bytes; a status bit each)"""
FD_ARM_TPDO_STATUS_AT = _ARM_TPDO_JOINT.size
"""per joint count n: the status byte is at ``FD_ARM_TPDO_STATUS_AT * n``, the counter after it"""


def fd_arm_tpdo_status(data: bytes, n_joints: int) -> tuple[int, int]:
    """(joint sample status, sample counter) of a CAN FD arm TPDO of ``n_joints``: bit k of
    the status set when joint k + 1's slot holds what it sampled at this SYNC. The length
    must be the padded one."""
    if len(data) != fd_arm_tpdo_length(n_joints):
        raise ProtocolError(f"CAN FD arm TPDO of {n_joints} joints: expected {fd_arm_tpdo_length(n_joints)} data "
                            f"bytes, got {len(data)}")
    at = FD_ARM_TPDO_STATUS_AT * n_joints
    return data[at], data[at + 1]


def encode_fd_arm_tpdo(positions: Sequence[float], velocities: Sequence[float], torques: Sequence[float],
                       torque_scales: Sequence[float], *, status: int | None = None, counter: int = 0) -> bytes:
    """CAN FD arm TPDO: per joint, in joint order, q [rad] as INT32 @ 1 urad, dq [rad/s]
    as INT16 @ 1 mrad/s, tau [N m] as INT16 at the joint's torque scale [N m/count] (the
    joint TPDO1's 8 bytes, :func:`encode_joint_tpdo1`); then the joint sample status
    (UNSIGNED8, bit k: joint k + 1 sampled at this SYNC; default: every joint) and the
    sample counter (UNSIGNED8); zero bytes up to the FD length (:func:`fd_arm_tpdo_length`)."""
    n = len(positions)
    if status is None:
        status = (1 << n) - 1
    if not 0 <= status < 1 << n or not 0 <= counter <= 0xFF:
        raise ProtocolError(f"CAN FD arm TPDO of {n} joints: status 0..0x{(1 << n) - 1:X} and counter 0..255 "
                            f"expected, got 0x{status:X} and {counter}")
    if not (len(velocities) == len(torques) == len(torque_scales) == n):
        raise ProtocolError(f"CAN FD arm TPDO: one velocity, torque and torque scale per position, got "
                            f"{n}, {len(velocities)}, {len(torques)} and {len(torque_scales)}")
    counts = []
    for k, (q, dq, tau, sc) in enumerate(zip(positions, velocities, torques, torque_scales)):
        counts += (_to_count(q, POSITION_SCALE, *_POS_RANGE, f"joint {k + 1} position"),
                   _to_count(dq, VELOCITY_SCALE, *_VEL_RANGE, f"joint {k + 1} velocity"),
                   _to_count(tau, sc, *_TAU_RANGE, f"joint {k + 1} torque"))
    return arm_tpdo_layout(n).struct.pack(*counts, status, counter).ljust(fd_arm_tpdo_length(n), b"\0")


def decode_fd_arm_tpdo(data: bytes, torque_scales: Sequence[float]) -> tuple[JointFeedback, ...]:
    """The joints' feedback of a CAN FD arm TPDO (one :class:`JointFeedback` per joint)."""
    q, dq, tau = decode_fd_arm_tpdo_values(data, torque_scales)
    return tuple(JointFeedback(*v) for v in zip(q, dq, tau))


def decode_fd_arm_tpdo_values(data: bytes, torque_scales: Sequence[float]
                              ) -> tuple[list[float], list[float], list[float]]:
    """Fast path for the master's cycle: (q [rad], dq [rad/s], tau [N m]) of every joint of
    a CAN FD arm TPDO, each a list in joint order; ``torque_scales`` [N m/count] one per
    joint. The length must be the padded one; the padding is not looked at."""
    n = len(torque_scales)
    st = arm_tpdo_layout(n).struct
    if len(data) != fd_arm_tpdo_length(n):
        raise ProtocolError(f"CAN FD arm TPDO of {n} joints: expected {fd_arm_tpdo_length(n)} data bytes, "
                            f"got {len(data)}")
    v = st.unpack_from(data)[:3 * n]
    return ([p * POSITION_SCALE for p in v[0::3]], [d * VELOCITY_SCALE for d in v[1::3]],
            [t * sc for t, sc in zip(v[2::3], torque_scales)])


def encode_ft_tpdo1(force: Sequence[float], status: int) -> bytes:
    """Fx, Fy, Fz [N] and status -> 8 bytes."""
    if len(force) != 3 or not _STATUS_RANGE[0] <= status <= _STATUS_RANGE[1]:
        raise ProtocolError("F/T TPDO1: need 3 force components and a UINT16 status")
    return _FT1.pack(*(_to_count(f, FORCE_SCALE, *_FORCE_RANGE, "force") for f in force), status)


def decode_ft_tpdo1(data: bytes) -> FtForce:
    need_length(data, _FT1.size, "F/T TPDO1")
    fx, fy, fz, st = _FT1.unpack(data)
    return FtForce((fx * FORCE_SCALE, fy * FORCE_SCALE, fz * FORCE_SCALE), st)


def encode_ft_tpdo2(torque: Sequence[float], counter: int) -> bytes:
    """Tx, Ty, Tz [N m] and counter -> 8 bytes."""
    if len(torque) != 3 or not _COUNTER_RANGE[0] <= counter <= _COUNTER_RANGE[1]:
        raise ProtocolError("F/T TPDO2: need 3 torque components and a UINT16 counter")
    return _FT2.pack(*(_to_count(t, FT_TORQUE_SCALE, *_FT_TORQUE_RANGE, "torque") for t in torque), counter)


def decode_ft_tpdo2(data: bytes) -> FtTorque:
    need_length(data, _FT2.size, "F/T TPDO2")
    tx, ty, tz, c = _FT2.unpack(data)
    return FtTorque((tx * FT_TORQUE_SCALE, ty * FT_TORQUE_SCALE, tz * FT_TORQUE_SCALE), c)
