"""Generate ``configs/pumhil.dbc`` from the definitions with cantools' database API.

    python -m pumhil.protocol.dbc > configs/pumhil.dbc

The DBC is for standard CAN tools (bus monitors, loggers) and for the tests that check the host
codecs against an independent decoder. The host's real-time path never uses it.
"""

from __future__ import annotations

import argparse
import sys
from collections import OrderedDict
from collections.abc import Mapping

from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion
from cantools.database.namedsignalvalue import NamedSignalValue

from . import definitions as d
from .cobid import cob_id, validate_node_id

__all__ = ["HOST", "drive_node_name", "message_name", "build_database", "dbc_string", "main"]

HOST = "HOST"


def drive_node_name(axis: str) -> str:
    return f"DRIVE_{axis.upper()}"


def message_name(frame: d.FrameDef, axis: str | None = None) -> str:
    return frame.name if axis is None else f"{frame.name}_{axis.upper()}"


def _choices(choices: Mapping[int, str] | None) -> OrderedDict[int, str | NamedSignalValue] | None:
    return None if choices is None else OrderedDict(sorted(choices.items()))


def _signals(frame: d.FrameDef, receivers: list[str]) -> list[Signal]:
    out: list[Signal] = []
    for offset, f in frame.layout:
        start = 8 * offset
        type_lo = -(1 << (f.size_bits - 1)) if f.signed else 0
        type_hi = (1 << (f.size_bits - 1)) - 1 if f.signed else (1 << f.size_bits) - 1
        if f.bits:
            prefix = {"statusword": "sw_"}.get(f.name, f"{f.name}_")
            for b in f.bits:
                out.append(Signal(
                    name=prefix + b.name, start=start + b.bit, length=1,
                    conversion=BaseConversion.factory(), minimum=0, maximum=1,
                    comment=f"{f.name} bit {b.bit}: {b.meaning}", receivers=list(receivers)))
            continue
        if f.dbc_name is not None:
            # the wire carries integer f.unit; the DBC shows the physical value in dbc_unit
            scale = d.COMMAND_V_PER_LSB
            name, unit = f.dbc_name, f.dbc_unit
            lo = None if f.minimum is None else f.minimum * scale
            hi = None if f.maximum is None else f.maximum * scale
            comment = f"{f.meaning}; raw {f.name} in {f.unit}, factor {scale:g} to {unit}"
        else:
            scale, name, unit = f.scale, f.name, f.unit or None
            lo = type_lo if f.minimum is None else f.minimum
            hi = type_hi if f.maximum is None else f.maximum
            if scale == int(scale):
                scale = int(scale)
            comment = f.meaning
            if f.name == "position_counts":
                comment += f"; {d.POSITION_UM_PER_COUNT:g} um per count"
        out.append(Signal(
            name=name, start=start, length=f.size_bits, byte_order="little_endian",
            is_signed=f.signed,
            conversion=BaseConversion.factory(scale=scale, offset=0,
                                              choices=_choices(f.choices)),
            minimum=lo, maximum=hi, unit=unit, comment=comment, receivers=list(receivers)))
    return out


def build_database(node_ids: Mapping[str, int] = d.DEFAULT_NODE_IDS) -> Database:
    """The cantools database of the stage: one drive node per axis with the given node ids."""
    for n in node_ids.values():
        validate_node_id(n)
    if len(set(node_ids.values())) != len(node_ids):
        raise ValueError(f"node ids must be distinct, got {dict(node_ids)}")
    drives = [drive_node_name(a) for a in node_ids]
    nodes = [Node(HOST, comment="pumhil host: NMT master, SYNC producer, runs the controllers")]
    nodes += [Node(drive_node_name(a), comment=f"C-185 drive of axis {a.upper()}, node id {n}")
              for a, n in node_ids.items()]
    messages: list[Message] = []
    for frame in d.FRAMES:
        if frame.function.per_node:
            for axis, node in node_ids.items():
                drive = drive_node_name(axis)
                host_side = frame.producer == "host"
                senders = [HOST] if host_side else [drive]
                receivers = [drive] if host_side else [HOST]
                messages.append(Message(
                    frame_id=cob_id(frame.function, node), name=message_name(frame, axis),
                    length=frame.dlc, signals=_signals(frame, receivers),
                    comment=f"{frame.name} of axis {axis.upper()} (node {node}); "
                            f"{frame.trigger}",
                    senders=senders, cycle_time=frame.cycle_time_ms))
        else:
            messages.append(Message(
                frame_id=cob_id(frame.function), name=message_name(frame), length=frame.dlc,
                signals=_signals(frame, drives), comment=f"{frame.name}; {frame.trigger}",
                senders=[HOST], cycle_time=frame.cycle_time_ms))
    messages.sort(key=lambda m: m.frame_id)
    return Database(messages=messages, nodes=nodes, version="pumhil protocol 1")


def dbc_string(node_ids: Mapping[str, int] = d.DEFAULT_NODE_IDS) -> str:
    """The DBC text, with LF line ends (cantools writes CRLF; git and diffs prefer LF)."""
    return build_database(node_ids).as_dbc_string().replace("\r\n", "\n")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m pumhil.protocol.dbc",
                                description="print the stage's DBC")
    p.add_argument("--node-x", type=int, default=d.DEFAULT_NODE_IDS["x"])
    p.add_argument("--node-y", type=int, default=d.DEFAULT_NODE_IDS["y"])
    a = p.parse_args(argv)
    sys.stdout.write(dbc_string({"x": a.node_x, "y": a.node_y}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
