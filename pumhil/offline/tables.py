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


def others_table(doc: dict) -> Table | None:
    """Every controller the paper's tables do not show (a plugin, ``pumhil compare
    --controller NAME``), per experiment: ours only, the paper has no number for them."""
    paper = set(CTRLS) | {COUPLING_VARIANT}
    rows = [(name, c, m) for name, per in doc.items() for c, m in per.items() if c not in paper]
    if not rows:
        return None
    t = Table(title="Other controllers: ours, µm (eq (33))", show_lines=True)
    for h in ("experiment", "controller", "X μe", "X Me", "Y μe", "Y Me", "Ae"):
        t.add_column(h, justify="left" if h in ("experiment", "controller") else "right")
    for name, c, m in rows:
        cells = [_cell(_get(m, ax, k), None) for ax in ("x", "y") for k in ("rms_um", "max_um")]
        t.add_row(name, _mark(m, label(c)), *cells, _cell(m.get("ae_um"), None))
    return t


def ranking_findings(doc: dict) -> list[str]:
    """Where our ranking ASMC < SMC-ESO < PID (RMS, per reported axis) differs from the paper's."""
    notes = []
    for name, d in doc.items():
        if not all(c in d for c in CTRLS):
            continue
        for ax in ("x", "y"):
            # Only the axes the paper reports: Tables 2 and 3 give X alone.
            if any(_get(d[c].get("paper"), ax, "rms_um") is None for c in CTRLS):
                continue
            vals = [_get(d[c], ax, "rms_um") for c in CTRLS]
            pid, smc, asmc = vals
            if not (asmc < smc < pid):
                notes.append(f"{name} {ax.upper()}: RMS PID {pid:.2f}, SMC-ESO {smc:.2f}, ASMC {asmc:.2f} µm "
                             f"— not ASMC < SMC-ESO < PID")
    return notes


def print_tables(doc: dict, console: Console | None = None) -> None:
    console = console or Console()
    for t in all_tables(doc):
        console.print(t)
    notes = ranking_findings(doc)
    if notes:
        console.print("[yellow]Ranking differs from the paper's:[/]")
        for n in notes:
            console.print(f"  {n}")
    elif any(all(c in d for c in CTRLS) for d in doc.values()):
        console.print("Ranking ASMC < SMC-ESO < PID in RMS error holds in every experiment.")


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
