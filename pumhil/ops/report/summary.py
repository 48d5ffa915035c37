"""A run folder's ``summary.md``: eq (33) in the paper's layout (with the paper's numbers
where the experiment has them), the stop reason, timing and bus figures, the figures."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pumhil.controllers import registry
from pumhil.ops.report.rundata import RunData

__all__ = ["run_summary_md", "metrics_table", "fmt"]

_TABLE_NAMES = {"table1_circle": "Table 1", "table2_triangle": "Table 2",
                "table3_robustness": "Table 3", "table4_specified_motion": "Table 4",
                "section51_coupling": "section 5.1"}


def fmt(v: Any, digits: int = 2, unit: str = "") -> str:
    """A number for a table cell; — for none (or not finite)."""
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return f"{v}{unit}"
    return f"{float(v):.{digits}f}{unit}"


def _paper_for(run: RunData) -> dict[str, Any] | None:
    """The paper's metrics for the run's experiment and controller, if it has them."""
    p = (run.config.get("experiment") or {}).get("paper")
    if not p:
        return None
    try:
        from pumhil.offline.paper import paper_cell

        return paper_cell(p["table"], p.get("key")).get(run.controller)
    except Exception:  # noqa: BLE001 - no paper figures is not worth failing the report for
        return None


def metrics_table(m: dict[str, Any], paper: dict[str, Any] | None = None) -> list[str]:
    """Eq (33) in the paper's layout: rows µe, Me, Ae; columns X, Y (and the paper's)."""

    def g(d: dict[str, Any] | None, ax: str | None, k: str) -> Any:
        if d is None:
            return None
        a = d.get(ax) if ax else d
        return None if a is None else a.get(k)

    head = "| Errors (µm) | X | Y |"
    sep = "|---|---:|---:|"
    if paper:
        head = "| Errors (µm) | X | Y | paper X | paper Y |"
        sep = "|---|---:|---:|---:|---:|"
    rows = [head, sep]
    for label, k in (("μe (RMS)", "rms_um"), ("Me (max)", "max_um")):
        cells = [fmt(g(m, "x", k)), fmt(g(m, "y", k))]
        if paper:
            cells += [fmt(g(paper, "x", k)), fmt(g(paper, "y", k))]
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    cells = [fmt(m.get("ae_um")), ""]
    if paper:
        cells += [fmt(paper.get("ae_um")), ""]
    rows.append("| Ae (average composite) | " + " | ".join(cells) + " |")
    return rows


def run_summary_md(run: RunData, figures: dict[str, Path]) -> str:
    """summary.md of a run; ``figures``: {title: path} (the PNGs sit next to it)."""
    lines = _status_lines(run) + _tracking_lines(run) + _timing_lines(run.metrics.get("timing") or {})
    lines += _bus_lines(run.metrics.get("bus") or {})
    rec = run.metrics.get("records") or {}
    if rec:
        lines += ["", f"Records: {rec.get('written', 0)} written, {rec.get('dropped', 0)} dropped."]
    for w in run.metrics.get("warnings") or []:
        lines.append(f"\nWarning: {w}")
    if figures:
        lines += ["", "## Figures", ""]
        for title, path in figures.items():
            lines += [f"### {title}", "", f"![{title}]({path.name})", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


def _status_lines(run: RunData) -> list[str]:
    """The title, the experiment's description, the status and the stop reason."""
    m = run.metrics
    lines = [f"# {run.experiment} — {registry.label(run.controller)} ({run.mode or 'run'})", ""]
    if run.description:
        lines += [run.description, ""]
    return lines + [f"**Status: {m.get('status', '?')}** (exit code {m.get('exit_code', '?')})", "",
                    f"Stop reason: {m.get('stop_reason') or 'none (the experiment ran to its end)'}", ""]


def _tracking_lines(run: RunData) -> list[str]:
    """Eq (33) over the evaluation window, the paper's numbers beside ours where it has them."""
    m = run.metrics
    ev = m.get("evaluation") or {}
    start, end = run.evaluation
    lines = ["## Tracking, eq (33)", "",
             f"Evaluation window t ≥ {start:g} s" + (f" and < {end:g} s" if end is not None else "")
             + f", {ev.get('n_samples', 0)} samples."
             + (f" {ev['note']}." if ev.get("note") else ""), ""]
    paper = _paper_for(run)
    lines += metrics_table(m, paper)
    if paper:
        p = (run.config.get("experiment") or {}).get("paper") or {}
        table = p.get("table")
        lines += ["", f"Paper: {_TABLE_NAMES.get(str(table), table)}"
                  + (f", {p.get('key')} Hz" if p.get("key") else "")
                  + f", {registry.label(run.controller)} (Ming et al. 2021)."]
    return lines


def _timing_lines(t: dict[str, Any]) -> list[str]:
    """Cycles, lateness and host-time percentiles, overruns (metrics.json's ``timing``)."""
    if not t:
        return []
    lat, host = t.get("lateness_us") or {}, t.get("host_us") or {}
    return ["", "## Timing", "",
            f"{t.get('cycles', 0)} cycles ({t.get('experiment_cycles', 0)} in the experiment), "
            f"wall time {fmt(t.get('wall_s'), 2, ' s')}"
            + (", lockstep (no deadlines: lateness is not meaningful)" if t.get("lockstep") else "")
            + ".", "",
            "| µs | p50 | p99 | p99.9 | max |", "|---|---:|---:|---:|---:|",
            f"| cycle lateness (SYNC − deadline) | {fmt(lat.get('p50'))} | {fmt(lat.get('p99'))} | "
            f"{fmt(lat.get('p99_9'))} | {fmt(lat.get('max'))} |",
            f"| host time (last TPDO → RPDOs) | {fmt(host.get('p50'))} | {fmt(host.get('p99'))} | | "
            f"{fmt(host.get('max'))} |", "",
            f"Overruns: {t.get('overruns', 0)} ({fmt(100 * (t.get('overrun_share') or 0.0), 3)} %); "
            f"cycles with a missing sample: {t.get('missing_sample_cycles', 0)}."]


def _bus_lines(b: dict[str, Any]) -> list[str]:
    """Frames, errors, bit rate and load (metrics.json's ``bus``)."""
    if not b:
        return []

    def pct(v: float | None) -> str:
        return fmt(None if v is None else 100 * v, 1) + (" %" if v is not None else "")

    lines = ["", "## Bus", "",
             "| frames sent | frames received | errors | late TPDOs | bit rate | load, measured "
             "| load, worst-case estimate |",
             "|---:|---:|---:|---:|---:|---:|---:|",
             f"| {b.get('frames_sent', 0)} | {b.get('frames_received', 0)} | {b.get('errors', 0)} | "
             f"{b.get('late_tpdos', 0)} | {fmt((b.get('bitrate') or 0) / 1e6, 3)} Mbit/s | "
             f"{pct(b.get('load_measured'))} | {pct(b.get('load_estimate'))} |"]
    if b.get("last_error"):
        lines += ["", f"Last bus error: {b['last_error']}"]
    return lines
