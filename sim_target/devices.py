"""The simulated devices on the bus: what a joint drive and the F/T sensor do with the
plant, and the CAN FD arm hub that sends the joints' feedback in one frame. The CANopen behaviour is the generic slave's (:mod:`drivers.slave`: the CiA 301
node and the CiA 402 drive); here are only the device glue and the SI values it
exchanges with the plant (:class:`JointIO`, :class:`WrenchIO`), encoded into the
dictionary through the codec's scales. Sans I/O: the runner (:mod:`sim_target.runner`)
does the bus.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.protocol import node_kernels as nk
from drivers.protocol import pdo
from drivers.protocol.datatypes import DataType
from drivers.protocol.ds402 import SW_FOLLOWING_ERROR, Ds402State
from drivers.protocol.frame import Frame
from drivers.protocol.nmt import NmtState
from drivers.protocol.od import (
    CONTROLWORD_INDEX, FOLLOWING_ERROR_ACTUAL_INDEX, FOLLOWING_ERROR_OFF, FOLLOWING_ERROR_TIMEOUT_INDEX,
    FOLLOWING_ERROR_WINDOW_INDEX, FT_COUNTER_INDEX, FT_FORCE_INDEX, FT_STATUS_INDEX, FT_TORQUE_INDEX,
    HUB_COUNTER_INDEX, HUB_POSITION_INDEX, HUB_STATUS_INDEX, HUB_TORQUE_INDEX, HUB_VELOCITY_INDEX, MAX_TORQUE_INDEX,
    MAX_VELOCITY_INDEX, MODE_CSP, MODE_CST, MODES_DISPLAY_INDEX, MODES_OF_OPERATION_INDEX,
    POSITION_ACTUAL_INDEX, POSITION_GAIN_INDEX, POSITION_LIMIT_INDEX, STATUSWORD_INDEX, TARGET_POSITION_INDEX,
    TARGET_TORQUE_INDEX, TARGET_TORQUE_PDO_INDEX, TARGET_VELOCITY_INDEX, TORQUE_ACTUAL_INDEX, TORQUE_OFFSET_INDEX,
    TORQUE_PDO_INDEX, VELOCITY_ACTUAL_INDEX, VELOCITY_GAIN_INDEX, VELOCITY_INTEGRAL_INDEX, VELOCITY_OFFSET_INDEX,
    VELOCITY_PDO_INDEX, ImageObjectStore, JointParams, ObjectStore, ft_dictionary, hub_dictionary, joint_dictionary,
)
from drivers.slave.drive import Cia402Drive
from drivers.slave.node import Cia301Node, ctl_property, default_compiled

I16 = DataType.INTEGER16
EMCY_FOLLOWING_ERROR = 0x8611
"""EMCY code of a following error (CiA 402)"""
FORCE_KEYS = tuple((FT_FORCE_INDEX, k) for k in (1, 2, 3))
"""the F/T sensor's Fx, Fy, Fz objects (index, sub-index)"""
TORQUE_KEYS = tuple((FT_TORQUE_INDEX, k) for k in (1, 2, 3))
"""the F/T sensor's Tx, Ty, Tz objects (index, sub-index)"""


# ====================================================================== joint

@dataclass
class JointIO:
    """What a joint node and the plant exchange for one joint (SI units)."""

    q: float = 0.0
    """joint position [rad]"""
    dq: float = 0.0
    """joint velocity [rad/s]"""
    tau_measured: float = 0.0
    """current-derived joint torque [N m]"""
    tau_command: float = 0.0
    """torque the drive is asked to produce [N m]"""
    brake_released: bool = False
    """holding brake open (only in operation enabled)"""
    torque_limited: bool = False
    """the drive could not produce tau_command (current or max-torque limit)"""


def _io_field(col: int, kind=float) -> property:
    """One value of an IO row, as ``kind``."""
    return property(lambda self: kind(self.row[col]), lambda self, v: self.row.__setitem__(col, v))


def _io_vector(col: int) -> property:
    """Three values of an IO row from ``col`` on, as a tuple of floats (a force or a torque)."""
    def get(self) -> tuple[float, float, float]:
        return tuple(float(x) for x in self.row[col:col + 3])

    def put(self, v) -> None:
        self.row[col:col + 3] = v
    return property(get, put)


class BoundJointIO:
    """A :class:`JointIO` whose values are row ``row`` of the plant IO array ``array``
    (float64, ``nk.IO_*`` columns): what the compiled SYNC answer reads (q, dq, the measured
    torque, the limit flag) and writes (the torque command) in place."""

    def __init__(self, array: np.ndarray, row: int):
        self.array, self.index = array, row
        self.row = array[row]

    q = _io_field(nk.IO_Q)
    dq = _io_field(nk.IO_DQ)
    tau_measured = _io_field(nk.IO_TAU_MEASURED)
    tau_command = _io_field(nk.IO_TAU_COMMAND)
    brake_released = _io_field(nk.IO_BRAKE, bool)
    torque_limited = _io_field(nk.IO_LIMITED, bool)


class JointNode(Cia402Drive):
    """A joint drive on the plant: the target torque goes to ``io.tau_command`` (limited by
    0x6072 of the rated torque), the plant's q, dq and current-derived torque come back.

    The target torque of cyclic synchronous torque is 0x6071 (per mille of 0x6076, CiA
    402), what a third-party master maps; 0x2003 is the same target at the finer PDO torque
    scale 0x2000 (0.01 N m a count where 0x6071 has 0.176 N m), which our own master maps
    (also into packed and CAN FD RPDOs). Whichever of the two was written last (SDO or
    RPDO) is the one in force; the other keeps its last value.

    Cyclic synchronous position and velocity are the drive's own loops at each SYNC on the
    plant's q and dq (docs/PROTOCOL.md): csp's position loop (P, 0x2020) makes the velocity
    demand, with the velocity offset 0x60B1 as feed-forward; csv's demand is 0x60FF plus
    0x60B1; both are limited to 0x607F and go through the velocity loop (PI, 0x2021 and
    0x2022, the integral held while the torque is at its limit), plus the torque offset
    0x60B2, limited by 0x6072. csp's target is clamped to 0x607D, and its following error
    beyond 0x6065 for 0x6066 ms is a fault (EMCY 0x8611, statusword bit 13). These modes
    take the Python path (the kernel answers cst only)."""

    _torque_src = ctl_property(nk.C_TORQUE_SRC, doc="the target in force: 0 = 0x2003, 1 = 0x6071")
    _clamped = ctl_property(nk.C_CLAMPED, doc="the last command was clamped by 0x6072 (statusword bit 11)")

    def __init__(self, node_id: int, params: JointParams, io: JointIO | BoundJointIO, *, period_ns: int,
                 realtime: bool = False, fd: bool = False, compiled: bool | None = None):
        """``compiled`` (default: unless ``HIL_REFERENCE_PATH=1``): the PDO objects and 0x6072 in
        a process image; the kernel answers its SYNCs in a group with a :class:`BoundJointIO`."""
        self.io = io
        compiled = default_compiled() if compiled is None else compiled
        od = joint_dictionary(params)
        store = ImageObjectStore(od, node_id, extra=((MAX_TORQUE_INDEX, 0),)) if compiled else ObjectStore(od, node_id)
        super().__init__(node_id, store, realtime=realtime, fd=fd, compiled=compiled)
        self.params = params
        self.period_ns = period_ns
        self.torque_scale = params.torque_scale
        """PDO torque scale [N m/count] (0x2000)"""
        self._rated_torque = params.rated_torque
        """0x6076 [N m] (the params are frozen)"""
        self._permille_scale = params.rated_torque / 1000
        """N m per count of 0x6077 and 0x6071 (per mille of the rated torque)"""
        self._torque_src = 0
        self._clamped = 0
        self._loop_on = False
        """csp/csv: the loops run (operation enabled); their state is the following"""
        self._integral = 0.0
        """the velocity loop's integral [N m]"""
        self._loop_sync = -1
        """the SYNC count the loops last integrated at (an asynchronous RPDO does not integrate)"""
        self._target_written = False
        """0x607A written since the drive last left csp operation (else csp starts at the actual position)"""
        self._fe_since = None
        """the SYNC count from which the following error has been beyond the window (None: inside)"""
        self._following_error = False
        """the fault in force is a following error (statusword bit 13 until the fault reset)"""
        self.store.on_write(TARGET_TORQUE_PDO_INDEX, 0, lambda e, v: setattr(self, "_torque_src", 0))
        self.store.on_write(TARGET_TORQUE_INDEX, 0, lambda e, v: setattr(self, "_torque_src", 1))
        self.store.on_write(TARGET_POSITION_INDEX, 0, lambda e, v: setattr(self, "_target_written", True))

    def on_power_state(self) -> None:
        self.io.brake_released = self.state.brake_released
        if not self.state.brake_released:
            self.io.tau_command = 0.0
        enabled = self.state is Ds402State.OPERATION_ENABLED
        if enabled and not self._loop_on:
            self._start_loops(0.0)
        elif not enabled and self._loop_on:
            self._loop_on = False
            self._target_written = False
        if self.state is Ds402State.SWITCH_ON_DISABLED:
            self._following_error = False  # a fault reset (or a fault it never was)

    def on_mode(self, old: int, new: int) -> None:
        if old == MODE_CSP:
            self._target_written = False
        if self._loop_on:  # bumpless: the integral takes the torque the drive produced
            self._start_loops(self.io.tau_command - self.store.get(TORQUE_OFFSET_INDEX) * self._permille_scale)

    def _start_loops(self, integral: float) -> None:
        """csp/csv start (operation enabled, or a switch into them): csp without a target
        position written holds the actual position."""
        self._loop_on = True
        self._integral = integral
        self._fe_since = None
        if self.store.get(MODES_DISPLAY_INDEX) == MODE_CSP and not self._target_written:
            self.store.set(TARGET_POSITION_INDEX, 0, pdo.joint_sample_counts(
                self.io.q, 0.0, 0.0, self.torque_scale, self._permille_scale)[0])

    def mode_status(self) -> int:
        in_fault = self.state in (Ds402State.FAULT, Ds402State.FAULT_REACTION_ACTIVE)
        return SW_FOLLOWING_ERROR if self._following_error and in_fault else 0

    def internal_limit(self) -> bool:
        return bool(self.io.torque_limited or self._clamped)

    def on_boot(self, now_ns: int) -> None:
        self._torque_src = 0
        self._clamped = 0
        self._loop_on = self._target_written = self._following_error = False
        super().on_boot(now_ns)

    def _apply_rpdo_values(self, values) -> None:
        values = list(values)
        super()._apply_rpdo_values(values)
        for e, _ in values:  # the later of the two target torques is the one in force
            if e.index == TARGET_TORQUE_PDO_INDEX:
                self._torque_src = 0
            elif e.index == TARGET_TORQUE_INDEX:
                self._torque_src = 1
            elif e.index == TARGET_POSITION_INDEX:
                self._target_written = True

    def _kernel_ready(self) -> bool:
        """Also: in cyclic synchronous torque (the kernel's; csp and csv are Python's)."""
        return (super()._kernel_ready() and self._cyc[nk.C_IO_ROW] >= 0
                and self.store.get(MODES_DISPLAY_INDEX) == MODE_CST)

    def kernel_device(self, group_index: dict):
        """The joint's step (``nk.K_JOINT``) on its IO row, when its IO is a row of the group's array."""
        slot = self.store.slot
        keys = {nk.J_TARGET: TARGET_TORQUE_PDO_INDEX, nk.J_MAX_TORQUE: MAX_TORQUE_INDEX,
                nk.J_POS: POSITION_ACTUAL_INDEX, nk.J_VEL: VELOCITY_ACTUAL_INDEX, nk.J_VEL16: VELOCITY_PDO_INDEX,
                nk.J_TAU: TORQUE_PDO_INDEX, nk.J_PERMILLE: TORQUE_ACTUAL_INDEX, nk.J_STATUS: STATUSWORD_INDEX,
                nk.J_CW: CONTROLWORD_INDEX, nk.J_MODE: MODES_OF_OPERATION_INDEX, nk.J_TARGET_CIA: TARGET_TORQUE_INDEX}
        fields = {nk.C_SLOTS + j: slot[index, 0] for j, index in keys.items()}
        fields[nk.C_IO_ROW] = self.io.index if isinstance(self.io, BoundJointIO) else -1
        consts = {nk.F_RATED: self._rated_torque, nk.F_TORQUE_SCALE: self.torque_scale,
                  nk.F_PERMILLE_SCALE: self._permille_scale, nk.F_POSITION_SCALE: pdo.POSITION_SCALE,
                  nk.F_VELOCITY_SCALE: pdo.VELOCITY_SCALE}
        return nk.K_JOINT, fields, consts, []

    def apply_target(self) -> None:
        if self.state is not Ds402State.OPERATION_ENABLED:
            self.io.tau_command = 0.0
            self._clamped = 0
            return
        get = self.store.get
        limit = self._rated_torque * min(get(MAX_TORQUE_INDEX), 1000) / 1000.0
        if get(MODES_DISPLAY_INDEX) != MODE_CST:
            tau = self._loops(limit)
            if self.state is not Ds402State.OPERATION_ENABLED:  # the loops' fault (following error)
                self._clamped = 0
                return
        elif self._torque_src:
            tau = get(TARGET_TORQUE_INDEX) * self._permille_scale
        else:
            tau = pdo.torque_from_counts(get(TARGET_TORQUE_PDO_INDEX), self.torque_scale)
        self._clamped = 1 if tau < -limit or tau > limit else 0
        self.io.tau_command = -limit if tau < -limit else limit if tau > limit else tau

    def _loops(self, limit: float) -> float:
        """csp / csv: the torque demand of the drive's loops (before the limit ``limit``);
        at a SYNC the integral steps and csp's following error is watched."""
        get, io = self.store.get, self.io
        at_sync = self._loop_sync != self.sync_count
        self._loop_sync = self.sync_count
        vmax = get(MAX_VELOCITY_INDEX) * pdo.VELOCITY_SCALE
        lo, hi = get(POSITION_LIMIT_INDEX, 1), get(POSITION_LIMIT_INDEX, 2)
        v_off = get(VELOCITY_OFFSET_INDEX) * pdo.VELOCITY_SCALE
        if get(MODES_DISPLAY_INDEX) == MODE_CSP:
            target = min(max(get(TARGET_POSITION_INDEX), lo), hi)  # the software position limits
            error = target * pdo.POSITION_SCALE - io.q
            v_ref = get(POSITION_GAIN_INDEX) * 1e-3 * error + v_off
            if at_sync:
                self._watch_following_error(round(error / pdo.POSITION_SCALE))
        else:
            v_ref = get(TARGET_VELOCITY_INDEX) * pdo.VELOCITY_SCALE + v_off
            if (io.q >= hi * pdo.POSITION_SCALE and v_ref > 0) or (io.q <= lo * pdo.POSITION_SCALE and v_ref < 0):
                v_ref = 0.0  # at a software position limit: no further out
        v_ref = min(max(v_ref, -vmax), vmax)
        ev = v_ref - io.dq
        tau = get(VELOCITY_GAIN_INDEX) * 1e-3 * ev + self._integral + get(TORQUE_OFFSET_INDEX) * self._permille_scale
        if at_sync and not (tau > limit and ev > 0) and not (tau < -limit and ev < 0):
            self._integral += get(VELOCITY_INTEGRAL_INDEX) * 1e-3 * ev * self.period_ns * 1e-9
        return tau

    def _watch_following_error(self, error: int) -> None:
        """csp at a SYNC: 0x60F4; beyond the window 0x6065 for the time 0x6066 or longer: fault."""
        self.store.set(FOLLOWING_ERROR_ACTUAL_INDEX, 0, max(-0x8000_0000, min(error, 0x7FFF_FFFF)))
        window = self.store.get(FOLLOWING_ERROR_WINDOW_INDEX)
        if window == FOLLOWING_ERROR_OFF or abs(error) <= window:
            self._fe_since = None
            return
        if self._fe_since is None:
            self._fe_since = self.sync_count
        if (self.sync_count - self._fe_since) * self.period_ns >= self.store.get(FOLLOWING_ERROR_TIMEOUT_INDEX) * 1_000_000:
            self._following_error = True
            self.fault(EMCY_FOLLOWING_ERROR, self._last_sync_ns or 0, error.to_bytes(4, "little", signed=True))

    def sample(self) -> None:
        """Copy the plant's joint state into the dictionary (saturated to the object ranges)."""
        io = self.io
        # 0x6077 in CiA units: per mille of the rated torque
        pos, vel, vel16, tau, permille = pdo.joint_sample_counts(io.q, io.dq, io.tau_measured, self.torque_scale,
                                                                self._permille_scale)
        self.store.set_many({(POSITION_ACTUAL_INDEX, 0): pos, (VELOCITY_ACTUAL_INDEX, 0): vel,
                             (VELOCITY_PDO_INDEX, 0): vel16, (TORQUE_PDO_INDEX, 0): tau,
                             (TORQUE_ACTUAL_INDEX, 0): permille})
        self._publish_internal_limit()


# ====================================================================== F/T sensor

@dataclass
class WrenchIO:
    """What the plant gives the F/T node: the wrench the environment exerts on the robot,
    in the sensor (= end-effector) frame, SI units, noise and offset included."""

    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    status: int = 0


class BoundWrenchIO:
    """A :class:`WrenchIO` whose values are row ``row`` of the plant IO array ``array``
    (float64: force ``nk.IO_FORCE``.., torque ``nk.IO_TORQUE``.., status ``nk.IO_STATUS``)."""

    def __init__(self, array: np.ndarray, row: int):
        self.array, self.index = array, row
        self.row = array[row]

    force = _io_vector(nk.IO_FORCE)
    torque = _io_vector(nk.IO_TORQUE)
    status = _io_field(nk.IO_STATUS, int)


class FtNode(Cia301Node):
    """The force/torque sensor node (node 16 by default)."""

    samples = property(lambda self: self._cyc[nk.C_SAMPLES], lambda self, v: self._cyc.__setitem__(nk.C_SAMPLES, v),
                       doc="the sample counter (0x2103, wraps at 16 bits)")

    def __init__(self, node_id: int, io: WrenchIO | BoundWrenchIO, *, realtime: bool = False, fd: bool = False,
                 compiled: bool | None = None, serial_number: int | None = None):
        compiled = default_compiled() if compiled is None else compiled
        store = (ImageObjectStore if compiled else ObjectStore)(ft_dictionary(), node_id)
        self.io = io
        super().__init__(node_id, store, realtime=realtime, fd=fd, compiled=compiled, serial_number=serial_number)
        self.samples = 0

    def _kernel_ready(self) -> bool:
        return super()._kernel_ready() and self._cyc[nk.C_IO_ROW] >= 0

    def kernel_device(self, group_index: dict):
        """The F/T step (``nk.K_WRENCH``) on its IO row, when its IO is a row of the group's array."""
        slot = self.store.slot
        keys = [*FORCE_KEYS, *TORQUE_KEYS, (FT_STATUS_INDEX, 0), (FT_COUNTER_INDEX, 0)]
        fields = {nk.C_SLOTS + nk.W_FX + i: slot[k] for i, k in enumerate(keys)}
        fields[nk.C_IO_ROW] = self.io.index if isinstance(self.io, BoundWrenchIO) else -1
        return nk.K_WRENCH, fields, {nk.F_FORCE_SCALE: pdo.FORCE_SCALE, nk.F_FT_TORQUE_SCALE: pdo.FT_TORQUE_SCALE}, []

    def on_sync(self, now_ns: int) -> list[Frame]:
        self.samples = (self.samples + 1) & 0xFFFF
        sat, (fx, fy, fz), (tx, ty, tz) = pdo.saturated_counts, self.io.force, self.io.torque
        (kfx, kfy, kfz), (ktx, kty, ktz) = FORCE_KEYS, TORQUE_KEYS
        self.store.set_many({
            kfx: sat(fx, pdo.FORCE_SCALE, I16), kfy: sat(fy, pdo.FORCE_SCALE, I16), kfz: sat(fz, pdo.FORCE_SCALE, I16),
            ktx: sat(tx, pdo.FT_TORQUE_SCALE, I16), kty: sat(ty, pdo.FT_TORQUE_SCALE, I16),
            ktz: sat(tz, pdo.FT_TORQUE_SCALE, I16),
            (FT_STATUS_INDEX, 0): self.io.status, (FT_COUNTER_INDEX, 0): self.samples})
        return []


# ====================================================================== CAN FD arm hub

class HubNode(Cia301Node):
    """The CAN FD arm hub (``bus.fd_arm_tpdo``, node 32 by default): the arm's gateway, a
    CANopen device of its own (NMT, heartbeat, boot-up, SDO server, its dictionary
    :func:`drivers.protocol.od.hub_dictionary`) on the arm's internal backplane to its
    joints. At each SYNC it takes every joint's values as the joint sampled them at that
    SYNC (the joint TPDO1's objects 0x6064, 0x2001, 0x2002, in their counts) and sends
    them in its one CAN FD TPDO1. The backplane is the joints' dictionaries: the arm hands
    the SYNC to the joints before the hub (:class:`sim_target.arm.SimArm`)."""

    def __init__(self, node_id: int, joints: list[JointNode], *, device_name: str, realtime: bool = False,
                 compiled: bool | None = None):
        compiled = default_compiled() if compiled is None else compiled
        od = hub_dictionary([j.node_id for j in joints], device_name)
        super().__init__(node_id, (ImageObjectStore if compiled else ObjectStore)(od, node_id), realtime=realtime,
                         fd=True, compiled=compiled)
        self.joints = joints
        self._joint_syncs = [j.sync_count for j in joints]
        """each joint's SYNC count at the hub's last sample: a joint sampled at this SYNC has
        counted it (and is operational); one stopped or off the backplane has not"""

    def _kernel_ready(self) -> bool:
        return super()._kernel_ready() and self._cyc[nk.C_KIND] == nk.K_HUB

    def kernel_device(self, group_index: dict):
        """The backplane (``nk.K_HUB``): each joint's sampled 0x6064, 0x2001, 0x2002 copied into
        the hub's arrays; the joints must be in the group (before the hub)."""
        if any(j not in group_index or group_index[j] > group_index[self] for j in self.joints):
            return nk.K_GENERIC, {}, {}, []  # not all its joints before it: the Python path
        slot, copies = self.store.slot, []
        for k, j in enumerate(self.joints, 1):
            js = j.store.slot
            copies += [(slot[HUB_POSITION_INDEX, k], group_index[j], js[POSITION_ACTUAL_INDEX, 0]),
                       (slot[HUB_VELOCITY_INDEX, k], group_index[j], js[VELOCITY_PDO_INDEX, 0]),
                       (slot[HUB_TORQUE_INDEX, k], group_index[j], js[TORQUE_PDO_INDEX, 0])]
        # a SYNC the kernel answers, every joint answered before the hub (all operational): all fresh
        fields = {nk.C_SLOTS + nk.H_STATUS: slot[HUB_STATUS_INDEX, 0],
                  nk.C_SLOTS + nk.H_COUNTER: slot[HUB_COUNTER_INDEX, 0],
                  nk.C_SLOTS + nk.H_ALL_FRESH: (1 << len(self.joints)) - 1}
        return nk.K_HUB, fields, {}, copies

    def on_sync(self, now_ns: int) -> list[Frame]:
        store, fresh = self.store, 0
        for k, j in enumerate(self.joints, 1):  # the backplane: the values the joint sampled at this SYNC
            js = j.store
            store.set(HUB_POSITION_INDEX, k, js.get(POSITION_ACTUAL_INDEX))
            store.set(HUB_VELOCITY_INDEX, k, js.get(VELOCITY_PDO_INDEX))
            store.set(HUB_TORQUE_INDEX, k, js.get(TORQUE_PDO_INDEX))
            count = j.sync_count
            if j.nmt is NmtState.OPERATIONAL and count != self._joint_syncs[k - 1]:
                fresh |= 1 << (k - 1)
            self._joint_syncs[k - 1] = count
        store.set(HUB_STATUS_INDEX, 0, fresh)
        store.set(HUB_COUNTER_INDEX, 0, (store.get(HUB_COUNTER_INDEX) + 1) & 0xFF)
        return []
