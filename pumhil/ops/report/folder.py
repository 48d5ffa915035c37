"""``pumhil report RUN_DIR``: a run folder's figures and summary.md (also at the end of every
``pumhil run`` unless ``--no-report``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from pumhil.ops.report.figures import (
    FIGURE_TITLES,
    figure_error,
    figure_estimates,
    figure_position,
    figure_timing,
    figure_xy,
    moves_both_axes,
    save,
)
from pumhil.ops.report.rundata import RunData, Series, load_run, run_series
from pumhil.ops.report.summary import run_summary_md

__all__ = ["report_run", "main"]


def report_run(run_dir: str | Path, out_dir: str | Path | None = None) -> dict[str, Path]:
    """Figures and summary.md of a run folder; returns ``{kind: path}`` (summary included)."""
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir else run.path
    out.mkdir(parents=True, exist_ok=True)
    s = run_series(run)
    status = run.metrics.get("status")
    note = run.mode + (f"; {status}: {(run.metrics.get('stop') or {}).get('reason', '?')}"
                       if status and status != "ok" else "")
    # in the order summary.md shows them
    figs = _tracking_figures(run, s, note, out)
    if len(run.data) and "lateness_us" in run.columns:
        figs["timing"] = save(_timing_figure(run, note), out / "timing.png")
    if s.estimates:
        fe = figure_estimates([s], run.experiment, note, window=run.evaluation)
        if fe is not None:
            figs["estimates"] = save(fe, out / "estimates.png")
    md = run_summary_md(run, {FIGURE_TITLES[k]: p for k, p in figs.items()})
    (out / "summary.md").write_text(md)
    figs["summary"] = out / "summary.md"
    return figs


def _tracking_figures(run: RunData, s: Series, note: str, out: Path) -> dict[str, Path]:
    """Position, error and XY path (when both axes move) of the experiment phase."""
    exp, window = run.experiment, run.evaluation
    figs: dict[str, Path] = {}
    if len(s.t_s):
        figs["position"] = save(figure_position([s], exp, window, run.trajectory, note), out / "position.png")
        figs["error"] = save(figure_error([s], exp, window, note), out / "error.png")
        if moves_both_axes([s]):
            figs["xy"] = save(figure_xy([s], exp, window, note), out / "xy.png")
    return figs


def _timing_figure(run: RunData, note: str) -> Any:
    """The lateness and host-time histograms, the stage's late threshold marked."""
    thr = (run.config.get("stage") or {}).get("safety", {}).get("late_threshold_s")
    lockstep = bool((run.metrics.get("timing") or {}).get("lockstep"))
    tnote = (note.replace("lockstep", "lockstep: no deadlines, the lateness is the loop's own delay", 1)
             if lockstep else note)
    return figure_timing(run.col("lateness_us"), run.col("host_us"), run.experiment, run.controller,
                         tnote, None if thr is None else thr * 1e6)


def main(args: argparse.Namespace) -> int:
    """``pumhil report RUN_DIR [--out DIR]``."""
    try:
        made = report_run(args.run_dir, getattr(args, "out", None))
    except FileNotFoundError as exc:
        print(f"pumhil report: error: {exc}", file=sys.stderr)
        return 2
    for p in made.values():
        print(f"wrote {p}")
    return 0
