"""One run of a campaign: a :class:`Task` (everything the simulation needs, already validated:
no file is read here, so a Dask worker on another machine needs pumhil, not the configs) in,
its outcome (eq (33) metrics and whether the loop went unstable) out."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from pumhil.config import Experiment, StageConfig
from pumhil.offline.compare import BusLockstep, simulate

#: the outcome columns of the table, with their meaning
OUTCOME_COLUMNS: dict[str, str] = {
    "x_rms_um": "eq (33) µe of X over the evaluation window, µm",
    "x_max_um": "eq (33) Me of X, µm",
    "y_rms_um": "eq (33) µe of Y, µm",
    "y_max_um": "eq (33) Me of Y, µm",
    "ae_um": "eq (33) Ae, the average composite error, µm",
    "n_samples": "samples in the evaluation window (the whole run when unstable)",
    "unstable": "the loop diverged: end stop, > 5 % of the window on the saturation, or (bus model) a safety stop",
    "saturated_share": "share of the window with a command on the saturation (1.0 for an unstable run, as "
                       "compare counts it)",
    "trip": "bus model: the safety supervisor's stop reason (e.g. following_error), if it stopped the run",
}


@dataclass(frozen=True)
class Task:
    label: str
    experiment: Experiment
    controller: str
    stage: StageConfig
    truth: Any  # firmware_sim.truth.TruthConfig
    seed: int
    latency_s: float | tuple[float, float] | None
    bus: BusLockstep | None
    duration_s: float | None


def run_task(task: Task) -> dict[str, Any]:
    """Simulate one run; its outcome columns (:data:`OUTCOME_COLUMNS`)."""
    run = simulate(task.experiment, task.controller, task.stage, latency_s=task.latency_s, truth=task.truth,
                   seed=task.seed, duration_s=task.duration_s, bus=task.bus)
    m = run.metrics
    trip = run.info.get("trip")
    return {"x_rms_um": m["x"]["rms_um"], "x_max_um": m["x"]["max_um"],
            "y_rms_um": m["y"]["rms_um"], "y_max_um": m["y"]["max_um"], "ae_um": m["ae_um"],
            "n_samples": m["n_samples"], "unstable": bool(run.diverged),
            "saturated_share": float(run.info.get("saturated_share", 0.0)),
            "trip": trip["reason"] if trip else ""}


def task_label(task: Task) -> str:
    return task.label


__all__ = ["OUTCOME_COLUMNS", "Task", "run_task", "task_label"]
