"""A device's object dictionary from any EDS or DCF (CiA 306), as :mod:`drivers.protocol.od` holds one.

The file is parsed by the ``canopen`` package's importer (``canopen.objectdictionary.import_od``:
the sections, ``DefaultValue``/``ParameterValue``, ``$NODEID``, access types, PDO-mapping
flags, limits), and its ``ObjectDictionary`` converted into ours, so that a
:class:`drivers.slave.node.Cia301Node` serves it (``python -m sim_target --extra-node``,
docs/PROTOCOL.md "Devices from an EDS"). What our dictionary cannot hold is refused, each
with a :class:`DeviceFileError` naming the file, the object and what was expected, never
served half: ``CompactSubObj`` and ``CompactPDO`` (objects the file only implies), objects of
object type DOMAIN, data types other than BOOLEAN, INTEGER8..64 (not 24/40/48/56),
UNSIGNED8..64 (idem), REAL32 and VISIBLE_STRING, a default or limit that does not parse or
fit its type, an access type outside ``ro wo rw rwr rww const``, more than four RPDOs or
TPDOs, and a default PDO mapping the node would refuse. A missing ``DefaultValue`` is 0, or
the nearest limit when 0 is outside ``LowLimit``..``HighLimit`` (an empty string for
VISIBLE_STRING); a value outside its own limits is refused; in a ``.dcf`` the ``ParameterValue`` (the node's
configured value) is the power-on value where it has one, in an ``.eds`` (a device type)
the ``DefaultValue`` always is (CiA 306: ``ParameterValue`` is the DCF's). ``rwr``/``rww`` (read/write on TPDO or RPDO
only) are served as ``rw``: SDO reads and writes both, and a PDO of either direction may map
them. Data type definitions (0x0001..0x0FFF) and ``[DummyUsage]`` are not objects of ours:
the node offers the dummies 0x0002..0x0007 in its RPDOs as every node here does.
"""
from __future__ import annotations

import re
from configparser import Error as ConfigParserError
from configparser import RawConfigParser
from dataclasses import dataclass
from pathlib import Path

from drivers.errors import ProtocolError, SdoAbortError
from drivers.protocol.datatypes import DataType, pack_value
from drivers.protocol.od import (
    DEVICE_TYPE_INDEX, ERROR_REGISTER_INDEX, RPDO_COMM_INDEX, RPDO_MAP_INDEX, TPDO_COMM_INDEX, TPDO_MAP_INDEX,
    Access, Entry, MappingEntry, Object, ObjectDictionary, ObjectStore, ObjectType,
)

ACCESS = {"ro": Access.RO, "wo": Access.WO, "rw": Access.RW, "rwr": Access.RW, "rww": Access.RW,
          "const": Access.CONST}
"""CiA 306 access types and how they are served (``rwr``/``rww`` as ``rw``)"""
PDOS_SERVED = 4
"""RPDOs and TPDOs a node serves (0x1400..0x1403, 0x1800..0x1803 with their mappings)"""
_OTHER_TYPES = {0x0A: "OCTET_STRING", 0x0B: "UNICODE_STRING", 0x0C: "TIME_OF_DAY", 0x0D: "TIME_DIFFERENCE",
                0x0F: "DOMAIN", 0x10: "INTEGER24", 0x11: "REAL64", 0x12: "INTEGER40", 0x13: "INTEGER48",
                0x14: "INTEGER56", 0x16: "UNSIGNED24", 0x18: "UNSIGNED40", 0x19: "UNSIGNED48", 0x1A: "UNSIGNED56"}
"""CiA 301 data types our dictionary has not, by name for the error"""
_SUPPORTED = ", ".join(dt.name for dt in DataType)


class DeviceFileError(ValueError):
    """An EDS/DCF that cannot be served: the file, the object and what was expected."""


@dataclass(frozen=True)
class DeviceFile:
    """A device from an EDS or DCF: its dictionary (values on ``node_id``), node id and profile."""

    path: Path
    od: ObjectDictionary
    node_id: int
    profile: int
    """the device profile number: 0x1000's low 16 bits (402 a drive, 401 I/O, 0 none)"""
    name: str
    """``[DeviceInfo] ProductName`` (the file's name if it has none)"""


def _raw(path: Path) -> RawConfigParser:
    cfg = RawConfigParser(inline_comment_prefixes=(";",), strict=False)
    cfg.optionxform = str
    try:
        with open(path, encoding="latin-1") as f:
            cfg.read_file(f)
    except OSError as exc:
        raise DeviceFileError(f"{path}: cannot read it: {exc.strerror}") from None
    except ConfigParserError as exc:
        raise DeviceFileError(f"{path}: not an EDS/DCF (CiA 306 INI sections expected): {exc}") from None
    return cfg


def _node_id(path: Path, cfg: RawConfigParser, node_id: int | None) -> int:
    if node_id is None:
        raw = cfg.get("DeviceComissioning", "NodeID", fallback=None)
        if raw is None:
            raise DeviceFileError(f"{path}: no node id: give one (FILE:NODE_ID), the file has no "
                                  "[DeviceComissioning] NodeID")
        try:
            node_id = int(raw, 0)
        except ValueError:
            raise DeviceFileError(f"{path}: [DeviceComissioning] NodeID={raw!r}: a number 1..127 expected") from None
    if not 1 <= node_id <= 127:
        raise DeviceFileError(f"{path}: node id {node_id}: 1..127 expected")
    return node_id


def _flag(path: Path, cfg: RawConfigParser, section: str, key: str) -> int:
    raw = cfg.get(section, key, fallback="0").strip() or "0"
    try:
        return int(raw, 0)
    except ValueError:
        raise DeviceFileError(f"{path}: [{section}] {key}={raw!r}: a number expected") from None


def _refuse_compact(path: Path, cfg: RawConfigParser) -> None:
    if _flag(path, cfg, "DeviceInfo", "CompactPDO"):
        raise DeviceFileError(f"{path}: [DeviceInfo] CompactPDO is set: the PDO objects it implies are not "
                              "supported, the file must list each 0x1400../0x1600../0x1800../0x1A00.. object")
    for section in cfg.sections():
        where = f"{path}: object 0x{section[:4].upper()}" if len(section) >= 4 else f"{path}: [{section}]"
        if _flag(path, cfg, section, "CompactSubObj"):
            raise DeviceFileError(f"{where}: CompactSubObj is not supported: each sub-index in its own "
                                  "[XXXXsubN] section expected")
        if len(section) == 4 and cfg.get(section, "ObjectType", fallback="0x7").strip().lower() in ("0x2", "2"):
            raise DeviceFileError(f"{where} is of object type DOMAIN: not supported, a VAR, ARRAY or RECORD "
                                  "of the supported data types expected")


_SECTION = re.compile(r"^([0-9A-Fa-f]{4})(?:[Ss]ub([0-9A-Fa-f]+))?$")


def _sections(cfg: RawConfigParser) -> dict[tuple[int, int], dict[str, str]]:
    """(index, sub-index) -> the keys of its section, lower-cased (an object's own section
    is sub-index 0 too; a sub 0 section overrides it where both are)."""
    out: dict[tuple[int, int], dict[str, str]] = {}
    for section in cfg.sections():
        m = _SECTION.match(section)
        if m:
            key = (int(m.group(1), 16), int(m.group(2) or "0", 16))
            out.setdefault(key, {}).update({k.lower(): v for k, v in cfg.items(section)})
    return out


def _entry(path: Path, sections: dict, var, index: int, sub: int, dcf: bool) -> Entry:
    where = f"{path}: object 0x{index:04X}:{sub} ({var.name})"
    if var.data_type not in DataType._value2member_map_:
        what = _OTHER_TYPES.get(var.data_type, f"0x{var.data_type:04X}")
        raise DeviceFileError(f"{where}: data type {what} is not supported: one of {_SUPPORTED} expected")
    dtype = DataType(var.data_type)
    access = ACCESS.get(var.access_type)
    if access is None:
        raise DeviceFileError(f"{where}: AccessType={var.access_type!r}: one of {', '.join(ACCESS)} expected")
    opts = sections.get((index, sub), {})
    # canopen's importer drops a value or limit it cannot parse: refused here instead
    for key, attr in (("parametervalue", "value"), ("defaultvalue", "default")):
        if opts.get(key, "").strip() and getattr(var, attr) is None:
            raise DeviceFileError(f"{where}: {key} {opts[key]!r} does not parse as {dtype.name}")
    for key, attr in (("lowlimit", "min"), ("highlimit", "max")):
        if opts.get(key, "").strip() and getattr(var, attr) is None:
            raise DeviceFileError(f"{where}: {key} {opts[key]!r}: an integer limit expected")
    value = var.value if dcf and var.value is not None else var.default
    if value is None:  # no DefaultValue: 0 (or the nearest limit), an empty string
        value = "" if dtype is DataType.VISIBLE_STRING else 0
        if var.min is not None and value < var.min:
            value = var.min
        if var.max is not None and value > var.max:
            value = var.max
    elif (var.min is not None and value < var.min) or (var.max is not None and value > var.max):
        raise DeviceFileError(f"{where}: value {value!r} outside its own limits {var.min}..{var.max}")
    try:
        pack_value(dtype, value)
    except ProtocolError as exc:
        raise DeviceFileError(f"{where}: value {value!r}: {exc}") from None
    return Entry(index, sub, var.name, dtype, access, value, low=var.min, high=var.max,
                 pdo_mappable=bool(var.pdo_mappable), unit=var.unit or "")


def load_device_file(path: str | Path, node_id: int | None = None) -> DeviceFile:
    """The device an EDS or DCF describes, on ``node_id`` (None: the DCF's ``[DeviceComissioning]
    NodeID``). :class:`DeviceFileError` for a file that cannot be served as it says."""
    from canopen import objectdictionary as cod

    path = Path(path)
    if path.suffix.lower() not in (".eds", ".dcf"):
        raise DeviceFileError(f"{path}: an .eds or .dcf file expected")
    cfg = _raw(path)
    node_id = _node_id(path, cfg, node_id)
    _refuse_compact(path, cfg)
    try:
        theirs = cod.import_od(str(path), node_id)
    except Exception as exc:  # canopen's importer: KeyError, ValueError, ObjectDictionaryError ...
        raise DeviceFileError(f"{path}: canopen's importer refused it: {type(exc).__name__}: {exc}") from None
    sections = _sections(cfg)
    dcf = path.suffix.lower() == ".dcf"
    objects = []
    for index in sorted(theirs.indices):
        if index < 0x1000:
            continue  # data type definitions and [DummyUsage] (see the module's docstring)
        obj = theirs.indices[index]
        if isinstance(obj, cod.ODVariable):
            objects.append(Object(index, obj.name, ObjectType.VAR, (_entry(path, sections, obj, index, 0, dcf),)))
            continue
        otype = ObjectType.ARRAY if isinstance(obj, cod.ODArray) else ObjectType.RECORD
        subs = sorted(obj.subindices)
        if not subs or subs[0] != 0:
            raise DeviceFileError(f"{path}: object 0x{index:04X} ({obj.name}): an {otype.name} needs its "
                                  "sub-index 0 (highest sub-index supported)")
        entries = tuple(_entry(path, sections, obj.subindices[s], index, s, dcf) for s in subs)
        objects.append(Object(index, obj.name, otype, entries))
    od = ObjectDictionary(path.name, tuple(objects))
    _check_served(path, od, node_id)
    profile = int(od.entry(DEVICE_TYPE_INDEX, 0).default) & 0xFFFF
    name = cfg.get("DeviceInfo", "ProductName", fallback="").strip() or path.name
    return DeviceFile(path, od, node_id, profile, name)


def _check_served(path: Path, od: ObjectDictionary, node_id: int) -> None:
    """What the node needs to serve the dictionary: 0x1000 and 0x1001, at most four PDOs of
    each direction, each with its mapping, and default mappings it accepts."""
    for index, what in ((DEVICE_TYPE_INDEX, "device type"), (ERROR_REGISTER_INDEX, "error register")):
        if not od.has_entry(index, 0):
            raise DeviceFileError(f"{path}: object 0x{index:04X} ({what}) missing: every CiA 301 device has it")
    store = ObjectStore(od, node_id)
    for comm_base, map_base, kind in ((RPDO_COMM_INDEX, RPDO_MAP_INDEX, "RPDO"), (TPDO_COMM_INDEX, TPDO_MAP_INDEX,
                                                                                  "TPDO")):
        for o in od.objects:
            if comm_base + PDOS_SERVED <= o.index < comm_base + 0x200 or \
                    map_base + PDOS_SERVED <= o.index < map_base + 0x200:
                raise DeviceFileError(f"{path}: object 0x{o.index:04X} ({o.name}): at most {PDOS_SERVED} {kind}s "
                                      f"are served (0x{comm_base:04X}..0x{comm_base + PDOS_SERVED - 1:04X})")
        for n in range(PDOS_SERVED):
            comm, mapping = comm_base + n, map_base + n
            if not od.has_object(comm) and not od.has_object(mapping):
                continue
            for index, subs in ((comm, (1, 2)), (mapping, (0,))):
                missing = [s for s in subs if not od.has_entry(index, s)]
                if missing:
                    raise DeviceFileError(f"{path}: {kind}{n + 1}: object 0x{index:04X} sub {missing[0]} missing "
                                          f"(a {kind} needs its communication and mapping parameters)")
            for sub in range(1, store.get(mapping, 0) + 1):
                if not od.has_entry(mapping, sub):
                    raise DeviceFileError(f"{path}: {kind}{n + 1}: 0x{mapping:04X} sub 0 counts {store.get(mapping, 0)} "
                                          f"entries, it has no sub {sub}")
                me = MappingEntry.from_u32(store.get(mapping, sub))
                try:
                    store.check_mappable(me, rpdo=kind == "RPDO")
                except SdoAbortError as exc:
                    raise DeviceFileError(
                        f"{path}: {kind}{n + 1}: 0x{mapping:04X} sub {sub} maps 0x{me.index:04X}:{me.subindex} "
                        f"({me.bits} bits), which the node refuses ({exc}): a PDO-mappable object of the dictionary "
                        f"with its type's length expected") from None
