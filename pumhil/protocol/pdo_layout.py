"""PDO layouts: what a configured TPDO/RPDO mapping means on the wire, as one struct each.

A CiA 301 PDO mapping entry (objects 0x1600.., 0x1A00..) is ``index << 16 | sub << 8 | bits``.
:func:`tpdo_layout` and :func:`rpdo_layout` turn the entries a device reports into a
:class:`TpdoLayout` / :class:`RpdoLayout`: a ``struct`` format and the field offsets of the
values the loop uses (position, statusword, sample time; controlword, command). The bridge's
mapping (docs/protocol.md, configs/devices/pumhil-bridge.eds) gives ``<iHH`` and ``<Hh``:
today's codec exactly (tests/pumhil/protocol/test_canopen_layout.py).

Pure data and arithmetic: no bus, no EDS reading (pumhil.protocol.eds does that), so the
real-time path (pumhil.rt.drives) builds its decoders from these alone.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["ROLES", "MappingError", "PdoField", "TpdoLayout", "RpdoLayout", "AxisLayout",
           "mapping_entry", "split_entry", "tpdo_layout", "rpdo_layout", "PDO_MAX_BITS"]

#: A classic CAN PDO carries at most 8 bytes.
PDO_MAX_BITS = 64

#: The objects whose values the loop uses, by (index, sub-index): the role each plays.
#: 0x2000/0x2001 are the bridge's own (configs/devices/pumhil-bridge.eds); 0x1013 is CiA 301's
#: high-resolution time stamp (us), 0x6004 CiA 406's position value, 0x6411 CiA 401's first
#: 16-bit analog output, the rest CiA 402.
ROLES: dict[tuple[int, int], str] = {
    (0x6064, 0): "position", (0x6004, 0): "position",
    (0x6041, 0): "statusword",
    (0x2001, 0): "sample_time", (0x1013, 0): "sample_time",
    (0x6040, 0): "controlword",
    (0x2000, 0): "command", (0x6071, 0): "command", (0x60FF, 0): "command", (0x6411, 1): "command",
}

#: struct codes per (role, bits): positions are read as int32 whatever the object's sign
#: (a free-running count wraps the same either way; pumhil.protocol.codec.unwrap_counts).
_CODES: dict[tuple[str, int], str] = {
    ("position", 32): "i", ("statusword", 16): "H", ("sample_time", 16): "H",
    ("sample_time", 32): "I", ("controlword", 16): "H", ("command", 16): "h", ("command", 32): "i",
}


class MappingError(ValueError):
    """A mapping the loop cannot use: the message names the object."""


def mapping_entry(index: int, sub: int, bits: int) -> int:
    """The u32 of a mapping sub-index: ``index << 16 | sub << 8 | bits``.

    >>> hex(mapping_entry(0x6064, 0, 32))
    '0x60640020'
    """
    return (index << 16) | (sub << 8) | bits


def split_entry(entry: int) -> tuple[int, int, int]:
    """``(index, sub, bits)`` of a mapping entry."""
    return entry >> 16, (entry >> 8) & 0xFF, entry & 0xFF


@dataclass(frozen=True)
class PdoField:
    index: int
    sub: int
    bits: int
    role: str          # one of ROLES' values, or "other" (skipped as padding)

    @property
    def code(self) -> str:
        return _CODES.get((self.role, self.bits), f"{self.bits // 8}x")

    def name(self) -> str:
        return f"0x{self.index:04X}:{self.sub:02X} {self.role} ({self.bits} bit)"


def _fields(entries: tuple[int, ...], what: str) -> tuple[PdoField, ...]:
    out = []
    total = 0
    for e in entries:
        index, sub, bits = split_entry(e)
        role = ROLES.get((index, sub), "other")
        if bits == 0 or bits % 8:
            raise MappingError(f"{what}: object 0x{index:04X}:{sub:02X} mapped with {bits} bits "
                               "(whole bytes only)")
        if role != "other" and (role, bits) not in _CODES:
            raise MappingError(f"{what}: object 0x{index:04X}:{sub:02X} ({role}) mapped with "
                               f"{bits} bits, which the loop cannot read")
        total += bits
        out.append(PdoField(index, sub, bits, role))
    if total > PDO_MAX_BITS:
        raise MappingError(f"{what}: {total} bits mapped ({', '.join(f.name() for f in out)}): "
                           f"a PDO holds at most {PDO_MAX_BITS}")
    roles = [f.role for f in out if f.role != "other"]
    dup = {r for r in roles if roles.count(r) > 1}
    if dup:
        raise MappingError(f"{what}: {sorted(dup)[0]} mapped twice")
    return tuple(out)


def _format(fields: tuple[PdoField, ...]) -> str:
    return "<" + "".join(f.code for f in fields)


def _slot(fields: tuple[PdoField, ...], role: str) -> int:
    """Position of ``role`` among the unpacked values (pad bytes yield none), -1 if absent."""
    i = 0
    for f in fields:
        if f.role == role:
            return i
        if "x" not in f.code:
            i += 1
    return -1


class _Mapped:
    """What a PDO's mapped fields give: its struct format, its length and each role's slot."""

    fields: tuple[PdoField, ...]

    @property
    def struct_format(self) -> str:
        return _format(self.fields)

    @property
    def dlc(self) -> int:
        return sum(f.bits for f in self.fields) // 8

    def slot(self, role: str) -> int:
        return _slot(self.fields, role)


@dataclass(frozen=True)
class TpdoLayout(_Mapped):
    """A TPDO as the loop reads it: ``struct_format`` and where position, statusword and
    sample time are among the unpacked values (-1: not mapped)."""

    cob_id: int
    fields: tuple[PdoField, ...]


@dataclass(frozen=True)
class RpdoLayout(_Mapped):
    """An RPDO as the loop writes it. ``command_per_v``: set-point units per volt of the
    controller's command (its sign is the command's direction); ``command_limit``: the
    largest set-point sent, in those units (the +-10 V the C-185 takes)."""

    cob_id: int
    fields: tuple[PdoField, ...]
    command_per_v: float
    command_limit: int


@dataclass(frozen=True)
class AxisLayout:
    """One axis's process data: the TPDO that carries its sample (from ``sample_node``), the
    RPDO that carries its command (to ``command_node``), and every node of the axis (one, or
    an encoder and an output module)."""

    tpdo: TpdoLayout
    rpdo: RpdoLayout
    nodes: tuple[int, ...]
    #: a TPDO without a sample time: the host's SYNC clock advances this much per SYNC
    sync_period_us: int = 1000

    @property
    def host_state_machine(self) -> bool:
        """No statusword/controlword on the wire (CiA 401/406 modules): the host keeps the
        CiA 402 state itself and sends 0 unless it is operation enabled."""
        return self.tpdo.slot("statusword") < 0 or self.rpdo.slot("controlword") < 0


def tpdo_layout(cob_id: int, entries: tuple[int, ...], what: str = "TPDO") -> TpdoLayout:
    """The layout of a TPDO mapped with ``entries``; it must carry a position."""
    fields = _fields(entries, what)
    layout = TpdoLayout(cob_id, fields)
    if layout.slot("position") < 0:
        raise MappingError(f"{what}: no position object mapped (0x6064 or 0x6004)")
    for role in ("controlword", "command"):
        if layout.slot(role) >= 0:
            raise MappingError(f"{what}: {role} mapped into a TPDO")
    return layout


def rpdo_layout(cob_id: int, entries: tuple[int, ...], command_per_v: float,
                what: str = "RPDO") -> RpdoLayout:
    """The layout of an RPDO mapped with ``entries``; it must carry the command. The command
    limit is +-10 V in set-point units, within the command object's integer range."""
    fields = _fields(entries, what)
    cmd = [f for f in fields if f.role == "command"]
    if not cmd:
        raise MappingError(f"{what}: no command object mapped (0x2000, 0x6071, 0x60FF or 0x6411:01)")
    for role in ("position", "statusword", "sample_time"):
        if any(f.role == role for f in fields):
            raise MappingError(f"{what}: {role} mapped into an RPDO")
    type_max = (1 << (cmd[0].bits - 1)) - 1
    limit = min(type_max, int(round(10.0 * abs(command_per_v))))
    return RpdoLayout(cob_id, fields, command_per_v, limit)
