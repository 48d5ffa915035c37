"""``drive_fault``: a drive fault must be reported and stop the run.

With ``--sim`` the simulator injects it (an EMCY with the fault code, the drive in FAULT); on a
real stage the step is skipped, with its reason, unless the script says how the operator
causes one (``real_stage:``).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pumhil.config import Experiment, StageConfig
from pumhil.config.schema import ConfigError
from pumhil.exitcodes import EXIT_SAFETY_STOP
from pumhil.ops.accept.checks import exit_check, read_records, stopped_safely, threshold_check
from pumhil.ops.accept.kinds import base
from pumhil.ops.accept.lines import LDict
from pumhil.ops.accept.model import Check, Step, hint

if TYPE_CHECKING:
    from pumhil.ops.accept.runner import Runner, RunResult

FAULT_METRICS = {"detection_ms": ("ms", "from the injected fault to the host's stop"),
                 "detection_cycles": ("", "cycles from the fault to the stop")}
FAULT_REASONS = ("emcy", "drive_fault")
REAL_STAGE_KEYS = ("operator_action", "within_s")
DEFAULT_CODE = 0x5000  # CiA 301: device hardware


@dataclass
class DriveFault(base.StepKind):
    """A fault on ``axis`` at ``at_s`` into the experiment (``code``: its EMCY code)."""

    kind = "drive_fault"
    keys = ("axis", "at_s", "code", "controller", "expect_reason", "real_stage", "thresholds")
    metrics = FAULT_METRICS

    stage: StageConfig
    controller: str
    experiment: Experiment
    axis: str
    at: float
    code: int
    reasons: list[str]
    real: dict[str, Any] | None  # how the operator causes one on a real stage
    fault: str                   # the simulator's --sim-fault

    @classmethod
    def prepare(cls, step: Step, ctx: base.Context, where: str) -> DriveFault | None:
        n0 = len(ctx.v.problems)
        axis = base.axis(ctx, step, where)
        at = ctx.v.optional(step.cfg, "at_s", where, 0.5, lo=0.0, hi=60.0)
        code = _code(ctx, step, where)
        ctrl = base.controller(ctx, step, where)
        reasons = base.reasons(step, FAULT_REASONS, ctx, where)
        real = _real_stage(ctx, step, where)
        stage = base.step_stage(ctx, step)
        exp = None
        if stage is not None and at is not None:
            exp = base.generated(ctx, step, where, "drive-fault",
                                 _experiment(axis, at, real, ctx.sim), stage)
        fault = f"drive_fault:axis={axis},at={at},code=0x{code:04X}"
        if ctx.sim:
            _check_fault(ctx, step, where, fault)
        if len(ctx.v.problems) > n0 or stage is None or ctrl is None or exp is None or at is None:
            return None
        return cls(stage, ctrl, exp, axis, at, code, [str(r) for r in reasons], real, fault)

    def default_name(self, step: Step) -> str:
        return f"drive fault on {step.cfg.get('axis', 'x')}"

    def run(self, runner: Runner, step: Step) -> None:
        if not runner.sim:
            if self.real is None:
                step.status = "skipped"
                step.reason = ("a drive fault needs the simulator's fault injection (--sim); on a "
                               "real stage add real_stage: {operator_action: ..., within_s: ...}")
                return
            runner.say(f"  operator: {self.real['operator_action']} (within "
                       f"{self.real.get('within_s', 30)} s)")
        res = runner.run(step, self.stage, self.experiment, self.controller,
                         sim_faults=(self.fault,), tag="drive-fault",
                         expect_stop=tuple(self.reasons))
        m = res.metrics
        stop = m.get("stop") or {}
        reason = stop.get("reason")
        exit_check(step, res, EXIT_SAFETY_STOP)
        step.checks.append(Check("stop reason", reason or "none", " or ".join(self.reasons),
                                 reason in self.reasons, note=m.get("stop_reason") or ""))
        step.checks.append(Check("axis named", stop.get("axis") or "none", self.axis,
                                 stop.get("axis") == self.axis))
        vals = _detection(res, stop) if runner.sim else {}
        for metric, th in step.thresholds.items():
            if not runner.sim:  # the operator's fault has no injection time to measure from
                step.reason = "detection time not measured on a real stage"
                continue
            step.checks.append(threshold_check(metric, th, vals[metric], FAULT_METRICS[metric][0]))
        stopped_safely(step, res)


def _code(ctx: base.Context, step: Step, where: str) -> int:
    """``code:`` an EMCY code (a number, or a string such as "0x5000")."""
    raw = step.cfg.get("code", DEFAULT_CODE)
    code: Any = raw
    if isinstance(raw, str):
        try:
            code = int(raw, 0)
        except ValueError:
            code = None
    if not isinstance(code, int) or isinstance(code, bool) or not 0 < code <= 0xFFFF:
        ctx.v.err(step.cfg.line_of("code"), f"{where}.code: expected an EMCY code 0x0001..0xFFFF, "
                                            f"got {step.cfg.get('code')!r}")
        return DEFAULT_CODE
    return code


def _real_stage(ctx: base.Context, step: Step, where: str) -> dict[str, Any] | None:
    """``real_stage: {operator_action: ..., within_s: S}``: how the operator causes a fault."""
    real = step.cfg.get("real_stage")
    if real is None:
        return None
    if not isinstance(real, dict) or "operator_action" not in real:
        ctx.v.err(step.cfg.line_of("real_stage"), f"{where}.real_stage: expected {{operator_action: "
                                                  f"'what the operator does', within_s: S}}")
        return None
    for k in real:
        if k not in REAL_STAGE_KEYS:
            ctx.v.err(real.line_of(k) if isinstance(real, LDict) else step.line,
                      f"{where}.real_stage: unknown key {k!r}{hint(k, REAL_STAGE_KEYS)}")
    w = real.get("within_s", 30.0)
    if isinstance(w, bool) or not isinstance(w, (int, float)) or not 0 < w <= 3600:
        ctx.v.err(real.line_of("within_s") if isinstance(real, LDict) else step.line,
                  f"{where}.real_stage.within_s: expected seconds in (0, 3600], got {w!r}")
        return None
    return real


def _experiment(axis: str, at: float, real: dict[str, Any] | None, sim: bool) -> dict[str, Any]:
    """A gentle sine on the axis: a second past the injection, or the operator's time."""
    within = float(real.get("within_s", 30.0)) if (real and not sim) else 0.0
    dur = (at + 1.0) if sim or real is None else within
    return {"description": f"acceptance: a drive fault on {axis} must be reported",
            "duration_s": round(dur, 6),
            "trajectory": {"kind": "sine", "axis": axis, "amplitude_mm": 0.05,
                           "frequency_hz": 0.5, "fade_in_s": 0.5},
            "evaluation": {"start_s": 0.0}}


def _check_fault(ctx: base.Context, step: Step, where: str, fault: str) -> None:
    """The simulator's own check of the fault it will inject."""
    from pumhil.ops.run import sim_fault_args  # heavy, and `pumhil accept` is in every parser

    try:
        sim_fault_args(argparse.Namespace(sim=True, sim_fault=[fault], sim_faults=None))
    except ConfigError as exc:
        ctx.v.err(step.line, f"{where}: {exc}")


def _detection(res: RunResult, stop: dict[str, Any]) -> dict[str, float | None]:
    """From the injection (the simulator's log) to the host's stop: ms and cycles. In
    lockstep the host's stop is stamped on the simulated clock, so the time is the cycles
    times the period there; in real time both are the machine's monotonic clock."""
    det: float | None = None
    cycles = None
    inj = sim_fault_events(res.out, "drive_fault")
    if inj and stop.get("t_ns"):
        c, d = read_records(res.out)
        # the fault is injected while its cycle's SYNC is delivered: that cycle is the last
        # one whose SYNC went out before the injection
        at = np.nonzero(d[:, c["t_sync_ns"]] <= inj[0]["mono_ns"])[0]
        tr = np.nonzero(d[:, c["safety"]] != 0)[0]
        if len(at) and len(tr):
            cycles = int(d[tr[0], c["cycle"]] - d[at[-1], c["cycle"]])
        if "lockstep" in str(res.metrics.get("mode", "")):
            period_ms = float(np.median(d[:, c["dt_s"]])) * 1e3 if len(d) else 1.0
            det = None if cycles is None else cycles * period_ms
        else:
            det = (stop["t_ns"] - inj[0]["mono_ns"]) / 1e6
    return {"detection_ms": det, "detection_cycles": cycles}


def sim_fault_events(out: Path, kind: str) -> list[dict[str, Any]]:
    """The simulator's injected faults of ``kind`` (its log's ``firmware_sim fault:`` lines)."""
    evs = []
    try:
        for line in (out / "sim.log").read_text().splitlines():
            if line.startswith("firmware_sim fault: "):
                e = json.loads(line.split(": ", 1)[1])
                if e.get("kind") == kind and "mono_ns" in e:
                    evs.append(e)
    except (OSError, ValueError):
        pass
    return evs
