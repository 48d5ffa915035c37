"""``compare``: one controller better than others in a metric, on the same experiment.

The runs are the experiment steps' (the runner shares a run with the same settings), so
comparing after the experiments costs nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

from pumhil.config import Experiment, StageConfig
from pumhil.ops.accept.checks import exit_check
from pumhil.ops.accept.kinds import base
from pumhil.ops.accept.metrics import EXPERIMENT_METRICS, Metrics, as_float, dig
from pumhil.ops.accept.model import Check, Step, hint, num

if TYPE_CHECKING:
    from pumhil.ops.accept.runner import Runner


@dataclass
class Compare(base.StepKind):
    """``better``'s ``metric`` is below each of ``than``'s, by ``margin`` (a share) at least."""

    kind = "compare"
    keys = ("experiment", "metric", "better", "than", "margin", "duration_s")
    metrics: ClassVar[Metrics] = {}  # no thresholds: the comparison is the check

    stage: StageConfig
    experiment: Experiment
    metric: str
    better: str
    than: list[str]
    margin: float
    duration: float | None

    @classmethod
    def prepare(cls, step: Step, ctx: base.Context, where: str) -> Compare | None:
        n0 = len(ctx.v.problems)
        c = step.cfg
        for key in ("experiment", "metric", "than"):
            if key not in c:
                ctx.v.err(step.line, f"{where}: {key}: is required")
        stage = base.step_stage(ctx, step)
        exp = base.experiment(ctx, step, where, "experiment", stage) if "experiment" in c else None
        metric = c.get("metric")
        if metric is not None and metric not in EXPERIMENT_METRICS:
            ctx.v.err(c.line_of("metric"), f"{where}.metric: unknown metric {metric!r}"
                                           f"{hint(metric, EXPERIMENT_METRICS)}; known: "
                                           f"{', '.join(EXPERIMENT_METRICS)}")
        better = base.controller(ctx, step, where, "better")
        than = _than(ctx, step, where, better)
        margin = ctx.v.optional(c, "margin", where, 0.0, lo=0.0, hi=0.99)
        dur = base.duration(ctx, step, where)
        if (len(ctx.v.problems) > n0 or stage is None or exp is None or better is None
                or margin is None):
            return None
        return cls(stage, exp, str(metric), better, than, margin, dur)

    def default_name(self, step: Step) -> str:
        return (f"{step.cfg.get('experiment')}: {self.better} better than "
                f"{', '.join(self.than)} in {self.metric}")

    def run(self, runner: Runner, step: Step) -> None:
        path, unit, _ = EXPERIMENT_METRICS[self.metric]
        vals: dict[str, float | None] = {}
        for ctrl in [self.better, *self.than]:
            res = runner.run(step, self.stage, self.experiment, ctrl, duration=self.duration,
                             cache=True)
            if res.exit_code != 0:
                exit_check(step, res)
                step.checks[-1].name = f"{ctrl}: exit code"
                vals[ctrl] = None
                continue
            vals[ctrl] = as_float(dig(res.metrics, path))
        b = vals.get(self.better)
        margin = f" - {self.margin * 100:g} %" if self.margin else ""
        for other in self.than:
            o = vals.get(other)
            limit = None if o is None else o * (1.0 - self.margin)
            ok = b is not None and limit is not None and b < limit
            step.checks.append(Check(f"{self.better} {self.metric} < {other}{margin}", b,
                                     f"< {num(limit) if limit is not None else 'n/a'} {unit}",
                                     ok, unit))


def _than(ctx: base.Context, step: Step, where: str, better: str | None) -> list[str]:
    """``than:``: one controller or a list, none of them ``better`` itself."""
    than = step.cfg.get("than", [])
    if isinstance(than, str):
        than = [than]
    if not isinstance(than, list) or not than:
        ctx.v.err(step.cfg.line_of("than"), f"{where}.than: expected a controller or a list of them")
        return []
    for t in than:
        problem = base.controller_problem(t)
        if problem:
            ctx.v.err(step.cfg.line_of("than"), f"{where}.than: {problem}")
        elif t == better:
            ctx.v.err(step.cfg.line_of("than"), f"{where}.than: {t!r} is compared with itself")
    return [str(t) for t in than]
