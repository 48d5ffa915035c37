"""The results table of a campaign: one row per run, written as CSV.

CSV, not Parquet: a campaign's table is small (a row of ~200 bytes per simulation, ~0.2 s of
CPU each: a million-run campaign would be days of a cluster and ~200 MB of text, a typical one
a few MB),
so Parquet's compression and column pruning buy nothing here, while it would add pyarrow
(~40 MB) to the dependencies. CSV is read by pandas, polars, R and a spreadsheet as it is, diffs
and greps as text, and with ``repr`` floats round-trips every number bit for bit - which is
how the Dask path is shown to give the same table as the local one (byte-identical files).
``campaign.json`` beside it says what each column is.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from pumhil.offline.campaign.plan import Plan
from pumhil.offline.campaign.runner import OUTCOME_COLUMNS

RUN_COLUMNS: dict[str, str] = {
    "run": "the run's number (the table's order: experiment, latency, grid point, draw, seed, controller)",
    "experiment": "experiment name",
    "controller": "controller name",
    "seed": "the simulated stage's noise seed",
    "latency": "the spec's latency: µs (X,Y when they differ), bus (the lockstep bus model) or stage",
    "latency_x_us": "X's sample-to-actuation latency, µs",
    "latency_y_us": "Y's sample-to-actuation latency, µs",
    "sample": "the Monte Carlo draw (empty without monte_carlo)",
}


def columns(plan: Plan) -> list[str]:
    """The run's columns, one per varied key (grid, then Monte Carlo; named by the key), the
    outcome's."""
    return [*RUN_COLUMNS, *plan.spec.varied_keys, *OUTCOME_COLUMNS]


def legend(plan: Plan) -> dict[str, str]:
    """Each column's meaning (campaign.json)."""
    spec = plan.spec
    params = {k: f"varied: {spec.where(k)}" for k in spec.varied_keys}
    return {**RUN_COLUMNS, **params, **OUTCOME_COLUMNS}


def rows(plan: Plan, outcomes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each run's row: what was run, then what came out."""
    out = []
    for run, outcome in zip(plan.runs, outcomes, strict=True):
        out.append({"run": run.index, "experiment": run.experiment, "controller": run.controller,
                    "seed": run.seed, "latency": run.latency, "latency_x_us": run.latency_x_us,
                    "latency_y_us": run.latency_y_us, "sample": run.sample, **run.params, **outcome})
    return out


def cell(value: Any) -> str:
    """A value as CSV text: floats exact (``repr``), booleans true/false, None empty, lists
    and mappings as JSON."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value)
    return str(value)


def write_csv(path: str | Path, cols: list[str], table: list[dict[str, Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(cols)
        for row in table:
            w.writerow([cell(row.get(c)) for c in cols])


def read_csv(path: str | Path) -> list[dict[str, str]]:
    with open(path, newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


SUMMARY_HEAD = ("experiment", "controller", "runs", "unstable", "Ae median", "Ae p90", "Ae max",
                "X µe median", "Y µe median")


def summary(table: list[dict[str, Any]]) -> list[tuple]:
    """Per experiment and controller (in the table's order): runs, unstable runs, and over the
    stable ones Ae's median, 90th percentile and maximum and the X and Y µe medians, µm
    (NaN where every run was unstable)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for row in table:
        groups.setdefault((row["experiment"], row["controller"]), []).append(row)
    out = []
    for (exp, ctrl), rs in groups.items():
        stable = [r for r in rs if not r["unstable"]]
        ae = np.array([r["ae_um"] for r in stable], dtype=float)
        xr = np.array([r["x_rms_um"] for r in stable], dtype=float)
        yr = np.array([r["y_rms_um"] for r in stable], dtype=float)

        def q(a: np.ndarray, p: float) -> float:
            return float(np.percentile(a, p)) if a.size else math.nan

        out.append((exp, ctrl, len(rs), len(rs) - len(stable), q(ae, 50), q(ae, 90), q(ae, 100),
                    q(xr, 50), q(yr, 50)))
    return out


def summary_markdown(table: list[dict[str, Any]]) -> str:
    lines = ["| " + " | ".join(SUMMARY_HEAD) + " |", "|" + "---|" * len(SUMMARY_HEAD)]
    for exp, ctrl, n, bad, *nums in summary(table):
        lines.append(f"| {exp} | {ctrl} | {n} | {bad} | " + " | ".join(
            "-" if math.isnan(v) else f"{v:.2f}" for v in nums) + " |")
    return "\n".join(lines) + "\n"


__all__ = ["RUN_COLUMNS", "SUMMARY_HEAD", "cell", "columns", "legend", "read_csv", "rows", "summary",
           "summary_markdown", "write_csv"]
