"""CiA 301 NMT state machine: states, commands and one transition table for both ends.

The slave (a simulated node) applies :func:`nmt_transition`; the master uses the same
table to know which state a command leads to and what heartbeat to expect.
"""
from __future__ import annotations

import enum

from drivers.errors import ProtocolError
from drivers.protocol.constants import HeartbeatState, NmtCommand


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
