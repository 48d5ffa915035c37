"""Hot-path codecs built from a :mod:`pumhil.protocol.pdo_layout` layout.

:func:`tpdo_decoder` and :func:`rpdo_encoder` return one function each, a length check and one
precompiled ``unpack``/``pack`` as :mod:`pumhil.protocol.codec`'s; for the bridge's layout they
return that module's :func:`~pumhil.protocol.codec.decode_tpdo` and
:func:`~pumhil.protocol.codec.encode_rpdo` themselves, so today's protocol costs what it did
(benchmarks/bench_profiles.py).
"""

from __future__ import annotations

import struct
from collections.abc import Callable

from .codec import FrameError, decode_tpdo, encode_rpdo
from .pdo_layout import RpdoLayout, TpdoLayout

__all__ = ["ABSENT", "TpdoDecoder", "RpdoEncoder", "tpdo_decoder", "rpdo_encoder", "command_units",
           "is_bridge_tpdo", "is_bridge_rpdo"]

#: The value a decoder returns for a statusword or sample time its TPDO does not carry.
ABSENT = -1

Buffer = bytes | bytearray | memoryview
TpdoDecoder = Callable[[Buffer], tuple[int, int, int]]
RpdoEncoder = Callable[[int, float], bytes]


def is_bridge_tpdo(layout: TpdoLayout) -> bool:
    """docs/protocol.md's TPDO1: position, statusword, 16-bit sample time, in that order."""
    return layout.struct_format == "<iHH" and [layout.slot(r) for r in
                                               ("position", "statusword", "sample_time")] == [0, 1, 2]


def is_bridge_rpdo(layout: RpdoLayout) -> bool:
    """docs/protocol.md's RPDO1: controlword, then the command in mV (1000 per volt)."""
    return (layout.struct_format == "<Hh" and layout.slot("controlword") == 0
            and layout.command_per_v == 1000.0 and layout.command_limit == 10000)


def tpdo_decoder(layout: TpdoLayout) -> TpdoDecoder:
    """data -> ``(position_counts, statusword, sample_time_us mod 65536)``; :data:`ABSENT` for
    what the mapping does not carry. Raises :class:`FrameError` for a wrong length."""
    if is_bridge_tpdo(layout):
        return decode_tpdo
    s = struct.Struct(layout.struct_format)
    size, unpack = s.size, s.unpack
    ip, isw, ist = (layout.slot(r) for r in ("position", "statusword", "sample_time"))
    what = f"TPDO 0x{layout.cob_id:03X}"

    def decode(data: Buffer) -> tuple[int, int, int]:
        if len(data) != size:
            raise FrameError(f"{what}: expected {size} data bytes, got {len(data)}")
        v = unpack(data)
        return (v[ip], v[isw] if isw >= 0 else ABSENT,
                v[ist] & 0xFFFF if ist >= 0 else ABSENT)

    return decode


def command_units(command_per_v: float, command_limit: int) -> Callable[[float], int]:
    """``command_v -> set-point units``: scaled, clamped to ``command_limit`` (in volts first,
    so an infinite command is the limit, as in :func:`~pumhil.protocol.codec.encode_rpdo`),
    rounded to the nearest unit (ties to even). The RPDO's value exactly, also for the offline
    model of a lockstep run (pumhil.offline.compare.BusLockstep)."""
    k, lim = command_per_v, command_limit
    lim_v = lim / abs(k)
    top, bottom = (lim, -lim) if k > 0 else (-lim, lim)

    def units(u: float) -> int:
        if u >= lim_v:
            return top
        if u <= -lim_v:
            return bottom
        return round(u * k)  # round(nan) raises ValueError, as encode_rpdo

    return units


def rpdo_encoder(layout: RpdoLayout) -> RpdoEncoder:
    """``(controlword, command_v) -> data``: the command in set-point units
    (:func:`command_units`). A layout without a controlword ignores it (the host keeps the
    state machine)."""
    if is_bridge_rpdo(layout):
        return encode_rpdo
    pack = struct.Struct(layout.struct_format).pack
    units = command_units(layout.command_per_v, layout.command_limit)
    cw_first = layout.slot("controlword") == 0
    has_cw = layout.slot("controlword") >= 0

    if not has_cw:
        return lambda cw, u: pack(units(u))
    if cw_first:
        return lambda cw, u: pack(cw, units(u))
    return lambda cw, u: pack(units(u), cw)
