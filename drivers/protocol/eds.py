"""EDS and DCF (CiA 306) files generated from the object dictionaries in :mod:`drivers.protocol.od`.

``python -m drivers.protocol.eds`` rewrites ``drivers/eds/*.eds`` (one per device type);
``python -m sim_target.dcf`` the DCFs beside them (one per node of each shipped robot, from
the dictionary that node holds, :func:`generate_dcf`). ``tests/test_od_eds.py`` checks that
the shipped files equal the generated text, that a third-party CANopen tool (the ``canopen``
package) loads them into the same objects and values, and that lely's ``dcfchk`` accepts them.
The text is deterministic: the ``[FileInfo]`` times are the fixed :data:`CREATED` and
:data:`MODIFIED`, not the time of generation.
"""
from __future__ import annotations

import sys
from datetime import datetime
from pathlib import Path

from drivers.protocol.od import (
    DEVICE_NAME_INDEX, DEVICE_TYPE_INDEX, DUMMY_TYPES, ERROR_REGISTER_INDEX, IDENTITY_INDEX, MANUFACTURER_AREA,
    RPDO_COMM_INDEX, RPDO_MAP_INDEX, TPDO_COMM_INDEX, TPDO_MAP_INDEX, Entry, NodeRelative, ObjectDictionary,
    ObjectType, ft_dictionary, hub_dictionary, joint_dictionary,
)

EDS_DIR = Path(__file__).resolve().parents[1] / "eds"
"""Where the shipped EDS files live (``drivers/eds/``, the place users load them from)."""
EDS_FILES = {"lwa3_joint.eds": joint_dictionary, "ft_sensor.eds": ft_dictionary,
             "lwa3_fd_hub.eds": hub_dictionary,
             "planar3_fd_hub.eds": lambda: hub_dictionary((1, 2, 3), "LWA3-sim planar3 CAN FD arm hub")}
"""the shipped files and their dictionaries (the CAN FD arm hubs' for the lwa3's joints 1..7
and the planar3's 1..3; the planar3's joints are of the one joint device type)"""
MANDATORY = (DEVICE_TYPE_INDEX, ERROR_REGISTER_INDEX, IDENTITY_INDEX)
AUTHOR = "lwa3-hil"
"""``CreatedBy`` and ``ModifiedBy`` of every file"""
CREATED = {"lwa3_joint.eds": datetime(2026, 12, 13, 1, 36), "ft_sensor.eds": datetime(2026, 12, 13, 1, 36),
           "lwa3_fd_hub.eds": datetime(2026, 12, 16, 14, 46)}
"""``CreationDate``/``CreationTime`` of an EDS: the commit that added it (UTC); a file not
listed (the planar3 hub's, every DCF) was created with :data:`MODIFIED`"""
MODIFIED = datetime(2026, 12, 22, 7, 15)
"""``ModificationDate``/``ModificationTime`` of every file: the last change of the
dictionaries (UTC). Set it anew, with :data:`FILE_REVISION`, when a dictionary changes."""
FILE_REVISION = 2
"""``FileRevision``: 2 since [FileInfo] has its times and the files their DCFs"""
BAUD_RATE_KBIT = 1000
"""the nominal bit rate of the bus (DESIGN 3.2): ``BaudRate_1000`` and the DCFs' ``Baudrate``"""


def _date_time(t: datetime) -> tuple[str, str]:
    """CiA 306 ``mm-dd-yyyy`` and ``hh:mm(AM|PM)``."""
    return t.strftime("%m-%d-%Y"), t.strftime("%I:%M%p")


def _fmt_default(e: Entry) -> str:
    d = e.default
    if isinstance(d, NodeRelative):
        return f"$NODEID+0x{d.base:X}"
    if isinstance(d, str):
        return d
    if isinstance(d, float):
        return repr(d)
    if e.dtype.name.startswith("UNSIGNED") and d > 9:
        return f"0x{d:X}"
    return str(d)


def _fmt_value(e: Entry, node_id: int) -> str:
    """A DCF ``ParameterValue``: the entry's value on node ``node_id`` (no ``$NODEID``)."""
    v = e.default_for(node_id)
    if isinstance(v, (str, float)):
        return v if isinstance(v, str) else repr(v)
    return f"0x{v:X}" if e.dtype.name.startswith("UNSIGNED") and v > 9 else str(v)


def _entry_lines(section: str, e: Entry, node_id: int | None = None) -> list[str]:
    lines = [f"[{section}]", f"ParameterName={e.name}", "ObjectType=0x7",
             f"DataType=0x{int(e.dtype):04X}", f"AccessType={e.access.value}",
             f"DefaultValue={_fmt_default(e)}", f"PDOMapping={int(e.pdo_mappable)}"]
    if node_id is not None:
        lines.append(f"ParameterValue={_fmt_value(e, node_id)}")
    if e.low is not None:
        lines.append(f"LowLimit={e.low}")
    if e.high is not None:
        lines.append(f"HighLimit={e.high}")
    return lines + [""]


def generate_eds(od: ObjectDictionary, file_name: str) -> str:
    """The EDS of a device type: its dictionary's objects and defaults."""
    return _device_file(od, file_name)


def generate_dcf(od: ObjectDictionary, node_id: int, file_name: str, *, eds_name: str, node_name: str,
                 network_name: str) -> str:
    """The DCF of one node (CiA 306): the EDS of the dictionary ``od`` that node holds, with
    every entry's value on it (``ParameterValue``, node id resolved) and its
    ``[DeviceComissioning]`` (node id, name, bit rate, network). The values are the node's
    as it powers on, before a master configures it; ``eds_name`` is its device type's EDS."""
    if not 1 <= node_id <= 127:
        raise ValueError(f"DCF {file_name}: node id 1..127 expected, got {node_id}")
    return _device_file(od, file_name, node=(node_id, eds_name, node_name, network_name))


def _device_file(od: ObjectDictionary, file_name: str, node: tuple[int, str, str, str] | None = None) -> str:
    ident = {e.subindex: e.default for e in od if e.index == IDENTITY_INDEX}
    name_entry = next(e for e in od if e.index == DEVICE_NAME_INDEX)
    n_rpdo = sum(1 for o in od.objects if RPDO_COMM_INDEX <= o.index < RPDO_MAP_INDEX)
    n_tpdo = sum(1 for o in od.objects if TPDO_COMM_INDEX <= o.index < TPDO_MAP_INDEX)
    (c_date, c_time), (m_date, m_time) = _date_time(CREATED.get(file_name, MODIFIED)), _date_time(MODIFIED)
    node_id = None if node is None else node[0]
    out = [
        "[FileInfo]", f"FileName={file_name}", "FileVersion=1", f"FileRevision={FILE_REVISION}", "EDSVersion=4.0",
        f"Description={name_entry.default} (lwa3-hil simulated device, generated from drivers/protocol/od.py)",
        f"CreationTime={c_time}", f"CreationDate={c_date}", f"CreatedBy={AUTHOR}",
        f"ModificationTime={m_time}", f"ModificationDate={m_date}", f"ModifiedBy={AUTHOR}",
        *(() if node is None else (f"LastEDS={node[1]}",)), "",
        *(() if node is None else (
            "[DeviceComissioning]", f"NodeID={node_id}", f"NodeName={node[2]}", f"Baudrate={BAUD_RATE_KBIT}",
            "NetNumber=0", f"NetworkName={node[3]}", "CANopenManager=0",
            # the identity's serial number (CiA 306; lely's dcfchk checks that they agree)
            f"LSS_SerialNumber={ident.get(4, 0)}", "")),
        "[DeviceInfo]", "VendorName=lwa3-hil", f"VendorNumber=0x{ident[1]:08X}",
        f"ProductName={name_entry.default}", f"ProductNumber=0x{ident[2]:08X}",
        f"RevisionNumber=0x{ident[3]:08X}", "OrderCode=",
        *(f"BaudRate_{b}={int(b == BAUD_RATE_KBIT)}" for b in (10, 20, 50, 125, 250, 500, 800, 1000)),
        "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8",
        "DynamicChannelsSupported=0", "GroupMessaging=0",
        f"NrOfRXPDO={n_rpdo}", f"NrOfTXPDO={n_tpdo}", "LSS_Supported=1", "",
        "[DummyUsage]",
        # dummy entries fill unused slices of a received PDO: offered only with RPDOs
        *(f"Dummy{i:04X}={int(i in DUMMY_TYPES and n_rpdo > 0)}" for i in range(1, 8)), "",
        "[Comments]", "Lines=0", "",
    ]
    groups = {
        "MandatoryObjects": [o for o in od.objects if o.index in MANDATORY],
        "OptionalObjects": [o for o in od.objects if o.index not in MANDATORY
                            and o.index not in MANUFACTURER_AREA],
        "ManufacturerObjects": [o for o in od.objects if o.index in MANUFACTURER_AREA],
    }
    for group, objs in groups.items():
        out += [f"[{group}]", f"SupportedObjects={len(objs)}"]
        out += [f"{i}=0x{o.index:04X}" for i, o in enumerate(objs, 1)] + [""]
        for o in objs:
            if o.otype is ObjectType.VAR:
                out += _entry_lines(f"{o.index:04X}", o.entries[0], node_id)
                continue
            out += [f"[{o.index:04X}]", f"ParameterName={o.name}",
                    f"ObjectType=0x{int(o.otype):X}", f"SubNumber={len(o.entries)}", ""]
            for e in o.entries:
                out += _entry_lines(f"{o.index:04X}sub{e.subindex:X}", e, node_id)
    return "\n".join(out)


def write_all(directory: Path = EDS_DIR) -> list[Path]:
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, builder in EDS_FILES.items():
        p = directory / name
        p.write_text(generate_eds(builder(), name), encoding="ascii")
        paths.append(p)
    return paths


if __name__ == "__main__":
    for p in write_all(Path(sys.argv[1]) if len(sys.argv) > 1 else EDS_DIR):
        print(f"wrote {p}")
