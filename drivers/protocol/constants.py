"""Protocol constants, each named once: the CiA 301 predefined connection set (COB-ID
bases), NMT commands and states, SDO abort codes, EMCY codes, the master's node id.

These are the numbers of docs/PROTOCOL.md; the document's tables are checked against this
module by ``tests/test_protocol_doc.py``.
"""
from __future__ import annotations

import enum

from drivers.errors import ABORT_CODES, abort_meaning  # noqa: F401 (the abort codes live with SdoAbortError)

BITRATE_BPS = 1_000_000
"""Nominal bit rate (bit/s) used for bus-load accounting. vcan itself has no bit timing."""
DATA_BITRATE_BPS = 5_000_000
"""CAN FD data-phase bit rate (bit/s) of the FD bus profile (``bus.fd: true``), default of
``bus.data_bitrate``: the bit-rate switch (BRS) of every FD frame this stack sends."""
DATA_BITRATE_MAX_BPS = 8_000_000
"""Highest data-phase bit rate accepted: ISO 11898-2:2016 specifies transceivers up to
5 Mbit/s, SIC transceivers (CiA 601-4) reach 8 Mbit/s."""

MAX_NODE_ID = 127
SYNC_COUNTER_MAX = 240
"""Value of 0x1019 (synchronous counter overflow): SYNC carries a counter 1..240."""

FT_NODE_ID = 16
"""Default node ID of the force/torque sensor."""


# COB-IDs of the predefined connection set: function code (bits 7..10) + node id (bits 0..6)
COB_NMT = 0x000
COB_SYNC = 0x080
EMCY_BASE = 0x080
"""EMCY of node n is 0x080 + n (n = 1..127; 0x080 itself is SYNC)."""
TPDO_BASES = (0x180, 0x280, 0x380, 0x480)
"""COB-ID bases of TPDO1..4 (node -> master)."""
RPDO_BASES = (0x200, 0x300, 0x400, 0x500)
"""COB-ID bases of RPDO1..4 (master -> node)."""
SDO_TX_BASE = 0x580
"""SDO server -> client (the node's answers)."""
SDO_RX_BASE = 0x600
"""SDO client -> server (the master's requests)."""
HEARTBEAT_BASE = 0x700
"""Heartbeat and boot-up of node n: 0x700 + n."""
FUNCTION_MASK = 0x780
NODE_ID_MASK = 0x07F

COB_LSS_SLAVE = 0x7E4
"""CiA 305 layer setting services: the LSS slaves' answers (:mod:`drivers.protocol.lss`)."""
COB_LSS_MASTER = 0x7E5
"""CiA 305 layer setting services: the LSS master's requests."""
UNCONFIGURED_NODE_ID = 0xFF
"""CiA 305: the node id of a node without a valid one; it waits for LSS (no boot-up, no NMT,
SDO or PDO) until it is given one."""

MASTER_NODE_ID = 0x7F
"""Node id under which the master produces its heartbeat (0x77F); the joints consume it
(0x1016)."""


def tpdo_cob(n: int, node_id: int) -> int:
    """COB-ID of TPDO ``n`` (1..4) of ``node_id``."""
    return TPDO_BASES[n - 1] + node_id


def rpdo_cob(n: int, node_id: int) -> int:
    """COB-ID of RPDO ``n`` (1..4) of ``node_id``."""
    return RPDO_BASES[n - 1] + node_id


def sdo_tx_cob(node_id: int) -> int:
    """COB-ID of the SDO answers of ``node_id`` (server -> client)."""
    return SDO_TX_BASE + node_id


def sdo_rx_cob(node_id: int) -> int:
    """COB-ID of the SDO requests to ``node_id`` (client -> server)."""
    return SDO_RX_BASE + node_id


def heartbeat_cob(node_id: int) -> int:
    """COB-ID of the heartbeat and boot-up of ``node_id``."""
    return HEARTBEAT_BASE + node_id


def emcy_cob(node_id: int) -> int:
    """COB-ID of the EMCY of ``node_id`` (1..127)."""
    return EMCY_BASE + node_id


PACKED_RPDO_COB_IDS = (0x1F0, 0x1F1)
"""Default COB-IDs of the optional packed torque RPDO (two frames for 7 joints).

Outside 0x201..0x27F (every joint's RPDO1) and outside the CiA 301 restricted IDs: they
are the TPDO1 IDs of node IDs 0x70/0x71, which this stack never assigns. See
docs/PROTOCOL.md, "Packed RPDO"."""


FD_ARM_RPDO_COB_ID = 0x1F0
"""COB-ID of the CAN FD arm RPDO (``bus.fd: true``): one FD frame carrying every joint's
controlword and target torque, each joint mapping its own slot into its RPDO1 (the
classic packed RPDO's first COB-ID; the two are never configured together). See
docs/PROTOCOL.md, "CAN FD profile"."""

FD_HUB_NODE_ID = 32
"""Default node ID of the CAN FD arm hub (``bus.fd_arm_tpdo``, ``bus.fd_hub_node_id``): the
arm's gateway node, which sends every joint's q, dq and tau in one CAN FD TPDO (its TPDO1,
0x180 + 32 = 0x1A0). No shipped robot uses it (joints 1..7, F/T sensor 16). See
docs/PROTOCOL.md, "CAN FD profile"."""


class NmtCommand(enum.IntEnum):
    """NMT command specifier (first byte of a frame on COB-ID 0x000)."""

    START = 0x01
    STOP = 0x02
    ENTER_PREOPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class HeartbeatState(enum.IntEnum):
    """NMT state byte of a heartbeat / boot-up frame on 0x700 + id."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F




class Abort(enum.IntEnum):
    """The SDO abort codes this stack produces (CiA 301 table 22)."""

    TOGGLE = 0x05030000
    TIMEOUT = 0x05040000
    BAD_COMMAND = 0x05040001
    BLOCK_SIZE = 0x05040002
    SEQUENCE = 0x05040003
    CRC = 0x05040004
    WRITE_ONLY = 0x06010001
    READ_ONLY = 0x06010002
    NO_OBJECT = 0x06020000
    NOT_MAPPABLE = 0x06040041
    PDO_LENGTH = 0x06040042
    PARAMETER_INCOMPATIBLE = 0x06040043
    LENGTH_MISMATCH = 0x06070010
    LENGTH_TOO_HIGH = 0x06070012
    LENGTH_TOO_LOW = 0x06070013
    NO_SUBINDEX = 0x06090011
    VALUE_RANGE = 0x06090030
    VALUE_TOO_HIGH = 0x06090031
    VALUE_TOO_LOW = 0x06090032
    GENERAL = 0x08000000
    DEVICE_STATE = 0x08000022




EMCY_CODES: dict[int, str] = {
    0x0000: "error reset or no error",
    0x1000: "generic error",
    0x2310: "continuous over-current (device output side)",
    0x3210: "DC link over-voltage",
    0x4310: "drive temperature too high",
    0x5000: "device hardware",
    0x6100: "internal software",
    0x7121: "motor blocked",
    0x8100: "communication: SYNC/heartbeat lost",
    0x8110: "CAN overrun (objects lost)",
    0x8120: "CAN in error passive mode",
    0x8130: "life guard error or heartbeat error",
    0x8140: "recovered from bus-off",
    0x8210: "PDO not processed due to length error",
    0x8220: "PDO length exceeded",
    0x8250: "RPDO timeout",
    0x8611: "following error",
    0xFF00: "manufacturer specific",
}


EMCY_ERROR_PASSIVE = 0x8120
"""a node's CAN controller went error passive: sent once, with the communication bit of the
error register and not the generic one (the node keeps working; a master counts it)"""
EMCY_BUS_OFF_RECOVERED = 0x8140
"""a node's CAN controller is back from bus-off: a communication error (generic and
communication bits; the node's 0x1029:01 behaviour; a master's fault naming it)"""


def emcy_meaning(code: int) -> str:
    """Meaning of an EMCY error code (exact entry, else its CiA 301 class by the high byte)."""
    if code in EMCY_CODES:
        return EMCY_CODES[code]
    classes = {
        0x10: "generic error", 0x20: "current", 0x30: "voltage", 0x40: "temperature",
        0x50: "device hardware", 0x60: "device software", 0x70: "additional modules",
        0x80: "monitoring / communication", 0x90: "external error", 0xF0: "additional functions",
        0xFF: "device specific",
    }
    return classes.get((code >> 8) & 0xF0 if (code >> 8) != 0xFF else 0xFF, "unknown error code")


class FrameKind(enum.Enum):
    """What a COB-ID means in the predefined connection set."""

    NMT = "nmt"
    SYNC = "sync"
    EMCY = "emcy"
    TPDO1 = "tpdo1"
    TPDO2 = "tpdo2"
    TPDO3 = "tpdo3"
    TPDO4 = "tpdo4"
    RPDO1 = "rpdo1"
    RPDO2 = "rpdo2"
    RPDO3 = "rpdo3"
    RPDO4 = "rpdo4"
    SDO_TX = "sdo_tx"
    SDO_RX = "sdo_rx"
    HEARTBEAT = "heartbeat"
    UNKNOWN = "unknown"


_KIND_BY_BASE = {
    EMCY_BASE: FrameKind.EMCY,
    **dict(zip(TPDO_BASES, (FrameKind.TPDO1, FrameKind.TPDO2, FrameKind.TPDO3, FrameKind.TPDO4))),
    **dict(zip(RPDO_BASES, (FrameKind.RPDO1, FrameKind.RPDO2, FrameKind.RPDO3, FrameKind.RPDO4))),
    SDO_TX_BASE: FrameKind.SDO_TX, SDO_RX_BASE: FrameKind.SDO_RX,
    HEARTBEAT_BASE: FrameKind.HEARTBEAT,
}


def classify(cob_id: int) -> tuple[FrameKind, int]:
    """Split an 11-bit COB-ID into (kind, node id) per the predefined connection set.

    >>> classify(0x185)
    (<FrameKind.TPDO1: 'tpdo1'>, 5)
    """
    if cob_id == COB_NMT:
        return FrameKind.NMT, 0
    if cob_id == COB_SYNC:
        return FrameKind.SYNC, 0
    if not 0 <= cob_id <= 0x7FF:
        return FrameKind.UNKNOWN, 0
    base, node = cob_id & FUNCTION_MASK, cob_id & NODE_ID_MASK
    kind = _KIND_BY_BASE.get(base)
    if kind is None or node == 0:
        return FrameKind.UNKNOWN, node
    return kind, node
