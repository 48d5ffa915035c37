"""The summary figures of a campaign, from its table (matplotlib's object API, headless).

* ``errors-<experiment>.png``: the distribution of eq (33)'s X µe, Y µe and Ae per controller
  over the stable runs (box: quartiles, whiskers 5 % to 95 %, every run a dot), the unstable
  runs counted under each box;
* ``robustness-<experiment>-<latency>.png``, per controller, what the varied keys do to Ae:
  with two grid keys a map of the median Ae over each grid cell (the other keys, draws and
  seeds pooled), its unstable share written in; else with two varied keys every run at its
  two values, coloured by Ae, the unstable ones as black crosses; with one key, Ae against it.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from pumhil.offline.campaign.spec import CampaignSpec

METRICS = (("x_rms_um", "X µe (µm)"), ("y_rms_um", "Y µe (µm)"), ("ae_um", "Ae (µm)"))
UNSTABLE_COLOUR = "0.2"
LATENCY_TITLES = {"bus": "of the lockstep bus model", "stage": "simulation.latency_s"}


def _figure(w: float, h: float) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _label(controller: str) -> str:
    from pumhil.controllers import registry

    try:
        return registry.label(controller)
    except ValueError:
        return controller


def _colour(controller: str) -> str | None:
    from pumhil.controllers import registry

    try:
        return registry.colour(controller)
    except ValueError:
        return None


def _plain_log(ax: Any) -> None:
    """A log y axis with plain numbers (1, 2, 5, 10, ...), not matplotlib's 4×10¹."""
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    ax.set_yscale("log")
    ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.yaxis.set_minor_formatter(NullFormatter())


def _plain_bar(bar: Any) -> None:
    from matplotlib.ticker import FuncFormatter

    bar.ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _pos: f"{v:g}"))
    bar.ax.yaxis.set_minor_formatter(FuncFormatter(lambda v, _pos: ""))


def _controllers(rows: list[dict[str, Any]]) -> list[str]:
    return list(dict.fromkeys(r["controller"] for r in rows))


def errors_figure(rows: list[dict[str, Any]], experiment: str) -> Any:
    """Box plots of X µe, Y µe and Ae per controller over the stable runs."""
    ctrls = _controllers(rows)
    fig = _figure(4.0 + 1.2 * len(ctrls) * len(METRICS) / 1.5, 4.6)
    axes = fig.subplots(1, len(METRICS))
    n_bad = {c: sum(1 for r in rows if r["controller"] == c and r["unstable"]) for c in ctrls}
    n_all = {c: sum(1 for r in rows if r["controller"] == c) for c in ctrls}
    fig.suptitle(f"{experiment}: eq (33) errors per controller over {len(rows)} runs (stable runs; "
                 f"box quartiles, whiskers 5-95 %)")
    for ax, (col, name) in zip(axes, METRICS):
        data = [np.array([r[col] for r in rows if r["controller"] == c and not r["unstable"]], dtype=float)
                for c in ctrls]
        pos = np.arange(1, len(ctrls) + 1)
        shown = [d if d.size else np.array([np.nan]) for d in data]
        box = ax.boxplot(shown, positions=pos, whis=(5, 95), widths=0.55, showfliers=False, patch_artist=True)
        for patch, c in zip(box["boxes"], ctrls):
            patch.set_facecolor(_colour(c) or "C0")
            patch.set_alpha(0.35)
        rng = np.random.default_rng(0)  # the dots' horizontal jitter only
        for p, d, c in zip(pos, data, ctrls):
            ax.plot(p + rng.uniform(-0.18, 0.18, d.size), d, ".", ms=3, color=_colour(c) or "C0", alpha=0.7)
        ax.set_xticks(pos, [f"{_label(c)}\n{n_all[c] - n_bad[c]} stable\n{n_bad[c]} unstable" for c in ctrls],
                      fontsize=8)
        if all(d.size and np.all(d > 0) for d in data):
            _plain_log(ax)
        ax.set_ylabel(name)
        ax.grid(True, axis="y", which="both", alpha=0.3)
    return fig


def _grid_map(fig: Any, rows: list[dict[str, Any]], ctrls: list[str], kx: str, ky: str,
              xs: list[Any], ys: list[Any]) -> None:
    from matplotlib.colors import LogNorm

    axes = np.atleast_1d(fig.subplots(1, len(ctrls), squeeze=False)[0])
    cells: dict[tuple[str, int, int], list[dict[str, Any]]] = {}
    for r in rows:
        cells.setdefault((r["controller"], xs.index(r[kx]), ys.index(r[ky])), []).append(r)
    med = {k: float(np.median([r["ae_um"] for r in v if not r["unstable"]])) if any(not r["unstable"] for r in v)
           else math.nan for k, v in cells.items()}
    finite = [v for v in med.values() if math.isfinite(v) and v > 0]
    norm = LogNorm(min(finite), max(finite)) if finite else None
    for ax, c in zip(axes, ctrls):
        grid = np.full((len(ys), len(xs)), np.nan)
        for (cc, i, j), m in med.items():
            if cc == c:
                grid[j, i] = m
        im = ax.imshow(np.ma.masked_invalid(grid), origin="lower", aspect="auto", cmap="viridis", norm=norm)
        ax.set_facecolor(UNSTABLE_COLOUR)
        for (cc, i, j), runs in cells.items():
            if cc != c:
                continue
            bad = sum(r["unstable"] for r in runs)
            text = "unstable" if bad == len(runs) else f"{med[(cc, i, j)]:.3g}"
            if 0 < bad < len(runs):
                text += f"\n{bad}/{len(runs)} unstable"
            ax.text(i, j, text, ha="center", va="center", fontsize=7, color="w")
        ax.set_xticks(range(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v) for v in xs], fontsize=8)
        ax.set_yticks(range(len(ys)), [f"{v:g}" if isinstance(v, float) else str(v) for v in ys], fontsize=8)
        ax.set_xlabel(kx, fontsize=8)
        ax.set_ylabel(ky, fontsize=8)
        ax.set_title(_label(c), fontsize=10)
    _plain_bar(fig.colorbar(im, ax=list(axes), label="median Ae (µm)"))


def _scatter_map(fig: Any, rows: list[dict[str, Any]], ctrls: list[str], kx: str, ky: str) -> None:
    from matplotlib.colors import LogNorm

    axes = fig.subplots(1, len(ctrls), squeeze=False)[0]
    ae = [r["ae_um"] for r in rows if not r["unstable"] and r["ae_um"] > 0]
    norm = LogNorm(min(ae), max(ae)) if ae else None
    sc = None
    for ax, c in zip(axes, ctrls):
        ok = [r for r in rows if r["controller"] == c and not r["unstable"]]
        bad = [r for r in rows if r["controller"] == c and r["unstable"]]
        sc = ax.scatter([r[kx] for r in ok], [r[ky] for r in ok], c=[r["ae_um"] for r in ok], s=18,
                        cmap="viridis", norm=norm)
        if bad:
            ax.plot([r[kx] for r in bad], [r[ky] for r in bad], "x", color="k", ms=6,
                    label=f"unstable ({len(bad)})")
            ax.legend(fontsize=7, loc="best")
        ax.set_xlabel(kx, fontsize=8)
        ax.set_ylabel(ky, fontsize=8)
        ax.set_title(_label(c), fontsize=10)
        ax.grid(True, alpha=0.3)
    if sc is not None:
        _plain_bar(fig.colorbar(sc, ax=list(axes), label="Ae (µm)"))


def _line(fig: Any, rows: list[dict[str, Any]], ctrls: list[str], key: str) -> None:
    ax = fig.subplots(1, 1)
    for c in ctrls:
        ok = sorted((r[key], r["ae_um"]) for r in rows if r["controller"] == c and not r["unstable"])
        bad = [r[key] for r in rows if r["controller"] == c and r["unstable"]]
        ax.plot([p[0] for p in ok], [p[1] for p in ok], "o", ms=3, color=_colour(c), label=_label(c), alpha=0.8)
        for v in bad:
            ax.axvline(v, color=_colour(c) or UNSTABLE_COLOUR, ls=":", lw=1)
        if bad:
            ax.plot([], [], ":", color=_colour(c), label=f"{_label(c)}: unstable ({len(bad)})")
    _plain_log(ax)
    ax.set_xlabel(key)
    ax.set_ylabel("Ae (µm)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)


def _numeric(rows: list[dict[str, Any]], key: str) -> bool:
    return all(isinstance(r[key], (int, float)) and not isinstance(r[key], bool) for r in rows)


def robustness_figure(rows: list[dict[str, Any]], spec: CampaignSpec, title: str) -> Any | None:
    """What the varied keys do to Ae, per controller (None: nothing numeric was varied)."""
    ctrls = _controllers(rows)
    grid = [k for k in spec.grid if len(spec.grid[k]) > 1]
    varied = [k for k in (*grid, *(spec.monte_carlo.vary if spec.monte_carlo else ())) if _numeric(rows, k)]
    if not varied:
        return None
    if len(grid) >= 2:
        fig = _figure(1.5 + 3.6 * len(ctrls), 4.0)
        _grid_map(fig, rows, ctrls, grid[0], grid[1], list(spec.grid[grid[0]]), list(spec.grid[grid[1]]))
        pools = (("the draws", spec.monte_carlo is not None), ("the seeds", len(spec.seeds) > 1),
                 ("the other grid keys", len(grid) > 2))
        pooled = [what for what, yes in pools if yes]
        how = f"{', '.join(pooled)} pooled" if pooled else "one run per cell"
        fig.suptitle(f"{title}: median Ae over each cell\n({how}; grey: every run unstable)", fontsize=10)
    elif len(varied) >= 2:
        fig = _figure(1.5 + 3.6 * len(ctrls), 4.0)
        _scatter_map(fig, rows, ctrls, varied[0], varied[1])
        fig.suptitle(f"{title}: Ae of every run at its\n{varied[0]} and {varied[1]}", fontsize=10)
    else:
        fig = _figure(7.0, 4.4)
        _line(fig, rows, ctrls, varied[0])
        fig.suptitle(f"{title}: Ae against {varied[0]}")
    return fig


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", name)


def draw_all(rows: list[dict[str, Any]], spec: CampaignSpec, out: str | Path) -> list[Path]:
    """Every figure of the campaign into ``out``; their paths."""
    out = Path(out)
    made = []
    for exp in dict.fromkeys(r["experiment"] for r in rows):
        er = [r for r in rows if r["experiment"] == exp]
        p = out / f"errors-{_safe(exp)}.png"
        errors_figure(er, exp).savefig(p, dpi=110)
        made.append(p)
        for lat in dict.fromkeys(r["latency"] for r in er):
            lr = [r for r in er if r["latency"] == lat]
            fig = robustness_figure(lr, spec, f"{exp}, latency {LATENCY_TITLES.get(lat, lat + ' µs')}")
            if fig is not None:
                p = out / f"robustness-{_safe(exp)}-{_safe(lat)}.png"
                fig.savefig(p, dpi=110)
                made.append(p)
    return made


__all__ = ["draw_all", "errors_figure", "robustness_figure"]
