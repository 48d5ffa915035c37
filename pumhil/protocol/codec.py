"""Frame codecs: precompiled :class:`struct.Struct` per frame, derived from the definitions.

Hot path (1 kHz, two axes): :func:`decode_tpdo` and :func:`encode_rpdo`, each a length check
and one precompiled ``unpack``/``pack``: a few hundred ns each on CPython, no cantools
(``benchmarks/bench_codec.py`` measures both side by side).

Every ``decode_*`` checks the length and the value ranges that make a frame meaningful, and
raises :class:`FrameError` (a ``ValueError``) for anything malformed, and nothing else for
bytes-like input. Every ``encode_*`` raises ``ValueError`` for arguments that do not fit.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from . import definitions as d
from .definitions import EmcyCode, NmtCommand, NmtState

__all__ = [
    "FrameError", "Emcy",
    "encode_nmt", "decode_nmt", "encode_sync", "decode_sync", "next_sync_counter",
    "encode_emcy", "decode_emcy", "emcy_is_error_reset", "encode_tpdo", "decode_tpdo",
    "encode_rpdo", "decode_rpdo", "command_mv", "encode_heartbeat", "decode_heartbeat",
    "unwrap_counts", "wrap_delta_u16", "wrap_i32",
]


class FrameError(ValueError):
    """A received frame is malformed (wrong length or a value the protocol does not define)."""


class Emcy(NamedTuple):
    error_code: int
    error_register: int
    source: int
    detail: int


_NMT = struct.Struct(d.NMT_FRAME.struct_format)
_SYNC = struct.Struct(d.SYNC_FRAME.struct_format)
_EMCY = struct.Struct(d.EMCY_FRAME.struct_format)
_TPDO = struct.Struct(d.TPDO1_FRAME.struct_format)
_RPDO = struct.Struct(d.RPDO1_FRAME.struct_format)
_HEARTBEAT = struct.Struct(d.HEARTBEAT_FRAME.struct_format)

NMT_DLC = _NMT.size
SYNC_DLC = _SYNC.size
EMCY_DLC = _EMCY.size
TPDO_DLC = _TPDO.size
RPDO_DLC = _RPDO.size
HEARTBEAT_DLC = _HEARTBEAT.size

_NMT_COMMANDS = frozenset(c.value for c in NmtCommand)
_NMT_STATES = {s.value: s for s in NmtState}

_LIMIT_MV = d.COMMAND_LIMIT_MV
_LIMIT_V = d.COMMAND_LIMIT_V
_MV_PER_V = 1.0 / d.COMMAND_V_PER_LSB  # 1000.0 exactly


def _check_len(data: bytes | bytearray | memoryview, size: int, name: str) -> None:
    if len(data) != size:
        raise FrameError(f"{name}: expected {size} data bytes, got {len(data)}")


def _pack(s: struct.Struct, name: str, *values: int) -> bytes:
    try:
        return s.pack(*values)
    except struct.error as e:
        raise ValueError(f"{name}: {values} does not fit {s.format!r}: {e}") from None


# ---------------------------------------------------------------------------------- NMT


def encode_nmt(command: NmtCommand | int, node: int = d.NMT_ALL_NODES) -> bytes:
    """NMT frame data ``[command, node]``; node 0 addresses all nodes."""
    if int(command) not in _NMT_COMMANDS:
        raise ValueError(f"NMT: unknown command {command!r}")
    if isinstance(node, bool) or not isinstance(node, int) or not 0 <= node <= d.NODE_ID_MAX:
        raise ValueError(f"NMT: node must be 0 (all) or 1..{d.NODE_ID_MAX}, got {node!r}")
    return _NMT.pack(int(command), node)


def decode_nmt(data: bytes | bytearray | memoryview) -> tuple[NmtCommand, int]:
    _check_len(data, NMT_DLC, "NMT")
    command, node = _NMT.unpack(data)
    if command not in _NMT_COMMANDS:
        raise FrameError(f"NMT: unknown command 0x{command:02X}")
    if node > d.NODE_ID_MAX:
        raise FrameError(f"NMT: node {node} out of range 0..{d.NODE_ID_MAX}")
    return NmtCommand(command), node


# ---------------------------------------------------------------------------------- SYNC


def encode_sync(counter: int) -> bytes:
    """SYNC frame data ``[counter]``, counter in 1..240."""
    if isinstance(counter, bool) or not isinstance(counter, int) or not (
            d.SYNC_COUNTER_MIN <= counter <= d.SYNC_COUNTER_MAX):
        raise ValueError(f"SYNC: counter must be in {d.SYNC_COUNTER_MIN}.."
                         f"{d.SYNC_COUNTER_MAX}, got {counter!r}")
    return _SYNC.pack(counter)


def decode_sync(data: bytes | bytearray | memoryview) -> int:
    _check_len(data, SYNC_DLC, "SYNC")
    counter = int(_SYNC.unpack(data)[0])
    if not d.SYNC_COUNTER_MIN <= counter <= d.SYNC_COUNTER_MAX:
        raise FrameError(f"SYNC: counter {counter} out of range "
                         f"{d.SYNC_COUNTER_MIN}..{d.SYNC_COUNTER_MAX}")
    return counter


def next_sync_counter(counter: int) -> int:
    """The counter after ``counter``: 1, 2, ..., 240, 1, ..."""
    return d.SYNC_COUNTER_MIN if counter >= d.SYNC_COUNTER_MAX else counter + 1


# ---------------------------------------------------------------------------------- EMCY


def encode_emcy(error_code: int, error_register: int, source: int = 0, detail: int = 0) -> bytes:
    return _pack(_EMCY, "EMCY", int(error_code), int(error_register), int(source), int(detail))


def decode_emcy(data: bytes | bytearray | memoryview) -> Emcy:
    """EMCY data -> :class:`Emcy`. Unknown error codes are returned as they are (a real drive
    may send CiA 301 codes this protocol does not list); compare with :class:`EmcyCode`."""
    _check_len(data, EMCY_DLC, "EMCY")
    return Emcy._make(_EMCY.unpack(data))


def emcy_is_error_reset(emcy: Emcy) -> bool:
    return emcy.error_code == EmcyCode.NO_ERROR


# ---------------------------------------------------------------------------------- TPDO1

_tpdo_unpack = _TPDO.unpack
_tpdo_pack = _TPDO.pack


def decode_tpdo(data: bytes | bytearray | memoryview) -> tuple[int, int, int]:
    """TPDO1 data -> ``(position_counts, statusword, sample_time_us)`` (raw int32 counts)."""
    if len(data) != TPDO_DLC:
        raise FrameError(f"TPDO1: expected {TPDO_DLC} data bytes, got {len(data)}")
    return _tpdo_unpack(data)


def encode_tpdo(position_counts: int, statusword: int, sample_time_us: int) -> bytes:
    """TPDO1 data (the drive's side; used by tests and offline tools). ``position_counts`` is
    reduced to int32 and ``sample_time_us`` to u16, as the drive's free-running counters are."""
    return _pack(_TPDO, "TPDO1", wrap_i32(position_counts), statusword,
                 sample_time_us & 0xFFFF)


# ---------------------------------------------------------------------------------- RPDO1

_rpdo_pack = _RPDO.pack
_rpdo_unpack = _RPDO.unpack


def command_mv(command_v: float) -> int:
    """Volts -> the int16 on the wire: clamp to +-10 V, round to the nearest mV (ties to even).

    NaN raises ValueError (a NaN command is a bug upstream; it is not silently turned into 0 V).
    """
    if command_v >= _LIMIT_V:
        return _LIMIT_MV
    if command_v <= -_LIMIT_V:
        return -_LIMIT_MV
    return round(command_v * _MV_PER_V)  # round(nan) raises ValueError


def encode_rpdo(controlword: int, command_v: float) -> bytes:
    """RPDO1 data ``[controlword u16, command_mv i16]`` from a command in volts."""
    if command_v >= _LIMIT_V:
        mv = _LIMIT_MV
    elif command_v <= -_LIMIT_V:
        mv = -_LIMIT_MV
    else:
        mv = round(command_v * _MV_PER_V)
    try:
        return _rpdo_pack(controlword, mv)
    except struct.error as e:
        raise ValueError(f"RPDO1: controlword {controlword!r} is not a u16: {e}") from None


def decode_rpdo(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """RPDO1 data -> ``(controlword, command_mv)``; command_mv as sent (not clamped)."""
    if len(data) != RPDO_DLC:
        raise FrameError(f"RPDO1: expected {RPDO_DLC} data bytes, got {len(data)}")
    return _rpdo_unpack(data)


# ---------------------------------------------------------------------------------- heartbeat


def encode_heartbeat(state: NmtState | int) -> bytes:
    if int(state) not in _NMT_STATES:
        raise ValueError(f"HEARTBEAT: unknown NMT state {state!r}")
    return _HEARTBEAT.pack(int(state))


def decode_heartbeat(data: bytes | bytearray | memoryview) -> NmtState:
    """Heartbeat data -> :class:`NmtState` (``BOOT_UP`` for the boot-up message)."""
    _check_len(data, HEARTBEAT_DLC, "HEARTBEAT")
    (value,) = _HEARTBEAT.unpack(data)
    try:
        return _NMT_STATES[value]
    except KeyError:
        raise FrameError(f"HEARTBEAT: unknown NMT state 0x{value:02X}") from None


# ---------------------------------------------------------------------------------- wrap-safe


def wrap_i32(value: int) -> int:
    """``value`` reduced to the int32 range (two's complement)."""
    return ((value + 0x8000_0000) & 0xFFFF_FFFF) - 0x8000_0000


def unwrap_counts(prev_unwrapped: int, raw_i32: int) -> int:
    """Extend a free-running int32 position to an unbounded int.

    ``prev_unwrapped`` is the previous unwrapped position (the first sample's raw value to
    start with); ``raw_i32`` the new raw int32. The step is the int32 modular difference, so
    it is right whenever the true step is within +-2**31 counts (+-214 m at 0.1 um/count).

    >>> unwrap_counts(2**31 - 5, -2**31 + 3) - (2**31 - 5)
    8
    """
    if not -0x8000_0000 <= raw_i32 <= 0x7FFF_FFFF:
        raise ValueError(f"raw position {raw_i32} is not an int32")
    return prev_unwrapped + ((raw_i32 - prev_unwrapped + 0x8000_0000) & 0xFFFF_FFFF) \
        - 0x8000_0000


def wrap_delta_u16(prev: int, cur: int) -> int:
    """Microseconds from ``prev`` to ``cur`` of the u16 sample timer: ``(cur - prev) mod 65536``.

    Right whenever the true interval is shorter than 65.536 ms (65 periods at 1 kHz).

    >>> wrap_delta_u16(65000, 464)
    1000
    """
    return (cur - prev) & 0xFFFF
