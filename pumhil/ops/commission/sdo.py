"""Commissioning over the bus: canopen's SDO client on a python-can bus of its own.

For each node of a :class:`~pumhil.ops.commission.plan.CommissionPlan`: 0x1018 read and checked
against the config (or the EDS), the plan's writes (the values before them kept for a restore),
everything read back; then each axis's PDO layout is built from the mappings *read back*, which
the loop decodes with. The nodes stay pre-operational (the loop starts them); nothing is enabled.
An SDO abort, a node that does not answer, a wrong identity or a read-back that differs is a
:class:`~pumhil.ops.commission.plan.CommissionError` with exit 4 naming the node and the object.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pumhil.exitcodes import EXIT_BUS_FAILURE
from pumhil.ops.commission.plan import CommissionError, CommissionPlan, NodePlan, Write
from pumhil.protocol.eds import object_name
from pumhil.protocol.pdo_layout import AxisLayout, MappingError, rpdo_layout, tpdo_layout
from pumhil.protocol.sdo_abort import abort_text

__all__ = ["Commissioned", "commission", "restore", "check_identity", "SdoAccess", "SDO_TIMEOUT_S"]

#: One SDO answer's wait: a device answers within a few ms; a simulator on a loaded machine
#: (the CI's two CPU hogs) took over 0.5 s now and then. Only a failure waits this long.
SDO_TIMEOUT_S = 2.0


@dataclass
class Commissioned:
    """What commissioning found and left: the loop's layouts, a line per node and mapping for
    ``pumhil check`` and the run's output, the values to restore."""

    layouts: tuple[AxisLayout, AxisLayout]
    lines: list[str]
    saved: list[tuple[int, Write]] = field(default_factory=list)


def _fail(node: NodePlan, index: int, sub: int, text: str) -> CommissionError:
    return CommissionError(f"{node.who}: {object_name(node.od, index, sub)}: {text}", EXIT_BUS_FAILURE)


def _sdo_var(remote: Any, node: NodePlan, index: int, sub: int) -> Any:
    obj = remote.sdo[index]
    return obj[sub] if hasattr(obj, "__getitem__") and not hasattr(obj, "raw") else obj


class SdoAccess:
    """Reads and writes of one node, every failure named."""

    def __init__(self, remote: Any, node: NodePlan):
        self.remote, self.node = remote, node

    def _call(self, index: int, sub: int, fn: Any) -> Any:
        from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

        try:
            return fn()
        except SdoAbortedError as exc:
            raise _fail(self.node, index, sub, f"SDO abort 0x{exc.code:08X} ({abort_text(exc.code)})") from None
        except SdoCommunicationError as exc:
            raise _fail(self.node, index, sub, f"no SDO answer ({exc}): is the node on the bus, "
                                               "pre-operational, with an SDO server?") from None

    def read(self, index: int, sub: int) -> int:
        return int(self._call(index, sub, lambda: _sdo_var(self.remote, self.node, index, sub).raw))

    def write(self, w: Write) -> None:
        var = _sdo_var(self.remote, self.node, w.index, w.sub)

        def do() -> None:
            var.raw = w.value

        self._call(w.index, w.sub, do)


def check_identity(sdo: SdoAccess, node: NodePlan) -> str:
    got = []
    for sub, (name, want) in enumerate((("vendor id", node.identity.vendor_id),
                                        ("product code", node.identity.product_code),
                                        ("revision", node.identity.revision)), start=1):
        if want is None:
            continue
        v = sdo.read(0x1018, sub)
        if v != want:
            raise _fail(node, 0x1018, sub, f"identity mismatch: the node reports {name} 0x{v:08X}, "
                                           f"the config/EDS ({node.eds.name}) 0x{want:08X}: another device "
                                           "than configured, or its EDS")
        got.append(f"{name} 0x{v:08X}")
    return ", ".join(got)


def _node(sdo: SdoAccess, node: NodePlan, saved: list[tuple[int, Write]], keep: bool) -> tuple[tuple[int, ...],
                                                                                          tuple[int, ...], str]:
    ident = check_identity(sdo, node)
    for w in node.writes:
        if keep:
            saved.append((node.node_id, Write(w.index, w.sub, sdo.read(w.index, w.sub))))
        sdo.write(w)
    final = {(w.index, w.sub): w.value for w in node.writes}
    for (index, sub), want in final.items():
        got = sdo.read(index, sub)
        if got != want:
            raise _fail(node, index, sub, f"read back 0x{got:X} after writing 0x{want:X}")

    def mapping(index: int) -> tuple[int, ...]:
        n = sdo.read(index, 0)
        return tuple(sdo.read(index, i) for i in range(1, n + 1))

    tpdo = mapping(0x1A00) if node.tpdo else ()
    rpdo = mapping(0x1600) if node.rpdo else ()
    return tpdo, rpdo, ident


def _describe(entries: tuple[int, ...], od: Any) -> str:
    return " + ".join(object_name(od, e >> 16, (e >> 8) & 0xFF) for e in entries)


def commission(plan: CommissionPlan, bus: Any) -> Commissioned:
    """Commission every node of ``plan`` on ``bus`` (a python-can bus, left open)."""
    import canopen

    net = canopen.Network(bus)
    net.connect()
    saved: list[tuple[int, Write]] = []
    lines: list[str] = []
    maps: dict[tuple[str, str], tuple[int, tuple[int, ...]]] = {}
    try:
        for node in plan.nodes:
            remote = canopen.RemoteNode(node.node_id, node.od)
            remote.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
            net.add_node(remote)
            tpdo, rpdo, ident = _node(SdoAccess(remote, node), node, saved, plan.restore)
            lines.append(f"{node.who}: {node.eds.name}, identity {ident or '(not checked)'}")
            if tpdo:
                maps[(node.axis, "tpdo")] = (node.node_id, tpdo)
                lines.append(f"{node.who}: TPDO1 0x{0x180 + node.node_id:03X} on SYNC: {_describe(tpdo, node.od)}")
            if rpdo:
                maps[(node.axis, "rpdo")] = (node.node_id, rpdo)
                lines.append(f"{node.who}: RPDO1 0x{0x200 + node.node_id:03X} on receipt: "
                             f"{_describe(rpdo, node.od)}")
    finally:
        net.notifier.stop() if net.notifier is not None else None
    layouts = []
    for i, axis in enumerate(("x", "y")):
        (tn, t), (rn, r) = maps[(axis, "tpdo")], maps[(axis, "rpdo")]
        try:
            lay = AxisLayout(tpdo_layout(0x180 + tn, t, f"node {tn} TPDO1 as read back"),
                             rpdo_layout(0x200 + rn, r, plan.command_per_v[i], f"node {rn} RPDO1 as read back"),
                             tuple(n.node_id for n in plan.axis_nodes(axis)), plan.sync_period_us)
        except MappingError as exc:
            raise CommissionError(str(exc), EXIT_BUS_FAILURE) from None
        layouts.append(lay)
    return Commissioned((layouts[0], layouts[1]), lines, saved)


def restore(plan: CommissionPlan, done: Commissioned, bus: Any) -> list[str]:
    """Write back what commissioning changed (last change first); the problems, as lines."""
    import canopen

    net = canopen.Network(bus)
    net.connect()
    problems = []
    by_id = {n.node_id: n for n in plan.nodes}
    try:
        remotes = {}
        for node_id, w in reversed(done.saved):
            node = by_id[node_id]
            if node_id not in remotes:
                remotes[node_id] = canopen.RemoteNode(node_id, node.od)
                remotes[node_id].sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
                net.add_node(remotes[node_id])
            try:
                SdoAccess(remotes[node_id], node).write(w)
            except CommissionError as exc:
                problems.append(str(exc))
    finally:
        net.notifier.stop() if net.notifier is not None else None
    return problems
