"""What commissioning writes to each node, from the stage config and the nodes' EDS files.

:func:`build_plan` reads each node's EDS (pumhil.protocol.eds), checks that the mappings the
profile needs (pumhil.protocol.profiles) exist in it, can be mapped and fit a PDO, and lists the
SDO writes in CiA 301's order (a PDO disabled, its mapping cleared, written, counted, its
transmission type set, enabled again). Every problem is a :class:`CommissionError` naming the
node and the object, before a frame is sent (exit 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pumhil.config import StageConfig
from pumhil.config.stage import REPO_CONFIGS, DriveAxisConfig
from pumhil.exitcodes import EXIT_BAD_INPUT
from pumhil.protocol.eds import EdsError, Identity, check_mapping, eds_identity, load_eds
from pumhil.protocol.pdo_layout import MappingError, rpdo_layout, tpdo_layout
from pumhil.protocol.profiles import (
    CIA402_MODES,
    default_command_per_v,
    rpdo_entries,
    tpdo_entries,
)

__all__ = ["CommissionError", "Write", "NodePlan", "CommissionPlan", "build_plan", "resolve_eds",
           "DEVICES_DIR", "sim_args"]

DEVICES_DIR = REPO_CONFIGS / "devices"
_DEFAULT_EDS = {"pumhil-bridge": "pumhil-bridge.eds", "cia402": "cia402-drive.eds",
                "cia401+cia406": "cia401-406-io.eds", "output": "cia401-analog-output.eds",
                "encoder": "cia406-encoder.eds"}
#: TPDO transmission type 1: on every SYNC; RPDO 0xFF: event-driven, acts on receipt
TPDO_ON_SYNC, RPDO_ON_RECEIPT = 0x01, 0xFF
PDO_DISABLED = 0x8000_0000


class CommissionError(Exception):
    """A node or its EDS cannot be used; ``exit_code`` 2 (configuration) or 4 (the device)."""

    def __init__(self, text: str, exit_code: int = EXIT_BAD_INPUT):
        super().__init__(text)
        self.exit_code = exit_code


@dataclass(frozen=True)
class Write:
    index: int
    sub: int
    value: int


@dataclass
class NodePlan:
    node_id: int
    axis: str
    role: str                       # drive | output | encoder | output+encoder
    eds: Path
    od: Any                         # canopen ObjectDictionary
    identity: Identity
    writes: list[Write] = field(default_factory=list)
    tpdo: tuple[int, ...] = ()      # the mapping entries it must end with
    rpdo: tuple[int, ...] = ()

    @property
    def who(self) -> str:
        return f"node {self.node_id} (axis {self.axis}, {self.role})"


@dataclass
class CommissionPlan:
    profile: str
    nodes: list[NodePlan]
    command_per_v: tuple[float, float]
    restore: bool
    sync_period_us: int = 1000

    def axis_nodes(self, axis: str) -> list[NodePlan]:
        return [n for n in self.nodes if n.axis == axis]


def sim_args(plan: CommissionPlan | None) -> list[str]:
    """``python -m firmware_sim`` flags for nodes of ``plan``'s profile built from the same EDS
    files (none for the bridge), an axis's encoder module on a node of its own where it has one."""
    if plan is None:
        return []
    out = ["--profile", plan.profile]
    for axis in ("x", "y"):
        first, *more = plan.axis_nodes(axis)
        out += [f"--eds-{axis}", str(first.eds.resolve())]
        for enc in more:  # two nodes per axis: the encoder module
            out += [f"--encoder-node-{axis}", str(enc.node_id), f"--eds-encoder-{axis}", str(enc.eds.resolve())]
    return out


def resolve_eds(given: str | None, default: str) -> Path:
    """A path as given, else a bare name in configs/devices."""
    if given is None:
        return DEVICES_DIR / default
    p = Path(given)
    if p.exists() or p.is_absolute() or len(p.parts) > 1:
        return p
    return DEVICES_DIR / given


def _identity(od: Any, cfg: DriveAxisConfig) -> Identity:
    e = eds_identity(od)
    return Identity(cfg.vendor_id if cfg.vendor_id is not None else e.vendor_id,
                    cfg.product_code if cfg.product_code is not None else e.product_code,
                    cfg.revision)


def _pdo_writes(comm: int, mapping: int, cob: int, entries: tuple[int, ...], ttype: int) -> list[Write]:
    w = [Write(comm, 1, cob | PDO_DISABLED), Write(mapping, 0, 0)]
    w += [Write(mapping, i + 1, e) for i, e in enumerate(entries)]
    w += [Write(mapping, 0, len(entries)), Write(comm, 2, ttype), Write(comm, 1, cob)]
    return w


def _node(stage: StageConfig, axis: str, node_id: int, role: str, eds: Path, cfg: DriveAxisConfig,
          tpdo: tuple[int, ...], rpdo: tuple[int, ...], extra: list[Write]) -> NodePlan:
    who = f"node {node_id} (axis {axis}, {role})"
    try:
        od = load_eds(eds, node_id)
    except EdsError as exc:
        raise CommissionError(f"{who}: {exc}") from None
    try:
        if tpdo:
            check_mapping(od, tpdo, "TPDO1 0x1A00")
        if rpdo:
            check_mapping(od, rpdo, "RPDO1 0x1600")
    except EdsError as exc:
        raise CommissionError(f"{who}: {eds}: {exc}") from None
    lc, d = stage.loop, stage.drives
    writes = [Write(0x1017, 0, int(round(stage.safety.heartbeat_period_s * 1000))),
              Write(0x1006, 0, int(round(lc.period_s * 1e6))),
              Write(0x1007, 0, int(round(lc.sample_timeout_s * 1e6)))]
    # A node of two per axis has one PDO of its own; the other is switched off, whatever its
    # EDS enables: an output module's TPDO on every SYNC would delay the RPDOs past the bus
    # model, an encoder module's RPDO would take the output module's commands.
    if tpdo:
        writes += _pdo_writes(0x1800, 0x1A00, 0x180 + node_id, tpdo, TPDO_ON_SYNC)
    elif 0x1800 in od:
        writes.append(Write(0x1800, 1, (0x180 + node_id) | PDO_DISABLED))
    if rpdo:
        writes += _pdo_writes(0x1400, 0x1600, 0x200 + node_id, rpdo, RPDO_ON_RECEIPT)
        writes.append(Write(0x1400, 5, d.rpdo_timeout_ms))
    elif 0x1400 in od:
        writes.append(Write(0x1400, 1, (0x200 + node_id) | PDO_DISABLED))
    writes += extra
    for w in writes:
        if w.index not in od:
            raise CommissionError(f"{who}: {eds}: object 0x{w.index:04X} is not in the EDS "
                                  "(commissioning writes it)")
    return NodePlan(node_id, axis, role, eds, od, _identity(od, cfg), writes, tpdo, rpdo)


def _fits(stage: StageConfig, axis: str, tpdo_node: int, rpdo_node: int, tpdo: tuple[int, ...],
          rpdo: tuple[int, ...], k: float) -> None:
    try:
        tpdo_layout(0x180 + tpdo_node, tpdo, f"node {tpdo_node} (axis {axis}) TPDO1")
        rpdo_layout(0x200 + rpdo_node, rpdo, k, f"node {rpdo_node} (axis {axis}) RPDO1")
    except MappingError as exc:
        raise CommissionError(str(exc)) from None


def build_plan(stage: StageConfig) -> CommissionPlan | None:
    """The writes for every node of a standard profile; None for the bridge (no SDO)."""
    d = stage.drives
    if d.profile == "pumhil-bridge":
        return None
    nodes: list[NodePlan] = []
    ks = []
    for axis in ("x", "y"):
        cfg: DriveAxisConfig = getattr(d, axis)
        node_id = getattr(stage.axes, axis).node_id
        k = cfg.command_per_v if cfg.command_per_v is not None else default_command_per_v(d.profile, d.setpoint)
        ks.append(k)
        tpdo, rpdo = tpdo_entries(d.profile), rpdo_entries(d.profile, d.setpoint)
        eds = resolve_eds(cfg.eds, _DEFAULT_EDS[d.profile])
        if d.profile == "cia402":
            extra = [Write(0x6060, 0, CIA402_MODES[d.setpoint]), Write(0x6007, 0, 1)]
            if d.setpoint == "torque":  # +-10 V reachable: the command limit in per mille
                extra.append(Write(0x6072, 0, int(round(10.0 * abs(k)))))
            _fits(stage, axis, node_id, node_id, tpdo, rpdo, k)
            nodes.append(_node(stage, axis, node_id, "drive", eds, cfg, tpdo, rpdo, extra))
            continue
        lost_master_0v = [Write(0x6443, 1, 1), Write(0x6444, 1, 0)]
        enc_id = cfg.encoder_node_id
        _fits(stage, axis, enc_id or node_id, node_id, tpdo, rpdo, k)
        if enc_id is None:
            nodes.append(_node(stage, axis, node_id, "output+encoder", eds, cfg, tpdo, rpdo, lost_master_0v))
            continue
        out_eds = resolve_eds(cfg.eds, _DEFAULT_EDS["output"])
        nodes.append(_node(stage, axis, node_id, "output", out_eds, cfg, (), rpdo, lost_master_0v))
        enc_eds = resolve_eds(cfg.encoder_eds, _DEFAULT_EDS["encoder"])
        enc_cfg = DriveAxisConfig()  # the identity overrides are the output module's
        nodes.append(_node(stage, axis, enc_id, "encoder", enc_eds, enc_cfg, tpdo, (), []))
    return CommissionPlan(d.profile, nodes, (ks[0], ks[1]), d.restore_on_exit,
                          int(round(stage.loop.period_s * 1e6)))
