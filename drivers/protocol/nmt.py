"""CiA 301 network management: the NMT state machine (states, commands and one transition
table for both ends) and the NMT services' frames, NMT node control (COB-ID 0x000) and the
heartbeat (error control, 0x700 + node id).

The slave (a simulated node) applies :func:`nmt_transition`; the master uses the same
table to know which state a command leads to and what heartbeat to expect.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass

from drivers.errors import ProtocolError
from drivers.protocol.constants import COB_NMT, MAX_NODE_ID, HeartbeatState, NmtCommand, heartbeat_cob
from drivers.protocol.frame import Frame, check_node_id, need_length


class NmtState(enum.Enum):
    INITIALISING = "initialising"
    PRE_OPERATIONAL = "pre-operational"
    OPERATIONAL = "operational"
    STOPPED = "stopped"

    @property
    def heartbeat(self) -> HeartbeatState:
        """The state byte this state reports in its heartbeat (0x00 = boot-up)."""
        return _HB[self]

    @classmethod
    def from_heartbeat(cls, hb: HeartbeatState) -> "NmtState":
        return {v: k for k, v in _HB.items()}[HeartbeatState(hb)]


_HB = {
    NmtState.INITIALISING: HeartbeatState.BOOTUP,
    NmtState.PRE_OPERATIONAL: HeartbeatState.PRE_OPERATIONAL,
    NmtState.OPERATIONAL: HeartbeatState.OPERATIONAL,
    NmtState.STOPPED: HeartbeatState.STOPPED,
}


class NmtEvent(enum.Enum):
    """What a transition asks the node to do besides changing state."""

    NONE = "none"
    RESET_APPLICATION = "reset application"  # reload the whole dictionary, then boot-up
    RESET_COMMUNICATION = "reset communication"  # reload 0x1000-0x1FFF, then boot-up


# (state, command) -> (next state, event). Reset commands pass through INITIALISING and
# end in PRE_OPERATIONAL after the boot-up message (CiA 301 fig. 48, transitions 10-14).
_S, _C = NmtState, NmtCommand
NMT_TRANSITIONS: dict[tuple[NmtState, NmtCommand], tuple[NmtState, NmtEvent]] = {}
for _st in (_S.PRE_OPERATIONAL, _S.OPERATIONAL, _S.STOPPED):
    NMT_TRANSITIONS[(_st, _C.START)] = (_S.OPERATIONAL, NmtEvent.NONE)
    NMT_TRANSITIONS[(_st, _C.STOP)] = (_S.STOPPED, NmtEvent.NONE)
    NMT_TRANSITIONS[(_st, _C.ENTER_PREOPERATIONAL)] = (_S.PRE_OPERATIONAL, NmtEvent.NONE)
    NMT_TRANSITIONS[(_st, _C.RESET_NODE)] = (_S.PRE_OPERATIONAL, NmtEvent.RESET_APPLICATION)
    NMT_TRANSITIONS[(_st, _C.RESET_COMMUNICATION)] = (_S.PRE_OPERATIONAL, NmtEvent.RESET_COMMUNICATION)
del _st

SDO_ALLOWED = (_S.PRE_OPERATIONAL, _S.OPERATIONAL)
"""States in which a node serves SDO."""
PDO_ALLOWED = (_S.OPERATIONAL,)
"""The state in which PDOs are exchanged."""
SYNC_EMCY_ALLOWED = {_S.PRE_OPERATIONAL, _S.OPERATIONAL}


def nmt_transition(state: NmtState, command: NmtCommand) -> tuple[NmtState, NmtEvent]:
    """Next state and event; ProtocolError if the command is not valid in ``state``."""
    try:
        return NMT_TRANSITIONS[(state, NmtCommand(command))]
    except (KeyError, ValueError):
        raise ProtocolError(f"NMT: command {command!r} is not valid in state {state.value}") from None


# --------------------------------------------------------------------------- NMT

@dataclass(frozen=True)
class NmtMessage:
    """NMT node control: command for ``node_id`` (0 = all nodes)."""

    command: NmtCommand
    node_id: int


def encode_nmt(command: NmtCommand, node_id: int) -> Frame:
    """NMT command on COB-ID 0x000: [command specifier, node id]."""
    check_node_id(node_id, allow_broadcast=True)
    return Frame(COB_NMT, bytes((int(NmtCommand(command)), node_id)))


def decode_nmt(data: bytes) -> NmtMessage:
    need_length(data, 2, "NMT")
    try:
        cmd = NmtCommand(data[0])
    except ValueError:
        raise ProtocolError(f"NMT: unknown command specifier 0x{data[0]:02X}") from None
    if data[1] > MAX_NODE_ID:
        raise ProtocolError(f"NMT: node id {data[1]} out of range 0..{MAX_NODE_ID}")
    return NmtMessage(cmd, data[1])


# --------------------------------------------------------------------------- heartbeat

def encode_heartbeat(node_id: int, state: HeartbeatState) -> Frame:
    """Heartbeat (or boot-up, state 0x00) on 0x700 + id."""
    check_node_id(node_id)
    return Frame(heartbeat_cob(node_id), bytes((int(HeartbeatState(state)),)))


def decode_heartbeat(data: bytes) -> HeartbeatState:
    need_length(data, 1, "heartbeat")
    try:
        return HeartbeatState(data[0] & 0x7F)
    except ValueError:
        raise ProtocolError(f"heartbeat: unknown NMT state 0x{data[0]:02X}") from None
