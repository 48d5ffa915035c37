"""A run folder read back (records.csv, metrics.json, config.yaml), and the runs the figures
draw, as :class:`Series`: the experiment phase of a run folder, or a ``compare`` simulation."""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import yaml

from pumhil.config import StageConfig
from pumhil.controllers import registry
from pumhil.controllers.telemetry import initial_estimates as _initial_estimates
from pumhil.controllers.telemetry import is_estimate
from pumhil.rt.phases import Phase

if TYPE_CHECKING:
    from pumhil.offline.compare import SimRun

__all__ = ["Series", "RunData", "load_run", "run_series", "sim_series", "initial_estimates"]


@dataclass
class Series:
    """One controller's run, in the units of the figures: time s, positions mm."""

    key: str                                  # controller name (pid, smc_eso, asmc, ...)
    t_s: np.ndarray
    ref_mm: np.ndarray                        # (N, 2)
    pos_mm: np.ndarray                        # (N, 2)
    estimates: dict[str, np.ndarray] = field(default_factory=dict)
    initial: dict[str, float] = field(default_factory=dict)
    diverged: bool = False

    @property
    def label(self) -> str:
        return registry.label(self.key) + (" (unstable)" if self.diverged else "")

    @property
    def colour(self) -> str | None:
        return registry.colour(self.key)

    @property
    def err_um(self) -> np.ndarray:
        return (self.pos_mm - self.ref_mm) * 1000.0


@dataclass
class RunData:
    """A run folder read back."""

    path: Path
    columns: tuple[str, ...]
    data: np.ndarray
    metrics: dict[str, Any]
    config: dict[str, Any]

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    @property
    def _experiment(self) -> dict[str, Any]:
        return self.config.get("experiment") or {}

    @property
    def experiment(self) -> str:
        return self._experiment.get("name") or self.metrics.get("experiment", "?")

    @property
    def controller(self) -> str:
        return self.config.get("controller") or self.metrics.get("controller", "?")

    @property
    def mode(self) -> str:
        return self.config.get("mode") or self.metrics.get("mode", "")

    @property
    def description(self) -> str:
        return self._experiment.get("description", "")

    @property
    def trajectory(self) -> dict[str, Any]:
        return self._experiment.get("trajectory") or {}

    @property
    def evaluation(self) -> tuple[float, float | None]:
        ev = self.metrics.get("evaluation") or self._experiment.get("evaluation") or {}
        return float(ev.get("start_s") or 0.0), ev.get("end_s")


def load_run(run_dir: str | Path) -> RunData:
    """records.csv, metrics.json and config.yaml of a run folder (records may be empty)."""
    p = Path(run_dir)
    rec = p / "records.csv"
    if not rec.exists():
        raise FileNotFoundError(f"{p}: no records.csv (is this a pumhil run folder?)")
    with open(rec, encoding="ascii") as f:
        header = tuple(f.readline().strip().split(","))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # a run that stopped before its first row
            data = np.loadtxt(rec, delimiter=",", skiprows=1, ndmin=2)
    except ValueError:  # a line cut short by a kill: read what parses
        data = _load_lenient(rec, len(header))
    if data.size == 0:
        data = np.empty((0, len(header)))
    metrics = json.loads((p / "metrics.json").read_text()) if (p / "metrics.json").exists() else {}
    config = yaml.safe_load((p / "config.yaml").read_text()) if (p / "config.yaml").exists() else {}
    return RunData(p, header, data, metrics or {}, config or {})


def _load_lenient(path: Path, width: int) -> np.ndarray:
    """The rows of ``path`` that parse, the others skipped."""
    rows = []
    with open(path, encoding="ascii", errors="replace") as f:
        f.readline()
        for line in f:
            parts = line.rstrip("\n").split(",")
            if len(parts) != width:
                continue
            try:
                rows.append([float(v) for v in parts])
            except ValueError:
                continue
    return np.array(rows, dtype=float).reshape(-1, width)


def _stage(plain: dict[str, Any] | None) -> StageConfig:
    """The StageConfig a run folder's config.yaml carries (else the default stage file)."""
    from pumhil.config import load_stage
    from pumhil.config.schema import build

    if plain:
        try:
            return build(StageConfig, plain, "config.yaml", "stage")
        except Exception:  # noqa: BLE001 - an older or edited folder: fall back
            pass
    return load_stage(None)


def initial_estimates(controller: str, stage_plain: dict[str, Any] | None = None) -> dict[str, float]:
    """The estimates' initial values for a run folder's stage config."""
    return _initial_estimates(controller, _stage(stage_plain))


def run_series(run: RunData) -> Series:
    """The experiment phase of a run as a :class:`Series`."""
    if "phase" not in run.columns or not len(run.data):
        return Series(run.controller, np.empty(0), np.empty((0, 2)), np.empty((0, 2)))
    m = run.col("phase") == Phase.EXPERIMENT
    t = run.col("t_s")[m]
    ref = np.column_stack((run.col("ref_x_mm")[m], run.col("ref_y_mm")[m]))
    pos = np.column_stack((run.col("pos_x_mm")[m], run.col("pos_y_mm")[m]))
    est = {c[4:]: run.col(c)[m] for c in run.columns if c.startswith("tel_") and is_estimate(c[4:])}
    initial = initial_estimates(run.controller, run.config.get("stage")) if est else {}
    return Series(run.controller, t, ref, pos, est, initial)


def sim_series(sim: SimRun, stage_plain: dict[str, Any] | None = None) -> Series:
    """A :class:`pumhil.offline.compare.SimRun` as a :class:`Series`."""
    est = {k: np.asarray(v) for k, v in sim.telemetry.items() if is_estimate(k)}
    initial = initial_estimates(sim.controller, stage_plain) if est else {}
    return Series(sim.controller, np.asarray(sim.t_s), np.asarray(sim.ref_mm), np.asarray(sim.pos_mm),
                  est, initial, bool(sim.diverged))
