"""Devices from an EDS or DCF, served beside the arm's nodes (``python -m sim_target --extra-node``).

``--extra-node FILE[:NODE_ID][:dictionary]``: the device the file describes
(:func:`drivers.protocol.eds_import.load_device_file`: its objects, defaults, access rights,
limits and PDO mappings) as a plain dictionary node, a :class:`drivers.slave.node.Cia301Node`
over an :class:`ObjectStore` of its dictionary: NMT, heartbeat, SDO read/write with the
file's access rights and limits, its TPDOs sent at SYNC or on a change of a mapped value
(as their transmission types say) with the dictionary's values, its RPDOs written into the
dictionary. The node id is ``NODE_ID`` or the DCF's ``[DeviceComissioning] NodeID``.

A CiA 402 drive's file (0x1000's low 16 bits 402) is refused unless ``:dictionary`` says
to serve its dictionary without the drive's behaviour: binding a foreign drive to a plant
joint is not offered (every joint of the plant is served by the arm's own joint node; see
docs/PROTOCOL.md "Devices from an EDS").
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivers.protocol.eds_import import PDOS_SERVED, DeviceFile, DeviceFileError, load_device_file
from drivers.protocol.od import RPDO_MAP_INDEX, TPDO_MAP_INDEX, MappingEntry, ObjectStore
from drivers.slave.node import Cia301Node

PROFILE_DRIVE = 402
"""CiA 402 (drives and motion control): 0x1000's low 16 bits"""
DICTIONARY_OPTION = "dictionary"


@dataclass(frozen=True)
class ExtraNodeSpec:
    """One ``--extra-node`` argument."""

    spec: str
    path: Path
    node_id: int | None
    """None: the DCF's ``[DeviceComissioning] NodeID``"""
    dictionary: bool = False
    """``:dictionary``: a CiA 402 drive's dictionary served without the drive's behaviour"""


def parse_extra_node(spec: str) -> ExtraNodeSpec:
    """``FILE[:NODE_ID][:dictionary]`` (NODE_ID decimal or 0x hex, 1..127); ValueError naming
    what is wrong."""
    path, *opts = spec.split(":")
    if not path:
        raise ValueError(f"--extra-node {spec!r}: FILE[:NODE_ID][:dictionary] expected (an .eds or .dcf file)")
    node_id, dictionary = None, False
    for opt in opts:
        if opt == DICTIONARY_OPTION and not dictionary:
            dictionary = True
            continue
        try:
            value = int(opt, 0)
        except ValueError:
            value = None
        if value is None or node_id is not None or not 1 <= value <= 127:
            raise ValueError(f"--extra-node {spec!r}: {opt!r}: a node id 1..127 (once) or "
                             f"{DICTIONARY_OPTION!r} expected after the file")
        node_id = value
    return ExtraNodeSpec(spec, Path(path), node_id, dictionary)


def load_extra_node(spec: ExtraNodeSpec, *, fd: bool) -> DeviceFile:
    """The device of ``spec``, checked for the bus profile (``fd``: PDOs of up to 64 bytes,
    else 8). :class:`DeviceFileError` for what cannot be served."""
    dev = load_device_file(spec.path, spec.node_id)
    if dev.profile == PROFILE_DRIVE and not spec.dictionary:
        raise DeviceFileError(
            f"{spec.path}: a CiA 402 drive (0x1000 low 16 bits = 402): binding a drive from a file to a plant "
            f"joint is not offered (each plant joint is the arm's own joint node); give "
            f"{spec.spec}:{DICTIONARY_OPTION} to serve its dictionary without CiA 402 behaviour")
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


def extra_node(dev: DeviceFile, *, realtime: bool, fd: bool) -> Cia301Node:
    """The plain dictionary node serving ``dev`` (``realtime``: its consumed heartbeats are
    watched on the wall clock)."""
    return Cia301Node(dev.node_id, ObjectStore(dev.od, dev.node_id), realtime=realtime, fd=fd)
