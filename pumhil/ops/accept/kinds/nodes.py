"""``nodes``: every configured drive answers, without enabling one.

Heartbeats (NMT state, period), then the encoders over ``samples`` SYNCs: the CiA 402 state,
the position and its noise at standstill (pumhil/ops/probe.py, as ``pumhil check``). No RPDO is
ever sent.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from pumhil.config import StageConfig
from pumhil.ops.accept.checks import threshold_check
from pumhil.ops.accept.kinds import base
from pumhil.ops.accept.model import Check, Step, hint
from pumhil.ops.accept.runner import BusFailure

if TYPE_CHECKING:
    from pumhil.ops.accept.runner import Runner

NODES_METRICS = {"noise_um": ("µm", "encoder noise at standstill (RMS about the mean), larger axis"),
                 "heartbeat_period_ms": ("ms", "heartbeat period, the two nodes' extremes")}
NMT_NAMES = ("pre_operational", "operational", "stopped")
STATE_NAMES = ("switch_on_disabled", "ready_to_switch_on", "switched_on", "operation_enabled",
               "fault", "not_ready_to_switch_on", "quick_stop_active", "fault_reaction_active")
#: the states a drive may be in before a run (fault only if the run resets it)
DEFAULT_STATES = ("switch_on_disabled", "ready_to_switch_on", "switched_on", "fault")
#: how long one SYNC's TPDOs may take
SYNC_WINDOW_S = 0.05


@dataclass
class Nodes(base.StepKind):
    """Listen ``listen_s`` for heartbeats, then read the encoders over ``samples`` SYNCs."""

    kind = "nodes"
    keys = ("listen_s", "samples", "nmt", "state", "thresholds")
    metrics = NODES_METRICS

    stage: StageConfig
    listen: float
    samples: int
    nmt: list[str]
    state: list[str] | None      # None: DEFAULT_STATES, fault only if the run resets it

    @classmethod
    def prepare(cls, step: Step, ctx: base.Context, where: str) -> Nodes | None:
        n0 = len(ctx.v.problems)
        c = step.cfg
        stage = base.step_stage(ctx, step)
        listen = ctx.v.optional(c, "listen_s", where, 0.5, lo=0.1, hi=60.0)
        samples = c.get("samples", 100)
        if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= 10000:
            ctx.v.err(c.line_of("samples"), f"{where}.samples: expected an integer 1..10000 (SYNCs "
                                            f"for the encoder reading), got {samples!r}")
            samples = 100
        nmt = c.get("nmt", list(NMT_NAMES))
        state = c.get("state", None)
        for key, val, names in (("nmt", nmt, NMT_NAMES), ("state", state, STATE_NAMES)):
            _names(ctx, step, where, key, val, names)
        if len(ctx.v.problems) > n0 or stage is None or listen is None:
            return None
        return cls(stage, listen, samples, _as_list(nmt),
                   None if state is None else _as_list(state))

    def default_name(self, step: Step) -> str:
        return "both drives answer"

    def run(self, runner: Runner, step: Step) -> None:
        out = runner.out / f"{step.index:02d}-nodes"
        out.mkdir(parents=True, exist_ok=True)
        step.run_dirs.append(str(out))
        found = self._read(runner, out)
        (out / "nodes.json").write_text(json.dumps(found, indent=2) + "\n")
        if found.get("error"):
            step.status, step.reason = "error", f"bus failure: {found['error']}"
            raise BusFailure(step.reason)
        self._check(step, found)

    def _read(self, runner: Runner, out: Any) -> dict[str, Any]:
        """:func:`read_nodes` on the bus, or on a simulator started for the step."""
        stage = self.stage
        if not runner.sim:
            from pumhil.ops.run import resolve_bus_kwargs  # heavy: see runner._plan

            return read_nodes(stage, resolve_bus_kwargs(stage, runner.bus_args), self.listen,
                              self.samples)
        from pumhil.ops.simproc import Simulator, SimulatorError, sim_socketcan_channel

        channel = sim_socketcan_channel(argparse.Namespace(**vars(runner.bus_args), sim=True))
        sim = Simulator(lockstep=False, node_ids=(stage.axes.x.node_id, stage.axes.y.node_id),
                        host_time_s=stage.loop.host_time_s, log_path=out / "sim.log",
                        config_dir=out, seed=stage.simulation.seed, socketcan_channel=channel)
        try:
            try:
                bus_kwargs = sim.start()
            except SimulatorError as exc:
                raise BusFailure(str(exc)) from None
            return read_nodes(stage, bus_kwargs, self.listen, self.samples)
        finally:
            sim.stop()

    def _check(self, step: Step, found: dict[str, Any]) -> None:
        """Per axis: heartbeat, NMT, CiA 402 state, position, limit switch; then thresholds."""
        soft = self.stage.limits.soft_stroke_mm
        states = self.state or [s for s in DEFAULT_STATES
                                if s != "fault" or self.stage.safety.reset_faults_on_start]
        noise: list[float] = []
        periods: list[float | None] = []
        for axis in ("x", "y"):
            n = found["nodes"][axis]
            who = f"{axis}: node {n['node_id']}"
            step.checks.append(Check(f"{who} heartbeat", n["heartbeats"], ">= 1",
                                     n["heartbeats"] >= 1))
            step.checks.append(Check(f"{who} NMT", n["nmt"] or "silent", " or ".join(self.nmt),
                                     n["nmt"] in self.nmt))
            step.checks.append(Check(f"{who} CiA 402 state", n["state"] or "no TPDO",
                                     " or ".join(states), n["state"] in states))
            pos = n.get("position_mm")
            step.checks.append(Check(f"{who} position", pos, f"inside ±{soft:g} mm",
                                     pos is not None and abs(pos) < soft, "mm"))
            if n.get("limit_switch"):
                step.checks.append(Check(f"{who} limit switch", "active", "inactive", False))
            if n.get("noise_um") is not None:
                noise.append(n["noise_um"])
            if n.get("heartbeat_period_ms") is not None:
                periods.append(n["heartbeat_period_ms"])
        self._thresholds(step, max(noise) if len(noise) == 2 else None, periods)

    def _thresholds(self, step: Step, noise: float | None, periods: list[float | None]) -> None:
        for metric, th in step.thresholds.items():
            unit = NODES_METRICS[metric][0]
            if metric == "heartbeat_period_ms":  # each node's period (none heard: n/a, failed)
                for pv in periods or [None]:
                    step.checks.append(threshold_check(metric, th, pv, unit))
            else:
                step.checks.append(threshold_check(metric, th, noise, unit))


def _names(ctx: base.Context, step: Step, where: str, key: str, val: Any,
           names: tuple[str, ...]) -> None:
    """``key:`` one of ``names`` or a list of them (None: not given)."""
    if val is None:
        return
    vals = [val] if isinstance(val, str) else val
    if not isinstance(vals, list):
        ctx.v.err(step.cfg.line_of(key), f"{where}.{key}: expected a name or a list of names")
        return
    for x in vals:
        if x not in names:
            ctx.v.err(step.cfg.line_of(key), f"{where}.{key}: unknown {key} {x!r}{hint(x, names)}; "
                                             f"known: {', '.join(names)}")


def _as_list(v: Any) -> list[str]:
    return [v] if isinstance(v, str) else list(v)


def _empty_node(node_id: int) -> dict[str, Any]:
    return {"node_id": node_id, "heartbeats": 0, "nmt": None, "state": None, "position_mm": None,
            "noise_um": None, "heartbeat_period_ms": None, "limit_switch": False}


def read_nodes(stage: StageConfig, bus_kwargs: dict[str, Any], listen_s: float,
               samples: int) -> dict[str, Any]:
    """Listen to the heartbeats, then read the encoders over ``samples`` SYNCs (a node not
    operational is started for it and put back). No RPDO is sent: no drive is enabled. A bus
    that fails is ``error`` in the result, not an exception."""
    import can

    from pumhil.rt.drives import open_bus

    axes = {"x": stage.axes.x, "y": stage.axes.y}
    out: dict[str, Any] = {"nodes": {a: _empty_node(cfg.node_id) for a, cfg in axes.items()}}
    try:
        bus = open_bus(bus_kwargs)
    except Exception as exc:  # noqa: BLE001 - every backend fails its own way
        out["error"] = f"cannot open the bus: {exc}"
        return out
    try:
        _probe(bus, bus_kwargs, axes, listen_s, samples, out)
    except (can.CanError, OSError) as exc:
        out["error"] = f"bus failure: {exc}"
    finally:
        try:
            bus.shutdown()
        except Exception:  # noqa: BLE001
            pass
    return out


def _probe(bus: Any, bus_kwargs: dict[str, Any], axes: dict[str, Any], listen_s: float,
           samples: int, out: dict[str, Any]) -> None:
    """The reading itself, into ``out``."""
    from pumhil.ops import probe

    if bus_kwargs.get("interface") == "socketcand":
        time.sleep(probe.SOCKETCAND_GRACE_S)
    hb = probe.listen(bus, listen_s).heartbeats
    present = [cfg.node_id for cfg in axes.values() if hb.get(cfg.node_id)]
    got: dict[int, list[tuple[int, int]]] = {}
    failed: list[Any] = []
    try:
        with probe.operational(bus, {n: hb[n][-1][1] for n in present}, failed):
            counter = 1
            for _ in range(samples if present else 0):
                for node, (counts, sw, _) in probe.sync_round(bus, present, counter,
                                                              SYNC_WINDOW_S).items():
                    got.setdefault(node, []).append((counts, sw))
                counter = counter % 240 + 1
                time.sleep(0.001)
    finally:  # in nodes.json even when the bus failed
        for n, cmd in failed:
            out.setdefault("warnings", []).append(f"could not put node {n} back ({cmd.name})")
    for a, cfg in axes.items():
        _summary(out["nodes"][a], cfg, hb.get(cfg.node_id, []), got.get(cfg.node_id))
    configured = {cfg.node_id for cfg in axes.values()}
    out["other_nodes"] = sorted(n for n in hb if n not in configured)


def _summary(rec: dict[str, Any], cfg: Any, beats: list[tuple[float, int]],
             samples: list[tuple[int, int]] | None) -> None:
    """One node's heartbeats and encoder samples, as nodes.json has them."""
    from pumhil.ops import probe
    from pumhil.protocol.cia402 import decode_statusword

    rec["heartbeats"] = len(beats)
    if beats:
        rec["nmt"] = probe.nmt_name(beats[-1][1])
        period = probe.heartbeat_period_s(beats)
        if period is not None:
            rec["heartbeat_period_ms"] = round(period * 1000, 1)
    if samples:
        mm = cfg.position_mm(np.array([c for c, _ in samples], dtype=float))
        rec["position_mm"] = float(np.mean(mm))
        rec["noise_um"] = float(np.std(mm) * 1000.0)
        rec["samples"] = len(samples)
        dec = decode_statusword(samples[-1][1])
        rec["state"] = dec.state.name.lower()
        rec["statusword"] = f"0x{samples[-1][1]:04X}"
        rec["limit_switch"] = bool(dec.pos_limit_switch or dec.neg_limit_switch)
