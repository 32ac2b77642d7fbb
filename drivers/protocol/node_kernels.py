"""The slave nodes' SYNC answer, compiled (numba): every node's latched RPDO values applied,
the device sampled and every due synchronous TPDO packed to bytes, in one call per SYNC.

The nodes' PDO-mappable objects live in a process image (an int64 row per node, kept by
:class:`drivers.protocol.od.ImageObjectStore`); the TPDO mappings are compiled to rows of
image slots and wire types (:func:`tpdo_row`) whenever a mapping, COB-ID or transmission
type changes. What the kernels do is what the Python path does (``drivers.slave``,
``sim_target.devices``), to the bit: the same float operations in the same order (no
fastmath), round half to even as Python's ``round``, the same saturation; the CiA 301/402
services (SDO, NMT, EMCY, the CiA 402 transitions, mapping) stay Python. A SYNC that
needs one of them is refused (:func:`sync_answer` returns -1, nothing changed) and taken
by the Python path. Kernels are cached on disk and called once by the constructors
(:func:`warm`), so that no compile or cache load falls on a SYNC.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from drivers.protocol.datatypes import DataType
from drivers.protocol.frame import fd_frame_length

# ---------------------------------------------------------------- wire types of the image slots
WIRE_CODE = {dt: 2 * dt.size + (dt.int_range[0] < 0) for dt in DataType if dt.is_integer and dt.size <= 4}
"""wire code of each integer type of up to 32 bits a PDO maps (little-endian): 2 * size in
bytes + 1 if signed (the 64-bit types are a plain node's only: the image is int64)"""

# ---------------------------------------------------------------- one node's control row (int64)
C_FAST = 0
"""1: the node's SYNC may be answered by the kernel (set by the Python side when the node's
state allows it: operational, CiA 402 operation enabled, no EMCY pending, no event TPDO)"""
C_SYNC_COUNT, C_EXPECTED, C_PHASE, C_OVERFLOW, C_LAST_SYNC_NS = 1, 2, 3, 4, 5
"""SYNCs received; the next expected counter (-1: none); the phase of the cyclic TPDOs
(the counter); 0x1019; when the last SYNC came (-1: none) [ns]"""
C_LATCH_SEQ, C_NOOP_CW = 6, 7
"""insertion counter of the RPDO latch; the controlword whose latch changes nothing (-1: none)"""
C_KIND, C_IO_ROW, C_SAMPLES = 8, 9, 10
"""device kind (K_*); its row of the plant IO array (-1: none); the F/T sample counter 0x2103"""
C_COPY_START, C_COPY_COUNT = 11, 12
"""the hub's backplane copies: its first row in the copy table, how many"""
C_TORQUE_SRC, C_CLAMPED = 13, 14
"""joint: the target torque in force (0: 0x2003 at the torque scale, 1: 0x6071 per mille of
0x6076, whichever was written last); the last SYNC's command was clamped by 0x6072 (0/1)"""
C_SLOTS = 16
"""from here: the device's image slots (joint: J_*, F/T: W_*)"""
CTL_WIDTH = 32

K_GENERIC, K_JOINT, K_WRENCH, K_HUB = 0, 1, 2, 3
"""device kinds: CiA 301 only; CiA 402 torque drive on the plant; F/T sensor; CAN FD arm hub"""

# joint slots, after C_SLOTS: target torque 0x2003, max torque 0x6072, the sample (0x6064,
# 0x606C, 0x2001, 0x2002, 0x6077), statusword 0x6041, controlword 0x6040, mode 0x6060,
# target torque 0x6071
J_TARGET, J_MAX_TORQUE, J_POS, J_VEL, J_VEL16, J_TAU, J_PERMILLE, J_STATUS, J_CW, J_MODE, J_TARGET_CIA = range(11)
# F/T slots: 0x2100:1..3, 0x2101:1..3, status 0x2102, counter 0x2103
W_FX, W_FY, W_FZ, W_TX, W_TY, W_TZ, W_STATUS, W_COUNTER = range(8)
# hub fields, after C_SLOTS: the slots of its joint sample status 0x2204 and sample counter
# 0x2205, and the status of every joint fresh
H_STATUS, H_COUNTER, H_ALL_FRESH = range(3)

# ---------------------------------------------------------------- plant IO row (float64)
IO_Q, IO_DQ, IO_TAU_MEASURED, IO_LIMITED, IO_TAU_COMMAND, IO_BRAKE = range(6)
"""joint: q [rad], dq [rad/s], measured torque [N m], torque limited (0/1), command [N m], brake open (0/1)"""
IO_FORCE, IO_TORQUE, IO_STATUS = 0, 3, 6
"""F/T: force [N] x3, torque [N m] x3, status"""
IO_WIDTH = 8

# ---------------------------------------------------------------- device constants (float64)
F_RATED, F_TORQUE_SCALE, F_PERMILLE_SCALE, F_POSITION_SCALE, F_VELOCITY_SCALE = range(5)
"""joint: 0x6076 [N m]; N m per count of 0x2002/0x2003 and of 0x6077; rad and rad/s per count"""
F_FORCE_SCALE, F_FT_TORQUE_SCALE = 0, 1
"""F/T: N and N m per count"""
FP_WIDTH = 8

# ---------------------------------------------------------------- one TPDO row (int64)
T_VALID, T_COB, T_TTYPE, T_COUNT, T_SIZE, T_FRAME_LEN, T_HAS_LAST, T_LEFT, T_START = range(9)
"""synchronous and valid (1/0); COB-ID; transmission type 0..240; mapped entries; mapped
bytes; frame length (CAN FD padded); the last sent bytes held (type 0); type n: SYNCs
until due (0: counting starts at the next SYNC, -1: waiting for the SYNC start value); the
SYNC start value (0x1800+n sub 6; 0: none)"""
T_ENTRIES = 10
"""from here: per entry its image slot, then (after MAX_ENTRIES) its wire code"""
MAX_ENTRIES = 64
"""mapping entries of a TPDO (CiA 1301: up to 64 in a CAN FD PDO)"""
TP_WIDTH = T_ENTRIES + 2 * MAX_ENTRIES
TPDOS_PER_NODE = 4
FRAME_BYTES = 64
"""bytes of one output frame slot (the CAN FD maximum)"""


def tpdo_row(row: np.ndarray, cob: int, ttype: int, slots, dtypes, start: int = 0) -> None:
    """Fill one TPDO row: a valid synchronous TPDO on ``cob`` mapping image ``slots`` of
    ``dtypes``, SYNC start value ``start`` (its countdown starts afresh)."""
    row[:] = 0
    size = sum(dt.size for dt in dtypes)
    row[T_VALID], row[T_COB], row[T_TTYPE], row[T_COUNT] = 1, cob & 0x7FF, ttype, len(slots)
    row[T_START] = start
    row[T_SIZE], row[T_FRAME_LEN] = size, fd_frame_length(size)  # up to 8 bytes: the size itself
    for i, (s, dt) in enumerate(zip(slots, dtypes)):
        row[T_ENTRIES + i] = s
        row[T_ENTRIES + MAX_ENTRIES + i] = WIRE_CODE[dt]


# ================================================================ kernels

@njit(cache=True)
def _in_range(v, code) -> bool:
    n = code >> 1
    if code & 1:
        lim = np.int64(1) << (8 * n - 1)
        return -lim <= v < lim
    return 0 <= v < (np.int64(1) << (8 * n))


@njit(cache=True)
def _saturated(x, lo, hi):
    """A quotient saturated to lo..hi, else rounded half to even (Python's ``round``)."""
    if x <= lo:
        return np.int64(lo)
    if x >= hi:
        return np.int64(hi)
    return np.int64(np.rint(x))


@njit(cache=True)
def _counts(value, scale, lo, hi):
    """``codec.saturated_counts``: SI value -> counts at ``scale``, saturated; non-finite 0."""
    if not np.isfinite(value):
        return np.int64(0)
    return _saturated(value / scale, lo, hi)


@njit(cache=True)
def _tpdo_in_range(image, tp) -> bool:
    """Every value a TPDO of ``tp`` maps fits its wire type (else the Python path raises)."""
    for k in range(tp.shape[0]):
        if tp[k, T_VALID]:
            for i in range(tp[k, T_COUNT]):
                if not _in_range(image[tp[k, T_ENTRIES + i]], tp[k, T_ENTRIES + MAX_ENTRIES + i]):
                    return False
    return True


@njit(cache=True)
def sync_due(tp, k, counter) -> bool:
    """Is the cyclic TPDO ``k`` (type n) due at this SYNC (``counter``, 0: none)? CiA 301:
    every n-th SYNC, counted from the first SYNC after its start (entering operational, a
    new configuration); with a SYNC start value s (sub 6, SYNCs with a counter), first at
    the SYNC whose counter is s, then every n-th. Advances its countdown."""
    ttype = tp[k, T_TTYPE]
    start = tp[k, T_START] if counter else 0
    left = tp[k, T_LEFT]
    if left == 0:
        left = -1 if start else ttype
    if left == -1:
        if counter != start:
            tp[k, T_LEFT] = -1
            return False
        left = 1
    left -= 1
    if left:
        tp[k, T_LEFT] = left
        return False
    tp[k, T_LEFT] = ttype
    return True


@njit(cache=True)
def pack_tpdos(image, tp, tp_last, phase, out_data, out_meta, n_out) -> int:
    """Pack the TPDOs of ``tp`` (one node's rows) due at this SYNC (``phase``: its counter,
    0 without one): cyclic type n as :func:`sync_due` says, type 0 only when its bytes
    changed (``tp_last`` holds the last sent). Frames go to ``out_data`` (FRAME_BYTES each,
    zero padded) and ``out_meta`` (COB-ID, offset, length) from frame ``n_out``; returns the
    new frame count, or -(k + 1) if a value of TPDO k does not fit its type (nothing of it
    packed)."""
    for k in range(tp.shape[0]):
        if not tp[k, T_VALID]:
            continue
        ttype = tp[k, T_TTYPE]
        if ttype and not sync_due(tp, k, phase):
            continue
        off = n_out * FRAME_BYTES
        pos = off
        for i in range(tp[k, T_COUNT]):
            v = image[tp[k, T_ENTRIES + i]]
            code = tp[k, T_ENTRIES + MAX_ENTRIES + i]
            if not _in_range(v, code):
                return -(k + 1)
            for b in range(code >> 1):
                out_data[pos] = (v >> (8 * b)) & 0xFF
                pos += 1
        size = tp[k, T_SIZE]
        if ttype == 0 and tp[k, T_HAS_LAST]:
            same = True
            for b in range(size):
                if out_data[off + b] != tp_last[k, b]:
                    same = False
                    break
            if same:
                continue
        for b in range(size):
            tp_last[k, b] = out_data[off + b]
        tp[k, T_HAS_LAST] = 1
        n = tp[k, T_FRAME_LEN]
        for b in range(size, n):
            out_data[off + b] = 0
        out_meta[n_out, 0] = tp[k, T_COB]
        out_meta[n_out, 1] = off
        out_meta[n_out, 2] = n
        n_out += 1
    return n_out


@njit(cache=True)
def _ready(image, ctl, latch_val, latch_first, tp, io, node, counter) -> bool:
    """May ``node``'s answer to a SYNC with ``counter`` be the kernel's? (no side effect)"""
    c = ctl[node]
    if not c[C_FAST] or (c[C_EXPECTED] >= 0 and c[C_EXPECTED] != counter):
        return False  # a Python service, or a lost SYNC (counted by the Python path)
    if c[C_KIND] == K_JOINT:
        for s in range(latch_first.shape[1]):
            if latch_first[node, s]:
                if s == c[C_SLOTS + J_MODE]:
                    return False  # a mode write (0x6060): the Python path checks it
                if s == c[C_SLOTS + J_CW] and latch_val[node, s] != c[C_NOOP_CW]:
                    return False  # a controlword that is not the one holding the state
    elif c[C_KIND] == K_WRENCH:
        st = io[c[C_IO_ROW], IO_STATUS]
        if st != np.floor(st) or not 0 <= st <= 0xFFFF:
            return False
    base = node * TPDOS_PER_NODE
    return _tpdo_in_range(image[node], tp[base:base + TPDOS_PER_NODE])


@njit(cache=True)
def _joint_step(image, c, latch_val, latch_first, io_row, fp, node, now_ns) -> None:
    """CiA 402 ``on_sync`` in operation enabled: the latched RPDO values applied (the
    controlword, a repeat, stored in 0x6040 too), the target torque in force (0x2003 or
    0x6071, the later latched) on the plant (limited by 0x6072 of 0x6076), the plant
    sampled into 0x6064, 0x606C, 0x2001, 0x2002, 0x6077 and statusword bit 11 (internal
    limit: the plant's, or the clamp by 0x6072) set or cleared."""
    img = image[node]
    c[C_LAST_SYNC_NS] = now_ns
    tgt, tgt_cia = c[C_SLOTS + J_TARGET], c[C_SLOTS + J_TARGET_CIA]
    seq_pdo, seq_cia = latch_first[node, tgt], latch_first[node, tgt_cia]
    if seq_pdo or seq_cia:
        c[C_TORQUE_SRC] = 1 if seq_cia > seq_pdo else 0
    for s in range(latch_first.shape[1]):
        if latch_first[node, s]:
            img[s] = latch_val[node, s]
            latch_first[node, s] = 0
    c[C_LATCH_SEQ] = 0
    limit = fp[F_RATED] * min(img[c[C_SLOTS + J_MAX_TORQUE]], 1000) / 1000.0
    if c[C_TORQUE_SRC]:
        tau = img[tgt_cia] * fp[F_PERMILLE_SCALE]
    else:
        tau = img[tgt] * fp[F_TORQUE_SCALE]
    clamped = tau < -limit or tau > limit
    c[C_CLAMPED] = 1 if clamped else 0
    io_row[IO_TAU_COMMAND] = -limit if tau < -limit else limit if tau > limit else tau
    q, dq, t = io_row[IO_Q], io_row[IO_DQ], io_row[IO_TAU_MEASURED]
    p = q / fp[F_POSITION_SCALE] if np.isfinite(q) else 0.0
    v = dq / fp[F_VELOCITY_SCALE] if np.isfinite(dq) else 0.0
    if np.isfinite(t):
        tq, m = t / fp[F_TORQUE_SCALE], t / fp[F_PERMILLE_SCALE]
    else:
        tq, m = 0.0, 0.0
    img[c[C_SLOTS + J_POS]] = _saturated(p, -0x8000_0000, 0x7FFF_FFFF)
    img[c[C_SLOTS + J_VEL]] = _saturated(v, -0x8000_0000, 0x7FFF_FFFF)
    img[c[C_SLOTS + J_VEL16]] = _saturated(v, -0x8000, 0x7FFF)
    img[c[C_SLOTS + J_TAU]] = _saturated(tq, -0x8000, 0x7FFF)
    img[c[C_SLOTS + J_PERMILLE]] = _saturated(m, -0x8000, 0x7FFF)
    sw = c[C_SLOTS + J_STATUS]
    img[sw] = img[sw] | 0x0800 if io_row[IO_LIMITED] != 0.0 or clamped else img[sw] & ~np.int64(0x0800)


@njit(cache=True)
def _wrench_step(img, c, io_row, fp) -> None:
    """F/T ``on_sync``: sample counter, force and torque saturated to INT16, status."""
    c[C_SAMPLES] = (c[C_SAMPLES] + 1) & 0xFFFF
    for a in range(3):
        img[c[C_SLOTS + W_FX + a]] = _counts(io_row[IO_FORCE + a], fp[F_FORCE_SCALE], -0x8000, 0x7FFF)
        img[c[C_SLOTS + W_TX + a]] = _counts(io_row[IO_TORQUE + a], fp[F_FT_TORQUE_SCALE], -0x8000, 0x7FFF)
    img[c[C_SLOTS + W_STATUS]] = np.int64(io_row[IO_STATUS])
    img[c[C_SLOTS + W_COUNTER]] = c[C_SAMPLES]


@njit(cache=True)
def sync_answer(image, ctl, latch_val, latch_first, tp, tp_last, io, fp, copies, out_data, out_meta,
                counter, now_ns) -> int:
    """The SYNC (``counter`` 1..240, at ``now_ns``) answered by every node of the group, in
    node order: the SYNC bookkeeping (count, next counter, phase), the device's step, the
    due TPDOs packed into ``out_data``/``out_meta``; returns the frame count, or -1 if a
    node needs the Python path (then nothing changed: the whole SYNC goes there)."""
    n_nodes = ctl.shape[0]
    if not 1 <= counter <= 240:
        return -1
    for node in range(n_nodes):
        if not _ready(image, ctl, latch_val, latch_first, tp, io, node, counter):
            return -1
    n_out = 0
    for node in range(n_nodes):
        c = ctl[node]
        overflow = c[C_OVERFLOW] if c[C_OVERFLOW] else 240
        c[C_EXPECTED] = 1 if counter >= overflow else counter + 1
        c[C_SYNC_COUNT] += 1
        c[C_PHASE] = counter
        kind = c[C_KIND]
        if kind == K_JOINT:
            _joint_step(image, c, latch_val, latch_first, io[c[C_IO_ROW]], fp[node], node, now_ns)
        elif kind == K_WRENCH:
            _wrench_step(image[node], c, io[c[C_IO_ROW]], fp[node])
        elif kind == K_HUB:
            for r in range(c[C_COPY_START], c[C_COPY_START] + c[C_COPY_COUNT]):
                image[node, copies[r, 0]] = image[copies[r, 1], copies[r, 2]]
            # every joint answered this SYNC before the hub (the kernel runs only when all are
            # ready, so operational): all fresh; the sample counter counts the SYNC
            image[node, c[C_SLOTS + H_STATUS]] = c[C_SLOTS + H_ALL_FRESH]
            cs = c[C_SLOTS + H_COUNTER]
            image[node, cs] = (image[node, cs] + 1) & 0xFF
        base = node * TPDOS_PER_NODE
        n_out = pack_tpdos(image[node], tp[base:base + TPDOS_PER_NODE], tp_last[base:base + TPDOS_PER_NODE],
                           counter, out_data, out_meta, n_out)
    return n_out
