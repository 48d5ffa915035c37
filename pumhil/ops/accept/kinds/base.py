"""What every step kind has: its keys and metrics, validation into typed settings, a run.

The validation helpers here are the ones several kinds share: the step's stage (with the
script's and the step's ``set:``), a controller by the registry's rules, an experiment file
or one the step generates (a move, an approach to a soft limit), validated like a file.
"""

from __future__ import annotations

import abc
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import yaml

from pumhil.config import Experiment, StageConfig, experiment_path, list_experiments, load_experiment, load_stage
from pumhil.config.schema import ConfigError
from pumhil.controllers import registry
from pumhil.ops.accept.metrics import Metrics
from pumhil.ops.accept.model import Step, hint
from pumhil.ops.accept.problems import Problems

if TYPE_CHECKING:
    from pumhil.ops.accept.runner import Runner

__all__ = ["Context", "StepKind", "step_stage", "controller", "controller_problem", "experiment",
           "duration", "generated", "axis", "reasons"]


@dataclass(frozen=True)
class Context:
    """What a step's validation may need besides its own settings."""

    v: Problems
    sim: bool                    # run against the simulator (--sim)
    stage_path: str | None       # the stage file: --stage, the script's stage:, or the default
    script_dir: Path             # experiment files may sit next to the script


class StepKind(abc.ABC):
    """One kind of step. A subclass names its settings (:attr:`keys`, besides ``name`` and
    ``set``) and metrics, validates a step's settings into an instance of itself
    (:meth:`prepare`) and runs it, appending its checks to the step (:meth:`run`)."""

    kind: ClassVar[str]
    keys: ClassVar[tuple[str, ...]]
    metrics: ClassVar[Metrics]
    stage: StageConfig

    @classmethod
    @abc.abstractmethod
    def prepare(cls, step: Step, ctx: Context, where: str) -> StepKind | None:
        """The validated settings; None (with the problems in ``ctx.v``) if they are not."""

    @abc.abstractmethod
    def default_name(self, step: Step) -> str:
        """The step's name in the report when the script gives none."""

    @abc.abstractmethod
    def run(self, runner: Runner, step: Step) -> None:
        """Run the step, appending its checks (or setting its status and reason)."""


def step_stage(ctx: Context, step: Step, extra: list[str] | None = None) -> StageConfig | None:
    """The stage config for this step: the stage file with every ``set:`` that applies."""
    try:
        return load_stage(ctx.stage_path, step.overrides + list(extra or []))
    except ConfigError as exc:
        line = step.cfg.line_of("set") if "set" in step.cfg else step.line
        ctx.v.err(line, f"steps[{step.index}] ({step.kind}): {exc}")
        return None


def controller_problem(name: object) -> str | None:
    """Why ``name`` is no usable controller (the registry's words), or None: registered, and a
    plugin imports and has the controller interface."""
    try:
        registry.check(name)  # type: ignore[arg-type]  # any YAML value; the registry says why not
    except registry.ControllerError as exc:
        return str(exc)
    return None


def controller(ctx: Context, step: Step, where: str, key: str = "controller") -> str | None:
    """``step.cfg[key]`` (the registry's default if not given) as a usable controller name."""
    name = step.cfg.get(key, registry.DEFAULT)
    problem = controller_problem(name)
    if problem:
        ctx.v.err(step.cfg.line_of(key), f"{where}.{key}: {problem}")
        return None
    return str(name)


def experiment(ctx: Context, step: Step, where: str, key: str,
               stage: StageConfig | None) -> Experiment | None:
    """The experiment named by ``step.cfg[key]`` (a shipped name, a file, or a file next to the
    script), validated against the stage's limits."""
    name = step.cfg.get(key)
    line = step.cfg.line_of(key)
    if not isinstance(name, str) or not name:
        ctx.v.err(line, f"{where}.{key}: expected an experiment name or file, got {name!r}")
        return None
    p = experiment_path(name)
    if not p.exists() and not Path(name).is_absolute() and (ctx.script_dir / name).exists():
        p = ctx.script_dir / name
    if not p.exists():
        ctx.v.err(line, f"{where}.{key}: experiment file not found: {p}"
                        f"{hint(Path(name).stem, list_experiments())}")
        return None
    if stage is None:
        return None
    try:
        return load_experiment(p, stage.limits)
    except ConfigError as exc:
        ctx.v.err(line, f"{where}.{key}: {exc}")
        return None


def duration(ctx: Context, step: Step, where: str) -> float | None:
    """``duration_s:`` if given (else None: the experiment's own)."""
    if "duration_s" not in step.cfg:
        return None
    return ctx.v.number(step.cfg, "duration_s", where, lo=0.0, lo_open=True)


def generated(ctx: Context, step: Step, where: str, name: str, data: dict[str, Any],
              stage: StageConfig) -> Experiment | None:
    """An experiment the step generates, validated like a file against the stage's limits."""
    # a file, not an object: the run loads its experiment by file, as `pumhil run` does, and
    # its folder keeps the path; it must outlive the validation, so it is not cleaned up here
    f = Path(tempfile.mkdtemp(prefix="pumhil-accept-")) / f"{name}.yaml"
    f.write_text(yaml.safe_dump(data, sort_keys=False))
    try:
        return load_experiment(f, stage.limits)
    except ConfigError as exc:
        ctx.v.err(step.line, f"{where}: the generated move is not possible: {exc.detail}")
        return None


def axis(ctx: Context, step: Step, where: str) -> str:
    """``axis:`` x or y (x if not given, or after a problem)."""
    a = step.cfg.get("axis", "x")
    if a not in ("x", "y"):
        ctx.v.err(step.cfg.line_of("axis"), f"{where}.axis: expected x or y, got {a!r}")
        return "x"
    return str(a)


def reasons(step: Step, default: tuple[str, ...], ctx: Context | None = None,
            where: str = "") -> list[str]:
    """``expect_reason:`` as a list (one name, or a list of them), else ``default``; with
    ``ctx``, anything else is a problem at its line (names are the stop reasons' labels)."""
    r = step.cfg.get("expect_reason", list(default))
    names = [r] if isinstance(r, str) else r
    if ctx is not None:
        from pumhil.rt.safety import Reason

        known = [x.label for x in Reason]
        if not isinstance(names, list) or not names:
            ctx.v.err(step.cfg.line_of("expect_reason"),
                      f"{where}.expect_reason: expected a reason name or a list of them, got {r!r}")
            return list(default)
        for n in names:
            if not isinstance(n, str) or n not in known:
                ctx.v.err(step.cfg.line_of("expect_reason"),
                          f"{where}.expect_reason: {n!r} is no stop reason{hint(str(n), known)}")
    return [str(n) for n in names] if isinstance(names, list) else list(default)
