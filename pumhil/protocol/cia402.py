"""CiA 402 on the host: statusword decoding, controlword commands, enable/disable sequences.

The sequences are data (:data:`STEPS`): for a target state, the controlword to send from each
current state. The host sends one RPDO per cycle anyway, so "the next controlword" is simply
what the next RPDO carries; the drive moves one transition per received controlword.

:func:`apply_controlword` is the drive's side of the same table (the spec's transition table
as code): the tests run the host sequences against it.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import NamedTuple

from .definitions import CW, STATUSWORD_BASE, SW, Controlword, State

__all__ = [
    "State", "Controlword", "SW", "CW", "STATUSWORD_BASE", "Status",
    "state_of", "decode_statusword", "STEPS", "next_controlword",
    "next_controlword_to_enable", "next_controlword_to_disable", "apply_controlword",
]


def _build_state_table() -> tuple[State, ...]:
    # Every state is identified by bits 0..6, so a 128-entry table indexed by sw & 0x7F
    # decodes any statusword with one lookup.
    states = [s for s in State if s is not State.UNKNOWN]
    table = []
    for low in range(128):
        hits = [s for s in states if s.matches(low)]
        assert len(hits) <= 1, (low, hits)  # the CiA 402 patterns do not overlap
        table.append(hits[0] if hits else State.UNKNOWN)
    return tuple(table)


_STATE_TABLE = _build_state_table()


def state_of(statusword: int) -> State:
    """The CiA 402 state a statusword reports (``State.UNKNOWN`` if it matches none)."""
    return _STATE_TABLE[statusword & 0x7F]


class Status(NamedTuple):
    """A decoded statusword: the state plus the flags the host acts on."""

    state: State
    fault: bool
    warning: bool
    watchdog_tripped: bool
    internal_limit: bool
    pos_limit_switch: bool
    neg_limit_switch: bool
    voltage_enabled: bool
    remote: bool
    raw: int

    @property
    def operation_enabled(self) -> bool:
        return self.state is State.OPERATION_ENABLED


_FAULT, _WARN, _WD = SW["fault"], SW["warning"], SW["watchdog_tripped"]
_LIM, _POS, _NEG = SW["internal_limit"], SW["pos_limit_switch"], SW["neg_limit_switch"]
_VOLT, _REMOTE = SW["voltage_enabled"], SW["remote"]


_new_status = tuple.__new__  # skips NamedTuple.__new__'s argument handling (hot path)


def decode_statusword(statusword: int) -> Status:
    sw = statusword
    return _new_status(Status, (
        _STATE_TABLE[sw & 0x7F], sw & _FAULT != 0, sw & _WARN != 0, sw & _WD != 0,
        sw & _LIM != 0, sw & _POS != 0, sw & _NEG != 0, sw & _VOLT != 0, sw & _REMOTE != 0,
        sw,
    ))


# ------------------------------------------------------------------------------------------
# Host-side sequences, as data
# ------------------------------------------------------------------------------------------

_S = State
_C = Controlword

STEPS: Mapping[State, Mapping[State, Controlword]] = MappingProxyType({
    # toward OPERATION_ENABLED: 2 shutdown, 3 switch on, 4 enable operation; 15 fault reset
    _S.OPERATION_ENABLED: MappingProxyType({
        _S.NOT_READY_TO_SWITCH_ON: _C.DISABLE_VOLTAGE,   # wait: the drive leaves it by itself
        _S.SWITCH_ON_DISABLED: _C.SHUTDOWN,
        _S.READY_TO_SWITCH_ON: _C.SWITCH_ON,
        _S.SWITCHED_ON: _C.ENABLE_OPERATION,
        _S.OPERATION_ENABLED: _C.ENABLE_OPERATION,       # hold
        _S.QUICK_STOP_ACTIVE: _C.DISABLE_VOLTAGE,        # 12 -> SWITCH_ON_DISABLED
        _S.FAULT_REACTION_ACTIVE: _C.DISABLE_VOLTAGE,    # wait: 14 -> FAULT by itself
        _S.FAULT: _C.FAULT_RESET,                        # 15 (rising edge, see below)
        _S.UNKNOWN: _C.DISABLE_VOLTAGE,
    }),
    # toward SWITCHED_ON (output 0 V, one step from enabled): 5 disable operation
    _S.SWITCHED_ON: MappingProxyType({
        _S.NOT_READY_TO_SWITCH_ON: _C.DISABLE_VOLTAGE,
        _S.SWITCH_ON_DISABLED: _C.SHUTDOWN,
        _S.READY_TO_SWITCH_ON: _C.SWITCH_ON,
        _S.SWITCHED_ON: _C.SWITCH_ON,                    # hold
        _S.OPERATION_ENABLED: _C.DISABLE_OPERATION,
        _S.QUICK_STOP_ACTIVE: _C.DISABLE_VOLTAGE,
        _S.FAULT_REACTION_ACTIVE: _C.DISABLE_VOLTAGE,
        _S.FAULT: _C.FAULT_RESET,
        _S.UNKNOWN: _C.DISABLE_VOLTAGE,
    }),
    # toward SWITCH_ON_DISABLED: disable voltage from anywhere (7, 9, 10, 12). A fault stays
    # latched: disabling never resets it.
    _S.SWITCH_ON_DISABLED: MappingProxyType({s: _C.DISABLE_VOLTAGE for s in State}),
})


def next_controlword(state: State, target: State = State.OPERATION_ENABLED,
                     last_controlword: int | None = None) -> int:
    """The controlword to send next, from ``state`` toward ``target``.

    ``target`` is OPERATION_ENABLED, SWITCHED_ON or SWITCH_ON_DISABLED. Fault reset acts on the
    rising edge of bit 7, so if the last controlword sent already had bit 7 set (and the
    drive is still in FAULT), this returns DISABLE_VOLTAGE first to re-arm the edge.

    Calling this toward an enabled target while in FAULT *is* the decision to reset the fault:
    whether to (after a limit switch trip, say) is the caller's policy, not this table's.
    """
    try:
        steps = STEPS[target]
    except KeyError:
        raise ValueError(f"unsupported target state {target}; one of "
                         f"{', '.join(t.name for t in STEPS)}") from None
    cw = steps[state]
    if cw == _C.FAULT_RESET and last_controlword is not None and \
            last_controlword & CW["fault_reset"]:
        return int(_C.DISABLE_VOLTAGE)
    return int(cw)


def next_controlword_to_enable(state: State, last_controlword: int | None = None) -> int:
    return next_controlword(state, State.OPERATION_ENABLED, last_controlword)


def next_controlword_to_disable(state: State) -> int:
    return next_controlword(state, State.SWITCH_ON_DISABLED)


# ------------------------------------------------------------------------------------------
# The drive's side (reference model of the spec's transition table)
# ------------------------------------------------------------------------------------------


def apply_controlword(state: State, controlword: int, last_controlword: int = 0) -> State:
    """The state a drive following docs/protocol.md enters on receiving ``controlword``.

    Models the controlword-driven transitions only (not faults, NMT or the automatic
    transitions 1 and 14). Decoding follows the CiA 402 command masks in
    :data:`pumhil.protocol.definitions.CONTROLWORD_DECODING`.
    """
    if controlword & 0x80:
        if state is State.FAULT and not last_controlword & 0x80:
            return State.SWITCH_ON_DISABLED  # 15
        return state
    if state is State.FAULT:
        return state
    if (controlword & 0x82) == 0x00 or (controlword & 0x86) == 0x02:
        # disable voltage, or quick stop (not used: same effect): 7, 9, 10, 12
        if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED,
                     State.QUICK_STOP_ACTIVE):
            return State.SWITCH_ON_DISABLED
        return state
    if (controlword & 0x87) == 0x06:  # shutdown: 2, 6, 8
        if state in (State.SWITCH_ON_DISABLED, State.SWITCHED_ON, State.OPERATION_ENABLED):
            return State.READY_TO_SWITCH_ON
        return state
    if (controlword & 0x8F) == 0x07:  # switch on (3) / disable operation (5)
        if state in (State.READY_TO_SWITCH_ON, State.OPERATION_ENABLED):
            return State.SWITCHED_ON
        return state
    if (controlword & 0x8F) == 0x0F:  # enable operation (4)
        if state is State.SWITCHED_ON:
            return State.OPERATION_ENABLED
        return state
    return state
