"""CiA 402 power drive system state machine, shared by the joint node and the master.

States, the controlword commands (CiA 402 table 33), the statusword patterns (table 30)
and one transition table (CiA 402 fig. 13, transitions 0-16). The node applies
:func:`ds402_transition`; the master uses :func:`state_from_statusword` and
:func:`path_to_enabled` to drive a joint to "operation enabled".
"""
from __future__ import annotations

import enum

from drivers.errors import ProtocolError


class Ds402State(enum.Enum):
    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"

    @property
    def brake_released(self) -> bool:
        """The holding brake is open only in "operation enabled" (DESIGN 3.2)."""
        return self is Ds402State.OPERATION_ENABLED

    @property
    def torque_applied(self) -> bool:
        """States in which the drive produces torque (quick stop ramps torque down)."""
        return self in (Ds402State.OPERATION_ENABLED, Ds402State.QUICK_STOP_ACTIVE,
                        Ds402State.FAULT_REACTION_ACTIVE)


class Command(enum.Enum):
    """Device control commands encoded in controlword bits 0-3 and 7."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    ENABLE_OPERATION = "enable operation"  # also "switch on + enable operation" (transition 3+4)
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    DISABLE_OPERATION = "disable operation"
    FAULT_RESET = "fault reset"


CONTROLWORD: dict[Command, int] = {
    Command.SHUTDOWN: 0x06,
    Command.SWITCH_ON: 0x07,
    Command.ENABLE_OPERATION: 0x0F,
    Command.DISABLE_VOLTAGE: 0x00,
    Command.QUICK_STOP: 0x02,
    Command.DISABLE_OPERATION: 0x07,  # same bits as switch on; meaning depends on state
    Command.FAULT_RESET: 0x80,
}
"""The controlword value the master sends for each command."""


def decode_controlword(cw: int) -> Command | None:
    """Command of a controlword per CiA 402 table 33 (None: no command bits match).

    Bit 7 (fault reset) is edge-triggered on the node; here it is reported as FAULT_RESET
    whenever set. "switch on" and "disable operation" share bits 0x07: the node resolves
    them by its state through the transition table.
    """
    if not 0 <= cw <= 0xFFFF:
        raise ProtocolError(f"controlword 0x{cw:X} out of range")
    if cw & 0x80:
        return Command.FAULT_RESET
    low = cw & 0x0F
    if low & 0x02 == 0:  # enable voltage = 0
        return Command.DISABLE_VOLTAGE
    if low & 0x06 == 0x02:  # quick stop bit (2) = 0, enable voltage = 1
        return Command.QUICK_STOP
    if low & 0x07 == 0x06:
        return Command.SHUTDOWN
    if low == 0x07:
        return Command.SWITCH_ON
    if low == 0x0F:
        return Command.ENABLE_OPERATION
    return None


# statusword patterns (mask, value) and the value each state reports
_SW_PATTERNS: list[tuple[int, int, Ds402State]] = [
    (0x4F, 0x00, Ds402State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, Ds402State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, Ds402State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, Ds402State.SWITCHED_ON),
    (0x6F, 0x27, Ds402State.OPERATION_ENABLED),
    (0x6F, 0x07, Ds402State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, Ds402State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, Ds402State.FAULT),
]
STATUSWORD_VALUE: dict[Ds402State, int] = {
    Ds402State.NOT_READY_TO_SWITCH_ON: 0x0000,
    Ds402State.SWITCH_ON_DISABLED: 0x0040,
    Ds402State.READY_TO_SWITCH_ON: 0x0021,
    Ds402State.SWITCHED_ON: 0x0023,
    Ds402State.OPERATION_ENABLED: 0x0027,
    Ds402State.QUICK_STOP_ACTIVE: 0x0007,
    Ds402State.FAULT_REACTION_ACTIVE: 0x000F,
    Ds402State.FAULT: 0x0008,
}
SW_VOLTAGE_ENABLED = 0x0010
SW_WARNING = 0x0080
SW_REMOTE = 0x0200
SW_TARGET_REACHED = 0x0400
SW_INTERNAL_LIMIT = 0x0800
"""Statusword bit 11: internal limit active (torque limited by current limit or 0x6072)."""
SW_TARGET_USED = 0x1000
"""Statusword bit 12 in the cyclic synchronous modes: the drive follows the target (position,
velocity, torque) as input."""
SW_FOLLOWING_ERROR = 0x2000
"""Statusword bit 13 in cyclic synchronous position: following error."""


def statusword(state: Ds402State, extra: int = SW_REMOTE) -> int:
    """Statusword reported in ``state``; ``extra`` adds bits 4, 7, 9-15 (remote by default)."""
    sw = STATUSWORD_VALUE[state] | extra
    if state in (Ds402State.READY_TO_SWITCH_ON, Ds402State.SWITCHED_ON, Ds402State.OPERATION_ENABLED,
                 Ds402State.QUICK_STOP_ACTIVE, Ds402State.FAULT_REACTION_ACTIVE):
        sw |= SW_VOLTAGE_ENABLED
    return sw


def state_from_statusword(sw: int) -> Ds402State:
    """Decode the power state from a statusword (CiA 402 table 30)."""
    for mask, value, state in _SW_PATTERNS:
        if sw & mask == value:
            return state
    raise ProtocolError(f"statusword 0x{sw:04X} matches no CiA 402 state")


S, C = Ds402State, Command
DS402_TRANSITIONS: dict[tuple[Ds402State, Command], tuple[Ds402State, int]] = {
    # (state, command) -> (next state, CiA 402 transition number)
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 2),
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): (S.SWITCHED_ON, 3),
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, 3),  # 3 then 4 at once
    (S.SWITCHED_ON, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, 4),
    (S.OPERATION_ENABLED, C.DISABLE_OPERATION): (S.SWITCHED_ON, 5),
    (S.SWITCHED_ON, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 6),
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 7),
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): (S.SWITCH_ON_DISABLED, 7),
    (S.OPERATION_ENABLED, C.SHUTDOWN): (S.READY_TO_SWITCH_ON, 8),
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 9),
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 10),
    (S.SWITCHED_ON, C.QUICK_STOP): (S.SWITCH_ON_DISABLED, 10),
    (S.OPERATION_ENABLED, C.QUICK_STOP): (S.QUICK_STOP_ACTIVE, 11),
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): (S.SWITCH_ON_DISABLED, 12),
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): (S.OPERATION_ENABLED, 16),
    (S.FAULT, C.FAULT_RESET): (S.SWITCH_ON_DISABLED, 15),
}
"""Commanded transitions. Not listed = refused (the node stays and counts it). Internal
transitions: 0 (not ready -> switch on disabled, after self-test), 1 is the same at
power-up, 12 also ends a completed quick stop (``QUICK_STOP_DONE``), 13 any state -> fault
reaction active on a fault, 14 fault reaction active -> fault when the reaction is done."""
INTERNAL_TRANSITIONS = {
    "self_test_done": (S.NOT_READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED, 1),
    "quick_stop_done": (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, 12),
    "fault_reaction_done": (S.FAULT_REACTION_ACTIVE, S.FAULT, 14),
}
FAULT_ENTRY = 13
"""Transition 13: any state except fault / fault reaction active -> fault reaction active."""
del S, C


def ds402_transition(state: Ds402State, command: Command) -> Ds402State:
    """Next state for a commanded transition; ProtocolError when it is refused."""
    if (state, command) not in DS402_TRANSITIONS and command is Command.SWITCH_ON \
            and state is Ds402State.OPERATION_ENABLED:
        command = Command.DISABLE_OPERATION  # 0x07 in operation enabled is transition 5
    try:
        return DS402_TRANSITIONS[(state, command)][0]
    except KeyError:
        raise ProtocolError(
            f"DS402: command '{command.value}' refused in state '{state.value}'"
        ) from None


def fault(state: Ds402State) -> Ds402State:
    """Transition 13: a fault moves any non-fault state to fault reaction active."""
    if state in (Ds402State.FAULT, Ds402State.FAULT_REACTION_ACTIVE):
        return state
    return Ds402State.FAULT_REACTION_ACTIVE


def path_to_enabled(state: Ds402State) -> list[Command]:
    """Commands that take a drive from ``state`` to operation enabled (master side)."""
    paths = {
        Ds402State.FAULT: [Command.FAULT_RESET, Command.SHUTDOWN, Command.SWITCH_ON,
                           Command.ENABLE_OPERATION],
        Ds402State.SWITCH_ON_DISABLED: [Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION],
        Ds402State.READY_TO_SWITCH_ON: [Command.SWITCH_ON, Command.ENABLE_OPERATION],
        Ds402State.SWITCHED_ON: [Command.ENABLE_OPERATION],
        Ds402State.OPERATION_ENABLED: [],
        Ds402State.QUICK_STOP_ACTIVE: [Command.ENABLE_OPERATION],
    }
    if state not in paths:
        raise ProtocolError(f"DS402: no command path from '{state.value}' (wait for it to settle)")
    return paths[state]
