"""Devices from an EDS or DCF, served beside the arm's nodes (``python -m sim_target --extra-node``).

``--extra-node FILE[:NODE_ID][:dictionary|:joint=K]``: the device the file describes
(:func:`drivers.protocol.eds_import.load_device_file`: its objects, defaults, access rights,
limits and PDO mappings) as a plain dictionary node, a :class:`drivers.slave.node.Cia301Node`
over an :class:`ObjectStore` of its dictionary: NMT, heartbeat, SDO read/write with the
file's access rights and limits, its TPDOs sent at SYNC or on a change of a mapped value
(as their transmission types say) with the dictionary's values, its RPDOs written into the
dictionary. The node id is ``NODE_ID`` or the DCF's ``[DeviceComissioning] NodeID``.

A CiA 402 drive's file (0x1000's low 16 bits 402) needs one of two options. ``:dictionary``
serves its dictionary without the drive's behaviour. ``:joint=K`` binds it to plant joint K
(1-based) in place of the arm's own joint node K, which is then not served: a
:class:`FileDrive`, the generic CiA 402 drive (:class:`drivers.slave.drive.Cia402Drive`,
the reference path, after the compiled group) over the file's dictionary, in cyclic
synchronous torque (the one mode offered): its target torque 0x6071 is what the plant gets
for joint K, its actual values (0x6064, 0x6063, 0x606C, 0x6077, those the file has) are the
plant's joint K, in the file's units (:class:`DriveUnits`). A file the binding cannot drive
is refused naming what it lacks (:func:`check_drive_file`); see docs/PROTOCOL.md "Devices
from an EDS".
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

from drivers.errors import SdoAbortError
from drivers.protocol.constants import Abort
from drivers.protocol.ds402 import Ds402State
from drivers.protocol.eds_import import PDOS_SERVED, DeviceFile, DeviceFileError, load_device_file
from drivers.protocol.od import (
    CONTROLWORD_INDEX, ERROR_CODE_INDEX, GEAR_RATIO_INDEX, MAX_TORQUE_INDEX, MODE_CST, MODES_DISPLAY_INDEX,
    MODES_OF_OPERATION_INDEX, POSITION_ACTUAL_INDEX, RATED_TORQUE_INDEX, RPDO_MAP_INDEX, STATUSWORD_INDEX,
    SUPPORTED_MODES_INDEX, SYNC_WATCHDOG_INDEX, TARGET_TORQUE_INDEX, TORQUE_ACTUAL_INDEX, TPDO_MAP_INDEX,
    VELOCITY_ACTUAL_INDEX, MappingEntry, ObjectStore,
)
from drivers.protocol.pdo import saturated_counts
from drivers.slave.drive import Cia402Drive
from drivers.slave.node import Cia301Node
from sim_target.devices import JointNode

PROFILE_DRIVE = 402
"""CiA 402 (drives and motion control): 0x1000's low 16 bits"""
DICTIONARY_OPTION = "dictionary"
JOINT_OPTION = "joint="
ENCODER_RESOLUTION_INDEX = 0x608F
"""position encoder resolution: sub 1 encoder increments per sub 2 motor revolutions (CiA 402)"""
FEED_CONSTANT_INDEX = 0x6092
"""feed constant: sub 1 feed (position units) per sub 2 driving shaft revolutions (CiA 402)"""
POSITION_INTERNAL_INDEX = 0x6063
"""position actual internal value [increments] (CiA 402)"""
CST_SUPPORTED = 1 << 9
"""0x6502 bit 9: cyclic synchronous torque"""
OFFERED_MODES = (0, MODE_CST)
"""the values of 0x6060 a bound drive takes: no mode, cyclic synchronous torque"""
_BINDING_NEEDS = ((CONTROLWORD_INDEX, "controlword", True, False), (STATUSWORD_INDEX, "statusword", False, False),
                  (MODES_OF_OPERATION_INDEX, "modes of operation", True, False),
                  (MODES_DISPLAY_INDEX, "modes of operation display", False, False),
                  (ERROR_CODE_INDEX, "error code", False, False), (TARGET_TORQUE_INDEX, "target torque", True, True),
                  (RATED_TORQUE_INDEX, "motor rated torque", False, False))
"""(index, name, SDO-writable, RPDO-mappable): the sub 0 objects a drive bound to a joint needs"""


@dataclass(frozen=True)
class ExtraNodeSpec:
    """One ``--extra-node`` argument."""

    spec: str
    path: Path
    node_id: int | None
    """None: the DCF's ``[DeviceComissioning] NodeID``"""
    dictionary: bool = False
    """``:dictionary``: a CiA 402 drive's dictionary served without the drive's behaviour"""
    joint: int | None = None
    """``:joint=K``: the CiA 402 drive bound to plant joint K (1-based) in place of the arm's node"""


@dataclass(frozen=True)
class JointDriveFile(DeviceFile):
    """A CiA 402 drive's file bound to plant joint ``joint`` (``:joint=K``)."""

    joint: int
    """the plant joint, 1-based"""


def parse_extra_node(spec: str) -> ExtraNodeSpec:
    """``FILE[:NODE_ID][:dictionary|:joint=K]`` (NODE_ID decimal or 0x hex, 1..127; K 1-based);
    ValueError naming what is wrong."""
    path, *opts = spec.split(":")
    usage = "FILE[:NODE_ID][:dictionary|:joint=K]"
    if not path:
        raise ValueError(f"--extra-node {spec!r}: {usage} expected (an .eds or .dcf file)")
    node_id, dictionary, joint = None, False, None
    for opt in opts:
        if opt == DICTIONARY_OPTION and not dictionary and joint is None:
            dictionary = True
            continue
        if opt.startswith(JOINT_OPTION) and joint is None and not dictionary:
            raw = opt[len(JOINT_OPTION):]
            if not raw.isdigit() or int(raw) < 1:
                raise ValueError(f"--extra-node {spec!r}: {opt!r}: joint=K with K a plant joint 1, 2, .. expected")
            joint = int(raw)
            continue
        try:
            value = int(opt, 0)
        except ValueError:
            value = None
        if value is None or node_id is not None or not 1 <= value <= 127:
            raise ValueError(f"--extra-node {spec!r}: {opt!r}: a node id 1..127 (once), then "
                             f"{DICTIONARY_OPTION!r} or 'joint=K' (one of them) expected after the file")
        node_id = value
    return ExtraNodeSpec(spec, Path(path), node_id, dictionary, joint)


def check_drive_file(dev: DeviceFile) -> None:
    """What binding a CiA 402 drive's file to a plant joint needs, else a
    :class:`DeviceFileError` naming everything missing: the objects of ``_BINDING_NEEDS``
    (0x6071 SDO-writable and PDO-mappable), 0x608F subs 1 and 2 (the position's units), a
    non-zero 0x6076; cyclic synchronous torque offered by 0x6502 (where the file has it) and
    admitted by 0x6060's limits; the factor group's numbers (0x608F, 0x6091, 0x6092 subs 1
    and 2, those the file has) non-zero."""
    od, missing = dev.od, []
    for index, name, writable, mappable in _BINDING_NEEDS:
        if not od.has_entry(index, 0):
            missing.append(f"0x{index:04X} ({name})")
            continue
        e = od.entry(index, 0)
        lacks = [w for w, bad in (("SDO-writable", writable and not e.access.writable),
                                  ("PDO-mappable", mappable and not e.pdo_mappable)) if bad]
        if lacks:
            missing.append(f"0x{index:04X} ({name}) {' and '.join(lacks)}")
    for sub in (1, 2):
        if not od.has_entry(ENCODER_RESOLUTION_INDEX, sub):
            missing.append(f"0x{ENCODER_RESOLUTION_INDEX:04X}:{sub} (position encoder resolution)")
    if missing:
        raise DeviceFileError(f"{dev.path}: cannot bind this CiA 402 drive to a plant joint: it lacks "
                              + ", ".join(missing))
    where = f"{dev.path}: cannot bind this CiA 402 drive to a plant joint:"
    if not od.entry(RATED_TORQUE_INDEX, 0).default:
        raise DeviceFileError(f"{where} 0x6076 (motor rated torque) is 0: the torque's unit, 1 mN m or more expected")
    if od.has_entry(SUPPORTED_MODES_INDEX, 0) and not int(od.entry(SUPPORTED_MODES_INDEX, 0).default) & CST_SUPPORTED:
        raise DeviceFileError(f"{where} 0x6502 (supported drive modes) lacks bit 9, cyclic synchronous torque, "
                              "the one mode the binding offers")
    mode = od.entry(MODES_OF_OPERATION_INDEX, 0)
    if (mode.low is not None and mode.low > MODE_CST) or (mode.high is not None and mode.high < MODE_CST):
        raise DeviceFileError(f"{where} 0x6060 (modes of operation) limits {mode.low}..{mode.high} exclude "
                              f"{MODE_CST} (cyclic synchronous torque)")
    for index, sub in DriveUnits.FACTORS:
        if od.has_entry(index, sub) and not od.entry(index, sub).default:
            raise DeviceFileError(f"{where} 0x{index:04X}:{sub} is 0: a factor of the position's units, 1 or more "
                                  "expected")


def load_extra_node(spec: ExtraNodeSpec, *, fd: bool) -> DeviceFile:
    """The device of ``spec``, checked for the bus profile (``fd``: PDOs of up to 64 bytes,
    else 8): a :class:`JointDriveFile` for ``:joint=K``. :class:`DeviceFileError` for what
    cannot be served."""
    dev = load_device_file(spec.path, spec.node_id)
    if dev.profile == PROFILE_DRIVE and not spec.dictionary and spec.joint is None:
        raise DeviceFileError(
            f"{spec.path}: a CiA 402 drive (0x1000 low 16 bits = 402): give {spec.spec}:joint=K to bind it to "
            f"plant joint K in place of the arm's joint node K, or {spec.spec}:{DICTIONARY_OPTION} to serve its "
            "dictionary without CiA 402 behaviour")
    if spec.joint is not None:
        if dev.profile != PROFILE_DRIVE:
            raise DeviceFileError(f"{spec.path}: joint={spec.joint} binds a CiA 402 drive, but 0x1000's low 16 "
                                  f"bits are {dev.profile}, not {PROFILE_DRIVE}")
        check_drive_file(dev)
        dev = JointDriveFile(**{f.name: getattr(dev, f.name) for f in fields(DeviceFile)}, joint=spec.joint)
    store = ObjectStore(dev.od, dev.node_id)
    max_bits = 512 if fd else 64
    for base, kind in ((RPDO_MAP_INDEX, "RPDO"), (TPDO_MAP_INDEX, "TPDO")):
        for n in range(PDOS_SERVED):
            if dev.od.has_object(base + n):
                bits = sum(MappingEntry.from_u32(store.get(base + n, s)).bits
                           for s in range(1, store.get(base + n, 0) + 1))
                if bits > max_bits:
                    raise DeviceFileError(
                        f"{spec.path}: {kind}{n + 1} (0x{base + n:04X}) maps {bits} bits: at most {max_bits} "
                        f"on the {'CAN FD' if fd else 'classic CAN'} profile")
    return dev


def check_node_ids(devices, taken: dict[int, str]) -> None:
    """Each device's node id free: not in ``taken`` (node id -> whose, e.g. the arm's joint 3)
    nor another device's. :class:`DeviceFileError` naming both."""
    taken = dict(taken)
    for dev in devices:
        if dev.node_id in taken:
            raise DeviceFileError(f"{dev.path}: node id {dev.node_id} is {taken[dev.node_id]} already: "
                                  "give another (FILE:NODE_ID)")
        taken[dev.node_id] = f"that of {dev.path}"


def check_joints(devices, n_joints: int, *, hub: bool) -> set[int]:
    """The plant joints the ``:joint=K`` devices replace (1-based): each K one of the plant's
    ``n_joints``, bound once, and no hub (``hub``: the CAN FD arm hub sends every joint node's
    values). :class:`DeviceFileError` naming the file."""
    bound: dict[int, Path] = {}
    for dev in devices:
        if not isinstance(dev, JointDriveFile):
            continue
        if not 1 <= dev.joint <= n_joints:
            raise DeviceFileError(f"{dev.path}: joint={dev.joint}: the plant has joints 1..{n_joints}")
        if dev.joint in bound:
            raise DeviceFileError(f"{dev.path}: joint={dev.joint} is bound to {bound[dev.joint]} already")
        if hub:
            raise DeviceFileError(f"{dev.path}: joint={dev.joint}: a joint cannot be replaced on a bus with the "
                                  "CAN FD arm hub (bus.fd_arm_tpdo), whose frame carries every joint node's values")
        bound[dev.joint] = dev.path
    return set(bound)


def extra_node(dev: DeviceFile, *, realtime: bool, fd: bool, joint_io=()) -> Cia301Node:
    """The node serving ``dev`` (``realtime``: its consumed heartbeats are watched on the wall
    clock): a :class:`FileDrive` on ``joint_io[K - 1]`` (the plant joints' IO) for a
    :class:`JointDriveFile`, else the plain dictionary node."""
    if isinstance(dev, JointDriveFile):
        return FileDrive(dev, joint_io[dev.joint - 1], realtime=realtime, fd=fd)
    return Cia301Node(dev.node_id, ObjectStore(dev.od, dev.node_id), realtime=realtime, fd=fd)


class DriveUnits:
    """A foreign drive's units, from its dictionary at the moment (SDO may change them): the
    factor group of CiA 402. Position units per joint (driving shaft) revolution: the feed
    constant 0x6092 sub 1 / sub 2, or, where the file has no 0x6092, the increments per
    revolution; increments per revolution: 0x608F sub 1 / sub 2 times the gear ratio 0x6091
    sub 1 / sub 2 (1 where the file has no 0x6091); velocity in position units per second;
    torque in per mille of 0x6076 [mN m], at the joint."""

    FACTORS = tuple((i, s) for i in (ENCODER_RESOLUTION_INDEX, GEAR_RATIO_INDEX, FEED_CONSTANT_INDEX) for s in (1, 2))
    """the factor group's numbers: never 0 (nor is 0x6076; a write of 0 is refused)"""

    def __init__(self, store: ObjectStore):
        self.store = store
        self._has = {i: store.od.has_entry(i, 2) for i in (GEAR_RATIO_INDEX, FEED_CONSTANT_INDEX)}

    def _ratio(self, index: int) -> float:
        return self.store.get(index, 1) / self.store.get(index, 2)

    def increments_per_rad(self) -> float:
        gear = self._ratio(GEAR_RATIO_INDEX) if self._has[GEAR_RATIO_INDEX] else 1.0
        return self._ratio(ENCODER_RESOLUTION_INDEX) * gear / (2 * math.pi)

    def position_per_rad(self) -> float:
        """position units per rad (the velocity's: per rad/s)"""
        if self._has[FEED_CONSTANT_INDEX]:
            return self._ratio(FEED_CONSTANT_INDEX) / (2 * math.pi)
        return self.increments_per_rad()

    def permille_nm(self) -> float:
        """N m per count of 0x6071 and 0x6077"""
        return self.store.get(RATED_TORQUE_INDEX) / 1e6


class FileDrive(Cia402Drive):
    """A CiA 402 drive from a device file bound to a plant joint (``:joint=K``), on the
    reference path (``compiled=False``): in cyclic synchronous torque (0x6060 = 10; 0 "no
    mode" too, any other value refused with SDO abort 0x06090030; a file's default mode
    other than these powers on as 0), the target torque 0x6071
    goes to ``io.tau_command`` (limited by 0x6072 of 0x6076 where the file has 0x6072), the
    plant's q, dq and measured torque come back into 0x6064, 0x6063, 0x606C and 0x6077 (those
    the file has, saturated to their types) in the file's units (:class:`DriveUnits`).
    0x6502 is served as the drive offers: bit 9 only. The file's 0x2010 (if any) is the other
    maker's object: no SYNC watchdog (consumed heartbeats, 0x1016, and RPDO deadlines, the
    event timers, are watched as the file sets them)."""

    def __init__(self, dev: JointDriveFile, io, *, realtime: bool = False, fd: bool = False):
        """``io``: the plant joint's :class:`sim_target.devices.JointIO` (or ``BoundJointIO``)."""
        self.io = io
        self.joint = dev.joint
        store = ObjectStore(dev.od, dev.node_id)
        self._clamped = False
        super().__init__(dev.node_id, store, realtime=realtime, fd=fd, compiled=False)
        self._absent[SYNC_WATCHDOG_INDEX] = 0
        self.units = DriveUnits(store)
        for index, sub in (*DriveUnits.FACTORS, (RATED_TORQUE_INDEX, 0)):
            if store.od.has_entry(index, sub):
                store.on_write(index, sub, self._refuse_zero)
        od = store.od
        self._max_torque = od.has_entry(MAX_TORQUE_INDEX, 0)
        self._actual = [(i, od.entry(i, 0).dtype) for i in
                        (POSITION_ACTUAL_INDEX, POSITION_INTERNAL_INDEX, VELOCITY_ACTUAL_INDEX, TORQUE_ACTUAL_INDEX)
                        if od.has_entry(i, 0) and od.entry(i, 0).dtype.is_integer]
        """the actual values the file has: (index, data type)"""

    @staticmethod
    def _refuse_zero(entry, value) -> None:
        if not value:
            raise SdoAbortError(Abort.VALUE_RANGE, index=entry.index, subindex=entry.subindex)

    def on_boot(self, now_ns: int) -> None:
        self._clamped = False
        if self.store.od.has_entry(SUPPORTED_MODES_INDEX, 0):
            self.store.set(SUPPORTED_MODES_INDEX, 0, CST_SUPPORTED)
        if self.store.get(MODES_OF_OPERATION_INDEX) not in OFFERED_MODES:
            self.store.set(MODES_OF_OPERATION_INDEX, 0, 0)  # a default mode not offered: no mode
        super().on_boot(now_ns)

    def _set_mode(self, value: int) -> None:
        """Only the modes offered (``OFFERED_MODES``), others refused (0x06090030), whatever
        modes the generic drive has: the file's drive is bound to the plant by its torque."""
        if value not in OFFERED_MODES:
            raise SdoAbortError(Abort.VALUE_RANGE, index=MODES_OF_OPERATION_INDEX, subindex=0)
        super()._set_mode(value)

    def on_power_state(self) -> None:
        self.io.brake_released = self.state.brake_released
        if not self.state.brake_released:
            self.io.tau_command = 0.0

    internal_limit = JointNode.internal_limit
    """the plant limited the torque, or 0x6072 clamped the target (as the arm's joint node)"""

    def apply_target(self) -> None:
        if self.state is not Ds402State.OPERATION_ENABLED:
            self.io.tau_command = 0.0
            self._clamped = False
            return
        get, scale = self.store.get, self.units.permille_nm()
        tau = get(TARGET_TORQUE_INDEX) * scale
        limit = get(MAX_TORQUE_INDEX) * scale if self._max_torque else math.inf
        self._clamped = tau < -limit or tau > limit
        self.io.tau_command = -limit if tau < -limit else limit if tau > limit else tau

    def sample(self) -> None:
        io, units = self.io, self.units
        per_rad = units.position_per_rad()
        si = {POSITION_ACTUAL_INDEX: (io.q, 1 / per_rad),
              POSITION_INTERNAL_INDEX: (io.q, 1 / units.increments_per_rad()), VELOCITY_ACTUAL_INDEX: (io.dq, 1 / per_rad), TORQUE_ACTUAL_INDEX: (io.tau_measured, units.permille_nm())}
        self.store.set_many({(i, 0): saturated_counts(*si[i], dtype) for i, dtype in self._actual})
        self._publish_internal_limit()
