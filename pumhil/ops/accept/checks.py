"""Checks more than one step kind makes on a run: its exit code, the experiment metrics, the
thresholds of the step's own metrics, and after a stop, that it stopped safely."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pumhil.exitcodes import EXIT_BUS_FAILURE
from pumhil.ops.accept.metrics import EXPERIMENT_METRICS, as_float, dig
from pumhil.ops.accept.model import Check, Step, Threshold
from pumhil.ops.accept.runner import BusFailure, RunResult

__all__ = ["exit_check", "experiment_checks", "threshold_check", "read_records", "stopped_safely"]

#: records.csv's column index by name, and its rows
Records = tuple[dict[str, int], Any]


def exit_check(step: Step, res: RunResult, expect: int = 0) -> None:
    """The run's exit code is ``expect``. A bus failure nobody expected ends the script."""
    reason = res.metrics.get("stop_reason") or ""
    ok = res.exit_code == expect
    step.checks.append(Check("exit code", res.exit_code, f"== {expect}", ok,
                             note=reason if not ok and reason else ""))
    if not ok and res.exit_code == EXIT_BUS_FAILURE and expect != EXIT_BUS_FAILURE:
        step.status = "error"
        step.reason = f"bus failure: {reason or 'see ' + str(res.out)}"
        raise BusFailure(step.reason)


def experiment_checks(step: Step, metrics: dict[str, Any]) -> None:
    """The step's thresholds on metrics.json's experiment metrics (the others are the step's)."""
    for metric, th in step.thresholds.items():
        if metric in EXPERIMENT_METRICS:
            path, unit, _ = EXPERIMENT_METRICS[metric]
            step.checks.append(threshold_check(metric, th, dig(metrics, path), unit))


def threshold_check(metric: str, th: Threshold, value: Any, unit: str, note: str = "") -> Check:
    """``value`` of ``metric`` against its threshold (not measured: n/a, failed)."""
    v = as_float(value)
    return Check(metric, v, th.text(unit), th.passes(v), unit, note)


def read_records(out: Path) -> Records:
    """A run's records.csv: ``({column: index}, rows)``."""
    from pumhil.ops.recorder import load_records

    cols, d = load_records(out / "records.csv")
    return {n: i for i, n in enumerate(cols)}, d


def stopped_safely(step: Step, res: RunResult) -> None:
    """After a stop: commands 0 V with the disable controlword from the trip on, every cycle
    recorded, none dropped."""
    c, d = read_records(res.out)
    m = res.metrics
    after = d[d[:, c["safety"]] != 0]
    zero = bool(len(after)) and bool((after[:, c["u_x_v"]] == 0).all()
                                     and (after[:, c["u_y_v"]] == 0).all()
                                     and (after[:, c["cw_x"]] == 0).all()
                                     and (after[:, c["cw_y"]] == 0).all())
    step.checks.append(Check("commands after the stop", "0 V, disable" if zero else "not zero",
                             "0 V, disable", zero))
    cycles = d[:, c["cycle"]]
    complete = (len(d) == m.get("timing", {}).get("cycles") and len(d) > 0
                and bool((np.diff(cycles) == 1).all()) and m.get("records", {}).get("dropped") == 0)
    step.checks.append(Check("records", f"{len(d)} cycles", "every cycle, none dropped",
                             complete))
