"""``pumhil compare --figures DIR``: per experiment the figures of every controller overlaid
(``DIR/<experiment>-position.png`` ...) and ``DIR/summary.md`` with the tables ``ours / paper
(ratio)``. compare() returns metrics only, so the figures re-simulate each experiment
(deterministic: the same seed gives the same run and the same numbers)."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pumhil.controllers import registry
from pumhil.ops.report.figures import (
    FIGURE_TITLES,
    figure_error,
    figure_estimates,
    figure_position,
    figure_xy,
    moves_both_axes,
    save,
)
from pumhil.ops.report.rundata import Series, sim_series
from pumhil.ops.report.summary import fmt

if TYPE_CHECKING:
    from pumhil.config import Experiment
    from pumhil.offline.compare import Progress, SimRun

__all__ = ["compare_figures", "compare_summary_md", "experiment_figures"]

#: One simulation to re-run: (experiment file, controller, stage file, --set overrides, latency s).
Job = tuple[str, str, str | None, list[str] | None, float | None]


def _simulate_job(args: Job) -> tuple[str, str, SimRun]:
    """One experiment with one controller, as compare ran it (in a worker process)."""
    from pumhil.config import load_experiment, load_stage
    from pumhil.offline import compare as cmp

    exp_path, controller, stage_path, overrides, latency_s = args
    stage = load_stage(stage_path, overrides)
    exp = load_experiment(exp_path, stage.limits)
    run = cmp.simulate(exp, controller, stage, latency_s=latency_s)
    return exp.name, controller, run


def _simulate_all(work: list[Job], jobs: int, progress: Progress | None = None,
                  label: Callable[[Job], str] | None = None) -> dict[str, dict[str, SimRun]]:
    """Every job's run, ``{experiment: {controller: run}}``; ``jobs`` processes at a time,
    each finished one reported to ``progress`` as ``label(job)``."""
    from pumhil.offline.compare import run_jobs

    results = run_jobs(_simulate_job, work, jobs, progress,
                       label or (lambda w: f"{Path(w[0]).stem} {w[1]}"))
    runs: dict[str, dict[str, SimRun]] = {}
    for name, c, r in results:
        runs.setdefault(name, {})[c] = r
    return runs


def _plain_traj(exp: Experiment) -> dict[str, Any]:
    s = exp.trajectory
    return {"frequency_hz": getattr(s, "frequency_hz", None), "kind": type(s).__name__}


def _subjects(series: list[Series], exp: Experiment) -> tuple[list[Series], tuple[Series, Series] | None]:
    """The series an experiment's figures show, and the pair whose difference they show.

    An experiment with variants is about a variant against what it varies (coupling: ASMC with
    and without coupling adaptation, 2 % apart): drawn beside PID's 30 times larger error, or
    SMC-ESO's, that difference is invisible. The others stay in summary.md's table."""
    if not exp.variants:
        return series, None
    base = {v: registry.info(v).variant_of for v in exp.variants}
    keys = set(base) | {b for b in base.values() if b}
    shown = [s for s in series if s.key in keys]
    if not shown:
        return series, None
    by = {s.key: s for s in shown}
    pairs = [(by[b], by[v]) for v, b in base.items() if b in by and v in by]
    return shown, (pairs[0] if len(pairs) == 1 else None)


def _disturbance(exp: Experiment, series: list[Series]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The experiment's input disturbance per axis, ``{axis: (t_s, volts)}``, over the run."""
    t = max((s.t_s for s in series), key=len)
    out = {}
    for axis in "xy":
        d = getattr(exp.disturbance, axis)
        if d is not None:
            out[axis] = (t, np.array([d.at(float(ti)) for ti in t]))
    return out


def experiment_figures(series: list[Series], exp: Experiment, note: str) -> dict[str, Any]:
    """One experiment's figures, ``{kind: Figure}``: the controllers it is about overlaid
    (:func:`_subjects`), its input disturbance under the errors."""
    name = exp.name
    window = (exp.evaluation.start_s, exp.evaluation.end_s)
    shown, pair = _subjects(series, exp)
    if len(shown) < len(series):
        left = ", ".join(s.label for s in series if s not in shown)
        note = f"{note}; not drawn: {left} (see the table)"
    f: dict[str, Any] = {}
    f["position"] = figure_position(shown, name, window, _plain_traj(exp), note)
    f["error"] = figure_error(shown, name, window, note, difference=pair,
                              disturbance=_disturbance(exp, shown))
    if moves_both_axes(shown):
        f["xy"] = figure_xy(shown, name, window, note)
    fe = figure_estimates(shown, name, note, window)
    if fe is not None:
        f["estimates"] = fe
    return f


def _experiment_figures(series: list[Series], exp: Experiment, note: str, out: Path) -> dict[str, Path]:
    """One experiment's figures saved; ``{kind: path}``."""
    return {kind: save(fig, out / f"{exp.name}-{kind}.png")
            for kind, fig in experiment_figures(series, exp, note).items()}


def compare_figures(doc: dict[str, Any], out_dir: str | Path, stage_path: str | None = None,
                    overrides: list[str] | None = None, latency_s: float | None = None,
                    jobs: int = 2, progress: Progress | None = None) -> dict[str, dict[str, Path]]:
    """Per experiment of ``doc`` (:func:`pumhil.offline.compare.with_paper`): the figures of every
    controller overlaid, and ``summary.md``. Returns ``{experiment: {kind: path}}``.

    ``progress`` (``pumhil.offline.compare.Progress``): one item per re-simulated run
    (``"<experiment> <controller>"``), then one per experiment drawn (``"<experiment> drawn"``)."""
    from pumhil.config import load_experiment, load_stage
    from pumhil.config.schema import to_plain
    from pumhil.offline.tables import markdown_tables

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stage = load_stage(stage_path, overrides)
    exps = {name: load_experiment(name, stage.limits) for name in doc}
    work: list[Job] = [(e.source, c, stage_path, overrides, latency_s) for e in exps.values()
                       for c in doc[e.name]]
    names = {e.source: e.name for e in exps.values()}
    total = len(work) + len(exps)

    def simulated(done: int, _n: int, item: str) -> None:
        if progress is not None:
            progress(done, total, item)

    runs = _simulate_all(work, jobs, simulated, lambda w: f"{names[w[0]]} {w[1]}")
    plain = to_plain(stage)
    lat = stage.simulation.latency_s if latency_s is None else latency_s
    note = f"simulated, latency {lat * 1e6:g} µs"
    made: dict[str, dict[str, Path]] = {}
    for k, (name, e) in enumerate(exps.items(), 1):
        series = [sim_series(runs[name][c], plain) for c in doc[name] if c in runs.get(name, {})]
        if series:
            made[name] = _experiment_figures(series, e, note, out)
        if progress is not None:
            progress(len(work) + k, total, f"{name} drawn")
    (out / "summary.md").write_text(compare_summary_md(doc, exps, made, note, markdown_tables(doc)))
    return made


def _metrics_row(c: str, m: dict[str, Any]) -> str:
    """One controller's row: ours (the paper's) per figure."""
    p = m.get("paper") or {}

    def cell(ax: str, k: str) -> str:
        ours = (m.get(ax) or {}).get(k)
        theirs = ((p or {}).get(ax) or {}).get(k) if p else None
        return fmt(ours) + (f" ({fmt(theirs)})" if theirs is not None else "")

    ae_p = p.get("ae_um") if p else None
    return (f"| {registry.label(c)}{' (unstable)' if m.get('diverged') else ''} | "
            f"{cell('x', 'rms_um')} | {cell('x', 'max_um')} | {cell('y', 'rms_um')} | "
            f"{cell('y', 'max_um')} | {fmt(m.get('ae_um'))}"
            + (f" ({fmt(ae_p)})" if ae_p is not None else "") + " |")


def compare_summary_md(doc: dict[str, Any], exps: dict[str, Experiment], made: dict[str, dict[str, Path]],
                       note: str, table_md: str) -> str:
    """compare's summary.md: the tables, then per experiment its figures and numbers."""
    lines = ["# pumhil compare: the paper's experiments, simulated", "",
             f"Every controller on the simulated stage, in-process ({note}). Each cell is "
             "`ours / paper (ratio)` in µm (⚠: ratio outside ±35 %); eq (33) over each "
             "experiment's evaluation window.", "", table_md.rstrip("\n"), ""]
    for name, figs in made.items():
        e = exps[name]
        lines += [f"## {name}", ""]
        if e.description:
            lines += [e.description, ""]
        lines += [f"Evaluation window t ≥ {e.evaluation.start_s:g} s.", ""]
        lines += ["| controller | X μe | X Me | Y μe | Y Me | Ae |", "|---|---:|---:|---:|---:|---:|"]
        lines += [_metrics_row(c, m) for c, m in doc.get(name, {}).items()]
        lines += ["", "ours (paper), µm.", ""]
        for kind, path in figs.items():
            lines += [f"![{name}: {FIGURE_TITLES[kind]}]({path.name})", ""]
    return "\n".join(lines).rstrip("\n") + "\n"
