"""The script model: a script, its steps, their checks and thresholds, and its errors."""

from __future__ import annotations

import difflib
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pumhil.ops.accept.lines import LDict

if TYPE_CHECKING:
    from pumhil.ops.accept.kinds.base import StepKind

__all__ = ["ScriptError", "Threshold", "Check", "Step", "Script", "num", "hint"]


class ScriptError(Exception):
    """Every problem found in a script (``problems``: ``(line, message)``); exit code 2."""

    def __init__(self, path: str, problems: list[tuple[int, str]]):
        self.path = path
        self.problems = problems
        super().__init__("\n".join(f"{path}:{line}: {msg}" if line else f"{path}: {msg}"
                                   for line, msg in problems))


def num(v: float) -> str:
    """A measured value or a bound, to four significant digits."""
    return f"{v:.4g}"


def hint(name: object, choices: Iterable[str]) -> str:
    """`` (did you mean 'x'?)`` for a close match among ``choices``, else nothing."""
    close = difflib.get_close_matches(str(name), list(choices), n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


@dataclass
class Threshold:
    """``lo <= value <= hi``, either bound optional (a validated threshold has one)."""

    lo: float | None = None
    hi: float | None = None

    def passes(self, v: float | None) -> bool:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            return False
        return (self.lo is None or v >= self.lo) and (self.hi is None or v <= self.hi)

    def text(self, unit: str = "") -> str:
        u = f" {unit}" if unit else ""
        if self.lo is not None and self.hi is not None:
            return f"{num(self.lo)}..{num(self.hi)}{u}"
        if self.hi is not None:
            return f"<= {num(self.hi)}{u}"
        return f">= {num(self.lo)}{u}" if self.lo is not None else f"any{u}"


@dataclass
class Check:
    """One measured value against its threshold."""

    name: str
    measured: Any
    threshold: str
    passed: bool
    unit: str = ""
    note: str = ""

    def measured_text(self) -> str:
        v = self.measured
        if isinstance(v, float):
            return f"{num(v)}{' ' + self.unit if self.unit else ''}"
        if v is None:
            return "n/a"
        return f"{v}{' ' + self.unit if self.unit and not isinstance(v, str) else ''}"

    def message(self) -> str:
        return (f"{self.name}: measured {self.measured_text()}, threshold {self.threshold}"
                + (f" ({self.note})" if self.note else ""))


@dataclass
class Step:
    """One step of a script: its settings as written, validated, and once run, its result."""

    index: int
    kind: str
    name: str
    line: int
    cfg: LDict
    overrides: list[str]
    thresholds: dict[str, Threshold] = field(default_factory=dict)
    #: the step's kind with its validated settings (None only while the script has problems)
    prepared: StepKind | None = None
    # results
    status: str = "not run"              # passed | failed | skipped | error | not run | deselected
    checks: list[Check] = field(default_factory=list)
    reason: str = ""
    run_dirs: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def title(self) -> str:
        return f"{self.index:02d} {self.kind}: {self.name}"


@dataclass
class Script:
    path: str
    description: str
    stage_path: str | None
    overrides: list[str]
    lockstep: bool
    steps: list[Step]
