"""``pumhil check``'s look at standard devices: identity and PDO mappings read by SDO, never
written (the run's commissioning writes them). One line per finding: (level, what, text, fix)."""

from __future__ import annotations

from typing import Any

from pumhil.ops.commission.plan import CommissionError, CommissionPlan, NodePlan
from pumhil.ops.commission.sdo import SDO_TIMEOUT_S, SdoAccess, check_identity
from pumhil.protocol.eds import object_name

__all__ = ["inspect"]

Line = tuple[str, str, str, str]


def _mapping(sdo: SdoAccess, index: int) -> tuple[int, ...]:
    n = sdo.read(index, 0)
    return tuple(sdo.read(index, i) for i in range(1, n + 1))


def _names(node: NodePlan, entries: tuple[int, ...]) -> str:
    return " + ".join(object_name(node.od, e >> 16, (e >> 8) & 0xFF) for e in entries) or "(nothing)"


def _node(remote: Any, node: NodePlan) -> list[Line]:
    sdo = SdoAccess(remote, node)
    out: list[Line] = []
    try:
        ident = check_identity(sdo, node)
        out.append(("ok", f"identity {node.who}", f"{node.who}: {node.eds.name}, {ident or 'not checked'}", ""))
    except CommissionError as exc:
        return [("error", f"identity {node.who}", str(exc),
                 f"give the device's own EDS (drives.{node.axis}.eds) or its identity "
                 f"(drives.{node.axis}.vendor_id / product_code)")]
    for what, index, want in (("TPDO1", 0x1A00, node.tpdo), ("RPDO1", 0x1600, node.rpdo)):
        if not want:
            continue
        try:
            now = _mapping(sdo, index)
        except CommissionError as exc:
            out.append(("error", f"mapping {node.who}", str(exc), "check the EDS against the device"))
            continue
        same = "as pumhil maps it" if now == want else f"pumhil run maps it to {_names(node, want)}"
        out.append(("ok", f"mapping {node.who}", f"{node.who}: {what} now {_names(node, now)} ({same})", ""))
    return out


def inspect(plan: CommissionPlan, bus: Any) -> list[Line]:
    """Every node of ``plan`` on ``bus``: its identity and its mappings now."""
    import canopen

    net = canopen.Network(bus)
    net.connect()
    lines: list[Line] = []
    try:
        for node in plan.nodes:
            remote = canopen.RemoteNode(node.node_id, node.od)
            remote.sdo.RESPONSE_TIMEOUT = SDO_TIMEOUT_S
            net.add_node(remote)
            lines += _node(remote, node)
    finally:
        if net.notifier is not None:
            net.notifier.stop()
    return lines
