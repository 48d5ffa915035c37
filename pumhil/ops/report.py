"""Figures and a markdown summary of a run folder, or of ``pumhil compare``'s simulations.

``pumhil report RUN_DIR`` (also at the end of every ``pumhil run`` unless ``--no-report``)
writes into ``RUN_DIR`` (or ``--out``):

============== ==========================================================================
position.png   reference and measured position per axis vs time (paper Figs. 6/7, 9, 12/13);
               right column: the last two periods of a periodic reference, enlarged
error.png      tracking error per axis vs time, µm, the evaluation window of eq (33) shaded
xy.png         the XY path, reference vs measured, equal aspect (Figs. 8, 14), and the same
               path with the error magnified; only when both axes move
timing.png     histograms of the cycle lateness and the host time (log counts)
estimates.png  the controller's adaptive estimates over time (``tel_theta_*``; SMC-ESO: the
               observer's lumped disturbance ``tel_a_hat_*``) with their initial values
summary.md     eq (33) in the paper's layout (µe, Me per axis, Ae), the paper's numbers where
               the experiment has them, the stop reason, timing and bus figures, the figures
============== ==========================================================================

``pumhil compare --figures DIR`` writes the same kinds of figures per experiment, every
controller overlaid (``DIR/<experiment>-position.png`` ...), and ``DIR/summary.md`` with the
tables ``ours / paper (ratio)``. compare() returns metrics only, so the figures re-simulate
each experiment (deterministic: the same seed gives the same run and the same numbers).

Headless: the figures use matplotlib's object API on the Agg canvas (no pyplot, no display,
no global figure state).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pumhil.controllers import registry
from pumhil.controllers.telemetry import estimate_label
from pumhil.controllers.telemetry import initial_estimates as _initial_estimates
from pumhil.controllers.telemetry import is_estimate as _is_estimate

__all__ = ["Series", "RunData", "load_run", "run_series", "report_run", "compare_figures",
           "figure_position", "figure_error", "figure_xy", "figure_timing", "figure_estimates",
           "estimate_label", "LABEL", "COLOURS", "main"]

#: Display names and colours of the built-ins (any controller's: ``registry.label``/``colour``).
LABEL = {n: registry.label(n) for n in registry.builtin_names()}
COLOURS = {n: registry.colour(n) for n in registry.builtin_names()}
EXPERIMENT_PHASE = 2
DPI = 120


# --------------------------------------------------------------------------- data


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
    metrics: dict
    config: dict

    def col(self, name: str) -> np.ndarray:
        return self.data[:, self.columns.index(name)]

    @property
    def experiment(self) -> str:
        return (self.config.get("experiment") or {}).get("name") or self.metrics.get(
            "experiment", "?")

    @property
    def controller(self) -> str:
        return self.config.get("controller") or self.metrics.get("controller", "?")

    @property
    def mode(self) -> str:
        return self.config.get("mode") or self.metrics.get("mode", "")

    @property
    def description(self) -> str:
        return (self.config.get("experiment") or {}).get("description", "")

    @property
    def trajectory(self) -> dict:
        return (self.config.get("experiment") or {}).get("trajectory") or {}

    @property
    def evaluation(self) -> tuple[float, float | None]:
        ev = self.metrics.get("evaluation") or (self.config.get("experiment") or {}).get(
            "evaluation") or {}
        return float(ev.get("start_s") or 0.0), ev.get("end_s")


def load_run(run_dir: str | Path) -> RunData:
    """records.csv, metrics.json and config.yaml of a run folder (records may be empty)."""
    p = Path(run_dir)
    rec = p / "records.csv"
    if not rec.exists():
        raise FileNotFoundError(f"{p}: no records.csv (is this a pumhil run folder?)")
    with open(rec, encoding="ascii") as f:
        header = tuple(f.readline().strip().split(","))
    import warnings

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


def _stage(plain: dict | None):
    """The StageConfig a run folder's config.yaml carries (else the default stage file)."""
    from pumhil.config import StageConfig, load_stage
    from pumhil.config.schema import build

    if plain:
        try:
            return build(StageConfig, plain, "config.yaml", "stage")
        except Exception:  # noqa: BLE001 - an older or edited folder: fall back
            pass
    return load_stage(None)


def initial_estimates(controller: str, stage_plain: dict | None = None) -> dict[str, float]:
    """The estimates' initial values for a run folder's stage config."""
    return _initial_estimates(controller, _stage(stage_plain))


def run_series(run: RunData) -> Series:
    """The experiment phase of a run as a :class:`Series`."""
    if "phase" not in run.columns or not len(run.data):
        return Series(run.controller, np.empty(0), np.empty((0, 2)), np.empty((0, 2)))
    m = run.col("phase") == EXPERIMENT_PHASE
    t = run.col("t_s")[m]
    ref = np.column_stack((run.col("ref_x_mm")[m], run.col("ref_y_mm")[m]))
    pos = np.column_stack((run.col("pos_x_mm")[m], run.col("pos_y_mm")[m]))
    est = {c[4:]: run.col(c)[m] for c in run.columns if c.startswith("tel_") and _is_estimate(c[4:])}
    initial = initial_estimates(run.controller, run.config.get("stage")) if est else {}
    return Series(run.controller, t, ref, pos, est, initial)


def sim_series(sim, stage_plain: dict | None = None) -> Series:
    """A :class:`pumhil.offline.compare.SimRun` as a :class:`Series`."""
    est = {k: np.asarray(v) for k, v in sim.telemetry.items() if _is_estimate(k)}
    initial = initial_estimates(sim.controller, stage_plain) if est else {}
    return Series(sim.controller, np.asarray(sim.t_s), np.asarray(sim.ref_mm), np.asarray(sim.pos_mm),
                  est, initial, bool(sim.diverged))


# --------------------------------------------------------------------------- figures

def _figure(w: float, h: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=DPI, layout="constrained")


def _save(fig, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path


def _zoom_window(traj: dict, t: np.ndarray, eval_end: float | None) -> tuple[float, float] | None:
    """The last two periods of a periodic reference (None for aperiodic ones)."""
    f = traj.get("frequency_hz")
    if not f or not len(t):
        return None
    end = float(np.nanmax(t)) if eval_end is None else min(float(eval_end), float(np.nanmax(t)))
    span = 2.0 / float(f)
    if span >= 0.5 * (end - float(np.nanmin(t))):
        return None
    return end - span, end


def _shade(ax, window: tuple[float, float | None], t_max: float) -> None:
    start, end = window
    end = t_max if end is None else end
    if end > start:
        ax.axvspan(start, end, color="0.92", zorder=0, lw=0)


def _heading(experiment: str, what: str, controllers: str, note: str = "") -> str:
    return f"{experiment} — {controllers}: {what}" + (f" ({note})" if note else "")


def figure_position(series: list[Series], experiment: str, window: tuple[float, float | None],
                    traj: dict, note: str = ""):
    """Reference and measured position per axis vs time; a zoom column for periodic refs."""
    t_all = np.concatenate([s.t_s for s in series]) if series else np.empty(0)
    zoom = _zoom_window(traj, t_all, window[1])
    ncols = 2 if zoom else 1
    fig = _figure(12 if zoom else 9, 6.5)
    axes = fig.subplots(2, ncols, squeeze=False, sharex="col")
    names = ", ".join(s.label for s in series)
    fig.suptitle(_heading(experiment, "reference and measured position", names, note))
    ref_s = series[0] if series else None
    for row, axis in enumerate("xy"):
        # an axis that holds still: micrometres, or the plot is all quantisation steps in mm
        span = float(np.ptp(ref_s.ref_mm[:, row])) if ref_s is not None and len(ref_s.t_s) else 0.0
        k, unit = (1000.0, "µm") if span < 0.01 else (1.0, "mm")
        for col in range(ncols):
            ax = axes[row][col]
            for s in series:
                t = s.t_s
                m = slice(None) if col == 0 or zoom is None else (t >= zoom[0]) & (t <= zoom[1])
                ax.plot(t[m], k * s.pos_mm[m, row], color=s.colour, lw=1.0,
                        label=f"{s.label} measured")
            if ref_s is not None:
                t = ref_s.t_s
                m = slice(None) if col == 0 or zoom is None else (t >= zoom[0]) & (t <= zoom[1])
                ax.plot(t[m], k * ref_s.ref_mm[m, row], color="0.55", lw=2.6, label="reference",
                        zorder=1)
            if col == 0:
                _shade(ax, window, float(np.nanmax(t_all)) if len(t_all) else 0.0)
                ax.set_ylabel(f"{axis.upper()} position ({unit})"
                              + ("\n(the reference holds still)" if unit == "µm" else ""))
            ax.grid(True, alpha=0.3)
            if row == 1:
                ax.set_xlabel("time t (s)")
            if row == 0:
                ax.set_title("whole experiment (grey: evaluation window)" if col == 0 or zoom is None
                             else f"last two periods, {zoom[0]:.2f}–{zoom[1]:.2f} s", fontsize=10)
    h, lab = axes[0][0].get_legend_handles_labels()
    fig.legend(h, lab, loc="outside lower center", ncols=len(lab), fontsize=9, frameon=False)
    return fig


def figure_error(series: list[Series], experiment: str, window: tuple[float, float | None],
                 note: str = ""):
    """Tracking error per axis vs time (µm), with each series' eq (33) figures in the legend."""
    from pumhil.motion.metrics import window_mask

    fig = _figure(10, 6.5)
    axes = fig.subplots(2, 1, sharex=True)
    names = ", ".join(s.label for s in series)
    fig.suptitle(_heading(experiment, "tracking error", names, note))
    t_max = max((float(np.nanmax(s.t_s)) for s in series if len(s.t_s)), default=0.0)
    for row, axis in enumerate("xy"):
        ax = axes[row]
        _shade(ax, window, t_max)
        for s in series:
            e = s.err_um[:, row]
            m = window_mask(s.t_s, window[0], window[1]) & np.isfinite(e)
            if m.any():
                rms, mx = float(np.sqrt(np.mean(e[m] ** 2))), float(np.max(np.abs(e[m])))
                lab = f"{s.label}: µe {rms:.2f} µm, Me {mx:.2f} µm"
            else:
                lab = f"{s.label} (no samples in the window)"
            ax.plot(s.t_s, e, color=s.colour, lw=0.8, label=lab)
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set_ylabel(f"{axis.upper()} error ${axis}-{axis}_d$ (µm)")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        # the fade-in transient can dwarf the steady error: scale to the evaluation window
        vals = [s.err_um[window_mask(s.t_s, window[0], window[1]), row] for s in series]
        vals = [v[np.isfinite(v)] for v in vals if len(v)]
        vals = [v for v in vals if len(v)]
        if vals:
            lim = max(float(np.max(np.abs(v))) for v in vals)
            if math.isfinite(lim) and lim > 0:
                ax.set_ylim(-1.6 * lim, 1.6 * lim)
    axes[0].set_title(f"grey: evaluation window of eq (33), t ≥ {window[0]:g} s; y range fitted to it",
                      fontsize=10)
    axes[1].set_xlabel("time t (s)")
    return fig


def moves_both_axes(series: list[Series]) -> bool:
    for s in series:
        if len(s.ref_mm) and np.all(np.ptp(s.ref_mm, axis=0) > 1e-3):
            return True
    return False


def figure_xy(series: list[Series], experiment: str, window: tuple[float, float | None],
              note: str = ""):
    """XY path over the evaluation window: reference vs measured (equal aspect), and the
    measured path with its error magnified so that it is visible at the path's scale."""
    from pumhil.motion.metrics import window_mask

    fig = _figure(12, 6)
    a1, a2 = fig.subplots(1, 2)
    names = ", ".join(s.label for s in series)
    fig.suptitle(_heading(experiment, "XY path", names, note))
    ref = series[0]
    mr = window_mask(ref.t_s, window[0], window[1])
    if not mr.any():
        mr = np.ones(len(ref.t_s), bool)
    span = float(np.max(np.ptp(ref.ref_mm[mr], axis=0))) if mr.any() else 1.0
    emax = 0.0
    for s in series:
        m = window_mask(s.t_s, window[0], window[1])
        if not m.any():
            m = np.ones(len(s.t_s), bool)
        e = s.pos_mm[m] - s.ref_mm[m]
        if len(e) and np.isfinite(e).any():
            emax = max(emax, float(np.nanmax(np.hypot(e[:, 0], e[:, 1]))))
    k = _magnification(span, emax)
    for ax in (a1, a2):
        ax.plot(ref.ref_mm[mr, 0], ref.ref_mm[mr, 1], color="black", ls="--", lw=1.0,
                label="reference", zorder=5)
    for s in series:
        m = window_mask(s.t_s, window[0], window[1])
        if not m.any():
            m = np.ones(len(s.t_s), bool)
        a1.plot(s.pos_mm[m, 0], s.pos_mm[m, 1], color=s.colour, lw=0.9, label=f"{s.label} measured")
        mag = s.ref_mm[m] + k * (s.pos_mm[m] - s.ref_mm[m])
        a2.plot(mag[:, 0], mag[:, 1], color=s.colour, lw=0.8, label=f"{s.label}, error ×{k:g}")
    for ax, title in ((a1, "reference vs measured"),
                      (a2, f"error magnified ×{k:g} (largest error {emax * 1000:.1f} µm)")):
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("X position (mm)")
        ax.set_ylabel("Y position (mm)")
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    return fig


def _magnification(span_mm: float, err_mm: float) -> float:
    """A round factor that makes the largest error about a tenth of the path's size."""
    if not (err_mm > 0 and span_mm > 0):
        return 1.0
    k = 0.1 * span_mm / err_mm
    if k <= 1.0:
        return 1.0
    p = 10 ** math.floor(math.log10(k))
    for m in (5, 2, 1):
        if m * p <= k:
            return float(m * p)
    return float(p)


def figure_timing(lateness_us: np.ndarray, host_us: np.ndarray, experiment: str, controller: str,
                  note: str = "", late_threshold_us: float | None = None):
    """Histograms of the cycle lateness (SYNC sent − deadline) and the host time (last TPDO
    received → both RPDOs sent), counts on a log axis."""
    fig = _figure(12, 4.8)
    axes = fig.subplots(1, 2)
    fig.suptitle(_heading(experiment, "loop timing", registry.label(controller), note))
    for ax, v, what in ((axes[0], lateness_us, "cycle lateness: SYNC sent − deadline (µs)"),
                        (axes[1], host_us, "host time: last TPDO in → both RPDOs out (µs)")):
        v = np.asarray(v, dtype=float)
        v = v[np.isfinite(v)]
        ax.set_xlabel(what)
        ax.set_ylabel("cycles (log scale)")
        ax.grid(True, which="both", alpha=0.3)
        if not len(v):
            ax.text(0.5, 0.5, "no samples", transform=ax.transAxes, ha="center")
            continue
        hi = float(np.max(v))
        lo = min(0.0, float(np.min(v)))
        bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 80)
        ax.hist(v, bins=bins, color="tab:blue", alpha=0.8, label=f"{len(v)} cycles")
        ax.set_yscale("log")
        p50, p99 = np.percentile(v, (50, 99))
        ax.axvline(p50, color="tab:green", ls="--", lw=1, label=f"p50 {p50:.1f} µs")
        ax.axvline(p99, color="tab:orange", ls="--", lw=1, label=f"p99 {p99:.1f} µs")
        ax.axvline(hi, color="tab:red", ls=":", lw=1, label=f"max {hi:.1f} µs")
        if ax is axes[0] and late_threshold_us and late_threshold_us <= 1.2 * hi:
            ax.axvline(late_threshold_us, color="black", lw=1,
                       label=f"late threshold {late_threshold_us:.0f} µs")
        ax.legend(loc="upper right", fontsize=8)
    return fig


def _estimate_axis(name: str) -> str:
    rest = name[len("a_hat_"):] if name.startswith("a_hat_") else name[len("theta_"):]
    return rest.split("_", 1)[0]


def figure_estimates(series: list[Series], experiment: str, note: str = ""):
    """Each adaptive estimate over time, one panel each (a column per axis), initial value
    dashed."""
    names: list[str] = []
    for s in series:
        for n in s.estimates:
            if n not in names:
                names.append(n)
    if not names:
        return None
    cols = sorted({_estimate_axis(n) for n in names})
    per = {a: [n for n in names if _estimate_axis(n) == a] for a in cols}
    nrows = max(len(v) for v in per.values())
    ncols = len(cols)
    fig = _figure(6 * ncols if ncols > 1 else 9, 1.9 * nrows + 1.2)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True)
    with_est = [s for s in series if s.estimates]
    fig.suptitle(_heading(experiment, "adaptive estimates", ", ".join(s.label for s in with_est), note))
    eq = {"x": "θ_x, eq (20)", "y": "θ_y, eq (18)"}
    for j, a in enumerate(cols):
        for i in range(nrows):
            ax = axes[i][j]
            if i >= len(per[a]):
                ax.set_visible(False)
                continue
            n = per[a][i]
            inits = {s.initial[n] for s in with_est if n in s.estimates and n in s.initial}
            for s in with_est:
                if n in s.estimates:
                    ax.plot(s.t_s, s.estimates[n], color=s.colour, lw=1.0, label=s.label)
                    if n in s.initial and len(inits) > 1:
                        ax.axhline(s.initial[n], color=s.colour, ls="--", lw=0.8,
                                   label=f"{s.label} initial {s.initial[n]:g}")
            if len(inits) == 1:
                v = inits.pop()
                ax.axhline(v, color="black", ls="--", lw=0.8, label=f"initial {v:g}")
            ax.set_ylabel(estimate_label(n), fontsize=8)
            ax.grid(True, alpha=0.3)
            ax.legend(loc="best", fontsize=7)
            if i == 0:
                ax.set_title(f"{a.upper()} axis" + (f" ({eq[a]})" if per[a][0].startswith("theta_")
                                                    and a in eq else ""), fontsize=10)
            if i == len(per[a]) - 1:
                ax.set_xlabel("time t (s)")
                ax.tick_params(labelbottom=True)
    return fig


# --------------------------------------------------------------------------- run report


def _f(v: Any, digits: int = 2, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return f"{v}{unit}"
    return f"{float(v):.{digits}f}{unit}"


def _paper_for(run: RunData) -> dict | None:
    p = (run.config.get("experiment") or {}).get("paper")
    if not p:
        return None
    try:
        from pumhil.offline.paper import paper_cell

        return paper_cell(p["table"], p.get("key")).get(run.controller)
    except Exception:  # noqa: BLE001
        return None


def metrics_table(m: dict, paper: dict | None = None) -> list[str]:
    """Eq (33) in the paper's layout: rows µe, Me, Ae; columns X, Y (and the paper's)."""

    def g(d, ax, k):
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
        cells = [_f(g(m, "x", k)), _f(g(m, "y", k))]
        if paper:
            cells += [_f(g(paper, "x", k)), _f(g(paper, "y", k))]
        rows.append(f"| {label} | " + " | ".join(cells) + " |")
    cells = [_f(m.get("ae_um")), ""]
    if paper:
        cells += [_f(paper.get("ae_um")), ""]
    rows.append("| Ae (average composite) | " + " | ".join(cells) + " |")
    return rows


_TABLE_NAMES = {"table1_circle": "Table 1", "table2_triangle": "Table 2",
                "table3_robustness": "Table 3", "table4_specified_motion": "Table 4",
                "section51_coupling": "section 5.1"}


def run_summary_md(run: RunData, figures: dict[str, Path]) -> str:
    m = run.metrics
    ctrl = registry.label(run.controller)
    lines = [f"# {run.experiment} — {ctrl} ({run.mode or 'run'})", ""]
    if run.description:
        lines += [run.description, ""]
    status = m.get("status", "?")
    lines.append(f"**Status: {status}** (exit code {m.get('exit_code', '?')})")
    lines.append("")
    lines.append(f"Stop reason: {m.get('stop_reason') or 'none (the experiment ran to its end)'}")
    lines.append("")
    ev = m.get("evaluation") or {}
    start, end = run.evaluation
    lines += ["## Tracking, eq (33)", "",
              f"Evaluation window t ≥ {start:g} s" + (f" and < {end:g} s" if end is not None else "")
              + f", {ev.get('n_samples', 0)} samples."
              + (f" {ev['note']}." if ev.get("note") else ""), ""]
    paper = _paper_for(run)
    lines += metrics_table(m, paper)
    if paper:
        p = (run.config.get("experiment") or {}).get("paper") or {}
        table = p.get("table")
        lines += ["", f"Paper: {_TABLE_NAMES.get(table, table) if isinstance(table, str) else table}"
                  + (f", {p.get('key')} Hz" if p.get("key") else "") + f", {ctrl} (Ming et al. 2021)."]
    t = m.get("timing") or {}
    if t:
        lat, host = t.get("lateness_us") or {}, t.get("host_us") or {}
        lines += ["", "## Timing", "",
                  f"{t.get('cycles', 0)} cycles ({t.get('experiment_cycles', 0)} in the experiment), "
                  f"wall time {_f(t.get('wall_s'), 2, ' s')}"
                  + (", lockstep (no deadlines: lateness is not meaningful)" if t.get("lockstep") else "")
                  + ".", "",
                  "| µs | p50 | p99 | p99.9 | max |", "|---|---:|---:|---:|---:|",
                  f"| cycle lateness (SYNC − deadline) | {_f(lat.get('p50'))} | {_f(lat.get('p99'))} | "
                  f"{_f(lat.get('p99_9'))} | {_f(lat.get('max'))} |",
                  f"| host time (last TPDO → RPDOs) | {_f(host.get('p50'))} | {_f(host.get('p99'))} | | "
                  f"{_f(host.get('max'))} |", "",
                  f"Overruns: {t.get('overruns', 0)} ({_f(100 * (t.get('overrun_share') or 0.0), 3)} %); "
                  f"cycles with a missing sample: {t.get('missing_sample_cycles', 0)}."]
    b = m.get("bus") or {}
    if b:
        def pct(v):
            return _f(None if v is None else 100 * v, 1) + (" %" if v is not None else "")

        lines += ["", "## Bus", "",
                  "| frames sent | frames received | errors | late TPDOs | bit rate | load, measured "
                  "| load, worst-case estimate |",
                  "|---:|---:|---:|---:|---:|---:|---:|",
                  f"| {b.get('frames_sent', 0)} | {b.get('frames_received', 0)} | {b.get('errors', 0)} | "
                  f"{b.get('late_tpdos', 0)} | {_f((b.get('bitrate') or 0) / 1e6, 3)} Mbit/s | "
                  f"{pct(b.get('load_measured'))} | {pct(b.get('load_estimate'))} |"]
        if b.get("last_error"):
            lines += ["", f"Last bus error: {b['last_error']}"]
    rec = m.get("records") or {}
    if rec:
        lines += ["", f"Records: {rec.get('written', 0)} written, {rec.get('dropped', 0)} dropped."]
    for w in m.get("warnings") or []:
        lines.append(f"\nWarning: {w}")
    if figures:
        lines += ["", "## Figures", ""]
        for title, path in figures.items():
            lines += [f"### {title}", "", f"![{title}]({path.name})", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


FIGURE_TITLES = {"position": "Reference and position", "error": "Tracking error",
                 "xy": "XY path", "timing": "Loop timing", "estimates": "Adaptive estimates"}


def report_run(run_dir: str | Path, out_dir: str | Path | None = None) -> dict[str, Path]:
    """Figures and summary.md of a run folder; returns ``{kind: path}`` (summary included)."""
    run = load_run(run_dir)
    out = Path(out_dir) if out_dir else run.path
    out.mkdir(parents=True, exist_ok=True)
    s = run_series(run)
    window = run.evaluation
    status = run.metrics.get("status")
    note = run.mode + (f"; {status}: {(run.metrics.get('stop') or {}).get('reason', '?')}"
                       if status and status != "ok" else "")
    exp, traj = run.experiment, run.trajectory
    figs: dict[str, Path] = {}
    if len(s.t_s):
        figs["position"] = _save(figure_position([s], exp, window, traj, note), out / "position.png")
        figs["error"] = _save(figure_error([s], exp, window, note), out / "error.png")
        if moves_both_axes([s]):
            figs["xy"] = _save(figure_xy([s], exp, window, note), out / "xy.png")
    if len(run.data) and "lateness_us" in run.columns:
        thr = (run.config.get("stage") or {}).get("safety", {}).get("late_threshold_s")
        lockstep = bool((run.metrics.get("timing") or {}).get("lockstep"))
        tnote = (note.replace("lockstep", "lockstep: no deadlines, the lateness is the loop's own delay", 1)
                 if lockstep else note)
        figs["timing"] = _save(figure_timing(run.col("lateness_us"), run.col("host_us"), exp,
                                             run.controller, tnote,
                                             None if thr is None else thr * 1e6), out / "timing.png")
    if s.estimates:
        fe = figure_estimates([s], exp, note)
        if fe is not None:
            figs["estimates"] = _save(fe, out / "estimates.png")
    md = run_summary_md(run, {FIGURE_TITLES[k]: p for k, p in figs.items()})
    (out / "summary.md").write_text(md)
    figs["summary"] = out / "summary.md"
    return figs


# --------------------------------------------------------------------------- compare figures


def _simulate_job(args):
    from pumhil.config import load_experiment, load_stage
    from pumhil.offline import compare as cmp

    exp_path, controller, stage_path, overrides, latency_s = args
    stage = load_stage(stage_path, overrides)
    exp = load_experiment(exp_path, stage.limits)
    run = cmp.simulate(exp, controller, stage, latency_s=latency_s)
    return exp.name, controller, run


def compare_figures(doc: dict, out_dir: str | Path, stage_path: str | None = None,
                    overrides: list[str] | None = None, latency_s: float | None = None,
                    jobs: int = 2) -> dict[str, dict[str, Path]]:
    """Per experiment of ``doc`` (:func:`pumhil.offline.compare.with_paper`): the figures of every
    controller overlaid, and ``summary.md``. Returns ``{experiment: {kind: path}}``."""
    from concurrent.futures import ProcessPoolExecutor

    from pumhil.config import load_experiment, load_stage
    from pumhil.offline.tables import markdown_tables

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stage = load_stage(stage_path, overrides)
    exps = {name: load_experiment(name, stage.limits) for name in doc}
    work = [(e.source, c, stage_path, overrides, latency_s) for e in exps.values()
            for c in doc[e.name]]
    if jobs > 1 and len(work) > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            results = list(pool.map(_simulate_job, work))
    else:
        results = [_simulate_job(w) for w in work]
    runs: dict[str, dict[str, Any]] = {}
    for name, c, r in results:
        runs.setdefault(name, {})[c] = r
    from pumhil.config.schema import to_plain

    plain = to_plain(stage)
    lat = stage.simulation.latency_s if latency_s is None else latency_s
    note = f"simulated, latency {lat * 1e6:g} µs"
    made: dict[str, dict[str, Path]] = {}
    for name, e in exps.items():
        series = [sim_series(runs[name][c], plain) for c in doc[name] if c in runs.get(name, {})]
        if not series:
            continue
        window = (e.evaluation.start_s, e.evaluation.end_s)
        traj = _plain_traj(e)
        f: dict[str, Path] = {}
        f["position"] = _save(figure_position(series, name, window, traj, note), out / f"{name}-position.png")
        f["error"] = _save(figure_error(series, name, window, note), out / f"{name}-error.png")
        if moves_both_axes(series):
            f["xy"] = _save(figure_xy(series, name, window, note), out / f"{name}-xy.png")
        fe = figure_estimates(series, name, note)
        if fe is not None:
            f["estimates"] = _save(fe, out / f"{name}-estimates.png")
        made[name] = f
    (out / "summary.md").write_text(compare_summary_md(doc, exps, made, note, markdown_tables(doc)))
    return made


def _plain_traj(exp) -> dict:
    s = exp.trajectory
    return {"frequency_hz": getattr(s, "frequency_hz", None), "kind": type(s).__name__}


def _ours_theirs(m: dict, p: dict, ax: str, k: str) -> str:
    """One cell of the compare summary: ours, and the paper's in brackets."""
    ours = (m.get(ax) or {}).get(k)
    theirs = (p.get(ax) or {}).get(k) if p else None
    return _f(ours) + (f" ({_f(theirs)})" if theirs is not None else "")


def compare_summary_md(doc: dict, exps: dict, made: dict[str, dict[str, Path]], note: str,
                       table_md: str) -> str:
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
        per = doc.get(name, {})
        lines += ["| controller | X μe | X Me | Y μe | Y Me | Ae |", "|---|---:|---:|---:|---:|---:|"]
        for c, m in per.items():
            p = m.get("paper") or {}
            ae_p = p.get("ae_um") if p else None
            cells = " | ".join(_ours_theirs(m, p, ax, k)
                               for ax, k in (("x", "rms_um"), ("x", "max_um"), ("y", "rms_um"), ("y", "max_um")))
            lines.append(f"| {registry.label(c)}{' (unstable)' if m.get('diverged') else ''} | "
                         f"{cells} | {_f(m.get('ae_um'))}"
                         + (f" ({_f(ae_p)})" if ae_p is not None else "") + " |")
        lines += ["", "ours (paper), µm.", ""]
        for kind, path in figs.items():
            lines += [f"![{name}: {FIGURE_TITLES[kind]}]({path.name})", ""]
    return "\n".join(lines).rstrip("\n") + "\n"


# --------------------------------------------------------------------------- command


def main(args) -> int:
    """``pumhil report RUN_DIR [--out DIR]``."""
    try:
        made = report_run(args.run_dir, getattr(args, "out", None))
    except FileNotFoundError as exc:
        import sys

        print(f"pumhil report: error: {exc}", file=sys.stderr)
        return 2
    for p in made.values():
        print(f"wrote {p}")
    return 0


def figure_paths(made: dict[str, Path]) -> Iterable[Path]:
    return (p for k, p in made.items() if p.suffix == ".png")
