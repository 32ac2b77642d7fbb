"""Object dictionaries as data, one per device type (joint drive, F/T sensor).

This is the single source of the objects: the EDS files in ``drivers/eds/`` are generated
from it (``python -m drivers.protocol.eds``, checked by ``tests/test_od_eds.py``) and the object table
in docs/PROTOCOL.md is checked against it. :class:`ObjectStore` holds one node's values and
enforces access, length and range exactly as the SDO server reports them (abort codes).
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from operator import itemgetter
from typing import Callable, Iterable, Iterator, NamedTuple, Sequence

import numpy as np

from drivers.errors import ProtocolError, SdoAbortError
from drivers.protocol.constants import COB_SYNC, EMCY_BASE, RPDO_BASES, SYNC_COUNTER_MAX, TPDO_BASES, Abort
from drivers.protocol.datatypes import DataType, pack_value, unpack_value


class Access(enum.Enum):
    """Access type as written in an EDS file."""

    RO = "ro"
    WO = "wo"
    RW = "rw"
    CONST = "const"

    @property
    def readable(self) -> bool:
        return self is not Access.WO

    @property
    def writable(self) -> bool:
        return self in (Access.RW, Access.WO)


class ObjectType(enum.IntEnum):
    """CiA 306 object code."""

    VAR = 7
    ARRAY = 8
    RECORD = 9


@dataclass(frozen=True)
class NodeRelative:
    """A default that depends on the node id: ``base + node_id`` (EDS: ``$NODEID+0x..``)."""

    base: int

    def resolve(self, node_id: int) -> int:
        return self.base + node_id


Default = int | float | str | NodeRelative


@dataclass(frozen=True)
class Entry:
    """One (index, subindex) of the dictionary."""

    index: int
    subindex: int
    name: str
    dtype: DataType
    access: Access
    default: Default
    low: int | None = None
    high: int | None = None
    pdo_mappable: bool = False
    unit: str = ""

    def default_for(self, node_id: int) -> int | float | str:
        d = self.default
        return d.resolve(node_id) if isinstance(d, NodeRelative) else d


@dataclass(frozen=True)
class Object:
    """An object (VAR, ARRAY or RECORD) with its sub-entries (sub 0 first for ARRAY/RECORD)."""

    index: int
    name: str
    otype: ObjectType
    entries: tuple[Entry, ...]


@dataclass(frozen=True)
class ObjectDictionary:
    """All objects of one device type, ordered by index."""

    device: str
    objects: tuple[Object, ...]
    _by_key: dict = field(default_factory=dict, compare=False, repr=False)

    def __post_init__(self) -> None:
        for obj in self.objects:
            for e in obj.entries:
                self._by_key[(e.index, e.subindex)] = e

    def entry(self, index: int, subindex: int) -> Entry:
        """The entry, or SdoAbortError 0x06020000 / 0x06090011 as an SDO server answers."""
        e = self._by_key.get((index, subindex))
        if e is None:
            code = Abort.NO_SUBINDEX if self.has_object(index) else Abort.NO_OBJECT
            raise SdoAbortError(code, index=index, subindex=subindex)
        return e

    def has_object(self, index: int) -> bool:
        return any(o.index == index for o in self.objects)

    def has_entry(self, index: int, subindex: int) -> bool:
        """The dictionary has (index, subindex) (a foreign EDS may leave out optional subs)."""
        return (index, subindex) in self._by_key

    def __iter__(self) -> Iterator[Entry]:
        for obj in self.objects:
            yield from obj.entries


class MappingEntry(NamedTuple):
    """One PDO mapping entry (0x1600/0x1A00 sub 1..8): index, subindex, length in bits."""

    index: int
    subindex: int
    bits: int

    @classmethod
    def from_u32(cls, value: int) -> "MappingEntry":
        return cls(value >> 16 & 0xFFFF, value >> 8 & 0xFF, value & 0xFF)

    def to_u32(self) -> int:
        return self.index << 16 | self.subindex << 8 | self.bits


# --------------------------------------------------------------------------- object indices
# Each object a program reads or writes by its index is named here once; the dictionaries
# below are built from these names (docs/PROTOCOL.md has the tables).

# CiA 301 communication area, every device
DEVICE_TYPE_INDEX = 0x1000
ERROR_REGISTER_INDEX = 0x1001
SYNC_COB_ID_INDEX = 0x1005
CYCLE_PERIOD_INDEX = 0x1006
"""communication cycle period [us]: the joints watch the SYNC only while it is set"""
ERROR_HISTORY_INDEX = 0x1003
"""pre-defined error field: sub 0 the number of errors (writing 0 clears), sub 1 the newest,
each the EMCY code in bits 0..15 and its first two manufacturer bytes in bits 16..31"""
ERROR_HISTORY_DEPTH = 8
DEVICE_NAME_INDEX = 0x1008
EMCY_COB_ID_INDEX = 0x1014
CONSUMER_HEARTBEAT_INDEX = 0x1016
CONSUMER_HEARTBEAT_ENTRIES = 4
"""consumer heartbeat entries of 0x1016 (the master's and up to three other nodes')"""
PRODUCER_HEARTBEAT_INDEX = 0x1017
IDENTITY_INDEX = 0x1018
SYNC_OVERFLOW_INDEX = 0x1019
ERROR_BEHAVIOUR_INDEX = 0x1029
"""error behaviour (CiA 301), sub 1: the NMT state a communication error leads to
(0: pre-operational if operational, 1: no change, 2: stopped). The nodes power on with 1:
a drive's reaction is its abort connection option code 0x6007 (fault), and in NMT
operational its statusword TPDO goes on telling a master about the fault."""
ERROR_BEHAVIOUR_PREOP, ERROR_BEHAVIOUR_KEEP, ERROR_BEHAVIOUR_STOPPED = 0, 1, 2
COMMUNICATION_AREA = range(0x1000, 0x2000)
"""the indices a reset communication reloads (CiA 301; the error history 0x1003 is kept,
see ``Cia301Node``)"""
MANUFACTURER_AREA = range(0x2000, 0x6000)
"""the manufacturer-specific profile area (CiA 301)"""
RPDO_COMM_INDEX, RPDO_MAP_INDEX, TPDO_COMM_INDEX, TPDO_MAP_INDEX = 0x1400, 0x1600, 0x1800, 0x1A00
"""the first PDO communication and mapping parameters; PDO n (1..) is the base + n - 1"""

# joint drive: manufacturer objects
TORQUE_SCALE_INDEX = 0x2000
"""torque PDO scale [uN m per count]"""
VELOCITY_PDO_INDEX = 0x2001
"""velocity actual value as INT16 [mrad/s] (the TPDO1's)"""
TORQUE_PDO_INDEX = 0x2002
"""torque actual value as INT16 [torque scale] (the TPDO1's)"""
TARGET_TORQUE_PDO_INDEX = 0x2003
"""target torque as INT16 [torque scale] (the RPDO's)"""
SYNC_WATCHDOG_INDEX = 0x2010
"""Manufacturer object of a joint: SYNC watchdog time [ms]. In operation enabled, no SYNC
for longer than this (while 0x1006, the communication cycle period, is non-zero) is SYNC
loss: fault, EMCY 0x8100. 0 = off. Written by the master at bring-up."""

# joint drive: CiA 402
ABORT_CONNECTION_INDEX = 0x6007
"""abort connection option code (CiA 402): what the drive does on a communication error
(heartbeat lost, RPDO or SYNC timeout): 0 nothing, 1 fault, 2 disable voltage, 3 quick stop"""
ABORT_CONNECTION_FAULT = 1
ERROR_CODE_INDEX = 0x603F
QUICK_STOP_OPTION_INDEX = 0x605A
FAULT_REACTION_OPTION_INDEX = 0x605E
CONTROLWORD_INDEX = 0x6040
STATUSWORD_INDEX = 0x6041
MODES_OF_OPERATION_INDEX = 0x6060
MODES_DISPLAY_INDEX = 0x6061
POSITION_ACTUAL_INDEX = 0x6064
"""position actual value INT32 [urad]"""
VELOCITY_ACTUAL_INDEX = 0x606C
"""velocity actual value INT32 [mrad/s]"""
TARGET_TORQUE_INDEX = 0x6071
MAX_TORQUE_INDEX = 0x6072
"""max torque [per mille of the rated torque]"""
RATED_TORQUE_INDEX = 0x6076
TORQUE_ACTUAL_INDEX = 0x6077
"""torque actual value [per mille of the rated torque]"""
POSITION_LIMIT_INDEX = 0x607D
MAX_VELOCITY_INDEX = 0x607F
GEAR_RATIO_INDEX = 0x6091
INTERPOLATION_PERIOD_INDEX = 0x60C2
"""interpolation time period (sub 1 value, sub 2 index: value x 10^index s), written by
masters at start-up; stored only (the drive acts at each SYNC, whatever it holds)"""
SUPPORTED_MODES_INDEX = 0x6502

# joint drive: the cyclic synchronous position and velocity modes (CiA 402 csp, csv) and
# the drive's own loops (docs/PROTOCOL.md, "Cyclic synchronous position and velocity")
TARGET_POSITION_INDEX = 0x607A
"""target position INT32 [urad] (csp), clamped to the software position limits 0x607D"""
TARGET_VELOCITY_INDEX = 0x60FF
"""target velocity INT32 [mrad/s] (csv)"""
VELOCITY_OFFSET_INDEX = 0x60B1
"""velocity offset INT32 [mrad/s]: csp's velocity feed-forward, added to csv's target"""
TORQUE_OFFSET_INDEX = 0x60B2
"""torque offset [per mille of the rated torque]: added to the loops' torque (csp, csv),
before the limit 0x6072 (not in cst, whose target torque is the whole demand)"""
FOLLOWING_ERROR_WINDOW_INDEX = 0x6065
"""following error window UNSIGNED32 [urad] (csp; 0xFFFFFFFF: off)"""
FOLLOWING_ERROR_TIMEOUT_INDEX = 0x6066
"""following error time out UNSIGNED16 [ms]: the error beyond the window for longer is a
fault (EMCY 0x8611)"""
FOLLOWING_ERROR_ACTUAL_INDEX = 0x60F4
"""following error actual value INT32 [urad] (csp: the clamped target minus the actual position)"""
POSITION_GAIN_INDEX = 0x2020
"""Manufacturer object of a joint: position loop gain [0.001 /s] (velocity demand per
position error)"""
VELOCITY_GAIN_INDEX = 0x2021
"""Manufacturer object of a joint: velocity loop proportional gain [mN m s/rad]"""
VELOCITY_INTEGRAL_INDEX = 0x2022
"""Manufacturer object of a joint: velocity loop integral gain [mN m/rad] (0: P only)"""
MODE_CSP, MODE_CSV = 8, 9
"""Modes of operation values of cyclic synchronous position and velocity (CiA 402)."""
FOLLOWING_ERROR_OFF = 0xFFFF_FFFF
"""0x6065 value that switches the following error monitoring off (CiA 402)."""
FOLLOWING_ERROR_WINDOW_URAD = 100_000
"""0x6065 default: 0.1 rad"""
FOLLOWING_ERROR_TIMEOUT_MS = 100
"""0x6066 default"""

# F/T sensor
FT_FORCE_INDEX = 0x2100
"""Fx, Fy, Fz (sub 1..3) INT16 [0.01 N]"""
FT_TORQUE_INDEX = 0x2101
"""Tx, Ty, Tz (sub 1..3) INT16 [0.001 N m]"""
FT_STATUS_INDEX = 0x2102
FT_COUNTER_INDEX = 0x2103

# SDO block transfer: a writable object longer than a segment
FT_CALIBRATION_NOTE_INDEX = 0x2104
"""the F/T sensor's calibration note: a VISIBLE_STRING a master may write and read (e.g. the
calibration certificate's id and date), of any length; a block transfer's use case"""
FT_CALIBRATION_NOTE_DEFAULT = "factory calibration"


# --------------------------------------------------------------------------- builders

U8, U16, U32 = DataType.UNSIGNED8, DataType.UNSIGNED16, DataType.UNSIGNED32
I8, I16, I32 = DataType.INTEGER8, DataType.INTEGER16, DataType.INTEGER32
STR = DataType.VISIBLE_STRING
RO, RW, CONST = Access.RO, Access.RW, Access.CONST


def _var(index: int, name: str, dtype: DataType, access: Access, default: Default, **kw) -> Object:
    return Object(index, name, ObjectType.VAR, (Entry(index, 0, name, dtype, access, default, **kw),))


def _record(index: int, name: str, subs: list[tuple], otype=ObjectType.RECORD) -> Object:
    """subs: (name, dtype, access, default, kwargs) for sub 1..n; sub 0 is the highest sub."""
    entries = [Entry(index, 0, "Highest sub-index supported", U8, CONST, len(subs))]
    for i, (sub_name, dtype, access, default, kw) in enumerate(subs, start=1):
        entries.append(Entry(index, i, sub_name, dtype, access, default, **kw))
    return Object(index, name, otype, tuple(entries))


def _pdo_comm(index: int, name: str, cob: Default, tx_type: int, *, inhibit_100us: int = 0,
              event_timer_ms: int = 0) -> Object:
    """CiA 301 PDO communication parameter. Sub 3 is the inhibit time of event-driven
    TPDOs (the least time between two, 100 us). Sub 5 is the event timer: for an RPDO the
    deadline monitoring time (no RPDO for that long in NMT operational is a communication
    error, EMCY 0x8250), for a TPDO the period of event-driven types 0xFE/0xFF; 0 = off.
    A TPDO has sub 6, the SYNC start value: 0, or the SYNC counter at which a TPDO of type n
    is first sent (then every n-th SYNC)."""
    subs = [
        ("COB-ID used by PDO", U32, RW, cob, {}),
        ("Transmission type", U8, RW, tx_type, {}),
        ("Inhibit time", U16, RW, inhibit_100us, {"unit": "100 us"}),
        ("Compatibility entry", U8, RW, 0, {}),
        ("Event timer", U16, RW, event_timer_ms, {"unit": "ms"}),
    ]
    if index >= TPDO_COMM_INDEX:
        subs.append(("SYNC start value", U8, RW, 0, {"low": 0, "high": SYNC_COUNTER_MAX}))
    return _record(index, name, subs)


def _pdo_map(index: int, name: str, mapped: list[MappingEntry], max_entries: int = 8) -> Object:
    """CiA 301 PDO mapping parameter: 8 entries (classic CAN), or up to 64 (CiA 1301, CAN FD)."""
    entries = [Entry(index, 0, "Number of mapped objects", U8, RW, len(mapped), low=0, high=max_entries)]
    for i in range(1, max_entries + 1):
        default = mapped[i - 1].to_u32() if i <= len(mapped) else 0
        entries.append(Entry(index, i, f"Mapped object {i}", U32, RW, default))
    return Object(index, name, ObjectType.RECORD, tuple(entries))


# default PDO mappings (DESIGN 3.2): the codec's cyclic layouts are derived from these
# (drivers.protocol.pdo), and so are the compiled kernels' (master_kernels)
JOINT_TPDO1_MAP = [MappingEntry(POSITION_ACTUAL_INDEX, 0, 32), MappingEntry(VELOCITY_PDO_INDEX, 0, 16),
                   MappingEntry(TORQUE_PDO_INDEX, 0, 16)]
JOINT_TPDO2_MAP = [MappingEntry(STATUSWORD_INDEX, 0, 16), MappingEntry(ERROR_REGISTER_INDEX, 0, 8),
                   MappingEntry(MODES_DISPLAY_INDEX, 0, 8)]
JOINT_RPDO1_MAP = [MappingEntry(CONTROLWORD_INDEX, 0, 16), MappingEntry(TARGET_TORQUE_PDO_INDEX, 0, 16)]
FT_TPDO1_MAP = [MappingEntry(FT_FORCE_INDEX, i, 16) for i in (1, 2, 3)] + [MappingEntry(FT_STATUS_INDEX, 0, 16)]
FT_TPDO2_MAP = [MappingEntry(FT_TORQUE_INDEX, i, 16) for i in (1, 2, 3)] + [MappingEntry(FT_COUNTER_INDEX, 0, 16)]

DEVICE_TYPE_JOINT = 0x0002_0192
"""0x1000 of a joint: CiA 402 (0x192 = 402), additional info 0x0002 = servo drive."""
DEVICE_TYPE_FT = 0x0000_0000
"""0x1000 of the F/T sensor: no standardised device profile (CiA 301: 0). Its values are
manufacturer objects (0x2100..0x2103, INT16 counts); it has none of the CiA 404 measuring
device objects (0x6100.. analogue inputs), so it does not claim CiA 404. The master tells
it by its product code (0x1018:2, :data:`FT_PRODUCT_CODE`)."""
FT_PRODUCT_CODE = 0x0000_0010
"""0x1018:2 of the F/T sensor."""
VENDOR_ID = 0x0000_0A3B
"""Identity vendor id used by the simulated devices (not a registered vendor id)."""
QUICK_STOP_STAY = 6
"""0x605A default: quick stop ramp, then stay in quick stop active (CiA 402 option 6)."""
MODE_CST = 10
"""Modes of operation value of cyclic synchronous torque (CiA 402)."""
PDO_EVENT_TIMER_SUB = 5
"""Sub-index of the event timer (RPDO: deadline monitoring time) in 0x1400../0x1800.. [ms]."""
PDO_COB_INVALID = 0x8000_0000
"""Bit 31 of a PDO COB-ID entry: PDO does not exist / is not valid."""
TX_EVENT_DRIVEN = 0xFF
"""Transmission type 0xFF: event-driven, device profile specific (CiA 301)."""
JOINT_TPDO2_INHIBIT_100US = 10
"""Joint TPDO2 (statusword) power-on inhibit time: at most one per 1 ms (10 x 100 us)."""
JOINT_TPDO2_EVENT_TIMER_MS = 100
"""Joint TPDO2 power-on event timer: repeated every 100 ms without a change, so that a
master that waits for the next statusword (python canopen's ``BaseNode402`` waits 0.2 s)
always gets one. Our own master re-configures TPDO2 to transmission type 0 at bring-up
(DESIGN 3.2: sent at the SYNC after a change; inhibit time and event timer do not apply)."""
FT_TPDO2_EVERY = 4
"""Transmission type of the F/T TPDO2 (torque): sent at the SYNCs whose counter is a
multiple of 4; the master waits for it in those cycles."""


@dataclass(frozen=True)
class JointParams:
    """The per-joint values a joint node exposes (read by the master over SDO at bring-up)."""

    gear_motor_revs: int = 160
    """0x6091:1 motor revolutions of the gear ratio"""
    gear_shaft_revs: int = 1
    """0x6091:2 shaft revolutions of the gear ratio"""
    rated_torque_mnm: int = 176_000
    """0x6076 rated torque = joint torque limit [mN m]"""
    torque_scale_unm: int = 10_000
    """0x2000 torque PDO scale [uN m per count]"""
    position_min_urad: int = -3_141_593
    """0x607D:1 software position limit, minimum [urad]"""
    position_max_urad: int = 3_141_593
    """0x607D:2 software position limit, maximum [urad]"""
    velocity_max_mrad_s: int = 2_000
    """0x607F max velocity [mrad/s]"""
    device_name: str = "LWA3-sim joint"
    product_code: int = 0x0000_0001
    position_gain_mhz: int = 10_000
    """0x2020 csp position loop gain [0.001/s]"""
    velocity_gain_mnm_s: int = 10_000
    """0x2021 csp/csv velocity loop proportional gain [mN m s/rad]"""
    velocity_integral_mnm: int = 100_000
    """0x2022 csp/csv velocity loop integral gain [mN m/rad]"""

    @property
    def torque_scale(self) -> float:
        """0x2000 in SI: torque PDO scale [N m per count]"""
        return self.torque_scale_unm * 1e-6

    @property
    def rated_torque(self) -> float:
        """0x6076 in SI: rated torque = joint torque limit [N m]"""
        return self.rated_torque_mnm * 1e-3


def _cia301_objects(device_type: int, device_name: str, product_code: int) -> list[Object]:
    """The CiA 301 communication objects every device here has (0x1000-0x1029)."""
    return [
        _var(DEVICE_TYPE_INDEX, "Device type", U32, CONST, device_type),
        _var(ERROR_REGISTER_INDEX, "Error register", U8, RO, 0, pdo_mappable=True),
        Object(ERROR_HISTORY_INDEX, "Pre-defined error field", ObjectType.ARRAY, (
            Entry(ERROR_HISTORY_INDEX, 0, "Number of errors", U8, RW, 0),
            *(Entry(ERROR_HISTORY_INDEX, i, f"Standard error field {i}", U32, RO, 0)
              for i in range(1, ERROR_HISTORY_DEPTH + 1)))),
        _var(SYNC_COB_ID_INDEX, "COB-ID SYNC message", U32, RW, COB_SYNC),
        _var(CYCLE_PERIOD_INDEX, "Communication cycle period", U32, RW, 0, unit="us"),
        _var(DEVICE_NAME_INDEX, "Manufacturer device name", STR, CONST, device_name),
        _var(EMCY_COB_ID_INDEX, "COB-ID EMCY", U32, RO, NodeRelative(EMCY_BASE)),
        _record(CONSUMER_HEARTBEAT_INDEX, "Consumer heartbeat time", [
            (f"Consumer heartbeat time {i}", U32, RW, 0, {"unit": "node id << 16 | ms"})
            for i in range(1, CONSUMER_HEARTBEAT_ENTRIES + 1)
        ], otype=ObjectType.ARRAY),
        _var(PRODUCER_HEARTBEAT_INDEX, "Producer heartbeat time", U16, RW, 100, unit="ms"),
        _record(IDENTITY_INDEX, "Identity object", [
            ("Vendor-ID", U32, RO, VENDOR_ID, {}),
            ("Product code", U32, RO, product_code, {}),
            ("Revision number", U32, RO, 0x0001_0000, {}),
            ("Serial number", U32, RO, 0, {}),
        ]),
        _var(SYNC_OVERFLOW_INDEX, "Synchronous counter overflow value", U8, RW, SYNC_COUNTER_MAX,
             low=0, high=SYNC_COUNTER_MAX),
        _record(ERROR_BEHAVIOUR_INDEX, "Error behaviour", [
            ("Communication error", U8, RW, ERROR_BEHAVIOUR_KEEP, {"low": 0, "high": 2}),
        ], otype=ObjectType.ARRAY),
    ]


def cyclic_mode_objects(p: JointParams) -> list[Object]:
    """The joint's objects of csp and csv (their own block, after the cst objects)."""
    m = dict(pdo_mappable=True)
    return [
        _var(POSITION_GAIN_INDEX, "Position loop gain", U32, RW, p.position_gain_mhz, unit="0.001/s"),
        _var(VELOCITY_GAIN_INDEX, "Velocity loop gain", U32, RW, p.velocity_gain_mnm_s, unit="mN m s/rad"),
        _var(VELOCITY_INTEGRAL_INDEX, "Velocity loop integral gain", U32, RW, p.velocity_integral_mnm,
             unit="mN m/rad"),
        _var(FOLLOWING_ERROR_WINDOW_INDEX, "Following error window", U32, RW, FOLLOWING_ERROR_WINDOW_URAD,
             unit="urad"),
        _var(FOLLOWING_ERROR_TIMEOUT_INDEX, "Following error time out", U16, RW, FOLLOWING_ERROR_TIMEOUT_MS,
             unit="ms"),
        _var(TARGET_POSITION_INDEX, "Target position", I32, RW, 0, unit="urad", **m),
        _var(VELOCITY_OFFSET_INDEX, "Velocity offset", I32, RW, 0, unit="mrad/s", **m),
        _var(TORQUE_OFFSET_INDEX, "Torque offset", I16, RW, 0, low=-1000, high=1000,
             unit="per mille of rated torque", **m),
        _var(FOLLOWING_ERROR_ACTUAL_INDEX, "Following error actual value", I32, RO, 0, unit="urad", **m),
        _var(TARGET_VELOCITY_INDEX, "Target velocity", I32, RW, 0, unit="mrad/s", **m),
    ]


def joint_dictionary(p: JointParams = JointParams()) -> ObjectDictionary:
    """Object dictionary of a joint drive (CiA 402 style: cyclic synchronous torque, position, velocity)."""
    m = dict(pdo_mappable=True)
    objs = [
        *_cia301_objects(DEVICE_TYPE_JOINT, p.device_name, p.product_code),
        _pdo_comm(RPDO_COMM_INDEX, "RPDO1 communication parameter", NodeRelative(RPDO_BASES[0]), 1),
        _pdo_comm(RPDO_COMM_INDEX + 1, "RPDO2 communication parameter",
                  NodeRelative(PDO_COB_INVALID | RPDO_BASES[1]), 1),
        _pdo_map(RPDO_MAP_INDEX, "RPDO1 mapping parameter", JOINT_RPDO1_MAP),
        _pdo_map(RPDO_MAP_INDEX + 1, "RPDO2 mapping parameter", []),
        _pdo_comm(TPDO_COMM_INDEX, "TPDO1 communication parameter", NodeRelative(TPDO_BASES[0]), 1),
        _pdo_comm(TPDO_COMM_INDEX + 1, "TPDO2 communication parameter", NodeRelative(TPDO_BASES[1]), TX_EVENT_DRIVEN,
                  inhibit_100us=JOINT_TPDO2_INHIBIT_100US, event_timer_ms=JOINT_TPDO2_EVENT_TIMER_MS),
        _pdo_map(TPDO_MAP_INDEX, "TPDO1 mapping parameter", JOINT_TPDO1_MAP),
        _pdo_map(TPDO_MAP_INDEX + 1, "TPDO2 mapping parameter", JOINT_TPDO2_MAP),
        _var(TORQUE_SCALE_INDEX, "Torque PDO scale", U32, RO, p.torque_scale_unm, unit="uN m/count"),
        _var(VELOCITY_PDO_INDEX, "Velocity actual value (PDO)", I16, RO, 0, unit="mrad/s", **m),
        _var(TORQUE_PDO_INDEX, "Torque actual value (PDO)", I16, RO, 0, unit="torque scale", **m),
        _var(TARGET_TORQUE_PDO_INDEX, "Target torque (PDO)", I16, RW, 0, unit="torque scale", **m),
        _var(SYNC_WATCHDOG_INDEX, "SYNC watchdog time", U16, RW, 0, unit="ms"),
        _var(ABORT_CONNECTION_INDEX, "Abort connection option code", I16, RW, ABORT_CONNECTION_FAULT, low=0, high=3),
        _var(ERROR_CODE_INDEX, "Error code", U16, RO, 0, **m),
        # 6: quick stop ramp, stay in quick stop active (a torque drive's ramp is immediate);
        # 0-4 end in switch on disabled, 5-8 stay (CiA 402)
        _var(QUICK_STOP_OPTION_INDEX, "Quick stop option code", I16, RW, QUICK_STOP_STAY, low=0, high=8),
        _var(FAULT_REACTION_OPTION_INDEX, "Fault reaction option code", I16, RW, 0, low=0, high=2),
        _var(CONTROLWORD_INDEX, "Controlword", U16, RW, 0, **m),
        _var(STATUSWORD_INDEX, "Statusword", U16, RO, 0, **m),
        _var(MODES_OF_OPERATION_INDEX, "Modes of operation", I8, RW, 0, low=0, high=MODE_CST, **m),
        _var(MODES_DISPLAY_INDEX, "Modes of operation display", I8, RO, 0, **m),
        _var(POSITION_ACTUAL_INDEX, "Position actual value", I32, RO, 0, unit="urad", **m),
        _var(VELOCITY_ACTUAL_INDEX, "Velocity actual value", I32, RO, 0, unit="mrad/s", **m),
        _var(TARGET_TORQUE_INDEX, "Target torque", I16, RW, 0, unit="per mille of rated torque", **m),
        _var(MAX_TORQUE_INDEX, "Max torque", U16, RW, 1000, low=0, high=1000, unit="per mille of rated torque"),
        _var(RATED_TORQUE_INDEX, "Motor rated torque", U32, RO, p.rated_torque_mnm, unit="mN m"),
        _var(TORQUE_ACTUAL_INDEX, "Torque actual value", I16, RO, 0, unit="per mille of rated torque", **m),
        _record(POSITION_LIMIT_INDEX, "Software position limit", [
            ("Min position limit", I32, RO, p.position_min_urad, {"unit": "urad"}),
            ("Max position limit", I32, RO, p.position_max_urad, {"unit": "urad"}),
        ], otype=ObjectType.ARRAY),
        _var(MAX_VELOCITY_INDEX, "Max profile velocity", U32, RO, p.velocity_max_mrad_s, unit="mrad/s"),
        _record(GEAR_RATIO_INDEX, "Gear ratio", [
            ("Motor revolutions", U32, RO, p.gear_motor_revs, {}),
            ("Shaft revolutions", U32, RO, p.gear_shaft_revs, {}),
        ]),
        _record(INTERPOLATION_PERIOD_INDEX, "Interpolation time period", [
            ("Interpolation time period value", U8, RW, 1, {}),
            ("Interpolation time index", I8, RW, -3, {"low": -128, "high": 63, "unit": "10^index s"}),
        ]),
        _var(SUPPORTED_MODES_INDEX, "Supported drive modes", U32, RO, 1 << 7 | 1 << 8 | 1 << 9),  # csp, csv, cst
        *cyclic_mode_objects(p),
    ]
    return ObjectDictionary("joint", tuple(objs))


def ft_dictionary(device_name: str = "LWA3-sim F/T sensor") -> ObjectDictionary:
    """Object dictionary of the force/torque sensor (node 16)."""
    m = dict(pdo_mappable=True)
    objs = [
        *_cia301_objects(DEVICE_TYPE_FT, device_name, FT_PRODUCT_CODE),
        _pdo_comm(TPDO_COMM_INDEX, "TPDO1 communication parameter", NodeRelative(TPDO_BASES[0]), 1),
        _pdo_comm(TPDO_COMM_INDEX + 1, "TPDO2 communication parameter", NodeRelative(TPDO_BASES[1]), FT_TPDO2_EVERY),
        _pdo_map(TPDO_MAP_INDEX, "TPDO1 mapping parameter", FT_TPDO1_MAP),
        _pdo_map(TPDO_MAP_INDEX + 1, "TPDO2 mapping parameter", FT_TPDO2_MAP),
        _record(FT_FORCE_INDEX, "Force", [
            (f"F{a}", I16, RO, 0, {"unit": "0.01 N", "pdo_mappable": True}) for a in "xyz"
        ], otype=ObjectType.ARRAY),
        _record(FT_TORQUE_INDEX, "Torque", [
            (f"T{a}", I16, RO, 0, {"unit": "0.001 N m", "pdo_mappable": True}) for a in "xyz"
        ], otype=ObjectType.ARRAY),
        _var(FT_STATUS_INDEX, "Sensor status", U16, RO, 0, **m),
        _var(FT_COUNTER_INDEX, "Sample counter", U16, RO, 0, **m),
        _var(FT_CALIBRATION_NOTE_INDEX, "Calibration note", STR, RW, FT_CALIBRATION_NOTE_DEFAULT),
    ]
    return ObjectDictionary("ft_sensor", tuple(objs))


DEVICE_TYPE_HUB = 0x0000_0000
"""0x1000 of the CAN FD arm hub: no standardised device profile (CiA 301: 0), a gateway of
the manufacturer's; the master tells it by its product code (0x1018:2)."""
HUB_PRODUCT_CODE = 0x0000_0020
"""0x1018:2 of the CAN FD arm hub."""
HUB_POSITION_INDEX, HUB_VELOCITY_INDEX, HUB_TORQUE_INDEX, HUB_JOINT_IDS_INDEX = 0x2200, 0x2201, 0x2202, 0x2203
"""The hub's arrays, sub k = joint k in joint order: position INT32 @ 1 urad, velocity INT16
@ 1 mrad/s, torque INT16 @ joint k's torque scale (the joint TPDO1's objects 0x6064,
0x2001, 0x2002 as sampled at the SYNC), and the node ID whose values sub k holds."""
HUB_STATUS_INDEX, HUB_COUNTER_INDEX = 0x2204, 0x2205
"""The hub's joint sample status (UNSIGNED8, bit k - 1 = slot k: set when joint k sampled its
values at this SYNC, i.e. it is operational on the backplane; clear when the slot repeats the
last values the joint sampled) and its sample counter (UNSIGNED8, +1 at every SYNC it
samples, wrapping at 256): mapped after the joints, so that a master applies its stale rule
to a joint behind the hub as to a joint TPDO1 that did not come."""
HUB_MAX_MAPPED = 64
"""Mapping entries of the hub's TPDO1 (0x1A00 sub 1..64, CiA 1301: up to 64 in a CAN FD PDO)."""
HUB_MAX_JOINTS = 7
"""joints of one hub: 8 bytes each and the status and counter bytes in one 64-byte frame (and
one status bit each in 0x2204)"""


def hub_tpdo_map(n_joints: int) -> list[MappingEntry]:
    """The hub's TPDO1 mapping (the CAN FD arm TPDO): per joint k, in joint order, its
    position, velocity and torque (0x2200:k, 0x2201:k, 0x2202:k; 8 bytes, the joint TPDO1's
    layout), then the joint sample status 0x2204 and the sample counter 0x2205."""
    out = []
    for k in range(1, n_joints + 1):
        out += [MappingEntry(HUB_POSITION_INDEX, k, 32), MappingEntry(HUB_VELOCITY_INDEX, k, 16),
                MappingEntry(HUB_TORQUE_INDEX, k, 16)]
    return out + [MappingEntry(HUB_STATUS_INDEX, 0, 8), MappingEntry(HUB_COUNTER_INDEX, 0, 8)]


def hub_dictionary(joint_ids=tuple(range(1, 8)), device_name: str = "LWA3-sim CAN FD arm hub") -> ObjectDictionary:
    """Object dictionary of the CAN FD arm hub (``bus.fd_arm_tpdo``): the arm's gateway node
    on its internal backplane to the joints ``joint_ids`` (in joint order), which sends
    their sampled q, dq, tau in one CAN FD TPDO (TPDO1, 0x180 + its node ID). Its TPDO1
    mapping powers on as :func:`hub_tpdo_map`; the master maps it again at bring-up."""
    ids = tuple(joint_ids)
    if not 1 <= len(ids) <= HUB_MAX_JOINTS:
        raise ValueError(f"CAN FD arm hub: 1..{HUB_MAX_JOINTS} joints (8 bytes each, then its status and counter "
                         f"bytes, in one 64-byte frame), got {len(ids)}")

    def per_joint(dtype: DataType, unit: str, mappable: bool = True, default=None):
        return [(f"Joint {k}", dtype, RO, ids[k - 1] if default == "id" else 0,
                 {"unit": unit, "pdo_mappable": mappable}) for k in range(1, len(ids) + 1)]

    objs = [
        *_cia301_objects(DEVICE_TYPE_HUB, device_name, HUB_PRODUCT_CODE),
        _pdo_comm(TPDO_COMM_INDEX, "TPDO1 communication parameter", NodeRelative(TPDO_BASES[0]), 1),
        _pdo_map(TPDO_MAP_INDEX, "TPDO1 mapping parameter", hub_tpdo_map(len(ids)), max_entries=HUB_MAX_MAPPED),
        _record(HUB_POSITION_INDEX, "Joint position actual value", per_joint(I32, "urad"), otype=ObjectType.ARRAY),
        _record(HUB_VELOCITY_INDEX, "Joint velocity actual value (PDO)", per_joint(I16, "mrad/s"),
                otype=ObjectType.ARRAY),
        _record(HUB_TORQUE_INDEX, "Joint torque actual value (PDO)", per_joint(I16, "the joint's torque scale"),
                otype=ObjectType.ARRAY),
        _record(HUB_JOINT_IDS_INDEX, "Joint node ID", per_joint(U8, "", False, "id"), otype=ObjectType.ARRAY),
        _var(HUB_STATUS_INDEX, "Joint sample status", U8, RO, 0, pdo_mappable=True),
        _var(HUB_COUNTER_INDEX, "Sample counter", U8, RO, 0, pdo_mappable=True),
    ]
    return ObjectDictionary("fd_arm_hub", tuple(objs))


DUMMY_TYPES = {int(dt): dt for dt in (I8, I16, I32, U8, U16, U32)}
"""Dummy mapping objects 0x0002..0x0007 (EDS [DummyUsage]): their index is their data type."""


def mapped_types(od: ObjectDictionary, mapping: Sequence[MappingEntry]) -> tuple[DataType, ...]:
    """The wire types of ``mapping`` in mapping order, as ``od`` defines its objects (a dummy
    entry 0x0002..0x0007: its own type): what a PDO of that mapping carries. ValueError
    for an object ``od`` does not have or an entry whose length is not its type's."""
    out = []
    for me in mapping:
        if me.index in DUMMY_TYPES and me.subindex == 0:
            dt = DUMMY_TYPES[me.index]
        else:
            try:
                dt = od.entry(me.index, me.subindex).dtype
            except SdoAbortError:
                raise ValueError(f"PDO mapping of the {od.device} dictionary: it has no object "
                                 f"0x{me.index:04X}:{me.subindex}") from None
        if dt.bits != me.bits:
            raise ValueError(f"PDO mapping of the {od.device} dictionary: 0x{me.index:04X}:{me.subindex} "
                             f"maps {me.bits} bits, its type {dt.name} has {dt.bits}")
        out.append(dt)
    return tuple(out)


# --------------------------------------------------------------------------- one node's values

WriteHook = Callable[[Entry, int | float | str], None]


def _table_reader(table, keys: Sequence) -> Callable[[], tuple]:
    """A function that returns ``table[key]`` for each of ``keys`` as a tuple, in one
    C-level ``itemgetter`` (a store's value dict, or a process image and its slots)."""
    if not keys:
        return tuple
    if len(keys) == 1:
        key = keys[0]
        return lambda: (table[key],)
    get = itemgetter(*keys)
    return lambda: get(table)


class ObjectStore:
    """One node's object values, with the checks of an SDO server.

    ``read``/``write`` take and return wire bytes (what SDO carries) and raise
    :class:`SdoAbortError` with the abort code a CiA 301 server answers. ``get``/``set`` are
    the device's own (local) access, without access-type checks. Hooks registered with
    :meth:`on_write` run after the range check and may veto by raising SdoAbortError.
    """

    def __init__(self, od: ObjectDictionary, node_id: int):
        self.od = od
        self.node_id = node_id
        self._values: dict[tuple[int, int], int | float | str] = {}
        self._hooks: dict[tuple[int, int], WriteHook] = {}
        self.reset()

    def reset(self, indices: Iterable[int] | None = None) -> None:
        """Load defaults (all objects, or only those in ``indices``, e.g. the comm area)."""
        keep = None if indices is None else set(indices)
        for e in self.od:
            if keep is None or e.index in keep:
                self._values[(e.index, e.subindex)] = e.default_for(self.node_id)

    def on_write(self, index: int, subindex: int, hook: WriteHook) -> None:
        self.od.entry(index, subindex)
        self._hooks[(index, subindex)] = hook

    def get(self, index: int, subindex: int = 0):
        try:
            return self._values[(index, subindex)]
        except KeyError:
            self.od.entry(index, subindex)  # raises the right abort
            raise

    def reader(self, keys: Sequence[tuple[int, int]]) -> Callable[[], tuple]:
        """A function that returns the values of ``keys`` (index, sub-index) as a tuple, for
        a PDO read at every SYNC: one C-level ``itemgetter`` on the value table, which stays
        the same dict for the store's life (``reset`` reloads it in place)."""
        return _table_reader(self._values, keys)

    def set(self, index: int, subindex: int, value) -> None:
        """Local write by the device itself (no access or hook checks)."""
        self._values[(index, subindex)] = value

    def set_many(self, values: dict[tuple[int, int], int]) -> None:
        """Local writes of several objects at once, ``{(index, sub-index): value}`` (a
        device's sample at a SYNC): as :meth:`set`, no access or hook checks."""
        self._values.update(values)

    def read(self, index: int, subindex: int) -> bytes:
        e = self.od.entry(index, subindex)
        if not e.access.readable:
            raise SdoAbortError(Abort.WRITE_ONLY, index=index, subindex=subindex)
        return pack_value(e.dtype, self._values[(index, subindex)])

    def check_writable(self, index: int, subindex: int) -> int | None:
        """SDO download initiate: the abort for a missing or read-only object, else its
        length in bytes (None: variable length)."""
        e = self.od.entry(index, subindex)
        if not e.access.writable:
            raise SdoAbortError(Abort.READ_ONLY, index=index, subindex=subindex)
        return e.dtype.size

    def write(self, index: int, subindex: int, data: bytes) -> None:
        e = self.od.entry(index, subindex)
        if not e.access.writable:
            raise SdoAbortError(Abort.READ_ONLY, index=index, subindex=subindex)
        if e.dtype.size is not None and len(data) != e.dtype.size:
            code = Abort.LENGTH_TOO_HIGH if len(data) > e.dtype.size else Abort.LENGTH_TOO_LOW
            raise SdoAbortError(code, index=index, subindex=subindex)
        try:
            value = unpack_value(e.dtype, data)
        except ProtocolError:
            raise SdoAbortError(Abort.LENGTH_MISMATCH, index=index, subindex=subindex) from None
        if e.low is not None and value < e.low:
            raise SdoAbortError(Abort.VALUE_TOO_LOW, index=index, subindex=subindex)
        if e.high is not None and value > e.high:
            raise SdoAbortError(Abort.VALUE_TOO_HIGH, index=index, subindex=subindex)
        hook = self._hooks.get((index, subindex))
        if hook is not None:
            hook(e, value)
        self._values[(index, subindex)] = value

    # --- PDO mapping helpers (shared by nodes; the codec packs the values)
    def mapping(self, map_index: int) -> list[MappingEntry]:
        n = self.get(map_index, 0)
        return [MappingEntry.from_u32(self.get(map_index, i)) for i in range(1, n + 1)]

    def check_mappable(self, me: MappingEntry, rpdo: bool) -> DataType:
        """Data type of a mapping entry, or the abort a server answers (0x06040041 etc.)."""
        if me.index in DUMMY_TYPES and me.subindex == 0:
            dt = DUMMY_TYPES[me.index]
            if not rpdo:  # dummy entries only make sense in a received PDO
                raise SdoAbortError(Abort.NOT_MAPPABLE, index=me.index, subindex=me.subindex)
        else:
            try:
                e = self.od.entry(me.index, me.subindex)
            except SdoAbortError:
                raise SdoAbortError(Abort.NO_OBJECT, index=me.index, subindex=me.subindex) from None
            if not e.pdo_mappable or (rpdo and not e.access.writable) or (
                    not rpdo and not e.access.readable):
                raise SdoAbortError(Abort.NOT_MAPPABLE, index=me.index, subindex=me.subindex)
            dt = e.dtype
        if dt.bits != me.bits:
            raise SdoAbortError(Abort.LENGTH_MISMATCH, index=me.index, subindex=me.subindex)
        return dt


class ImageObjectStore(ObjectStore):
    """An :class:`ObjectStore` whose PDO-mappable objects (and ``extra`` keys a device needs
    at every SYNC, e.g. 0x6072) live in a process image: one int64 row, ``image``, that the
    compiled SYNC answer (:mod:`drivers.protocol.node_kernels`) reads and writes in place.
    SDO reads and writes, ``get``/``set`` and the hooks behave as the plain store's; the
    image objects hold integers (their types are the integer types)."""

    def __init__(self, od: ObjectDictionary, node_id: int, extra: Sequence[tuple[int, int]] = ()):
        keys = [(e.index, e.subindex) for e in od if e.pdo_mappable] + list(extra)
        bad = [f"0x{i:04X}:{s}" for i, s in keys
               if not od.entry(i, s).dtype.is_integer or od.entry(i, s).dtype.bits > 32]
        if bad:
            raise ValueError(f"process image: integer objects of up to 32 bits only, got {', '.join(bad)}")
        self.image_keys: tuple[tuple[int, int], ...] = tuple(dict.fromkeys(keys))
        """the image's objects, slot by slot"""
        self.slot: dict[tuple[int, int], int] = {k: i for i, k in enumerate(self.image_keys)}
        """(index, sub-index) -> its slot in the image row"""
        self.image = np.zeros(len(self.image_keys), dtype=np.int64)
        self._img = memoryview(self.image)
        super().__init__(od, node_id)

    def bind_image(self, row: np.ndarray) -> None:
        """Move the image into ``row`` (a node group's shared array), values kept."""
        if row.dtype != np.int64 or row.ndim != 1 or row.size < self.image.size or not row.flags.c_contiguous:
            raise ValueError(f"process image: a contiguous int64 row of >= {self.image.size} slots expected")
        row[:self.image.size] = self.image
        self.image = row
        self._img = memoryview(row)

    def entry_of_slot(self, slot: int) -> MappingEntry:
        """The mapping entry of an image slot (index, sub-index, the type's bits)."""
        index, sub = self.image_keys[slot]
        return MappingEntry(index, sub, self.od.entry(index, sub).dtype.bits)

    def reset(self, indices: Iterable[int] | None = None) -> None:
        super().reset(indices)
        values, img = self._values, self._img
        for key, slot in self.slot.items():
            if key in values:
                img[slot] = values.pop(key)

    def get(self, index: int, subindex: int = 0):
        slot = self.slot.get((index, subindex))
        return super().get(index, subindex) if slot is None else self._img[slot]

    def reader(self, keys: Sequence[tuple[int, int]]) -> Callable[[], tuple]:
        if not keys or any(k not in self.slot for k in keys):
            return super().reader(keys)
        return _table_reader(self._img, [self.slot[k] for k in keys])

    def set(self, index: int, subindex: int, value) -> None:
        slot = self.slot.get((index, subindex))
        if slot is None:
            self._values[(index, subindex)] = value
        else:
            self._img[slot] = value

    def set_many(self, values: dict[tuple[int, int], int]) -> None:
        for (index, subindex), v in values.items():
            self.set(index, subindex, v)

    def read(self, index: int, subindex: int) -> bytes:
        slot = self.slot.get((index, subindex))
        if slot is None:
            return super().read(index, subindex)
        if not self.od.entry(index, subindex).access.readable:
            raise SdoAbortError(Abort.WRITE_ONLY, index=index, subindex=subindex)
        return pack_value(self.od.entry(index, subindex).dtype, self._img[slot])

    def write(self, index: int, subindex: int, data: bytes) -> None:
        super().write(index, subindex, data)  # checks, hooks, then the value in the table
        slot = self.slot.get((index, subindex))
        if slot is not None:
            self._img[slot] = self._values.pop((index, subindex))
