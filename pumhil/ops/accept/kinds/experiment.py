"""``experiment``: an experiment file with a controller; thresholds on its metrics.json."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from pumhil.config import Experiment as ExperimentFile
from pumhil.config import StageConfig
from pumhil.ops.accept.checks import exit_check, experiment_checks
from pumhil.ops.accept.kinds import base
from pumhil.ops.accept.metrics import experiment_units
from pumhil.ops.accept.model import Step

if TYPE_CHECKING:
    from pumhil.ops.accept.runner import Runner


@dataclass
class Experiment(base.StepKind):
    """Run an experiment; its run is shared with the compare steps over the same one."""

    kind = "experiment"
    keys = ("file", "controller", "duration_s", "thresholds")
    metrics = experiment_units()

    stage: StageConfig
    controller: str
    experiment: ExperimentFile
    duration: float | None

    @classmethod
    def prepare(cls, step: Step, ctx: base.Context, where: str) -> Experiment | None:
        n0 = len(ctx.v.problems)
        stage = base.step_stage(ctx, step)
        ctrl = base.controller(ctx, step, where)
        exp = base.experiment(ctx, step, where, "file", stage)
        dur = base.duration(ctx, step, where)
        if "file" not in step.cfg:
            ctx.v.err(step.line, f"{where}: file: is required (an experiment name or file)")
        if len(ctx.v.problems) > n0 or stage is None or ctrl is None or exp is None:
            return None
        return cls(stage, ctrl, exp, dur)

    def default_name(self, step: Step) -> str:
        return f"{self.experiment.name} {self.controller}"

    def run(self, runner: Runner, step: Step) -> None:
        res = runner.run(step, self.stage, self.experiment, self.controller,
                         duration=self.duration, cache=True)
        exit_check(step, res)
        experiment_checks(step, res.metrics)
