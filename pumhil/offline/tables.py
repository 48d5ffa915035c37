"""Tables shaped like the paper's Tables 1 to 4, ours beside the paper's numbers.

Each cell reads ``ours (paper)`` in µm. Input: the document of :func:`pumhil.offline.compare.with_paper`.
"""

from __future__ import annotations

from rich.console import Console
from rich.table import Table

from pumhil.controllers import registry
from pumhil.offline.paper import CONTROLLER_NAMES, COUPLING_VARIANT

#: The paper's controllers: the columns of Tables 1 to 4 (a table shows those that were run).
CTRLS = CONTROLLER_NAMES
#: Display names of the built-ins (any controller's: :func:`label`).
LABEL = {n: registry.label(n) for n in registry.builtin_names()}


def label(controller: str) -> str:
    return registry.label(controller)


def _cell(ours, paper) -> str:
    o = "—" if ours is None else f"{ours:.2f}"
    if paper is None:
        return o
    return f"{o} ({paper:.2f})"


def _get(m: dict | None, axis: str | None, key: str):
    if m is None:
        return None
    if axis is None:
        return m.get(key)
    a = m.get(axis)
    return None if a is None else a.get(key)


def _diverged(m: dict) -> bool:
    return bool(m.get("diverged"))


def _mark(run: dict, text: str) -> str:
    return text + (" [red]unstable[/]" if _diverged(run) else "")


def table1(doc: dict) -> Table | None:
    found = [(f, doc.get(f"circle-{f}hz")) for f in ("1", "5", "10")]
    rows = [(f, d) for f, d in found if d]
    ctrls = _paper_ctrls(d for _, d in rows)
    if not ctrls:
        return None
    t = Table(title="Table 1 — circular motion (1 mm): ours (paper), µm", show_lines=True)
    t.add_column("Freq (Hz)")
    t.add_column("Errors")
    for c in ctrls:
        for ax in ("x", "y"):
            t.add_column(f"{label(c)} {ax.upper()}", justify="right")
    for f, d in rows:
        for name, key in (("μe", "rms_um"), ("Me", "max_um")):
            cells = []
            for c in ctrls:
                for ax in ("x", "y"):
                    cells.append(_mark(d[c], _cell(_get(d[c], ax, key), _get(d[c]["paper"], ax, key)))
                                 if c in d else "—")
            t.add_row(f, name, *cells)
        cells = []
        for c in ctrls:
            cells += [_cell(d[c]["ae_um"], _get(d[c]["paper"], None, "ae_um")) if c in d else "—", ""]
        t.add_row(f, "Ae", *cells)
    return t


def _paper_ctrls(docs) -> tuple[str, ...]:
    """The paper's controllers that were run in any of ``docs`` (``pumhil compare --controller``
    may have run some or none)."""
    seen = set()
    for d in docs:
        seen |= set(d)
    return tuple(c for c in CTRLS if c in seen)


def _x_only_table(doc: dict, prefix: str, freqs: tuple[str, ...], title: str) -> Table | None:
    found = [(f, doc.get(f"{prefix}-{f}hz")) for f in freqs]
    present = [(f, d) for f, d in found if d]
    ctrls = _paper_ctrls(d for _, d in present)
    if not ctrls:
        return None
    t = Table(title=title, show_lines=True)
    t.add_column("Errors (µm)")
    for f, _ in present:
        t.add_column(f"{f} Hz μe", justify="right")
        t.add_column(f"{f} Hz Me", justify="right")
    for c in ctrls:
        cells = []
        for _, d in present:
            for key in ("rms_um", "max_um"):
                cells.append(_mark(d[c], _cell(_get(d[c], "x", key), _get(d[c]["paper"], "x", key)))
                             if c in d else "—")
        t.add_row(label(c), *cells)
    return t


def table4(doc: dict) -> Table | None:
    d = doc.get("specified-motion")
    ctrls = _paper_ctrls([d] if d else [])
    if not d or not ctrls:
        return None
    t = Table(title="Table 4 — specified motion: ours (paper), µm", show_lines=True)
    t.add_column("Errors")
    for c in ctrls:
        for ax in ("x", "y"):
            t.add_column(f"{label(c)} {ax.upper()}", justify="right")
    for name, key in (("μe", "rms_um"), ("Me", "max_um")):
        cells = []
        for c in ctrls:
            for ax in ("x", "y"):
                cells.append(_mark(d[c], _cell(_get(d[c], ax, key), _get(d[c]["paper"], ax, key))))
        t.add_row(name, *cells)
    cells = []
    for c in ctrls:
        cells += [_cell(d[c]["ae_um"], _get(d[c]["paper"], None, "ae_um")), ""]
    t.add_row("Ae", *cells)
    return t


def coupling_table(doc: dict) -> Table | None:
    d = doc.get("coupling")
    if not d:
        return None
    t = Table(title="Section 5.1 — coupling compensation, circle 1 mm 10 Hz: X RMS, ours (paper), µm")
    t.add_column("ASMC")
    t.add_column("X μe", justify="right")
    t.add_column("Y μe", justify="right")
    if COUPLING_VARIANT not in d and "asmc" not in d:
        return None
    for c, case in ((COUPLING_VARIANT, "without coupling adaptation (case 1)"),
                    ("asmc", "with coupling adaptation (case 2)")):
        if c in d:
            t.add_row(case, _cell(_get(d[c], "x", "rms_um"), _get(d[c]["paper"], "x", "rms_um")),
                      _cell(_get(d[c], "y", "rms_um"), None))
    return t


def all_tables(doc: dict) -> list[Table]:
    out = [table1(doc),
           _x_only_table(doc, "triangle", ("1", "2"), "Table 2 — triangular wave, X: ours (paper), µm"),
           _x_only_table(doc, "robustness", ("1", "5", "10"),
                         "Table 3 — robustness, extreme disturbance on X, X errors: ours (paper), µm"),
           table4(doc), coupling_table(doc), others_table(doc)]
    return [t for t in out if t is not None]


#: The experiments the paper's tables show (Tables 1 to 4, section 5.1), by name.
PAPER_EXPERIMENTS = frozenset(
    [f"circle-{f}hz" for f in ("1", "5", "10")] + [f"triangle-{f}hz" for f in ("1", "2")]
    + [f"robustness-{f}hz" for f in ("1", "5", "10")] + ["specified-motion", "coupling"])


def others_table(doc: dict) -> Table | None:
    """What the paper's tables do not show: every controller of an experiment outside them
    (``pumhil compare -e configs/examples/csv-path.yaml``), and in the paper's experiments the
    controllers it did not run (a plugin, ``pumhil compare --controller NAME``). Ours only: the
    paper has no number for them."""
    paper = set(CTRLS) | {COUPLING_VARIANT}
    rows = [(name, c, m) for name, per in doc.items() for c, m in per.items()
            if name not in PAPER_EXPERIMENTS or c not in paper]
    if not rows:
        return None
    title = ("Other experiments and controllers" if any(n not in PAPER_EXPERIMENTS for n, _, _ in rows)
             else "Other controllers")
    t = Table(title=f"{title}: ours, µm (eq (33); the paper has no numbers for these)", show_lines=True)
    for h in ("experiment", "controller", "X μe", "X Me", "Y μe", "Y Me", "Ae"):
        t.add_column(h, justify="left" if h in ("experiment", "controller") else "right")
    for name, c, m in rows:
        cells = [_cell(_get(m, ax, k), None) for ax in ("x", "y") for k in ("rms_um", "max_um")]
        t.add_row(name, _mark(m, label(c)), *cells, _cell(m.get("ae_um"), None))
    return t


#: The ranking the paper reports, best first (lower error is better).
RANKING = ("asmc", "smc_eso", "pid")
_METRIC_LABEL = {"rms_um": "μe", "max_um": "Me"}


def _ranked_axes(d: dict) -> tuple[str, ...]:
    """The axes the tables show for one experiment: those the paper gives numbers for (Tables
    2 and 3: X alone), both for an experiment without the paper's numbers."""
    papers = [d[c].get("paper") for c in RANKING]
    if all(p is None for p in papers):
        return ("x", "y")
    return tuple(ax for ax in ("x", "y")
                 if all(_get(p, ax, "rms_um") is not None for p in papers))


def _order(cells: dict[str, float | None]) -> str:
    """``SMC-ESO 1.05 < ASMC 1.71 < PID 14.08`` (ascending; ``—`` for a missing number)."""
    known = sorted((v, c) for c, v in cells.items() if v is not None)
    text = " < ".join(f"{label(c)} {v:.2f}" for v, c in known)
    return text + "".join(f", {label(c)} —" for c, v in cells.items() if v is None)


def _holds(cells: dict[str, float | None]) -> bool:
    vals = [cells[c] for c in RANKING]
    known = [v for v in vals if v is not None]
    return len(known) == len(vals) and all(a < b for a, b in zip(known, known[1:]))


def ranking(doc: dict) -> tuple[int, list[str]]:
    """Our ranking ASMC < SMC-ESO < PID, computed from our numbers per experiment, axis and
    metric (μe and Me, on the axes the tables show): ``(cases checked, the cases where it does
    not hold)``, each of those with our order and, where the paper has the numbers, its."""
    n, notes = 0, []
    for name, d in doc.items():
        if not all(c in d for c in RANKING):
            continue
        for ax in _ranked_axes(d):
            for key in ("rms_um", "max_um"):
                ours = {c: _get(d[c], ax, key) for c in RANKING}
                if all(v is None for v in ours.values()):
                    continue
                n += 1
                if _holds(ours):
                    continue
                line = f"{name} {ax.upper()} {_METRIC_LABEL[key]}: {_order(ours)} µm"
                theirs = {c: _get(d[c].get("paper"), ax, key) for c in RANKING}
                if all(v is not None for v in theirs.values()):
                    line += f" (paper: {_order(theirs)})"
                notes.append(line)
    return n, notes


def ranking_findings(doc: dict) -> list[str]:
    """Where our numbers break the ranking ASMC < SMC-ESO < PID (see :func:`ranking`)."""
    return ranking(doc)[1]


def ranking_text(doc: dict) -> list[str]:
    """The ranking's verdict as printed under the tables (plain text; empty when no experiment
    ran all three of the paper's controllers)."""
    n, notes = ranking(doc)
    if not n:
        return []
    if not notes:
        return [f"Ranking ASMC < SMC-ESO < PID holds in every experiment, axis and metric above "
                f"(μe and Me, {n} cases)."]
    return ([f"Ranking ASMC < SMC-ESO < PID holds in {n - len(notes)} of {n} cases (experiment, "
             f"axis, μe/Me); not in:"] + [f"  {line}" for line in notes])


def print_tables(doc: dict, console: Console | None = None) -> None:
    console = console or Console()
    for t in all_tables(doc):
        console.print(t)
    lines = ranking_text(doc)
    if lines:
        colour = "yellow" if len(lines) > 1 else "green"
        console.print(f"[{colour}]{lines[0]}[/]", highlight=False)
        for line in lines[1:]:
            console.print(line, highlight=False, markup=False)


def _ratio_cell(ours, paper) -> str:
    if ours is None:
        return "—"
    if paper is None:
        return f"{ours:.2f}"
    r = ours / paper
    flag = "" if 1 / 1.35 <= r <= 1.35 else " ⚠"
    return f"{ours:.2f} / {paper:.2f} ({r:.2f}{flag})"


def markdown_tables(doc: dict) -> str:
    """Every cell as ``ours / paper (ratio)``; ⚠ marks a ratio outside ±35 %."""
    lines = ["| experiment | controller | X μe | X Me | Y μe | Y Me | Ae |", "|---|---|---|---|---|---|---|"]
    for name, per in doc.items():
        for c, m in per.items():
            p = m.get("paper")
            cells = [_ratio_cell(_get(m, ax, k), _get(p, ax, k)) for ax in ("x", "y") for k in ("rms_um", "max_um")]
            cells.append(_ratio_cell(m.get("ae_um"), _get(p, None, "ae_um")))
            mark = " (unstable)" if _diverged(m) else ""
            lines.append(f"| {name} | {label(c)}{mark} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
