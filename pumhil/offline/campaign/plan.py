"""A campaign spec expanded into its runs, every run's stage, truth and experiment built and
validated before the first simulation starts (a bad value is exit 2, not a failure an hour in).

Order of the runs (the table's rows): experiment, latency, grid point (the grid's keys in the
spec's order, the last varying fastest), Monte Carlo draw, seed, controller. Every controller
sees the same draws and seeds (common random numbers: their differences are the controllers').
"""

from __future__ import annotations

import itertools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from firmware_sim.truth import TruthConfigError, load_truth
from pumhil.config import Experiment, StageConfig, load_experiment
from pumhil.config.schema import ConfigError, build_with_overrides, read_yaml
from pumhil.config.stage import DEFAULT_STAGE
from pumhil.controllers.assembly import build_controller
from pumhil.offline.campaign.draws import draws
from pumhil.offline.campaign.runner import Task
from pumhil.offline.campaign.spec import TRUTH_PREFIX, CampaignSpec, Latency
from pumhil.offline.compare import BusLockstep


@dataclass(frozen=True)
class Run:
    """One row of the table, before its outcome."""

    index: int
    experiment: str
    controller: str
    seed: int
    latency: str           # Latency.label
    latency_x_us: float
    latency_y_us: float
    sample: int | None     # the Monte Carlo draw
    params: dict[str, Any]  # the varied keys' values


@dataclass(frozen=True)
class Plan:
    spec: CampaignSpec
    runs: list[Run]
    tasks: list[Task]


def _assignment(key: str, value: Any) -> str:
    """``key=value`` as ``--set`` takes it (JSON is YAML 1.2: numbers round-trip exactly)."""
    return f"{key}={json.dumps(value)}"


def _split(params: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    stage = {k: v for k, v in params.items() if not k.startswith(TRUTH_PREFIX)}
    truth = {k[len(TRUTH_PREFIX):]: v for k, v in params.items() if k.startswith(TRUTH_PREFIX)}
    return stage, truth


class _Builder:
    """Builds each distinct stage, truth and experiment once, and names the campaign key
    and value behind any error."""

    def __init__(self, spec: CampaignSpec, stage_path: str | Path | None, cli_overrides: list[str]):
        self.spec = spec
        self.stage_file = Path(stage_path) if stage_path is not None else (spec.stage_path or DEFAULT_STAGE)
        self.raw = read_yaml(self.stage_file)
        self.cli = list(cli_overrides)
        self.stages: dict[tuple, StageConfig] = {}
        self.truths: dict[tuple, Any] = {}
        self.experiments: dict[tuple, Experiment] = {}

    def stage(self, values: dict[str, Any]) -> StageConfig:
        key = tuple(_assignment(k, v) for k, v in values.items())
        if key not in self.stages:
            try:
                stage = build_with_overrides(StageConfig, self.raw, [*key, *self.cli], str(self.stage_file))
            except ConfigError as exc:
                raise self._blame(exc, values) from None
            for name in self.spec.controllers:
                try:
                    build_controller(name, stage)  # a plugin is imported and checked here, once
                except ValueError as exc:
                    raise ConfigError(self.spec.source, "controllers", f"{name}: {exc}") from None
            self.stages[key] = stage
        return self.stages[key]

    def _blame(self, exc: ConfigError, values: dict[str, Any]) -> ConfigError:
        if exc.source.startswith("--set "):
            key = exc.source[len("--set "):].split("=", 1)[0]
            if key in values:
                sub = f" ({exc.key})" if exc.key != key else ""
                return ConfigError(self.spec.source, self.spec.where(key),
                                   f"{json.dumps(values[key])}{sub}: {exc.detail}")
            return exc  # a --set of the command line
        for key, value in values.items():  # a rule across keys (k1 from bandwidth_hz): which value breaks it
            try:
                build_with_overrides(StageConfig, self.raw, [_assignment(key, value), *self.cli], str(self.stage_file))
            except ConfigError as single:
                detail = single.detail.split(" (with --set ", 1)[0]  # the campaign's key, not a --set, set it
                return ConfigError(self.spec.source, self.spec.where(key),
                                   f"{json.dumps(value)}: {single.source}: {single.key}: {detail}")
        if values:
            given = ", ".join(f"{k} = {json.dumps(v)}" for k, v in values.items())
            return ConfigError(self.spec.source, "", f"with {given}: {exc}")
        return exc

    def truth(self, stage: StageConfig, values: dict[str, Any]) -> Any:
        key = (stage.simulation.truth, tuple(_assignment(k, v) for k, v in values.items()))
        if key not in self.truths:
            try:
                self.truths[key] = load_truth(stage.simulation.truth, overrides=dict(values) or None)
            except TruthConfigError as exc:
                raise self._blame_truth(exc, values) from None
        return self.truths[key]

    def _blame_truth(self, exc: TruthConfigError, values: dict[str, Any]) -> ConfigError:
        line = exc.errors[0]
        for k, v in values.items():
            if f": {k}" in line or f": {k}." in line or f": {k}[" in line:
                full = TRUTH_PREFIX + k
                return ConfigError(self.spec.source, self.spec.where(full), f"{json.dumps(v)}: {line}")
        return ConfigError(self.spec.source, "", line if not values else
                           f"with {', '.join(f'{TRUTH_PREFIX}{k} = {json.dumps(v)}' for k, v in values.items())}: "
                           f"{line}")

    def experiment(self, name: str, stage: StageConfig) -> Experiment:
        key = (name, stage.limits)
        if key not in self.experiments:
            try:
                exp = load_experiment(name, stage.limits)
            except ConfigError as exc:
                i = self.spec.experiments.index(name)
                raise ConfigError(self.spec.source, f"experiments[{i}]", f"{name}: {exc}") from None
            d = self.spec.duration_s
            if d is not None and not d > exp.evaluation.start_s:
                raise ConfigError(self.spec.source, "duration_s", f"{d:g} s ends {exp.name} before its evaluation "
                                  f"window starts (evaluation.start_s = {exp.evaluation.start_s:g} s)")
            self.experiments[key] = exp
        return self.experiments[key]


def _latency(lat: Latency, stage: StageConfig) -> tuple[float | tuple[float, float] | None, BusLockstep | None,
                                                        float, float]:
    """(latency_s for simulate, the bus model, X and Y latency in µs for the table)."""
    if lat.kind == "bus":
        bus = BusLockstep.for_stage(stage)
        return None, bus, float(bus.latency_us[0]), float(bus.latency_us[1])
    if lat.kind == "stage":
        us = stage.simulation.latency_s * 1e6
        return None, None, us, us
    assert lat.x_us is not None and lat.y_us is not None
    x_s, y_s = lat.x_us * 1e-6, lat.y_us * 1e-6
    return (x_s if x_s == y_s else (x_s, y_s)), None, lat.x_us, lat.y_us


def points(spec: CampaignSpec) -> list[tuple[int | None, dict[str, Any]]]:
    """(Monte Carlo draw or None, the varied keys' values): every grid point with every draw."""
    grid = [dict(zip(spec.grid, combo)) for combo in itertools.product(*spec.grid.values())]
    samples: list[tuple[int | None, dict[str, Any]]] = (
        list(enumerate(draws(spec.monte_carlo))) if spec.monte_carlo else [(None, {})])
    return [(i, {**g, **s}) for g in grid for i, s in samples]


def plan(spec: CampaignSpec, stage_path: str | Path | None = None, cli_overrides: list[str] | None = None) -> Plan:
    """Every run of ``spec``, built and validated. ``stage_path`` and ``cli_overrides`` (the
    command line's ``--stage``, ``--set``: after the spec's, so they win) apply to every run."""
    b = _Builder(spec, stage_path, cli_overrides or [])
    runs: list[Run] = []
    tasks: list[Task] = []
    pts = points(spec)
    for exp_name in spec.experiments:
        for lat in spec.latencies:
            for sample, params in pts:
                stage_values, truth_values = _split({**spec.fixed, **params})
                stage = b.stage(stage_values)
                truth = b.truth(stage, truth_values)
                exp = b.experiment(exp_name, stage)
                latency_s, bus, x_us, y_us = _latency(lat, stage)
                duration = None if spec.duration_s is None else min(spec.duration_s, exp.duration_s)
                for seed in spec.seeds:
                    s = stage.simulation.seed if seed is None else seed
                    for controller in spec.controllers:
                        i = len(runs)
                        runs.append(Run(i, exp.name, controller, s, lat.label, x_us, y_us, sample, params))
                        tasks.append(Task(f"#{i} {exp.name} {controller}", exp, controller, stage, truth, s,
                                          latency_s, bus, duration))
    return Plan(spec, runs, tasks)


__all__ = ["Plan", "Run", "plan", "points"]
