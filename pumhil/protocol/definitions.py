"""The protocol as data: every id, layout, scaling and bit meaning, in one place.

CANopen's idea that "the object dictionary is data, not code": nothing here does I/O or
encodes anything. The struct codecs (:mod:`.codec`), the DBC (:mod:`.dbc`), the timing budget
(:mod:`.timing`) and the tables of ``docs/protocol.md`` (:mod:`.doctables`) are all derived
from these definitions, so they cannot disagree with each other.

Source of the decisions: ``docs/protocol-decisions.md``; the authority once written is
``docs/protocol.md``. Everything is CiA 301 / CiA 402 flavoured, classic CAN 2.0A (11-bit ids),
little-endian multi-byte fields.
"""

from __future__ import annotations

import enum
import struct
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

# --------------------------------------------------------------------------------------------
# Bus, nodes, periods
# --------------------------------------------------------------------------------------------

BITRATE_BPS = 1_000_000
"""Default (nominal) bit rate."""

FD_DATA_BITRATE_BPS = 5_000_000
"""Data-phase bit rate assumed for the CAN FD variant of the timing budget."""

CYCLE_PERIOD_S = 1e-3
"""The host produces SYNC at 1 kHz."""

HEARTBEAT_PERIOD_MS = 100
"""Default producer heartbeat time of each drive."""

WATCHDOG_PERIODS = 5
"""Command watchdog: this many SYNCs (or this many x 1 ms of wall time) without a valid RPDO."""

NODE_ID_MIN = 1
NODE_ID_MAX = 127

AXES = ("x", "y")
DEFAULT_NODE_IDS: Mapping[str, int] = MappingProxyType({"x": 1, "y": 2})

# --------------------------------------------------------------------------------------------
# Scalings and ranges
# --------------------------------------------------------------------------------------------

POSITION_UM_PER_COUNT = 0.1
"""Encoder resolution: 0.1 um per count (position_counts is int32, free-running, wraps)."""

COMMAND_V_PER_LSB = 0.001
"""Command resolution: 1 mV per LSB (command_mv is int16)."""

COMMAND_LIMIT_MV = 10_000
"""The host clamps, and the drive clamps again, to +-10 V."""

COMMAND_LIMIT_V = COMMAND_LIMIT_MV * COMMAND_V_PER_LSB

STROKE_MM = 10.0
"""Mechanical hard stop at +-10 mm."""

LIMIT_SWITCH_MM = 9.9
"""Hard limit switches at +-9.9 mm, inside the hard stop."""

SYNC_COUNTER_MIN = 1
SYNC_COUNTER_MAX = 240
"""SYNC counter runs 1..240 and wraps to 1 (CiA 301 synchronous counter overflow value 240)."""

SAMPLE_TIMER_MODULUS = 1 << 16
"""sample_time_us is the drive's microsecond clock modulo 65536."""

POSITION_MODULUS = 1 << 32
"""position_counts wraps as an int32."""

# --------------------------------------------------------------------------------------------
# CiA 301: function codes (COB-ID = function code + node id for per-node objects)
# --------------------------------------------------------------------------------------------


class Function(enum.Enum):
    """A CANopen communication object. Value: (function code, one COB-ID per node?)."""

    NMT = (0x000, False)
    SYNC = (0x080, False)
    EMCY = (0x080, True)
    TPDO1 = (0x180, True)
    RPDO1 = (0x200, True)
    HEARTBEAT = (0x700, True)

    @property
    def code(self) -> int:
        return self.value[0]

    @property
    def per_node(self) -> bool:
        return self.value[1]


# --------------------------------------------------------------------------------------------
# CiA 301: NMT
# --------------------------------------------------------------------------------------------


class NmtCommand(enum.IntEnum):
    """Byte 0 of the NMT frame (COB-ID 0x000)."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(enum.IntEnum):
    """The heartbeat byte (COB-ID 0x700 + node)."""

    BOOT_UP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


NMT_ALL_NODES = 0
"""Node byte of an NMT frame addressed to every node."""

# (from, command) -> to. BOOT_UP stands for "initialisation": a node leaves it on its own,
# after sending the boot-up message, into PRE_OPERATIONAL.
NMT_TRANSITIONS: tuple[tuple[str, str, str], ...] = (
    ("power-on / reset", "(automatic, boot-up message sent)", "PRE_OPERATIONAL"),
    ("PRE_OPERATIONAL", "START", "OPERATIONAL"),
    ("PRE_OPERATIONAL", "STOP", "STOPPED"),
    ("OPERATIONAL", "ENTER_PRE_OPERATIONAL", "PRE_OPERATIONAL"),
    ("OPERATIONAL", "STOP", "STOPPED"),
    ("STOPPED", "START", "OPERATIONAL"),
    ("STOPPED", "ENTER_PRE_OPERATIONAL", "PRE_OPERATIONAL"),
    ("any", "RESET_NODE", "initialisation (application and communication reset)"),
    ("any", "RESET_COMMUNICATION", "initialisation (communication reset only)"),
)

# Which services a drive runs in each NMT state (CiA 301 table, restricted to this protocol).
NMT_SERVICES: tuple[tuple[str, str, str, str, str, str], ...] = (
    # state, NMT rx, heartbeat tx, SYNC rx / TPDO tx, RPDO rx, EMCY tx
    ("PRE_OPERATIONAL", "yes", "yes", "no (SYNC ignored, no TPDO)", "no (ignored)", "yes"),
    ("OPERATIONAL", "yes", "yes", "yes", "yes", "yes"),
    ("STOPPED", "yes", "yes", "no", "no", "no"),
)

# --------------------------------------------------------------------------------------------
# CiA 402: statusword, controlword, states
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Bit:
    """One bit of a bit-field word."""

    bit: int
    name: str
    meaning: str
    reserved: bool = False

    @property
    def mask(self) -> int:
        return 1 << self.bit


STATUSWORD_BITS: tuple[Bit, ...] = (
    Bit(0, "ready_to_switch_on", "ready to switch on"),
    Bit(1, "switched_on", "switched on"),
    Bit(2, "operation_enabled", "operation enabled (the drive outputs the command)"),
    Bit(3, "fault", "fault (latched until fault reset)"),
    Bit(4, "voltage_enabled", "voltage enabled (set in ready to switch on, switched on, "
                              "operation enabled)"),
    Bit(5, "quick_stop", "quick stop NOT active: 1 in ready to switch on, switched on, "
                         "operation enabled (quick stop is not used)"),
    Bit(6, "switch_on_disabled", "switch on disabled"),
    Bit(7, "warning", "warning (not used in version 1: 0)"),
    Bit(8, "watchdog_tripped", "manufacturer: command watchdog tripped (with bit 3)"),
    Bit(9, "remote", "remote (always 1)"),
    Bit(10, "reserved10", "reserved, 0", reserved=True),
    Bit(11, "internal_limit", "internal limit active: a limit switch is active"),
    Bit(12, "reserved12", "reserved, 0", reserved=True),
    Bit(13, "reserved13", "reserved, 0", reserved=True),
    Bit(14, "pos_limit_switch", "manufacturer: positive limit switch active"),
    Bit(15, "neg_limit_switch", "manufacturer: negative limit switch active"),
)

SW = MappingProxyType({b.name: b.mask for b in STATUSWORD_BITS})
"""Statusword bit masks by name, e.g. ``SW["fault"] == 0x0008``."""

CONTROLWORD_BITS: tuple[Bit, ...] = (
    Bit(0, "switch_on", "switch on"),
    Bit(1, "enable_voltage", "enable voltage"),
    Bit(2, "quick_stop", "quick stop NOT requested (1 = no quick stop)"),
    Bit(3, "enable_operation", "enable operation"),
    Bit(7, "fault_reset", "fault reset (acts on the rising edge 0 -> 1)"),
)

CW = MappingProxyType({b.name: b.mask for b in CONTROLWORD_BITS})


class State(enum.Enum):
    """CiA 402 power state machine states. Value: (statusword mask, masked value)."""

    NOT_READY_TO_SWITCH_ON = (0x4F, 0x00)
    SWITCH_ON_DISABLED = (0x4F, 0x40)
    READY_TO_SWITCH_ON = (0x6F, 0x21)
    SWITCHED_ON = (0x6F, 0x23)
    OPERATION_ENABLED = (0x6F, 0x27)
    QUICK_STOP_ACTIVE = (0x6F, 0x07)
    FAULT_REACTION_ACTIVE = (0x4F, 0x0F)
    FAULT = (0x4F, 0x08)
    UNKNOWN = (0x00, 0xFF)  # a statusword that matches no state: never equal, masked

    @property
    def mask(self) -> int:
        return self.value[0]

    @property
    def pattern(self) -> int:
        return self.value[1]

    def matches(self, statusword: int) -> bool:
        return (statusword & self.mask) == self.pattern


STATES_USED_BY_THE_DRIVE = (
    State.SWITCH_ON_DISABLED,
    State.READY_TO_SWITCH_ON,
    State.SWITCHED_ON,
    State.OPERATION_ENABLED,
    State.FAULT,
)
"""The drive reports only these. The others decode (the host knows them) but never occur:
NOT_READY_TO_SWITCH_ON is passed before the first TPDO can be sent, quick stop is not used,
and the fault reaction (output to 0) completes within the cycle that detects the fault."""

# The statusword a drive sends in each state, before adding the flag bits (8, 11, 14, 15).
# Bit 9 (remote) is always set; bits 4 and 5 in the three powered states.
STATUSWORD_BASE: Mapping[State, int] = MappingProxyType({
    State.SWITCH_ON_DISABLED: 0x0240,
    State.READY_TO_SWITCH_ON: 0x0231,
    State.SWITCHED_ON: 0x0233,
    State.OPERATION_ENABLED: 0x0237,
    State.FAULT: 0x0208,
})


class Controlword(enum.IntEnum):
    """The controlword values the host sends (CiA 402 device control commands)."""

    DISABLE_VOLTAGE = 0x0000
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_OPERATION = 0x0007  # same value as SWITCH_ON; the state it is sent in decides
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


CONTROLWORD_VALUE_NAMES: Mapping[int, str] = MappingProxyType({
    0x0000: "disable_voltage",
    0x0006: "shutdown",
    0x0007: "switch_on_or_disable_operation",
    0x000F: "enable_operation",
    0x0080: "fault_reset",
})


@dataclass(frozen=True, slots=True)
class CommandDecode:
    """How a drive recognises a device control command in a controlword (CiA 402 masks)."""

    command: str
    mask: int
    value: int
    note: str = ""


# Evaluated in this order; the first match wins. Bit 7 set never matches a state command.
CONTROLWORD_DECODING: tuple[CommandDecode, ...] = (
    CommandDecode("fault_reset", 0x0080, 0x0080, "acts only on the rising edge of bit 7, "
                  "only in FAULT"),
    CommandDecode("disable_voltage", 0x0082, 0x0000),
    CommandDecode("quick_stop", 0x0086, 0x0002, "not used: treated as disable_voltage"),
    CommandDecode("shutdown", 0x0087, 0x0006),
    CommandDecode("switch_on / disable_operation", 0x008F, 0x0007),
    CommandDecode("enable_operation", 0x008F, 0x000F),
)


@dataclass(frozen=True, slots=True)
class Transition:
    """One transition of the CiA 402 power state machine (numbered as in CiA 402)."""

    number: str
    source: str
    target: str
    event: str
    drive_action: str


STATE_TRANSITIONS: tuple[Transition, ...] = (
    Transition("0", "(power-on / reset node)", "NOT_READY_TO_SWITCH_ON", "automatic",
               "initialise; output 0 V"),
    Transition("1", "NOT_READY_TO_SWITCH_ON", "SWITCH_ON_DISABLED", "automatic",
               "self test done"),
    Transition("2", "SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON", "shutdown 0x0006", "none"),
    Transition("3", "READY_TO_SWITCH_ON", "SWITCHED_ON", "switch on 0x0007",
               "output stage powered, output 0 V"),
    Transition("4", "SWITCHED_ON", "OPERATION_ENABLED", "enable operation 0x000F",
               "output follows command_mv; command watchdog armed"),
    Transition("5", "OPERATION_ENABLED", "SWITCHED_ON", "disable operation 0x0007",
               "output 0 V; watchdog disarmed"),
    Transition("6", "SWITCHED_ON", "READY_TO_SWITCH_ON", "shutdown 0x0006", "output 0 V"),
    Transition("7", "READY_TO_SWITCH_ON", "SWITCH_ON_DISABLED",
               "disable voltage 0x0000 (or quick stop)", "none"),
    Transition("8", "OPERATION_ENABLED", "READY_TO_SWITCH_ON", "shutdown 0x0006",
               "output 0 V; watchdog disarmed"),
    Transition("9", "OPERATION_ENABLED", "SWITCH_ON_DISABLED",
               "disable voltage 0x0000 (or quick stop)", "output 0 V; watchdog disarmed"),
    Transition("10", "SWITCHED_ON", "SWITCH_ON_DISABLED",
               "disable voltage 0x0000 (or quick stop)", "output 0 V"),
    Transition("13, 14", "any", "FAULT", "fault detected (watchdog, limit switch, hardware)",
               "output 0 V at once, EMCY once, latch"),
    Transition("15", "FAULT", "SWITCH_ON_DISABLED", "fault reset 0x0080 (rising edge)",
               "clear latch (limit switch: see direction rule); EMCY 0x0000"),
    Transition("NMT", "READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED",
               "SWITCH_ON_DISABLED", "NMT stop or enter pre-operational",
               "output 0 V; watchdog disarmed"),
)

# --------------------------------------------------------------------------------------------
# EMCY codes and error register
# --------------------------------------------------------------------------------------------


class EmcyCode(enum.IntEnum):
    """Error codes the drive sends (CiA 301 ranges; 0xFFxx manufacturer-specific)."""

    NO_ERROR = 0x0000
    SYNC_LOST = 0x8130
    COMMAND_WATCHDOG = 0x8250
    POSITIVE_LIMIT_SWITCH = 0xFF01
    NEGATIVE_LIMIT_SWITCH = 0xFF02
    HARDWARE_FAULT = 0x5000


ERROR_REGISTER_BITS: tuple[Bit, ...] = (
    Bit(0, "generic", "generic error (set whenever any error is present)"),
    Bit(4, "communication", "communication error"),
    Bit(7, "manufacturer", "manufacturer-specific error"),
)

ER = MappingProxyType({b.name: b.mask for b in ERROR_REGISTER_BITS})


@dataclass(frozen=True, slots=True)
class EmcyDef:
    code: EmcyCode
    error_register: int
    detail: str
    raised_when: str
    effect: str


EMCY_CODES: tuple[EmcyDef, ...] = (
    EmcyDef(EmcyCode.NO_ERROR, 0x00, "0", "after a successful fault reset", "none"),
    EmcyDef(EmcyCode.COMMAND_WATCHDOG, ER["generic"] | ER["communication"],
            "us since the last valid RPDO",
            "in OPERATION_ENABLED: WATCHDOG_PERIODS SYNCs with no valid RPDO in between, or no "
            "valid RPDO for WATCHDOG_PERIODS x 1 ms of drive wall time",
            "FAULT; output 0 V; statusword bits 3 and 8"),
    EmcyDef(EmcyCode.SYNC_LOST, ER["generic"] | ER["communication"],
            "us since the last SYNC",
            "in OPERATION_ENABLED, a valid RPDO arrives after SYNCs had run and then stopped "
            "for WATCHDOG_PERIODS x 1 ms of drive wall time (if RPDOs stop too, 0x8250 trips "
            "instead)",
            "FAULT; output 0 V; statusword bit 3"),
    EmcyDef(EmcyCode.POSITIVE_LIMIT_SWITCH, ER["generic"] | ER["manufacturer"],
            "position_counts at the trip",
            "positive hard limit switch (+9.9 mm) becomes active in OPERATION_ENABLED",
            "FAULT; output 0 V; statusword bits 3, 11, 14"),
    EmcyDef(EmcyCode.NEGATIVE_LIMIT_SWITCH, ER["generic"] | ER["manufacturer"],
            "position_counts at the trip",
            "negative hard limit switch (-9.9 mm) becomes active in OPERATION_ENABLED",
            "FAULT; output 0 V; statusword bits 3, 11, 15"),
    EmcyDef(EmcyCode.HARDWARE_FAULT, ER["generic"], "manufacturer fault id",
            "drive hardware fault (in the simulator: injected)",
            "FAULT; output 0 V; statusword bit 3"),
)

EMCY_BY_CODE: Mapping[int, EmcyDef] = MappingProxyType({e.code.value: e for e in EMCY_CODES})

# --------------------------------------------------------------------------------------------
# Frame layouts
# --------------------------------------------------------------------------------------------

_CTYPE_BITS = {"B": 8, "H": 16, "h": 16, "I": 32, "i": 32}
_CTYPE_NAME = {"B": "u8", "H": "u16", "h": "i16", "I": "u32", "i": "i32"}


@dataclass(frozen=True, slots=True)
class Field:
    """One field of a frame. ``ctype`` is a :mod:`struct` code (little-endian frame).

    The physical value is ``raw * scale`` in ``unit``. ``dbc_name`` (if set) is the name of the
    scaled signal in the DBC (e.g. ``command_mv`` on the wire is ``command_v`` in the DBC).
    ``bits`` splits the field into one-bit signals in the DBC.
    """

    name: str
    ctype: str
    meaning: str
    unit: str = ""
    scale: float = 1.0
    minimum: int | None = None
    maximum: int | None = None
    choices: Mapping[int, str] | None = None
    bits: tuple[Bit, ...] = ()
    dbc_name: str | None = None
    dbc_unit: str | None = None
    valid: str | None = None  # the doc's "valid" column, when a range does not say it

    @property
    def size_bits(self) -> int:
        return _CTYPE_BITS[self.ctype]

    @property
    def size(self) -> int:
        return self.size_bits // 8

    @property
    def signed(self) -> bool:
        return self.ctype in ("b", "h", "i", "q")

    @property
    def type_name(self) -> str:
        return _CTYPE_NAME[self.ctype]


@dataclass(frozen=True, slots=True)
class FrameDef:
    """One frame (communication object) of the protocol."""

    name: str
    function: Function
    fields: tuple[Field, ...]
    producer: str
    consumers: str
    trigger: str
    cycle_time_ms: int | None = None
    _offsets: tuple[int, ...] = field(init=False, repr=False, compare=False, default=())

    def __post_init__(self) -> None:
        offsets, at = [], 0
        for f in self.fields:
            offsets.append(at)
            at += f.size
        object.__setattr__(self, "_offsets", tuple(offsets))

    @property
    def struct_format(self) -> str:
        return "<" + "".join(f.ctype for f in self.fields)

    @property
    def dlc(self) -> int:
        return struct.calcsize(self.struct_format)

    def offset(self, field_name: str) -> int:
        for f, off in zip(self.fields, self._offsets):
            if f.name == field_name:
                return off
        raise KeyError(field_name)

    @property
    def layout(self) -> tuple[tuple[int, Field], ...]:
        """``(byte offset, field)`` pairs."""
        return tuple(zip(self._offsets, self.fields))


NMT_FRAME = FrameDef(
    "NMT", Function.NMT,
    (
        Field("command", "B", "NMT command", choices=MappingProxyType(
            {c.value: c.name.lower() for c in NmtCommand}),
            valid="0x01, 0x02, 0x80, 0x81, 0x82"),
        Field("node", "B", "addressed node id, 0 = all nodes", maximum=NODE_ID_MAX,
              choices=MappingProxyType({NMT_ALL_NODES: "all_nodes"})),
    ),
    producer="host", consumers="all drives", trigger="on demand (start-up, shut-down)",
)

SYNC_FRAME = FrameDef(
    "SYNC", Function.SYNC,
    (Field("counter", "B", "SYNC counter, 1..240 then wraps to 1",
           minimum=SYNC_COUNTER_MIN, maximum=SYNC_COUNTER_MAX),),
    producer="host", consumers="all drives", trigger="every 1 ms", cycle_time_ms=1,
)

EMCY_FRAME = FrameDef(
    "EMCY", Function.EMCY,
    (
        Field("error_code", "H", "CiA 301 error code", choices=MappingProxyType(
            {c.value: c.name.lower() for c in EmcyCode}),
            valid="codes of section 3.4 (the host accepts any)"),
        Field("error_register", "B", "CiA 301 error register (object 0x1001): bit 0 generic, "
              "bit 4 communication, bit 7 manufacturer"),
        Field("source", "B", "node id of the drive that raised it (informational)",
              maximum=NODE_ID_MAX),
        Field("detail", "i", "code-specific detail (informational)"),
    ),
    producer="drive", consumers="host", trigger="once per error event",
)

TPDO1_FRAME = FrameDef(
    "TPDO1", Function.TPDO1,
    (
        Field("position_counts", "i", "encoder position sampled at SYNC reception; "
              "free-running, wraps at int32", unit="count", scale=1.0),
        Field("statusword", "H", "CiA 402 statusword at the sample", bits=STATUSWORD_BITS),
        Field("sample_time_us", "H", "drive's microsecond clock at the encoder sample, "
              "mod 65536", unit="us"),
    ),
    producer="drive", consumers="host",
    trigger="at once on every SYNC, while NMT OPERATIONAL", cycle_time_ms=1,
)

RPDO1_FRAME = FrameDef(
    "RPDO1", Function.RPDO1,
    (
        Field("controlword", "H", "CiA 402 controlword",
              choices=CONTROLWORD_VALUE_NAMES),
        Field("command_mv", "h", "motor command, 1 mV per LSB; the drive clamps to +-10000",
              unit="mV", scale=1.0, minimum=-COMMAND_LIMIT_MV, maximum=COMMAND_LIMIT_MV,
              dbc_name="command_v", dbc_unit="V"),
    ),
    producer="host", consumers="drive",
    trigger="event-driven: once per cycle after the host's computation; acts on receipt",
    cycle_time_ms=1,
)

HEARTBEAT_FRAME = FrameDef(
    "HEARTBEAT", Function.HEARTBEAT,
    (Field("nmt_state", "B", "NMT state; 0x00 = boot-up message", choices=MappingProxyType(
        {s.value: s.name.lower() for s in NmtState}), valid="0x00, 0x04, 0x05, 0x7F"),),
    producer="drive", consumers="host",
    trigger=f"boot-up once after reset, then every {HEARTBEAT_PERIOD_MS} ms",
    cycle_time_ms=HEARTBEAT_PERIOD_MS,
)

FRAMES: tuple[FrameDef, ...] = (
    NMT_FRAME, SYNC_FRAME, EMCY_FRAME, TPDO1_FRAME, RPDO1_FRAME, HEARTBEAT_FRAME,
)
FRAMES_BY_NAME: Mapping[str, FrameDef] = MappingProxyType({f.name: f for f in FRAMES})

# The frames of one 1 kHz cycle, in bus order: SYNC, then per axis the TPDOs (id order), then
# after the host's computation the RPDOs (id order).
CYCLE_BROADCAST = (SYNC_FRAME,)
CYCLE_FROM_DRIVES = (TPDO1_FRAME,)
CYCLE_TO_DRIVES = (RPDO1_FRAME,)
