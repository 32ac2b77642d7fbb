"""EDS (CiA 306) files generated from the object dictionaries in :mod:`drivers.protocol.od`.

``python -m drivers.protocol.eds`` rewrites ``drivers/eds/*.eds``; ``tests/test_od_eds.py`` checks that
the shipped files equal the generated text and that a third-party CANopen tool (the
``canopen`` package) loads them into the same objects.
"""
from __future__ import annotations

import sys
from pathlib import Path

from drivers.protocol.od import (
    DEVICE_NAME_INDEX, DEVICE_TYPE_INDEX, DUMMY_TYPES, ERROR_REGISTER_INDEX, IDENTITY_INDEX, MANUFACTURER_AREA,
    RPDO_COMM_INDEX, RPDO_MAP_INDEX, TPDO_COMM_INDEX, TPDO_MAP_INDEX, Entry, NodeRelative, ObjectDictionary,
    ObjectType, ft_dictionary, hub_dictionary, joint_dictionary,
)

EDS_DIR = Path(__file__).resolve().parents[1] / "eds"
"""Where the shipped EDS files live (``drivers/eds/``, the place users load them from)."""
EDS_FILES = {"lwa3_joint.eds": joint_dictionary, "ft_sensor.eds": ft_dictionary,
             "lwa3_fd_hub.eds": hub_dictionary}
"""the shipped files and their dictionaries (the CAN FD arm hub's for the lwa3's joints 1..7)"""
MANDATORY = (DEVICE_TYPE_INDEX, ERROR_REGISTER_INDEX, IDENTITY_INDEX)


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


def _entry_lines(section: str, e: Entry) -> list[str]:
    lines = [f"[{section}]", f"ParameterName={e.name}", "ObjectType=0x7",
             f"DataType=0x{int(e.dtype):04X}", f"AccessType={e.access.value}",
             f"DefaultValue={_fmt_default(e)}", f"PDOMapping={int(e.pdo_mappable)}"]
    if e.low is not None:
        lines.append(f"LowLimit={e.low}")
    if e.high is not None:
        lines.append(f"HighLimit={e.high}")
    return lines + [""]


def generate_eds(od: ObjectDictionary, file_name: str) -> str:
    ident = {e.subindex: e.default for e in od if e.index == IDENTITY_INDEX}
    name_entry = next(e for e in od if e.index == DEVICE_NAME_INDEX)
    n_rpdo = sum(1 for o in od.objects if RPDO_COMM_INDEX <= o.index < RPDO_MAP_INDEX)
    n_tpdo = sum(1 for o in od.objects if TPDO_COMM_INDEX <= o.index < TPDO_MAP_INDEX)
    out = [
        "[FileInfo]", f"FileName={file_name}", "FileVersion=1", "FileRevision=1", "EDSVersion=4.0",
        f"Description={name_entry.default} (lwa3-hil simulated device, generated from drivers/protocol/od.py)",
        "CreatedBy=lwa3-hil", "",
        "[DeviceInfo]", "VendorName=lwa3-hil", f"VendorNumber=0x{ident[1]:08X}",
        f"ProductName={name_entry.default}", f"ProductNumber=0x{ident[2]:08X}",
        f"RevisionNumber=0x{ident[3]:08X}", "OrderCode=",
        *(f"BaudRate_{b}={int(b == 1000)}" for b in (10, 20, 50, 125, 250, 500, 800, 1000)),
        "SimpleBootUpMaster=0", "SimpleBootUpSlave=1", "Granularity=8",
        "DynamicChannelsSupported=0", "GroupMessaging=0",
        f"NrOfRXPDO={n_rpdo}", f"NrOfTXPDO={n_tpdo}", "LSS_Supported=0", "",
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
                out += _entry_lines(f"{o.index:04X}", o.entries[0])
                continue
            out += [f"[{o.index:04X}]", f"ParameterName={o.name}",
                    f"ObjectType=0x{int(o.otype):X}", f"SubNumber={len(o.entries)}", ""]
            for e in o.entries:
                out += _entry_lines(f"{o.index:04X}sub{e.subindex:X}", e)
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
