"""NMT and CiA 402 state machines: every transition and every refused one, table-driven."""
from __future__ import annotations

import itertools

import pytest
from hypothesis import given, strategies as st

from drivers.protocol import ds402
from drivers.protocol.ds402 import Command, Ds402State, ds402_transition, state_from_statusword, statusword
from drivers.errors import ProtocolError
from drivers.protocol.nmt import NmtEvent, NmtState, nmt_transition
from drivers.protocol.constants import HeartbeatState, NmtCommand

N, NC = NmtState, NmtCommand
NMT_EXPECTED = {
    (N.PRE_OPERATIONAL, NC.START): N.OPERATIONAL,
    (N.PRE_OPERATIONAL, NC.STOP): N.STOPPED,
    (N.PRE_OPERATIONAL, NC.ENTER_PREOPERATIONAL): N.PRE_OPERATIONAL,
    (N.OPERATIONAL, NC.STOP): N.STOPPED,
    (N.OPERATIONAL, NC.ENTER_PREOPERATIONAL): N.PRE_OPERATIONAL,
    (N.OPERATIONAL, NC.START): N.OPERATIONAL,
    (N.STOPPED, NC.START): N.OPERATIONAL,
    (N.STOPPED, NC.ENTER_PREOPERATIONAL): N.PRE_OPERATIONAL,
    (N.STOPPED, NC.STOP): N.STOPPED,
}


@pytest.mark.parametrize("state,cmd", list(itertools.product(NmtState, NmtCommand)))
def test_nmt_every_pair(state, cmd):
    if state is N.INITIALISING:
        with pytest.raises(ProtocolError, match="not valid in state initialising"):
            nmt_transition(state, cmd)
        return
    nxt, event = nmt_transition(state, cmd)
    if cmd is NC.RESET_NODE:
        assert (nxt, event) == (N.PRE_OPERATIONAL, NmtEvent.RESET_APPLICATION)
    elif cmd is NC.RESET_COMMUNICATION:
        assert (nxt, event) == (N.PRE_OPERATIONAL, NmtEvent.RESET_COMMUNICATION)
    else:
        assert nxt is NMT_EXPECTED[(state, cmd)] and event is NmtEvent.NONE


def test_nmt_heartbeat_states():
    assert N.OPERATIONAL.heartbeat is HeartbeatState.OPERATIONAL
    assert N.STOPPED.heartbeat == 0x04 and N.PRE_OPERATIONAL.heartbeat == 0x7F
    assert N.INITIALISING.heartbeat == 0x00
    for s in NmtState:
        assert NmtState.from_heartbeat(s.heartbeat) is s


S, C = Ds402State, Command
DS402_EXPECTED = {  # CiA 402 fig. 13, numbered transitions
    (S.SWITCH_ON_DISABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 2
    (S.READY_TO_SWITCH_ON, C.SWITCH_ON): S.SWITCHED_ON,  # 3
    (S.READY_TO_SWITCH_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 3+4
    (S.SWITCHED_ON, C.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 4
    (S.OPERATION_ENABLED, C.DISABLE_OPERATION): S.SWITCHED_ON,  # 5
    (S.OPERATION_ENABLED, C.SWITCH_ON): S.SWITCHED_ON,  # 5 (same controlword 0x07)
    (S.SWITCHED_ON, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 6
    (S.READY_TO_SWITCH_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 7
    (S.READY_TO_SWITCH_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 7
    (S.OPERATION_ENABLED, C.SHUTDOWN): S.READY_TO_SWITCH_ON,  # 8
    (S.OPERATION_ENABLED, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 9
    (S.SWITCHED_ON, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 10
    (S.SWITCHED_ON, C.QUICK_STOP): S.SWITCH_ON_DISABLED,  # 10
    (S.OPERATION_ENABLED, C.QUICK_STOP): S.QUICK_STOP_ACTIVE,  # 11
    (S.QUICK_STOP_ACTIVE, C.DISABLE_VOLTAGE): S.SWITCH_ON_DISABLED,  # 12
    (S.QUICK_STOP_ACTIVE, C.ENABLE_OPERATION): S.OPERATION_ENABLED,  # 16
    (S.FAULT, C.FAULT_RESET): S.SWITCH_ON_DISABLED,  # 15
}


@pytest.mark.parametrize("state,cmd", list(itertools.product(Ds402State, Command)))
def test_ds402_every_pair(state, cmd):
    if (state, cmd) in DS402_EXPECTED:
        assert ds402_transition(state, cmd) is DS402_EXPECTED[(state, cmd)]
    else:
        with pytest.raises(ProtocolError, match="refused in state"):
            ds402_transition(state, cmd)


@pytest.mark.parametrize("cw,cmd", [
    (0x06, C.SHUTDOWN), (0x07, C.SWITCH_ON), (0x0F, C.ENABLE_OPERATION), (0x00, C.DISABLE_VOLTAGE),
    (0x02, C.QUICK_STOP), (0x80, C.FAULT_RESET), (0x0B, C.QUICK_STOP), (0x0D, C.DISABLE_VOLTAGE),
    (0x010F, C.ENABLE_OPERATION),  # bit 8 (halt) does not change the command
])
def test_controlword_decoding(cw, cmd):
    assert ds402.decode_controlword(cw) is cmd


def test_controlword_values_match_their_commands():
    for cmd, cw in ds402.CONTROLWORD.items():
        dec = ds402.decode_controlword(cw)
        assert dec is cmd or (cmd is C.DISABLE_OPERATION and dec is C.SWITCH_ON)


@pytest.mark.parametrize("state", list(Ds402State))
def test_statusword_round_trip(state):
    assert state_from_statusword(statusword(state)) is state
    assert state_from_statusword(statusword(state, extra=0)) is state


@pytest.mark.parametrize("sw,state", [  # CiA 402 table 30 patterns with other bits set
    (0x0250, S.SWITCH_ON_DISABLED), (0x0231, S.READY_TO_SWITCH_ON), (0x0233, S.SWITCHED_ON),
    (0x0237, S.OPERATION_ENABLED), (0x0217, S.QUICK_STOP_ACTIVE), (0x021F, S.FAULT_REACTION_ACTIVE),
    (0x0218, S.FAULT), (0x0000, S.NOT_READY_TO_SWITCH_ON),
])
def test_statusword_patterns(sw, state):
    assert state_from_statusword(sw) is state


def test_brake_only_open_in_operation_enabled():
    assert [s for s in Ds402State if s.brake_released] == [S.OPERATION_ENABLED]


@pytest.mark.parametrize("start", [S.FAULT, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON,
                                   S.SWITCHED_ON, S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE])
def test_path_to_enabled_reaches_operation_enabled(start):
    s = start
    for cmd in ds402.path_to_enabled(start):
        s = ds402_transition(s, cmd)
    assert s is S.OPERATION_ENABLED


def test_fault_entry():
    for s in Ds402State:
        nxt = ds402.fault(s)
        assert nxt is (s if s in (S.FAULT, S.FAULT_REACTION_ACTIVE) else S.FAULT_REACTION_ACTIVE)


@given(st.integers(0, 0xFFFF))
def test_statusword_decode_only_protocol_error(sw):
    try:
        state_from_statusword(sw)
    except ProtocolError:
        pass


@given(st.integers(0, 0xFFFF), st.sampled_from(list(Ds402State)))
def test_controlword_fuzz(cw, state):
    cmd = ds402.decode_controlword(cw)
    if cmd is None:
        return
    try:
        ds402_transition(state, cmd)
    except ProtocolError:
        pass
