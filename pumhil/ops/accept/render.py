"""The table of every check after a script: measured, threshold, pass/FAIL; and the verdict."""

from __future__ import annotations

from typing import Any

from pumhil.exitcodes import EXIT_OK
from pumhil.ops.accept.model import Script, Step

__all__ = ["render"]

STATUS_STYLE = {"passed": "green", "failed": "bold red", "error": "bold red", "skipped": "yellow",
                "not run": "dim", "deselected": "dim"}


def render(script: Script, console: Any, code: int) -> None:
    """Print the table and the verdict line to a rich console."""
    from rich.table import Table  # rich is for the end of a run, not for every parser
    from rich.text import Text

    t = Table(title=f"pumhil accept {script.path}" + (f" - {script.description}"
                                                        if script.description else ""),
              show_lines=False, expand=False)
    for col in ("step", "check", "measured", "threshold", "result"):
        t.add_column(col, overflow="fold")
    for s in script.steps:
        if s.status != "deselected":
            _rows(t, s, Text)
    console.print(t)
    counts: dict[str, int] = {}
    for s in script.steps:
        if s.status != "deselected":
            counts[s.status] = counts.get(s.status, 0) + 1
    summary = ", ".join(f"{n} {k}" for k, n in counts.items())
    verdict = "PASSED" if code == EXIT_OK else "FAILED"
    console.print(Text(f"{verdict}: {summary} (exit {code})",
                       style="bold green" if code == EXIT_OK else "bold red"))


def _rows(t: Any, s: Step, text: Any) -> None:
    """One step's rows: a row per check (the step's title on the first), and its reason."""
    status = text(s.status, style=STATUS_STYLE[s.status])
    if not s.checks:
        t.add_row(s.title, s.reason or "-", "", "", status)
        return
    for i, c in enumerate(s.checks):
        res = text("pass" if c.passed else "FAIL", style="green" if c.passed else "bold red")
        t.add_row(s.title if i == 0 else "", c.name + (f" ({c.note})" if c.note else ""),
                  c.measured_text(), c.threshold, res)
    if s.reason and s.status != "passed":
        t.add_row("", s.reason, "", "", status)
