"""``soft_limit``: a deliberate, slow approach past a soft limit lowered for the step.

It must stop on the soft-stroke guard (or its look-ahead, the stopping distance), far inside
the hard stroke, with 0 V and the disable controlword from then on.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pumhil.config import Experiment, StageConfig
from pumhil.exitcodes import EXIT_SAFETY_STOP
from pumhil.ops.accept.checks import exit_check, read_records, stopped_safely, threshold_check
from pumhil.ops.accept.kinds import base
from pumhil.ops.accept.model import Check, Step

if TYPE_CHECKING:
    from pumhil.ops.accept.runner import Runner, RunResult

SOFT_LIMIT_METRICS = {"overshoot_um": ("µm", "how far past the soft limit the axis got"),
                      "max_abs_position_mm": ("mm", "largest |position| of the run")}
SOFT_REASONS = ("soft_limit", "stopping_distance")


@dataclass
class SoftLimit(base.StepKind):
    """Approach ``soft_limit_mm`` (lowered for the step) on one axis, ``beyond_mm`` past it."""

    kind = "soft_limit"
    keys = ("axis", "soft_limit_mm", "beyond_mm", "speed_mm_s", "from_mm", "controller",
            "expect_reason", "thresholds")
    metrics = SOFT_LIMIT_METRICS

    stage: StageConfig           # with the lowered soft limit
    controller: str
    experiment: Experiment
    axis: str
    soft: float                  # the lowered soft limit, mm (> 0)
    hard: float                  # the stage's hard stroke, mm
    reasons: list[str]

    @classmethod
    def prepare(cls, step: Step, ctx: base.Context, where: str) -> SoftLimit | None:
        n0 = len(ctx.v.problems)
        c, v = step.cfg, ctx.v
        axis = base.axis(ctx, step, where)
        if "soft_limit_mm" not in c:
            v.err(step.line, f"{where}: soft_limit_mm: is required (the lowered soft limit of this "
                             f"test, mm; a negative value approaches the negative limit)")
            return None
        soft = v.number(c, "soft_limit_mm", where)
        beyond = v.optional(c, "beyond_mm", where, 0.1, lo=0.0, lo_open=True, hi=5.0)
        speed = v.optional(c, "speed_mm_s", where, 0.5, lo=0.0, lo_open=True, hi=10.0)
        frm = v.point(c, "from_mm", where) if "from_mm" in c else (0.0, 0.0)
        ctrl = base.controller(ctx, step, where)
        reasons = base.reasons(step, SOFT_REASONS, ctx, where)
        stage = base.step_stage(ctx, step)
        if soft is None or beyond is None or speed is None or frm is None or stage is None:
            return None
        if soft == 0 or abs(soft) >= stage.limits.soft_stroke_mm:
            v.err(c.line_of("soft_limit_mm"), f"{where}.soft_limit_mm: must be inside the stage's "
                                              f"soft stroke ±{stage.limits.soft_stroke_mm:g} mm and "
                                              f"not 0, got {soft!r}")
            return None
        i = "xy".index(axis)
        if abs(frm[i]) >= abs(soft):
            v.err(c.line_of("from_mm") if "from_mm" in c else step.line,
                  f"{where}.from_mm: the start must be inside the lowered soft limit {soft:g} mm")
        exp = base.generated(ctx, step, where, "soft-limit", _approach(axis, soft, beyond, speed, frm),
                             stage)  # inside the stage's real limits
        lowered = base.step_stage(ctx, step, [f"limits.soft_stroke_mm={abs(soft)}"])
        if len(v.problems) > n0 or ctrl is None or exp is None or lowered is None:
            return None
        return cls(lowered, ctrl, exp, axis, abs(soft), stage.limits.hard_stroke_mm,
                   [str(r) for r in reasons])

    def default_name(self, step: Step) -> str:
        return f"soft limit {step.cfg.get('axis', 'x')} at {step.cfg.get('soft_limit_mm')} mm"

    def run(self, runner: Runner, step: Step) -> None:
        res = runner.run(step, self.stage, self.experiment, self.controller, tag="soft-limit",
                         expect_stop=tuple(self.reasons))
        m = res.metrics
        reason = (m.get("stop") or {}).get("reason")
        exit_check(step, res, EXIT_SAFETY_STOP)
        step.checks.append(Check("stop reason", reason or "none", " or ".join(self.reasons),
                                 reason in self.reasons, note=m.get("stop_reason") or ""))
        rec, true = _max_abs(res, self.axis)
        worst = max(rec, true) if true is not None else rec
        step.checks.append(Check("max |position|", worst, f"< {self.hard:g} mm (hard stroke)",
                                 worst < self.hard, "mm",
                                 "true position from the simulator" if true is not None else ""))
        vals = {"overshoot_um": (worst - self.soft) * 1000.0, "max_abs_position_mm": worst}
        for metric, th in step.thresholds.items():
            step.checks.append(threshold_check(metric, th, vals[metric], SOFT_LIMIT_METRICS[metric][0]))
        stopped_safely(step, res)


def _approach(axis: str, soft: float, beyond: float, speed: float,
              frm: tuple[float, float]) -> dict[str, object]:
    """The experiment: from ``frm`` to ``beyond`` past the soft limit at ``speed``, a dwell."""
    i = "xy".index(axis)
    target = list(frm)
    target[i] = math.copysign(abs(soft) + beyond, soft)
    seg = max(0.2, abs(target[i] - frm[i]) / speed)
    return {"description": f"acceptance: approach the soft limit {soft:g} mm on {axis}",
            "duration_s": round(seg + 0.5, 6),
            "trajectory": {"kind": "point_to_point", "waypoints_mm": [list(frm), target],
                           "segment_s": round(seg, 6), "dwell_s": 0.5},
            "evaluation": {"start_s": 0.0}}


def _max_abs(res: RunResult, axis: str) -> tuple[float, float | None]:
    """The largest |position| of the run: recorded, and the simulator's true one if it says."""
    c, d = read_records(res.out)
    q = d[:, c[f"pos_{axis}_mm"]]
    q = q[np.isfinite(q)]
    rec = float(np.max(np.abs(q))) if len(q) else math.nan
    true = None
    sim = res.metrics.get("simulator") or ""
    if sim.startswith("firmware_sim stats:"):
        try:
            st = json.loads(sim.split(":", 1)[1])
            true = float(st["stage"]["max_abs_position_mm"]["xy".index(axis)])
        except (ValueError, KeyError, IndexError, TypeError):
            pass
    return rec, true
