"""The report's figures, one function per kind, each a matplotlib Figure of one or more
:class:`Series` (a run, or every controller of a ``compare`` experiment overlaid).

Headless: matplotlib's object API on the Agg canvas (no pyplot, no display, no global figure
state); matplotlib is imported inside the functions, as the figures are drawn.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pumhil.controllers import registry
from pumhil.controllers.telemetry import estimate_label
from pumhil.motion.metrics import window_mask
from pumhil.ops.report.rundata import Series

__all__ = ["figure_position", "figure_error", "figure_xy", "figure_timing", "figure_estimates",
           "moves_both_axes", "save", "FIGURE_TITLES", "DPI"]

DPI = 120
#: The figures' titles in the summaries, by kind.
FIGURE_TITLES = {"position": "Reference and position", "error": "Tracking error",
                 "xy": "XY path", "timing": "Loop timing", "estimates": "Adaptive estimates"}
#: The equations of the paper's adaptive estimates, per axis.
_ESTIMATE_EQ = {"x": "θ_x, eq (20)", "y": "θ_y, eq (18)"}

Window = tuple[float, float | None]

#: A line whose peak is this many times the next smaller peak runs off the y range (and an XY
#: path's error gets its own magnification): the range follows the best controllers.
OFF_RANGE_FACTOR = 3.0
#: Errors (µm) equal within this are one line, "identical" (positions: this in mm / 1000).
IDENTICAL_UM = 1e-3
#: An estimate has settled when its fitted drift across the evaluation window is at most this
#: fraction of its size in the run ...
SETTLED_FRACTION = 0.01
#: ... or at most this many times its scatter about the fitted line.
SETTLED_SCATTER = 2.0


def _figure(w: float, h: float) -> Any:
    from matplotlib.figure import Figure

    return Figure(figsize=(w, h), dpi=DPI, layout="constrained")


def save(fig: Any, path: Path) -> Path:
    """``fig`` as a PNG at ``path``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI)
    return path


def _heading(experiment: str, what: str, controllers: str, note: str = "") -> str:
    return f"{experiment} — {controllers}: {what}" + (f" ({note})" if note else "")


def _names(series: list[Series]) -> str:
    return ", ".join(s.label for s in series)


def _shade(ax: Any, window: Window, t_max: float) -> None:
    """The evaluation window, grey behind the lines."""
    start, end = window
    end = t_max if end is None else end
    if end > start:
        ax.axvspan(start, end, color="0.92", zorder=0, lw=0)


def _window_or_all(t_s: np.ndarray, window: Window) -> np.ndarray:
    """The samples in the evaluation window; all of them if none is."""
    m = window_mask(t_s, window[0], window[1])
    return m if m.any() else np.ones(len(t_s), bool)


def _peak(v: np.ndarray) -> float:
    """The largest finite |v| (0 for none)."""
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.max(np.abs(v))) if v.size else 0.0


def _fitted(peaks: list[float]) -> list[bool]:
    """Which of ``peaks`` a range is fitted to: all but those above a gap of
    :data:`OFF_RANGE_FACTOR` between one peak and the next smaller one."""
    order = sorted(range(len(peaks)), key=lambda i: peaks[i])
    fitted = [True] * len(peaks)
    for lo, hi in zip(order, order[1:]):
        if peaks[lo] > 0 and peaks[hi] > OFF_RANGE_FACTOR * peaks[lo]:
            for i in order[order.index(hi):]:
                fitted[i] = False
            break
    return fitted


def _same(a: Series, va: np.ndarray, b: Series, vb: np.ndarray, tol: float) -> bool:
    """Equal within ``tol`` at the same times (NaN where the other is NaN)."""
    if va.shape != vb.shape or a.t_s.shape != b.t_s.shape or not np.allclose(a.t_s, b.t_s):
        return False
    if not np.array_equal(np.isnan(va), np.isnan(vb)):
        return False
    d = np.abs(va - vb)
    return bool(np.all(d[np.isfinite(d)] <= tol))


def _groups(series: list[Series], values: Callable[[Series], np.ndarray],
            tol: float = IDENTICAL_UM) -> list[list[Series]]:
    """``series`` grouped where ``values`` are identical within ``tol``, in their order: three
    equal lines drawn as one, said to be identical, rather than one hiding the others."""
    groups: list[list[Series]] = []
    for s in series:
        v = values(s)
        for g in groups:
            if _same(g[0], values(g[0]), s, v, tol):
                g.append(s)
                break
        else:
            groups.append([s])
    return groups


def _group_label(group: list[Series]) -> str:
    return group[0].label if len(group) == 1 else " = ".join(s.label for s in group) + " (identical)"


def _group_colour(group: list[Series]) -> str | None:
    return group[0].colour if len(group) == 1 else "0.25"


# --------------------------------------------------------------------------- position


def _zoom_window(traj: dict[str, Any], t: np.ndarray, eval_end: float | None) -> tuple[float, float] | None:
    """The last two periods of a periodic reference (None for aperiodic ones)."""
    f = traj.get("frequency_hz")
    if not f or not len(t):
        return None
    end = float(np.nanmax(t)) if eval_end is None else min(float(eval_end), float(np.nanmax(t)))
    span = 2.0 / float(f)
    if span >= 0.5 * (end - float(np.nanmin(t))):
        return None
    return end - span, end


def _position_unit(ref_s: Series | None, row: int) -> tuple[float, str]:
    """(scale from mm, unit) of an axis: micrometres for one that holds still, or the plot is
    all quantisation steps in mm."""
    span = float(np.ptp(ref_s.ref_mm[:, row])) if ref_s is not None and len(ref_s.t_s) else 0.0
    return (1000.0, "µm") if span < 0.01 else (1.0, "mm")


def _plot_positions(ax: Any, series: list[Series], ref_s: Series | None, row: int, k: float,
                    view: tuple[float, float] | None) -> None:
    """Every series' measured position and the reference, all of it or within ``view``."""
    def shown(t: np.ndarray) -> Any:
        return slice(None) if view is None else (t >= view[0]) & (t <= view[1])

    for g in _groups(series, lambda s: s.pos_mm[:, row], IDENTICAL_UM / 1000.0):
        s = g[0]
        m = shown(s.t_s)
        ax.plot(s.t_s[m], k * s.pos_mm[m, row], color=_group_colour(g), lw=1.0,
                label=f"{_group_label(g)} measured")
    if ref_s is not None:
        m = shown(ref_s.t_s)
        ax.plot(ref_s.t_s[m], k * ref_s.ref_mm[m, row], color="0.55", lw=2.6, label="reference",
                zorder=1)


def figure_position(series: list[Series], experiment: str, window: Window, traj: dict[str, Any],
                    note: str = "") -> Any:
    """Reference and measured position per axis vs time; a zoom column for periodic refs."""
    t_all = np.concatenate([s.t_s for s in series]) if series else np.empty(0)
    zoom = _zoom_window(traj, t_all, window[1])
    views = [None] if zoom is None else [None, zoom]
    fig = _figure(12 if zoom else 9, 6.5)
    axes = fig.subplots(2, len(views), squeeze=False, sharex="col")
    fig.suptitle(_heading(experiment, "reference and measured position", _names(series), note))
    ref_s = series[0] if series else None
    t_max = float(np.nanmax(t_all)) if len(t_all) else 0.0
    for row, axis in enumerate("xy"):
        k, unit = _position_unit(ref_s, row)
        for col, view in enumerate(views):
            ax = axes[row][col]
            _plot_positions(ax, series, ref_s, row, k, view)
            if view is None:
                _shade(ax, window, t_max)
                ax.set_ylabel(f"{axis.upper()} position ({unit})"
                              + ("\n(the reference holds still)" if unit == "µm" else ""))
            ax.grid(True, alpha=0.3)
            if row == 1:
                ax.set_xlabel("time t (s)")
            if row == 0:
                ax.set_title("whole experiment (grey: evaluation window)" if view is None
                             else f"last two periods, {view[0]:.2f}–{view[1]:.2f} s", fontsize=10)
    h, lab = axes[0][0].get_legend_handles_labels()
    fig.legend(h, lab, loc="outside lower center", ncols=len(lab), fontsize=9, frameon=False)
    if axes[1][0].get_legend_handles_labels()[1] != lab:  # lines identical on Y only
        axes[1][0].legend(loc="upper right", fontsize=8)
    return fig


# --------------------------------------------------------------------------- error


def _error_label(group: list[Series], e: np.ndarray, window: Window) -> str:
    """A line's legend entry: its eq (33) figures over the evaluation window."""
    s = group[0]
    m = window_mask(s.t_s, window[0], window[1]) & np.isfinite(e)
    if not m.any():
        return f"{_group_label(group)} (no samples in the window)"
    rms, mx = float(np.sqrt(np.mean(e[m] ** 2))), float(np.max(np.abs(e[m])))
    return f"{_group_label(group)}: µe {rms:.2f} µm, Me {mx:.2f} µm"


def _y_range(ax: Any, peak: float) -> None:
    """±1.6 × ``peak``: room for the legend above the lines."""
    if math.isfinite(peak) and peak > 0:
        ax.set_ylim(-1.6 * peak, 1.6 * peak)


def _range_note(names: list[str], peaks: list[float], fitted: list[bool], unit: str = "µm") -> str:
    """What set the y range, and which lines run off it with their own peak."""
    if all(fitted):
        return ""
    kept = ", ".join(n for n, f in zip(names, fitted) if f)
    off = ", ".join(f"{n} (max {p:.1f} {unit})" for n, p, f in zip(names, peaks, fitted) if not f)
    return f"y range fitted to {kept}; off it: {off}"


def _error_axis(ax: Any, series: list[Series], window: Window, row: int) -> str:
    """One axis' error lines; returns the note on its y range ("" if every line fits).

    The y range comes from the evaluation window (the fade-in transient can dwarf the steady
    error) and from the lines within :data:`OFF_RANGE_FACTOR` of each other: one controller
    far worse than the rest would flatten the others' lines, whose difference is the point.
    The largest lines go beneath and wider, the smallest on top and narrower, all a little
    transparent: where two lines coincide, the one beneath still shows at both edges; a line
    off the range is faint, as it only crosses the range."""
    groups = _groups(series, lambda s: s.err_um[:, row])
    peaks = [_peak(g[0].err_um[window_mask(g[0].t_s, window[0], window[1]), row]) for g in groups]
    fitted = _fitted(peaks)
    n = len(groups)
    lines: list[Any] = [None] * n
    for z, i in enumerate(sorted(range(n), key=lambda j: -peaks[j])):
        g = groups[i]
        e = g[0].err_um[:, row]
        label = _error_label(g, e, window) + ("" if fitted[i] else " — off the y range")
        lw = 0.8 if n == 1 else 1.3 - 0.6 * z / (n - 1)
        (lines[i],) = ax.plot(g[0].t_s, e, color=_group_colour(g), lw=lw if fitted[i] else 0.6,
                              alpha=0.85 if fitted[i] else 0.4, zorder=2 + z, label=label)
    ax.legend(lines, [ln.get_label() for ln in lines], loc="upper right", fontsize=8)
    _y_range(ax, max((p for p, f in zip(peaks, fitted) if f), default=0.0))
    return _range_note([_group_label(g) for g in groups], peaks, fitted)


def _difference_axis(ax: Any, pair: tuple[Series, Series], window: Window) -> None:
    """Error of ``pair[0]`` minus that of ``pair[1]``, per axis: an effect of a few per cent
    of the error, invisible between two nearly equal lines, is the whole line here."""
    a, b = pair
    n = min(len(a.t_s), len(b.t_s))
    t = a.t_s[:n]
    m = window_mask(t, window[0], window[1])
    peaks = []
    for row, (axis, colour) in enumerate((("x", "tab:red"), ("y", "tab:orange"))):
        d = a.err_um[:n, row] - b.err_um[:n, row]
        dm = d[m & np.isfinite(d)]
        peaks.append(_peak(dm))
        what = ("identical" if peaks[-1] <= IDENTICAL_UM
                else f"RMS {float(np.sqrt(np.mean(dm ** 2))):.2f} µm, max {peaks[-1]:.2f} µm" if len(dm)
                else "no samples in the window")
        ax.plot(t, d, color=colour, lw=0.8, ls="-" if row == 0 else "--", label=f"{axis.upper()}: {what}")
    ax.axhline(0.0, color="black", lw=0.6)
    ax.set_ylabel(f"{a.label} − {b.label}\nerror difference (µm)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    _y_range(ax, max(peaks, default=0.0))


def _disturbance_axis(ax: Any, disturbance: dict[str, tuple[np.ndarray, np.ndarray]]) -> None:
    """The input disturbance added to each command, in volts (the unit of u)."""
    for axis, (t, v) in sorted(disturbance.items()):
        ax.plot(t, v, color="tab:brown" if axis == "x" else "tab:olive", lw=1.0,
                label=f"added to the {axis.upper()} command: {float(np.min(v)):.3f} … {float(np.max(v)):.3f} V")
    ax.set_ylabel("input disturbance (V)", fontsize=9)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)


def figure_error(series: list[Series], experiment: str, window: Window, note: str = "", *,
                 difference: tuple[Series, Series] | None = None,
                 disturbance: dict[str, tuple[np.ndarray, np.ndarray]] | None = None) -> Any:
    """Tracking error per axis vs time (µm), with each series' eq (33) figures in the legend.

    ``difference``: a row with the error of one series minus another's; ``disturbance``: a row
    with the input disturbance per axis, ``{axis: (t_s, volts)}``."""
    rows = 2 + (difference is not None) + bool(disturbance)
    fig = _figure(10, 6.5 + 2.2 * (rows - 2))
    axes = fig.subplots(rows, 1, sharex=True)
    fig.suptitle(_heading(experiment, "tracking error", _names(series), note))
    t_max = max((float(np.nanmax(s.t_s)) for s in series if len(s.t_s)), default=0.0)
    notes = []
    for row, axis in enumerate("xy"):
        ax = axes[row]
        _shade(ax, window, t_max)
        notes.append(_error_axis(ax, series, window, row))
        ax.axhline(0.0, color="black", lw=0.6)
        ax.set_ylabel(f"{axis.upper()} error ${axis}-{axis}_d$ (µm)")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(f"grey: evaluation window of eq (33), t ≥ {window[0]:g} s; y range fitted to it"
                      + (f"\nX: {notes[0]}" if notes[0] else ""), fontsize=10)
    if notes[1]:
        axes[1].set_title(f"Y: {notes[1]}", fontsize=10)
    extra = list(axes[2:])
    if difference is not None:
        ax = extra.pop(0)
        _shade(ax, window, t_max)
        _difference_axis(ax, difference, window)
    if disturbance:
        _disturbance_axis(extra.pop(0), disturbance)
    axes[-1].set_xlabel("time t (s)")
    return fig


# --------------------------------------------------------------------------- XY path


def moves_both_axes(series: list[Series]) -> bool:
    """Any series whose reference moves in X and in Y (an XY path worth drawing)."""
    for s in series:
        if len(s.ref_mm) and np.all(np.ptp(s.ref_mm, axis=0) > 1e-3):
            return True
    return False


def _composite_peak(s: Series, window: Window) -> float:
    """A series' largest composite error (mm) in the evaluation window."""
    m = _window_or_all(s.t_s, window)
    e = s.pos_mm[m] - s.ref_mm[m]
    return _peak(np.hypot(e[:, 0], e[:, 1])) if len(e) else 0.0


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


def _magnifications(series: list[Series], span: float, window: Window) -> tuple[list[float], list[float], list[bool]]:
    """Per series: (error magnification, largest error mm, whether it is one of the series the
    magnification is fitted to); one far worse than the rest (:func:`_fitted`) gets its own."""
    peaks = [_composite_peak(s, window) for s in series]
    fitted = _fitted(peaks)
    k_fit = _magnification(span, max((p for p, f in zip(peaks, fitted) if f), default=0.0))
    return [k_fit if f else _magnification(span, p) for p, f in zip(peaks, fitted)], peaks, fitted


def _magnified_title(series: list[Series], ks: list[float], peaks: list[float]) -> str:
    """Which series are magnified by how much, each factor with its largest error."""
    parts = []
    for k in sorted(set(ks), reverse=True):
        idx = [i for i, ki in enumerate(ks) if ki == k]
        parts.append(f"×{k:g}: {', '.join(series[i].label for i in idx)} "
                     f"(largest error {max(peaks[i] for i in idx) * 1000:.1f} µm)")
    return "error magnified " + ";\n".join(parts)


def figure_xy(series: list[Series], experiment: str, window: Window, note: str = "") -> Any:
    """XY path over the evaluation window: reference vs measured (equal aspect), and the
    measured path with its error magnified so that it is visible at the path's scale; the
    magnification follows the best controllers, one far worse gets its own (dotted)."""
    fig = _figure(12, 6)
    a1, a2 = fig.subplots(1, 2)
    fig.suptitle(_heading(experiment, "XY path", _names(series), note))
    ref = series[0]
    mr = _window_or_all(ref.t_s, window)
    span = float(np.max(np.ptp(ref.ref_mm[mr], axis=0))) if mr.any() else 1.0
    ks, peaks, fitted = _magnifications(series, span, window)
    for ax in (a1, a2):
        ax.plot(ref.ref_mm[mr, 0], ref.ref_mm[mr, 1], color="black", ls="--", lw=1.0,
                label="reference", zorder=5)
    # as in the error plots: the larger error beneath and wider, so the smaller one on top
    # leaves it showing at both edges
    depth = {i: z for z, i in enumerate(sorted(range(len(series)), key=lambda j: -peaks[j] * ks[j]))}
    n = len(series)
    for i, (s, k, f) in enumerate(zip(series, ks, fitted)):
        m = _window_or_all(s.t_s, window)
        a1.plot(s.pos_mm[m, 0], s.pos_mm[m, 1], color=s.colour, lw=0.9, label=f"{s.label} measured")
        mag = s.ref_mm[m] + k * (s.pos_mm[m] - s.ref_mm[m])
        a2.plot(mag[:, 0], mag[:, 1], color=s.colour, ls="-" if f else ":", alpha=0.85,
                lw=0.8 if n == 1 else 1.4 - 0.7 * depth[i] / (n - 1), zorder=2 + depth[i],
                label=f"{s.label}, error ×{k:g}" + ("" if f else " (its own)"))
    for ax, title in ((a1, "reference vs measured"), (a2, _magnified_title(series, ks, peaks))):
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("X position (mm)")
        ax.set_ylabel("Y position (mm)")
        ax.set_title(title, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    return fig


# --------------------------------------------------------------------------- timing


def _histogram(ax: Any, values: np.ndarray, what: str, late_threshold_us: float | None = None) -> None:
    """One timing figure's histogram (log counts) with its p50, p99 and max marked."""
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    ax.set_xlabel(what)
    ax.set_ylabel("cycles (log scale)")
    ax.grid(True, which="both", alpha=0.3)
    if not len(v):
        ax.text(0.5, 0.5, "no samples", transform=ax.transAxes, ha="center")
        return
    hi = float(np.max(v))
    lo = min(0.0, float(np.min(v)))
    bins = np.linspace(lo, hi if hi > lo else lo + 1.0, 80)
    ax.hist(v, bins=bins, color="tab:blue", alpha=0.8, label=f"{len(v)} cycles")
    ax.set_yscale("log")
    p50, p99 = np.percentile(v, (50, 99))
    ax.axvline(p50, color="tab:green", ls="--", lw=1, label=f"p50 {p50:.1f} µs")
    ax.axvline(p99, color="tab:orange", ls="--", lw=1, label=f"p99 {p99:.1f} µs")
    ax.axvline(hi, color="tab:red", ls=":", lw=1, label=f"max {hi:.1f} µs")
    if late_threshold_us and late_threshold_us <= 1.2 * hi:
        ax.axvline(late_threshold_us, color="black", lw=1,
                   label=f"late threshold {late_threshold_us:.0f} µs")
    ax.legend(loc="upper right", fontsize=8)


def figure_timing(lateness_us: np.ndarray, host_us: np.ndarray, experiment: str, controller: str,
                  note: str = "", late_threshold_us: float | None = None) -> Any:
    """Histograms of the cycle lateness (SYNC sent − deadline) and the host time (last TPDO
    received → both RPDOs sent), counts on a log axis."""
    fig = _figure(12, 4.8)
    axes = fig.subplots(1, 2)
    fig.suptitle(_heading(experiment, "loop timing", registry.label(controller), note))
    _histogram(axes[0], lateness_us, "cycle lateness: SYNC sent − deadline (µs)", late_threshold_us)
    _histogram(axes[1], host_us, "host time: last TPDO in → both RPDOs out (µs)")
    return fig


# --------------------------------------------------------------------------- estimates


def _estimate_axis(name: str) -> str:
    rest = name[len("a_hat_"):] if name.startswith("a_hat_") else name[len("theta_"):]
    return rest.split("_", 1)[0]


def _estimate_names(series: list[Series]) -> list[str]:
    """Every series' estimates, in their order of first appearance."""
    names: list[str] = []
    for s in series:
        for n in s.estimates:
            if n not in names:
                names.append(n)
    return names


def _drift(t: np.ndarray, v: np.ndarray, window: Window) -> tuple[float, float, bool] | None:
    """A least-squares line through ``v`` over ``window``: (slope per s, its drift across the
    window, settled); None with fewer than 2 samples. Settled: the drift is at most
    :data:`SETTLED_FRACTION` of the estimate's largest size in the run, or at most
    :data:`SETTLED_SCATTER` times the scatter about the line (an oscillation, not a trend)."""
    m = window_mask(t, window[0], window[1]) & np.isfinite(v)
    if m.sum() < 2 or np.ptp(t[m]) <= 0:
        return None
    tm, vm = t[m] - t[m][0], v[m]
    slope, offset = (float(c) for c in np.polyfit(tm, vm, 1))
    drift = slope * float(tm[-1])
    scatter = float(np.std(vm - (offset + slope * tm)))
    size = float(np.nanmax(np.abs(v)))
    settled = abs(drift) <= SETTLED_FRACTION * size or abs(drift) <= SETTLED_SCATTER * scatter
    return slope, drift, settled


def _unit(n: str) -> str:
    m = re.search(r"\(([^()]*)\)$", estimate_label(n))
    return m.group(1) if m else ""


def _plot_estimate(ax: Any, with_est: list[Series], n: str, window: Window) -> list[tuple[Series, bool]]:
    """Estimate ``n`` of each series, its initial value dashed (once, if all share it), and a
    note of its drift over ``window``; returns (series, settled) of each with a drift."""
    inits = {s.initial[n] for s in with_est if n in s.estimates and n in s.initial}
    settled: list[tuple[Series, bool]] = []
    notes = []
    for s in with_est:
        if n in s.estimates:
            ax.plot(s.t_s, s.estimates[n], color=s.colour, lw=1.0, label=s.label)
            if n in s.initial and len(inits) > 1:
                ax.axhline(s.initial[n], color=s.colour, ls="--", lw=0.8,
                           label=f"{s.label} initial {s.initial[n]:g}")
            d = _drift(s.t_s, np.asarray(s.estimates[n], dtype=float), window)
            if d is not None:
                slope, drift, ok = d
                settled.append((s, ok))
                notes.append(f"{s.label}: {slope:+.3g} {_unit(n)}/s, {drift:+.3g} across the window: "
                             + ("settled" if ok else "drifting"))
    if len(inits) == 1:
        v = inits.pop()
        ax.axhline(v, color="black", ls="--", lw=0.8, label=f"initial {v:g}")
    if notes:
        ax.text(0.01, 0.03, "\n".join(notes), transform=ax.transAxes, fontsize=7, va="bottom",
                bbox={"facecolor": "white", "alpha": 0.75, "lw": 0})
    ax.set_ylabel(estimate_label(n), fontsize=8)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    return settled


def _is_asmc(key: str) -> bool:
    try:
        i = registry.info(key)
    except registry.UnknownControllerError:
        return False
    return "asmc" in (i.name, i.variant_of)


def _drift_note(settled: list[tuple[Series, bool]], window: Window) -> str:
    """How many estimates still drift over the window, and why ASMC's may."""
    if not settled:
        return ""
    over = f"over t ≥ {window[0]:.3g} s" + (f" to {window[1]:.3g} s" if window[1] is not None else "")
    drifting = [s for s, ok in settled if not ok]
    if not drifting:
        return f"all {len(settled)} estimates settled {over}"
    why = ("\nthe paper's ASMC adaptation law has no projection to bound them"
           if any(_is_asmc(s.key) for s in drifting) else "")
    return (f"{len(drifting)} of {len(settled)} estimates still drift {over}: not converged "
            f"(a fitted line moving more than {SETTLED_FRACTION:.0%} of the estimate and "
            f"{SETTLED_SCATTER:g}× its scatter across the window){why}")


def figure_estimates(series: list[Series], experiment: str, note: str = "",
                     window: Window | None = None) -> Any | None:
    """Each adaptive estimate over time, one panel each (a column per axis), initial value
    dashed, its drift over ``window`` noted (default: the second half of the run); None when
    no series has estimates."""
    names = _estimate_names(series)
    if not names:
        return None
    with_est = [s for s in series if s.estimates]
    if window is None:
        t = np.concatenate([s.t_s for s in with_est])
        window = (float(np.nanmin(t) + np.nanmax(t)) / 2 if len(t) else 0.0, None)
    cols = sorted({_estimate_axis(n) for n in names})
    per = {a: [n for n in names if _estimate_axis(n) == a] for a in cols}
    nrows = max(len(v) for v in per.values())
    ncols = len(cols)
    fig = _figure(6 * ncols if ncols > 1 else 9, 1.9 * nrows + 1.4)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=True)
    settled: list[tuple[Series, bool]] = []
    for j, a in enumerate(cols):
        for i in range(nrows):
            ax = axes[i][j]
            if i >= len(per[a]):
                ax.set_visible(False)
                continue
            settled += _plot_estimate(ax, with_est, per[a][i], window)
            if i == 0:
                eq = _ESTIMATE_EQ.get(a) if per[a][0].startswith("theta_") else None
                ax.set_title(f"{a.upper()} axis" + (f" ({eq})" if eq else ""), fontsize=10)
            if i == len(per[a]) - 1:
                ax.set_xlabel("time t (s)")
                ax.tick_params(labelbottom=True)
    drift = _drift_note(settled, window)
    fig.suptitle(_heading(experiment, "adaptive estimates", _names(with_est), note)
                 + (f"\n{drift}" if drift else ""), fontsize=11)
    return fig
