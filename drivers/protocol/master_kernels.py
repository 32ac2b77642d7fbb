"""The master's cyclic PDOs compiled (numba): one call decodes a cycle's received TPDOs
into the arm's state arrays, one call encodes the cycle's torque RPDOs. No I/O.

The byte layouts are the PDO codec's (:mod:`drivers.protocol.pdo`, derived from the object
dictionary's mappings; docs/PROTOCOL.md): the encode's per-joint offsets are arrays built
from them (:func:`classic_layout` ..), the decode's offsets are this module's constants
taken from them, compiled in, and checked against the codec's bytes when this module is
imported (a cache compiled for another layout is compiled again). The scales are passed
in, never read here as globals, so that the on-disk cache cannot keep an old one; the
codec stays the reference that the tests compare these kernels with, and the source of
every error message (:mod:`drivers.master.cyclic` re-encodes a refused frame through it). Why compiled: in interpreted Python each TPDO's decode and each RPDO's
encode cost ~1 us of calls for nanoseconds of arithmetic (docs/ARCHITECTURE.md, "Compiled
kernels").

Received frames are *events*: the master copies each TPDO's data into one row of a byte
buffer (:data:`ROW` bytes: the slot, then the data, whose length it has checked) in the
order they came, and :func:`decode_tpdos` applies them in that order, so that the rules
that depend on order (a second TPDO of one slot in a cycle is a duplicate, a position step
is measured from the value before it) are the reference path's. Slots, in a driver of ``n`` joints:
joint ``i``'s TPDO1 ``i``; the F/T TPDO1 ``n``, its TPDO2 ``n + 1``; the CAN FD arm hub's
TPDO ``n + 2``; joint ``j``'s TPDO2 (statusword) ``n + 3 + j``.
"""
from __future__ import annotations

import numpy as np
from numba import njit, types

from drivers.protocol import pdo
from drivers.protocol.datatypes import DataType
from drivers.protocol.frame import fd_padded

ROW = 65
"""bytes per received event: the slot (one byte), then up to 64 data bytes (CAN FD)"""
EVENTS = 64
"""events buffered before they are decoded (the master decodes earlier when they fill)"""
DUPLICATE, JUMP, STATUSWORD = 1, 2, 4
"""an event's flags (:func:`decode_tpdos`): a second TPDO of its slot since the epoch
began, a position step beyond a joint's jump limit, a statusword decoded"""
FIXED_SCALES = (pdo.POSITION_SCALE, pdo.VELOCITY_SCALE, pdo.FORCE_SCALE, pdo.FT_TORQUE_SCALE)
"""the codec's fixed scales, the last four of :func:`decode_tpdos`'s ``params``: rad, rad/s, N, N m per count"""
NO_CONTROLWORD = -1
"""a layout's controlword offset for a joint whose frame carries none (packed RPDOs)"""


# --------------------------------------------------------------------------- the codec's layouts

_I16, _I32, _U16 = DataType.INTEGER16, DataType.INTEGER32, DataType.UNSIGNED16
_KERNEL_TYPES = {
    "joint TPDO1 (position, velocity, torque)": (pdo.JOINT_TPDO1.dtypes, (_I32, _I16, _I16)),
    "joint TPDO2 (statusword)": (pdo.JOINT_TPDO2.dtypes[:1], (_U16,)),
    "F/T TPDO1 (force)": (pdo.FT_TPDO1.dtypes[:3], (_I16,) * 3),
    "F/T TPDO2 (torque)": (pdo.FT_TPDO2.dtypes[:3], (_I16,) * 3),
    "joint RPDO1 (controlword, target torque)": (pdo.JOINT_RPDO1.dtypes, (_U16, _I16)),
    "packed RPDO (target torque)": (pdo.PACKED_TORQUE.dtypes, (_I16,)),
}
for _what, (_mapped, _read) in _KERNEL_TYPES.items():
    if tuple(_mapped) != _read:
        raise ValueError(f"master kernels: the {_what} maps {[dt.name for dt in _mapped]}, the compiled decode "
                         f"and encode read and write {[dt.name for dt in _read]}: adapt this module's kernels")

POS_AT, VEL_AT, TAU_AT = pdo.JOINT_TPDO1.offsets
"""the joint TPDO1's position, velocity and torque offsets [bytes] (also of each joint's
slot of the arm hub's TPDO, whose layout the codec checks is the joint TPDO1's)"""
JOINT_BYTES = pdo.JOINT_TPDO1.size
"""bytes of one joint's feedback (a joint TPDO1, a slot of the arm TPDO)"""
FORCE_AT = pdo.FT_TPDO1.offsets[:3]
"""Fx, Fy, Fz offsets in the F/T TPDO1 [bytes]"""
FT_TORQUE_AT = pdo.FT_TPDO2.offsets[:3]
"""Tx, Ty, Tz offsets in the F/T TPDO2 [bytes]"""
HUB_STATUS_AT = pdo.FD_ARM_TPDO_STATUS_AT
"""per joint of the arm hub's TPDO: its joint sample status byte is at ``HUB_STATUS_AT * n`` [bytes]"""
STATUSWORD_AT = pdo.JOINT_TPDO2.offsets[0]
"""the statusword's offset in the joint TPDO2 [bytes]"""
CONTROLWORD_AT, TARGET_AT = pdo.JOINT_RPDO1.offsets
"""the controlword's and target torque's offsets in a joint RPDO1 (and in each joint's slot
of the CAN FD arm RPDO) [bytes]"""

_U8 = types.Array(types.uint8, 1, "C")
_F64 = types.Array(types.float64, 1, "C")
_I64 = types.Array(types.int64, 1, "C")


# --------------------------------------------------------------------------- typed layouts

def awaited_slots(n_joints: int) -> int:
    """The slots below this one are TPDOs a cycle can wait for (the joints' TPDO1, the F/T
    TPDOs, the arm hub's); joint ``j``'s statusword is slot ``awaited_slots(n) + j``."""
    return n_joints + 3


def slot_lengths(n_joints: int, hub: bool) -> tuple[int, ...]:
    """The data length [bytes] of each slot's TPDO (module docstring: the slots), as the
    codec's decoders require it: joint TPDO1 and the F/T TPDOs 8, the arm hub's TPDO its
    padded length (``hub``; 0 without one: no such frame is taken), a joint TPDO2 4."""
    hub_len = pdo.fd_arm_tpdo_length(n_joints) if hub else 0
    return ((JOINT_BYTES,) * n_joints + (pdo.FT_TPDO1.size, pdo.FT_TPDO2.size, hub_len)
            + (pdo.JOINT_TPDO2.size,) * n_joints)


def classic_layout(n_joints: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """Joint RPDO1 (controlword UINT16, target torque INT16): one 4-byte frame per joint.
    Returns (per joint: frame, torque offset, controlword offset), the frames' lengths."""
    layout = np.array([(j, TARGET_AT, CONTROLWORD_AT) for j in range(n_joints)], np.int64)
    return layout.reshape(n_joints, 3), (pdo.JOINT_RPDO1.size,) * n_joints


def packed_layout(n_joints: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """Packed torque RPDOs: up to 4 INT16 torques per frame in joint order, no
    controlword (:func:`drivers.protocol.pdo.encode_packed_torques`)."""
    per, size = pdo.PACKED_MAX_JOINTS, pdo.PACKED_TORQUE.size
    layout = np.array([(j // per, size * (j % per), NO_CONTROLWORD) for j in range(n_joints)], np.int64)
    return layout.reshape(n_joints, 3), tuple(size * min(per, n_joints - per * f) for f in range(-(-n_joints // per)))


def fd_layout(n_joints: int) -> tuple[np.ndarray, tuple[int, ...]]:
    """The CAN FD arm RPDO: per joint controlword UINT16 + torque INT16 at 4 j, zero
    padding to the FD length (:func:`drivers.protocol.pdo.encode_fd_arm_rpdo`)."""
    step = pdo.JOINT_RPDO1.size
    layout = np.array([(0, step * j + TARGET_AT, step * j + CONTROLWORD_AT) for j in range(n_joints)], np.int64)
    return layout.reshape(n_joints, 3), (pdo.fd_arm_rpdo_length(n_joints),)


# --------------------------------------------------------------------------- decode

@njit(types.int64(_U8, types.int64), cache=True, nogil=True)
def _i16(b, o):
    v = np.int64(b[o]) | np.int64(b[o + 1]) << 8
    return v - 0x10000 if v >= 0x8000 else v


@njit(types.int64(_U8, types.int64), cache=True, nogil=True)
def _i32(b, o):
    v = np.int64(b[o]) | np.int64(b[o + 1]) << 8 | np.int64(b[o + 2]) << 16 | np.int64(b[o + 3]) << 24
    return v - 0x1_0000_0000 if v >= 0x8000_0000 else v


@njit(types.int64(_U8, types.int64, types.int64, _F64, _F64, _I64, _I64, _I64), cache=True, nogil=True)
def decode_tpdos(raw, fill, epoch, params, state, seen, statuswords, flags):
    """Apply the received TPDOs in the first ``fill`` bytes of ``raw`` (rows of :data:`ROW`),
    in order, to ``state`` (q [rad], dq [rad/s], tau [N m] of the n joints, then the F/T
    force [N] and torque [N m]: 3 n + 6) and ``statuswords`` (n); ``params``: each joint's
    torque scale [N m/count], each joint's jump limit [rad], then :data:`FIXED_SCALES` (2 n + 4).

    A joint TPDO1 or the hub's TPDO sets q, dq, tau of its joint(s); flagged
    :data:`DUPLICATE` if its slot was seen in this ``epoch`` already (``seen`` holds each
    awaited slot's last epoch), :data:`JUMP` if a position moved more than its joint's
    limit from the value before (the hub: once per frame); the value is used either way.
    The hub's TPDO also marks each joint its sample status calls fresh as seen (joint
    ``j``'s slot ``j``, which no joint TPDO1 uses with the hub): the master's stale rule.
    The F/T TPDOs set force or torque; a joint TPDO2 its statusword (flagged
    :data:`STATUSWORD`). Writes each event's flags to ``flags``; returns them OR-ed."""
    n = statuswords.shape[0]
    pos_scale, vel_scale, force_scale, torque_scale = params[2 * n:2 * n + 4]
    any_flags = 0
    for e in range(fill // ROW):
        o = e * ROW
        slot = np.int64(raw[o])
        d = o + 1
        f = 0
        if slot < n or slot == n + 2:
            if seen[slot] == epoch:
                f |= DUPLICATE
            seen[slot] = epoch
            first, count = (slot, 1) if slot < n else (0, n)
            jumped = False
            for j in range(first, first + count):
                b = d + JOINT_BYTES * (j - first)
                q = _i32(raw, b + POS_AT) * pos_scale
                jumped |= abs(q - state[j]) > params[n + j]
                state[j] = q
                state[n + j] = _i16(raw, b + VEL_AT) * vel_scale
                state[2 * n + j] = _i16(raw, b + TAU_AT) * params[j]
            if jumped:
                f |= JUMP
            if slot == n + 2:  # the hub's joint sample status: a fresh joint's slot is seen
                status = np.int64(raw[d + HUB_STATUS_AT * n])
                for j in range(n):
                    if status >> j & 1:
                        seen[j] = epoch
        elif slot == n:
            for k in range(3):
                state[3 * n + k] = _i16(raw, d + FORCE_AT[k]) * force_scale
        elif slot == n + 1:
            for k in range(3):
                state[3 * n + 3 + k] = _i16(raw, d + FT_TORQUE_AT[k]) * torque_scale
        else:
            statuswords[slot - n - 3] = np.int64(raw[d + STATUSWORD_AT]) | np.int64(raw[d + STATUSWORD_AT + 1]) << 8
            f |= STATUSWORD
        flags[e] = f
        any_flags |= f
    return any_flags


# --------------------------------------------------------------------------- encode

@njit(types.int64(types.Array(types.float64, 1, "A"), types.int64, _F64, types.Array(types.int64, 2, "C"),
                  types.Array(types.uint8, 2, "C")), cache=True, nogil=True)
def encode_torques(tau, controlword, scales, layout, out):
    """Encode the target torques ``tau`` [N m] at ``scales`` [N m/count] (INT16, rounded
    half to even as the codec's ``round``) and ``controlword`` (UINT16, checked by the
    caller) into the rows of ``out`` per ``layout`` (per joint: frame, torque offset,
    controlword offset or :data:`NO_CONTROLWORD`). Returns -1, or the first frame a
    torque does not fit (not finite, or beyond -0x8000..0x7FFF counts); the frames
    before it are complete."""
    for j in range(tau.shape[0]):
        x = tau[j]
        if not np.isfinite(x):
            return layout[j, 0]
        count = np.rint(x / scales[j])
        if not -0x8000 <= count <= 0x7FFF:
            return layout[j, 0]
        v = np.int64(count) & 0xFFFF
        row, t, cw = layout[j, 0], layout[j, 1], layout[j, 2]
        out[row, t] = v & 0xFF
        out[row, t + 1] = v >> 8
        if cw != NO_CONTROLWORD:
            out[row, cw] = controlword & 0xFF
            out[row, cw + 1] = controlword >> 8
    return -1


def entry_point(kernel):
    """The compiled function of a kernel's one signature, called without the dispatcher's
    typing of every argument (~0.2-0.5 us a call): for a caller whose arguments are the
    typed arrays it built once for that signature. No compile can follow a call."""
    (signature,) = kernel.signatures
    return kernel.overloads[signature].entry_point


# --------------------------------------------------------------------------- the cache holds this layout

def _decoded(frames) -> tuple[list[float], list[int], list[int]]:
    """State, statuswords and the seen epochs :func:`decode_tpdos` makes of ``frames``
    ((slot, data), two joints, every scale 1: the counts; epoch 0, -1 unseen)."""
    raw = np.zeros(EVENTS * ROW, np.uint8)
    for e, (slot, data) in enumerate(frames):
        raw[e * ROW] = slot
        raw[e * ROW + 1:e * ROW + 1 + len(data)] = np.frombuffer(data, np.uint8)
    state, statuswords = np.zeros(3 * 2 + 6), np.zeros(2, np.int64)
    params = np.array([1.0, 1.0, np.inf, np.inf, 1.0, 1.0, 1.0, 1.0])
    seen = np.full(awaited_slots(2), -1, np.int64)
    decode_tpdos(raw, len(frames) * ROW, 0, params, state, seen, statuswords, np.zeros(EVENTS, np.int64))
    return state.tolist(), statuswords.tolist(), seen.tolist()


def decodes_the_codecs_bytes() -> bool:
    """Whether the loaded :func:`decode_tpdos` reads the codec's bytes (a joint's TPDO1 and
    TPDO2, the F/T TPDOs, the arm hub's TPDO) to the counts they were packed from. Its
    offsets are compiled in: a cache compiled before the dictionary's mappings changed
    would not (the on-disk cache is keyed by this file's text only)."""
    cyclic = _decoded(((0, pdo.JOINT_TPDO1.struct.pack(123_456, -321, 77)),
                       (2, pdo.FT_TPDO1.struct.pack(11, -22, 33, 5)), (3, pdo.FT_TPDO2.struct.pack(-44, 55, -66, 7)),
                       (5, pdo.JOINT_TPDO2.struct.pack(0x1237, 0, 10))))
    hub = _decoded(((4, fd_padded(pdo.arm_tpdo_layout(2).struct.pack(-7, 8, -9, 10, -11, 12, 0b10, 9))),))
    return (cyclic == ([123_456, 0, -321, 0, 77, 0, 11, -22, 33, -44, 55, -66], [0x1237, 0], [0, -1, -1, -1, -1])
            and hub == ([-7, 10, 8, -11, -9, 12] + [0] * 6, [0, 0], [-1, 0, -1, -1, 0]))


if not decodes_the_codecs_bytes():
    decode_tpdos.recompile()  # the on-disk cache was compiled for other offsets
    if not decodes_the_codecs_bytes():
        raise RuntimeError("master kernels: decode_tpdos does not read the codec's PDO layouts "
                           "(drivers.protocol.pdo); adapt drivers/protocol/master_kernels.py")
