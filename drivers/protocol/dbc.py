"""DBC databases generated from the object dictionaries, with cantools' database API.

A DBC lets any CAN tool (cantools, SavvyCAN, PCAN-View, Vector tools, Foxglove's CAN
decoders) decode a capture of our bus. :func:`build_database` takes the nodes of one bus
as (node id, :class:`ObjectDictionary`) and makes one message per valid PDO of the
dictionary's power-on mapping (the mapping our master also configures), one signal per
mapped object with its scale to SI units, unit and range, plus the frames every CiA 301
node has (NMT, SYNC, EMCY, heartbeat) and the optional packed torque RPDOs. The shipped
files in ``drivers/dbc/`` are written by ``python -m sim_target.dbc`` from the sim target's
own node dictionaries (per-joint torque scales included) and checked by
``tests/test_dbc.py``. SDO frames are not described: they are a protocol, not signals.

The CAN FD profile (``bus.fd: true``) has its own file per robot (``<robot>_fd.dbc``,
``build_database(nodes, fd=True)``): bus type "CAN FD", every message an FD frame
(``VFrameFormat`` StandardCAN_FD, bit-rate switch), the one FD arm RPDO that the
master maps into every joint's RPDO1 in place of the per-joint RPDO1 messages, and, with
the arm hub among the nodes (``bus.fd_arm_tpdo``), its one FD arm TPDO in place of the
joints' TPDO1 messages.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cantools
from cantools.database.can import Database, Message, Node, Signal
from cantools.database.can.formats.dbc import DbcSpecifics
from cantools.database.can.formats.dbc.dbc_attribute import DbcAttribute
from cantools.database.can.formats.dbc.dbc_attribute_definition import DbcAttributeDefinition
from cantools.database.conversion import BaseConversion

from drivers.protocol import pdo
from drivers.protocol.datatypes import DataType
from drivers.protocol.constants import (
    COB_NMT, COB_SYNC, FD_ARM_RPDO_COB_ID, MASTER_NODE_ID, PACKED_RPDO_COB_IDS, HeartbeatState, emcy_cob,
    heartbeat_cob, rpdo_cob, tpdo_cob,
)
from drivers.protocol.od import (
    CONTROLWORD_INDEX, DUMMY_TYPES, HUB_COUNTER_INDEX, HUB_JOINT_IDS_INDEX, HUB_STATUS_INDEX, MODE_CSP, MODE_CST, MODE_CSV,
    MODES_DISPLAY_INDEX, MODES_OF_OPERATION_INDEX, PDO_COB_INVALID, POSITION_ACTUAL_INDEX, RATED_TORQUE_INDEX,
    RPDO_COMM_INDEX, RPDO_MAP_INDEX, TARGET_TORQUE_PDO_INDEX, TORQUE_PDO_INDEX, TORQUE_SCALE_INDEX, TPDO_COMM_INDEX,
    TPDO_MAP_INDEX, VELOCITY_PDO_INDEX, Entry, MappingEntry, ObjectDictionary,
)

DBC_DIR = Path(__file__).resolve().parents[1] / "dbc"
"""Where the shipped DBC files live (``drivers/dbc/``, beside ``drivers/eds/``)."""
MASTER = "Master"


@dataclass(frozen=True)
class BusNode:
    """One node of the bus a DBC describes."""

    node_id: int
    od: ObjectDictionary

    @property
    def name(self) -> str:
        prefix = {"joint": "Joint", "fd_arm_hub": "Hub"}.get(self.od.device, "FT")
        return f"{prefix}{self.node_id}"


def signal_name(entry: Entry) -> str:
    """A DBC identifier from an object name: 'Velocity actual value (PDO)' -> 'VelocityActualValue'."""
    words = re.sub(r"\(.*?\)", "", entry.name).replace("-", " ").split()
    return "".join(w[:1].upper() + w[1:] for w in words)


def scale_and_unit(entry: Entry, od: ObjectDictionary) -> tuple[float, str]:
    """SI scale and unit of a mapped object, from its unit in the dictionary and the codec's
    PDO scales (the one place they are defined)."""
    unit = entry.unit
    if unit == "urad":
        return pdo.POSITION_SCALE, "rad"
    if unit == "mrad/s":
        return pdo.VELOCITY_SCALE, "rad/s"
    if unit == "0.01 N":
        return pdo.FORCE_SCALE, "N"
    if unit == "0.001 N m":
        return pdo.FT_TORQUE_SCALE, "N m"
    if unit == "torque scale":
        return od.entry(TORQUE_SCALE_INDEX, 0).default / 1e6, "N m"
    if unit == "per mille of rated torque":
        return od.entry(RATED_TORQUE_INDEX, 0).default / 1e6, "N m"  # 0x6076 [mN m] / 1000 per count
    if unit:
        raise ValueError(f"{od.device} 0x{entry.index:04X}:{entry.subindex:02X} '{entry.name}': "
                         f"unit {unit!r} has no SI scale for a DBC (known: urad, mrad/s, 0.01 N, "
                         f"0.001 N m, torque scale, per mille of rated torque)")
    return 1, ""


def _raw_range(dtype: DataType) -> tuple[int, int]:
    bits = dtype.bits
    if dtype.name.startswith("INTEGER"):
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    return 0, (1 << bits) - 1


_MODE_NAMES = {0: "NoMode", MODE_CSP: "CyclicSynchronousPosition", MODE_CSV: "CyclicSynchronousVelocity",
               MODE_CST: "CyclicSynchronousTorque"}
CHOICES = {(MODES_DISPLAY_INDEX, 0): _MODE_NAMES, (MODES_OF_OPERATION_INDEX, 0): _MODE_NAMES}


def _signal(name: str, start: int, entry: Entry, od: ObjectDictionary, receivers: list[str],
            comment: str | None = None) -> Signal:
    scale, unit = scale_and_unit(entry, od)
    lo, hi = _raw_range(entry.dtype)
    if entry.low is not None:
        lo = entry.low
    if entry.high is not None:
        hi = entry.high
    choices = CHOICES.get((entry.index, entry.subindex))
    conv = BaseConversion.factory(scale=scale, offset=0, choices=dict(choices) if choices else None)
    return Signal(name, start, entry.dtype.bits, "little_endian", entry.dtype.name.startswith("INTEGER"),
                  conversion=conv, minimum=_round(lo * scale), maximum=_round(hi * scale), unit=unit or None,
                  receivers=receivers,
                  comment=comment or f"0x{entry.index:04X}:{entry.subindex:02X} {entry.name}")


def _round(x: float) -> float | int:
    r = round(x, 9)
    return int(r) if float(r).is_integer() else r


def _ttype_text(ttype: int) -> str:
    if ttype == 0:
        return "transmission type 0: at the SYNC after a change"
    if ttype == 1:
        return "transmission type 1: every SYNC"
    if ttype <= 240:
        return f"transmission type {ttype}: at the SYNCs whose counter is a multiple of {ttype}"
    return f"transmission type 0x{ttype:X}: event-driven (on change, inhibit time, event timer)"


def pdo_messages(node: BusNode) -> list[Message]:
    """One message per valid PDO of the node's power-on mapping."""
    od = node.od
    out = []
    for base_c, base_m, rx in ((RPDO_COMM_INDEX, RPDO_MAP_INDEX, True), (TPDO_COMM_INDEX, TPDO_MAP_INDEX, False)):
        for i in range(4):
            if not od.has_object(base_c + i):
                continue
            cob = od.entry(base_c + i, 1).default_for(node.node_id)
            count = od.entry(base_m + i, 0).default
            if cob & PDO_COB_INVALID or not count:
                continue
            ttype = od.entry(base_c + i, 2).default
            kind = f"{'R' if rx else 'T'}PDO{i + 1}"
            receivers = [node.name] if rx else [MASTER]
            signals, start = [], 0
            for k in range(1, count + 1):
                me = MappingEntry.from_u32(od.entry(base_m + i, k).default)
                if me.index in DUMMY_TYPES:
                    start += me.bits
                    continue
                e = od.entry(me.index, me.subindex)
                signals.append(_signal(signal_name(e), start, e, od, receivers))
                start += me.bits
            out.append(Message(cob & 0x7FF, f"{node.name}_{kind}", start // 8, signals,
                               senders=[MASTER if rx else node.name],
                               comment=f"{kind} of node {node.node_id} ({od.device}), {_ttype_text(ttype)}"))
    return out


def _u(name: str, start: int, bits: int, receivers: list[str], comment: str, choices=None,
       unit: str | None = None) -> Signal:
    conv = BaseConversion.factory(scale=1, offset=0, choices=choices)
    return Signal(name, start, bits, "little_endian", False, conversion=conv, minimum=0,
                  maximum=(1 << bits) - 1, unit=unit, receivers=receivers, comment=comment)


HEARTBEAT_CHOICES = {int(s): s.name.title().replace("_", "") for s in HeartbeatState}


def service_messages(nodes: Sequence[BusNode]) -> list[Message]:
    """NMT, SYNC (with counter), and each node's EMCY and heartbeat (CiA 301)."""
    names = [n.name for n in nodes]
    out = [
        Message(COB_NMT, "NMT", 2, [
            _u("Command", 0, 8, names, "NMT command specifier",
               {1: "Start", 2: "Stop", 0x80: "EnterPreOperational", 0x81: "ResetNode", 0x82: "ResetCommunication"}),
            _u("NodeId", 8, 8, names, "addressed node (0 = all)"),
        ], senders=[MASTER], comment="CiA 301 NMT node control"),
        Message(COB_SYNC, "SYNC", 1, [_u("Counter", 0, 8, names, "SYNC counter 1..0x1019 (a 0-byte SYNC has none)")],
                senders=[MASTER], comment="CiA 301 SYNC with counter"),
        Message(heartbeat_cob(MASTER_NODE_ID), "Heartbeat_Master", 1,
                [_u("State", 0, 8, names, "NMT state of the master", HEARTBEAT_CHOICES)],
                senders=[MASTER], comment="the master's heartbeat (node id 0x7F), consumed by the joints (0x1016)"),
    ]
    for n in nodes:
        out.append(Message(emcy_cob(n.node_id), f"{n.name}_EMCY", 8, [
            _u("ErrorCode", 0, 16, [MASTER], "CiA 301 emergency error code (0x0000 = error reset)"),
            _u("ErrorRegister", 16, 8, [MASTER], "0x1001 error register"),
            _u("Manufacturer", 24, 40, [MASTER], "manufacturer-specific error field"),
        ], senders=[n.name], comment=f"EMCY of node {n.node_id}"))
        out.append(Message(heartbeat_cob(n.node_id), f"{n.name}_Heartbeat", 1,
                           [_u("State", 0, 8, [MASTER], "NMT state (0 = boot-up)", HEARTBEAT_CHOICES)],
                           senders=[n.name], comment=f"heartbeat / boot-up of node {n.node_id}"))
    return out


def packed_rpdo_messages(nodes: Sequence[BusNode]) -> list[Message]:
    """The optional packed torque RPDOs (``bus.packed_rpdo``): up to 4 joints' target
    torques per frame at each joint's torque scale, mapped by the master at bring-up."""
    joints = [n for n in nodes if n.od.device == "joint"]
    out = []
    per, slot = pdo.PACKED_MAX_JOINTS, pdo.PACKED_TORQUE.size
    for f, cob in enumerate(PACKED_RPDO_COB_IDS):
        group = joints[per * f: per * f + per]
        if not group:
            break
        sigs = [_signal(f"TargetTorque{n.name}", 8 * slot * k, n.od.entry(TARGET_TORQUE_PDO_INDEX, 0), n.od,
                        [n.name], comment=f"0x2003 Target torque (PDO) of node {n.node_id}")
                for k, n in enumerate(group)]
        out.append(Message(cob, f"PackedTorque{f + 1}", slot * len(group), sigs, senders=[MASTER],
                           comment="packed torque RPDO (only with bus.packed_rpdo: true), transmission type 1"))
    return out


def fd_arm_rpdo_message(nodes: Sequence[BusNode]) -> Message:
    """The CAN FD arm RPDO (``bus.fd``): per joint, in joint order, its controlword and
    target torque at its torque scale, 4 bytes each, padded to a valid FD length; each
    joint maps its slot into its RPDO1 at bring-up (32-bit dummies for the others)."""
    joints = [n for n in nodes if n.od.device == "joint"]
    slot = pdo.JOINT_RPDO1  # each joint's slot: its RPDO1's layout
    cw_at, target_at = (8 * o for o in slot.offsets)
    sigs = []
    for k, n in enumerate(joints):
        at = 8 * slot.size * k
        sigs.append(_signal(f"Controlword{n.name}", at + cw_at, n.od.entry(CONTROLWORD_INDEX, 0), n.od, [n.name],
                            comment=f"0x6040 Controlword of node {n.node_id}"))
        sigs.append(_signal(f"TargetTorque{n.name}", at + target_at, n.od.entry(TARGET_TORQUE_PDO_INDEX, 0), n.od,
                            [n.name], comment=f"0x2003 Target torque (PDO) of node {n.node_id}"))
    return Message(FD_ARM_RPDO_COB_ID, "ArmRpdoFD", pdo.fd_arm_rpdo_length(len(joints)), sigs, senders=[MASTER],
                   is_fd=True, comment="CAN FD arm RPDO (bus.fd: true): every joint's controlword and target torque, "
                                       "transmission type 1; mapped into each joint's RPDO1")


def fd_arm_tpdo_message(nodes: Sequence[BusNode]) -> Message | None:
    """The CAN FD arm TPDO (``bus.fd_arm_tpdo``; None when ``nodes`` has no arm hub): the
    hub's TPDO1, per joint in joint order its position, velocity and torque, scaled as the
    joint's own TPDO1 (its torque at its torque scale), 8 bytes each, padded to a valid FD
    length."""
    hub = next((n for n in nodes if n.od.device == "fd_arm_hub"), None)
    if hub is None:
        return None
    joints = {n.node_id: n for n in nodes if n.od.device == "joint"}
    n_carried = hub.od.entry(HUB_JOINT_IDS_INDEX, 0).default
    carried = [hub.od.entry(HUB_JOINT_IDS_INDEX, k).default for k in range(1, n_carried + 1)]
    if sorted(carried) != sorted(joints):
        raise ValueError(f"DBC: the arm hub {hub.node_id} carries joints {carried}, the bus has {sorted(joints)}")
    sigs = []
    tpdo1 = pdo.JOINT_TPDO1  # each joint's slot: its TPDO1's layout
    fields = tuple(zip(("Position", "Velocity", "Torque"),
                       (POSITION_ACTUAL_INDEX, VELOCITY_PDO_INDEX, TORQUE_PDO_INDEX), (8 * o for o in tpdo1.offsets)))
    for k, nid in enumerate(carried):
        j = joints[nid]
        for what, index, start in fields:
            e = j.od.entry(index, 0)
            sigs.append(_signal(f"{what}{j.name}", 8 * tpdo1.size * k + start, e, j.od, [MASTER],
                                comment=f"0x{index:04X} {e.name} of node {nid}, as its TPDO1 carries it"))
    at = 8 * pdo.FD_ARM_TPDO_STATUS_AT * len(carried)
    for k, (index, what, comment) in enumerate((
            (HUB_STATUS_INDEX, "SampleStatus", "bit k: joint k + 1 sampled at this SYNC (its values fresh)"),
            (HUB_COUNTER_INDEX, "SampleCounter", "+1 at every SYNC the hub samples, wraps at 256"))):
        e = hub.od.entry(index, 0)
        sigs.append(_signal(f"{what}{hub.name}", at + 8 * k, e, hub.od, [MASTER],
                            comment=f"0x{index:04X} {e.name} of the arm hub: {comment}"))
    cob = hub.od.entry(TPDO_COMM_INDEX, 1).default_for(hub.node_id)
    return Message(cob & 0x7FF, f"{hub.name}_ArmTpdoFD", pdo.fd_arm_tpdo_length(len(carried)), sigs,
                   senders=[hub.name], is_fd=True,
                   comment=f"CAN FD arm TPDO (bus.fd_arm_tpdo): TPDO1 of the arm hub, node {hub.node_id}, every "
                           "joint's position, velocity and torque, then its joint sample status and sample "
                           "counter, transmission type 1; the joints' own TPDO1 are switched off at bring-up")


_BUS_TYPE = DbcAttributeDefinition("BusType", default_value="", kind=None, type_name="STRING")
"""the database attribute by which DBC tools (and cantools' writer) tell a CAN FD bus"""


def build_database(nodes: Sequence[BusNode], fd: bool = False) -> Database:
    """The DBC database of one bus; ``fd``: the CAN FD profile (every message an FD frame,
    the FD arm RPDO in place of the joints' RPDO1 and of the packed RPDOs)."""
    ids = [n.node_id for n in nodes]
    if len(set(ids)) != len(ids):
        raise ValueError(f"DBC: node ids {ids} are not unique")
    messages = service_messages(nodes) + ([fd_arm_rpdo_message(nodes)] if fd else packed_rpdo_messages(nodes))
    arm_tpdo = fd_arm_tpdo_message(nodes) if fd else None
    if any(n.od.device == "fd_arm_hub" for n in nodes) and not fd:
        raise ValueError("DBC: the CAN FD arm hub is on the CAN FD profile only (build_database(..., fd=True))")
    if arm_tpdo is not None:
        messages.append(arm_tpdo)
    for n in nodes:
        if n.od.device == "fd_arm_hub":
            continue  # its one PDO is the arm TPDO above
        pdos = pdo_messages(n)
        if fd and n.od.device == "joint":  # its RPDO1 is remapped to its slot of the FD arm RPDO
            pdos = [m for m in pdos if m.frame_id != rpdo_cob(1, n.node_id)]
            if arm_tpdo is not None:  # its TPDO1 is switched off: the hub sends its values
                pdos = [m for m in pdos if m.frame_id != tpdo_cob(1, n.node_id)]
        messages += pdos
    messages.sort(key=lambda m: m.frame_id)
    specifics = None
    if fd:
        for m in messages:
            m.is_fd = True
        specifics = DbcSpecifics(attributes={"BusType": DbcAttribute("CAN FD", _BUS_TYPE)},
                                 attribute_definitions={"BusType": _BUS_TYPE})
    db = Database(messages=messages, nodes=[Node(MASTER, comment="the CANopen master (NMT, SYNC)")]
                  + [Node(n.name, comment=f"node {n.node_id}: {n.od.device}") for n in nodes],
                  version="", dbc_specifics=specifics)
    db.refresh()
    return db


def generate_dbc(nodes: Sequence[BusNode], fd: bool = False) -> str:
    """The DBC text (cantools writes CRLF; the shipped files use LF like the rest of the repo)."""
    return build_database(nodes, fd).as_dbc_string().replace("\r\n", "\n")


def differences(shipped: Database, expected: Database) -> list[str]:
    """What a shipped DBC says differently from the dictionaries (one line per difference,
    naming the message and signal), empty when they agree."""
    out = []
    exp = {m.frame_id: m for m in expected.messages}
    got = {m.frame_id: m for m in shipped.messages}
    for fid in sorted(exp.keys() - got.keys()):
        out.append(f"message 0x{fid:03X} {exp[fid].name}: missing")
    for fid in sorted(got.keys() - exp.keys()):
        out.append(f"message 0x{fid:03X} {got[fid].name}: not in the dictionaries")
    for fid in sorted(exp.keys() & got.keys()):
        e, g = exp[fid], got[fid]
        where = f"message 0x{fid:03X} {e.name}"
        if (g.name, g.length) != (e.name, e.length):
            out.append(f"{where}: name/length {g.name}/{g.length}, expected {e.name}/{e.length}")
        if g.is_fd != e.is_fd:
            out.append(f"{where}: {'a CAN FD' if g.is_fd else 'a classic CAN'} frame, expected "
                       f"{'a CAN FD' if e.is_fd else 'a classic CAN'} frame")
        es = {s.name: s for s in e.signals}
        gs = {s.name: s for s in g.signals}
        for name in sorted(es.keys() ^ gs.keys()):
            out.append(f"{where} signal {name}: {'missing' if name in es else 'not in the dictionaries'}")
        for name in sorted(es.keys() & gs.keys()):
            a, b = gs[name], es[name]
            for field in ("start", "length", "byte_order", "is_signed", "scale", "offset", "minimum",
                          "maximum", "unit", "choices"):
                va, vb = getattr(a, field), getattr(b, field)
                if field == "choices":
                    va = {int(k): str(v) for k, v in (va or {}).items()}
                    vb = {int(k): str(v) for k, v in (vb or {}).items()}
                if va != vb:
                    out.append(f"{where} signal {name}: {field} {va!r}, expected {vb!r}")
    return out


def load(path: Path) -> Database:
    """A DBC file through cantools (a syntax error names the file and line)."""
    return cantools.database.load_file(str(path), database_format="dbc", strict=True)
