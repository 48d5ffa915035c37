"""A campaign file (``configs/campaigns/*.yaml``), validated into a :class:`CampaignSpec`.

What a campaign varies, each run being one ``simulate`` of ``pumhil compare``:

* ``experiments`` and ``controllers`` (names, as ``pumhil compare -e`` and ``--controller``);
* ``seeds``: the simulated stage's noise seed (``simulation.seed``);
* ``latency_us``: the sample-to-actuation latency (a number, ``[X, Y]``, ``bus`` for the
  lockstep bus model of ``compare --bus-model``, ``stage`` for ``simulation.latency_s``);
* ``grid``: ``{dotted key: [values]}``, every combination;
* ``monte_carlo``: ``n`` draws of ``{dotted key: distribution}`` (uniform, or normal within
  optional bounds), every draw with every grid point.

A dotted key is a stage config key exactly as ``--set`` takes it (``controllers.feedback.
bandwidth_hz.x``), or ``truth.`` and a key of the simulator's truth as ``sweep-latency
--truth-set`` takes it (``truth.plant.x.b0_factor``). ``set`` holds fixed values of both kinds.
Every flaw is a :class:`ConfigError` naming the file, the key and the value (exit 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pumhil.config.schema import ConfigError, FieldError, build, read_yaml, spec
from pumhil.offline.compare import PERIOD_S
from pumhil.offline.paper import CONTROLLER_NAMES

TRUTH_PREFIX = "truth."
#: stage keys a campaign sets through its own keys (``seeds``, ``latency_us``)
OWN_KEYS = {"simulation.seed": "seeds", "simulation.latency_s": "latency_us"}
MAX_RUNS = 1_000_000


@dataclass(frozen=True, kw_only=True)
class Distribution:
    """One Monte Carlo key's distribution: ``uniform`` on [min, max], or ``normal`` (mean,
    std) truncated to [min, max] where given."""

    dist: Literal["uniform", "normal"] = spec(doc="uniform or normal")
    min: float | None = spec(None, doc="lower bound (uniform: required; normal: truncation)")
    max: float | None = spec(None, doc="upper bound (uniform: required; normal: truncation)")
    mean: float | None = spec(None, doc="normal: mean")
    std: float | None = spec(None, min=0, exclusive_min=True, doc="normal: standard deviation")

    def validate(self):
        if self.dist == "uniform":
            for name in ("min", "max"):
                if getattr(self, name) is None:
                    raise FieldError(name, "missing (required for a uniform distribution)")
            for name in ("mean", "std"):
                value = getattr(self, name)
                if value is not None:
                    raise FieldError(name, f"not used by a uniform distribution (min, max), got {value!r}")
        else:
            for name in ("mean", "std"):
                if getattr(self, name) is None:
                    raise FieldError(name, "missing (required for a normal distribution)")
        if self.min is not None and self.max is not None and not self.min < self.max:
            raise FieldError("max", f"must be above min = {self.min!r}, got {self.max!r}")
        if self.dist == "normal":
            mass = normal_mass(self.mean, self.std, self.min, self.max)  # type: ignore[arg-type]
            if mass < 1e-3:
                raise FieldError("min", f"[{self.min}, {self.max}] holds only {mass:.2g} of normal({self.mean}, "
                                        f"{self.std}): bounds and distribution do not fit")


def normal_mass(mean: float, std: float, lo: float | None, hi: float | None) -> float:
    """P(lo <= X <= hi) for X ~ normal(mean, std); a bound None is unbounded."""
    def cdf(x: float | None, inf: float) -> float:
        return inf if x is None else 0.5 * (1.0 + math.erf((x - mean) / (std * math.sqrt(2.0))))

    return cdf(hi, 1.0) - cdf(lo, 0.0)


@dataclass(frozen=True, kw_only=True)
class MonteCarlo:
    n: int = spec(doc="number of draws", min=1, max=MAX_RUNS)
    seed: int = spec(0, min=0, doc="seed of the draws (each key its own stream: adding a key changes no other's)")
    vary: dict[str, Distribution] = spec(doc="dotted key -> distribution")


@dataclass(frozen=True)
class Latency:
    """One latency of the campaign: ``stage`` (``simulation.latency_s``), ``fixed`` (per axis,
    µs) or ``bus`` (compare's lockstep bus model, from the run's stage)."""

    kind: Literal["stage", "fixed", "bus"]
    x_us: float | None = None
    y_us: float | None = None

    @property
    def label(self) -> str:
        if self.kind != "fixed":
            return self.kind
        return f"{self.x_us:g}" if self.x_us == self.y_us else f"{self.x_us:g},{self.y_us:g}"


@dataclass(frozen=True, kw_only=True)
class _CampaignFile:
    description: str = spec("", doc="one line shown with the results")
    stage: str | None = spec(None, doc="stage config, relative to this file (default configs/stage.yaml)")
    experiments: tuple[str, ...] = spec(doc="experiment names (configs/experiments) or files relative to this file")
    controllers: tuple[str, ...] = spec(CONTROLLER_NAMES, doc="controller names (any registered one)")
    seeds: Any = spec(None, doc="noise seeds: a list, or N for 0..N-1 (default: simulation.seed)")
    latency_us: Any = spec(None, doc="latencies: numbers (µs), [X, Y] pairs, bus, stage (default: stage)")
    duration_s: float | None = spec(None, min=0, exclusive_min=True,
                                    doc="cut every experiment to this (past its evaluation.start_s)")
    set: dict[str, Any] = spec(default_factory=dict, doc="fixed values, dotted keys")
    grid: dict[str, tuple[Any, ...]] = spec(default_factory=dict, doc="dotted key -> values, every combination")
    monte_carlo: MonteCarlo | None = spec(None, doc="random draws of dotted keys")


@dataclass(frozen=True)
class CampaignSpec:
    source: str
    description: str
    stage_path: Path | None
    experiments: tuple[str, ...]
    controllers: tuple[str, ...]
    seeds: tuple[int | None, ...]
    latencies: tuple[Latency, ...]
    duration_s: float | None
    fixed: dict[str, Any]
    grid: dict[str, tuple[Any, ...]]
    monte_carlo: MonteCarlo | None

    @property
    def varied_keys(self) -> tuple[str, ...]:
        """The grid's keys, then the Monte Carlo keys: the table's parameter columns."""
        mc = tuple(self.monte_carlo.vary) if self.monte_carlo else ()
        return tuple(self.grid) + mc

    def where(self, key: str) -> str:
        """The spec key a dotted key was given under (``grid.KEY``, ...), for messages."""
        if key in self.grid:
            return f"grid.{key}"
        if self.monte_carlo and key in self.monte_carlo.vary:
            return f"monte_carlo.vary.{key}"
        return f"set.{key}"


def _seeds(value: Any, source: str) -> tuple[int | None, ...]:
    if value is None:
        return (None,)
    if isinstance(value, int) and not isinstance(value, bool):
        if not 1 <= value <= MAX_RUNS:
            raise ConfigError(source, "seeds", f"a count must be 1 to {MAX_RUNS}, got {value!r}")
        return tuple(range(value))
    if not isinstance(value, list) or not value:
        raise ConfigError(source, "seeds", f"expected a non-empty list of seeds or a count, got {value!r}")
    for i, s in enumerate(value):
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise ConfigError(source, f"seeds[{i}]", f"expected an integer >= 0, got {s!r}")
    if len(set(value)) != len(value):
        raise ConfigError(source, "seeds", f"a seed is given twice: {value!r}")
    return tuple(value)


def _number_us(value: Any, source: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(source, key, f"expected a latency in µs, [X, Y], bus or stage, got {value!r}")
    if not 0.0 <= value <= PERIOD_S * 1e6:
        raise ConfigError(source, key, f"a latency must be within one control period, 0 to "
                                       f"{PERIOD_S * 1e6:g} µs, got {value!r}")
    return float(value)


def _latencies(value: Any, source: str) -> tuple[Latency, ...]:
    if value is None:
        return (Latency("stage"),)
    items = value if isinstance(value, list) else [value]
    if not items:
        raise ConfigError(source, "latency_us", "expected at least one latency, got []")
    out = []
    for i, v in enumerate(items):
        key = f"latency_us[{i}]" if isinstance(value, list) else "latency_us"
        if v in ("bus", "stage"):
            out.append(Latency(v))
        elif isinstance(v, list):
            if len(v) != 2:
                raise ConfigError(source, key, f"expected [X, Y] in µs, got {v!r}")
            out.append(Latency("fixed", _number_us(v[0], source, key + "[0]"), _number_us(v[1], source, key + "[1]")))
        else:
            us = _number_us(v, source, key)
            out.append(Latency("fixed", us, us))
    if len(set(out)) != len(out):
        raise ConfigError(source, "latency_us", f"a latency is given twice: {value!r}")
    return tuple(out)


def _check_keys(f: _CampaignFile, source: str, seeds_given: bool, latency_given: bool) -> None:
    """Each dotted key in one place only, and none that a campaign key sets."""
    seen: dict[str, str] = {}
    sections = [("set", f.set), ("grid", f.grid)]
    if f.monte_carlo is not None:
        sections.append(("monte_carlo.vary", f.monte_carlo.vary))
    for section, keys in sections:
        for key in keys:
            where = f"{section}.{key}"
            if not key or key.startswith(".") or key.endswith(".") or ".." in key or key == TRUTH_PREFIX[:-1]:
                raise ConfigError(source, where, "expected a dotted key such as controllers.feedback.beta.x "
                                                 "or truth.plant.x.b0_factor")
            if key in seen:
                raise ConfigError(source, where, f"also given as {seen[key]}: each key in one place")
            seen[key] = where
            own = OWN_KEYS.get(key)
            if own is not None and (seeds_given if own == "seeds" else latency_given):
                raise ConfigError(source, where, f"the campaign's {own} sets it: vary it there")
    for key, values in f.grid.items():
        if not values:
            raise ConfigError(source, f"grid.{key}", "expected a non-empty list of values, got []")


def load_campaign(path: str | Path) -> CampaignSpec:
    """Read and validate a campaign file. Its runs' stage, truth and experiments are built
    and checked by :func:`pumhil.offline.campaign.plan.plan` (every run before any)."""
    p = Path(path)
    source = str(p)
    raw = read_yaml(p)
    f = build(_CampaignFile, raw, source)
    if not f.experiments:
        raise ConfigError(source, "experiments", "expected at least one experiment, got []")
    if not f.controllers:
        raise ConfigError(source, "controllers", "expected at least one controller, got []")
    for key, items in (("experiments", f.experiments), ("controllers", f.controllers)):
        if len(set(items)) != len(items):
            raise ConfigError(source, key, f"a name is given twice: {list(items)!r}")
    seeds = _seeds(f.seeds, source)
    latencies = _latencies(f.latency_us, source)
    _check_keys(f, source, f.seeds is not None, f.latency_us is not None)
    stage_path = None if f.stage is None else _relative(p, f.stage)
    experiments = tuple(str(_relative(p, e)) if e.endswith((".yaml", ".yml")) else e for e in f.experiments)
    n_runs = len(experiments) * len(f.controllers) * len(seeds) * len(latencies)
    for values in f.grid.values():
        n_runs *= len(values)
    n_runs *= f.monte_carlo.n if f.monte_carlo else 1
    if n_runs > MAX_RUNS:
        raise ConfigError(source, "grid" if f.grid else "monte_carlo.n",
                          f"the campaign has {n_runs} runs, more than {MAX_RUNS}: split it")
    return CampaignSpec(source, f.description, stage_path, experiments, f.controllers, seeds, latencies,
                        f.duration_s, dict(f.set), dict(f.grid), f.monte_carlo)


def _relative(spec_file: Path, given: str) -> Path:
    q = Path(given)
    return q if q.is_absolute() else spec_file.parent / q


__all__ = ["CampaignSpec", "Distribution", "Latency", "MonteCarlo", "TRUTH_PREFIX", "load_campaign", "normal_mass"]
