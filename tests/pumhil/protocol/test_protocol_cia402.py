"""CiA 402: statusword decoding and the host's enable/disable sequences."""

from __future__ import annotations

import pytest
from hypothesis import given
from hypothesis import strategies as st

from pumhil.protocol import cia402
from pumhil.protocol.cia402 import (
    STATUSWORD_BASE,
    SW,
    Controlword,
    State,
    apply_controlword,
    decode_statusword,
    next_controlword,
    next_controlword_to_disable,
    next_controlword_to_enable,
    state_of,
)

# statusword patterns straight from CiA 402 (bits 6..0), independent of the tables under test
CANONICAL = {
    State.NOT_READY_TO_SWITCH_ON: 0b000_0000,
    State.SWITCH_ON_DISABLED: 0b100_0000,
    State.READY_TO_SWITCH_ON: 0b010_0001,
    State.SWITCHED_ON: 0b010_0011,
    State.OPERATION_ENABLED: 0b010_0111,
    State.QUICK_STOP_ACTIVE: 0b000_0111,
    State.FAULT_REACTION_ACTIVE: 0b000_1111,
    State.FAULT: 0b000_1000,
}

FLAGS = (SW["warning"] | SW["watchdog_tripped"] | SW["remote"] | SW["internal_limit"]
         | SW["pos_limit_switch"] | SW["neg_limit_switch"] | 0x0400 | 0x3000)


@pytest.mark.parametrize("state", list(CANONICAL))
def test_every_state_decodes(state):
    sw = CANONICAL[state]
    assert state_of(sw) is state
    assert state_of(sw | FLAGS) is state  # bits 7..15 never change the state
    if state.mask == 0x4F:  # bit 5 is "don't care" in these states
        assert state_of(sw | 0x20) is state
    assert decode_statusword(sw).state is state


def test_the_drive_statuswords_decode_to_their_states():
    for state, sw in STATUSWORD_BASE.items():
        s = decode_statusword(sw)
        assert s.state is state and s.remote and s.raw == sw
        assert s.fault == (state is State.FAULT)
        assert s.voltage_enabled == (state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
                                               State.OPERATION_ENABLED))
    assert decode_statusword(0x0237).operation_enabled


def test_fault_flags():
    s = decode_statusword(STATUSWORD_BASE[State.FAULT] | SW["internal_limit"]
                          | SW["pos_limit_switch"])
    assert s.state is State.FAULT and s.fault and s.internal_limit and s.pos_limit_switch
    assert not s.neg_limit_switch and not s.watchdog_tripped
    s = decode_statusword(STATUSWORD_BASE[State.FAULT] | SW["watchdog_tripped"])
    assert s.watchdog_tripped and not s.internal_limit


def test_unknown_patterns():
    assert state_of(0b000_0001) is State.UNKNOWN  # ready to switch on but quick stop active
    assert state_of(0b100_1000) is State.UNKNOWN  # fault and switch on disabled


@given(st.integers(0, 0xFFFF))
def test_state_of_agrees_with_the_masks(sw):
    hits = [s for s in CANONICAL if (sw & s.mask) == CANONICAL[s] & s.mask]
    assert state_of(sw) is (hits[0] if hits else State.UNKNOWN)
    assert len(hits) <= 1


AUTOMATIC = {State.NOT_READY_TO_SWITCH_ON: State.SWITCH_ON_DISABLED,
             State.FAULT_REACTION_ACTIVE: State.FAULT}


def run(state: State, step, max_steps: int = 10) -> list[State]:
    """Feed the host's controlwords to the reference drive model until it settles."""
    path, last = [state], 0
    for _ in range(max_steps):
        cw = step(state, last)
        state = AUTOMATIC.get(state, apply_controlword(state, cw, last))
        last = cw
        path.append(state)
    return path


@pytest.mark.parametrize("start", [s for s in State if s is not State.UNKNOWN])
def test_enable_sequence_reaches_operation_enabled_from_every_state(start):
    path = run(start, lambda s, last: next_controlword_to_enable(s, last))
    assert path[-1] is State.OPERATION_ENABLED
    assert path[-2] is State.OPERATION_ENABLED  # and stays
    assert path.index(State.OPERATION_ENABLED) <= 5


def test_enable_sequence_is_the_402_sequence():
    assert [next_controlword_to_enable(s) for s in (
        State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON,
        State.OPERATION_ENABLED, State.FAULT)] == [0x0006, 0x0007, 0x000F, 0x000F, 0x0080]


def test_fault_reset_needs_a_fresh_rising_edge():
    assert next_controlword_to_enable(State.FAULT, last_controlword=0x000F) == 0x0080
    assert next_controlword_to_enable(State.FAULT, last_controlword=0x0080) == 0x0000
    # the drive side: a held 0x0080 does not reset twice
    assert apply_controlword(State.FAULT, 0x0080, 0x0000) is State.SWITCH_ON_DISABLED
    assert apply_controlword(State.FAULT, 0x0080, 0x0080) is State.FAULT
    assert apply_controlword(State.FAULT, 0x000F, 0x0000) is State.FAULT


@pytest.mark.parametrize("start", [s for s in State if s is not State.UNKNOWN])
def test_disable_reaches_switch_on_disabled_or_stays_faulted(start):
    path = run(start, lambda s, last: next_controlword_to_disable(s))
    expected = State.FAULT if start in (State.FAULT, State.FAULT_REACTION_ACTIVE) \
        else State.SWITCH_ON_DISABLED
    assert path[-1] is expected
    assert path.index(expected) <= 2
    assert State.OPERATION_ENABLED not in path[1:]


def test_disable_operation_target_switched_on():
    assert next_controlword(State.OPERATION_ENABLED, State.SWITCHED_ON) == 0x0007
    path = run(State.SWITCH_ON_DISABLED,
               lambda s, last: next_controlword(s, State.SWITCHED_ON, last))
    assert path[-1] is State.SWITCHED_ON


def test_unsupported_target():
    with pytest.raises(ValueError):
        next_controlword(State.SWITCHED_ON, State.FAULT)


def test_controlword_values():
    assert (Controlword.SHUTDOWN, Controlword.SWITCH_ON, Controlword.ENABLE_OPERATION,
            Controlword.DISABLE_OPERATION, Controlword.DISABLE_VOLTAGE,
            Controlword.FAULT_RESET) == (0x06, 0x07, 0x0F, 0x07, 0x00, 0x80)
    assert cia402.CW["fault_reset"] == 0x80
