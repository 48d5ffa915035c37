"""Collecting a script's problems: typed settings read from its YAML, each mistake with its line.

Validation never stops at the first problem: the operator gets every one at once.
"""

from __future__ import annotations

import math
from typing import Any

import yaml

from pumhil.ops.accept.lines import LDict
from pumhil.ops.accept.metrics import Metrics
from pumhil.ops.accept.model import Threshold, hint

__all__ = ["Problems", "thresholds", "overrides"]


def _finite_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


class Problems:
    """The problems of one script (``(line, message)``) and the readers that record them."""

    def __init__(self, path: str):
        self.path = path
        self.problems: list[tuple[int, str]] = []

    def err(self, line: int, msg: str) -> None:
        self.problems.append((line, msg))

    def number(self, d: LDict, key: str, where: str, *, lo: float | None = None,
               lo_open: bool = False, hi: float | None = None) -> float | None:
        """``d[key]`` as a finite number within the bounds, else a problem and None."""
        v = d.get(key)
        line = d.line_of(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            self.err(line, f"{where}.{key}: expected a number, got {v!r}")
            return None
        f = float(v)
        if not math.isfinite(f):
            self.err(line, f"{where}.{key}: expected a finite number, got {v!r}")
            return None
        if lo is not None and (f <= lo if lo_open else f < lo):
            self.err(line, f"{where}.{key}: must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
            return None
        if hi is not None and f > hi:
            self.err(line, f"{where}.{key}: must be <= {hi:g}, got {v!r}")
            return None
        return f

    def optional(self, d: LDict, key: str, where: str, default: float, **bounds: Any) -> float | None:
        """:meth:`number` if ``key`` is given, else ``default``."""
        return self.number(d, key, where, **bounds) if key in d else default

    def point(self, d: LDict, key: str, where: str) -> tuple[float, float] | None:
        """``d[key]`` as ``(x_mm, y_mm)``, else a problem and None."""
        v = d.get(key)
        if not isinstance(v, list) or len(v) != 2 or not all(_finite_number(x) for x in v):
            self.err(d.line_of(key), f"{where}.{key}: expected [x_mm, y_mm] (two finite numbers), "
                                     f"got {v!r}")
            return None
        return float(v[0]), float(v[1])


def thresholds(v: Problems, d: LDict, where: str, allowed: Metrics) -> dict[str, Threshold]:
    """The step's ``thresholds:``, each metric one the step measures."""
    raw = d.get("thresholds")
    if raw is None:
        return {}
    line = d.line_of("thresholds")
    if not isinstance(raw, dict):
        v.err(line, f"{where}.thresholds: expected a mapping of metric: threshold, got {raw!r}")
        return {}
    out: dict[str, Threshold] = {}
    for metric, t in raw.items():
        ml = raw.line_of(metric) if isinstance(raw, LDict) else line
        if metric not in allowed:
            known = ", ".join(allowed) if allowed else "none"
            v.err(ml, f"{where}.thresholds: unknown metric {metric!r}{hint(metric, allowed)}; "
                      f"known for this step: {known}")
            continue
        th = _threshold(v, ml, f"{where}.thresholds.{metric}", t)
        if th is not None:
            out[metric] = th
    return out


def _threshold(v: Problems, line: int, where: str, t: Any) -> Threshold | None:
    """A bare number (a maximum) or ``{max: V, min: V}``."""
    if isinstance(t, (int, float)) and not isinstance(t, bool):
        if not math.isfinite(t):
            v.err(line, f"{where}: expected a finite number, got {t!r}")
            return None
        return Threshold(hi=float(t))
    if not isinstance(t, dict):
        v.err(line, f"{where}: expected a number (a maximum) or {{max: V, min: V}}, got {t!r}")
        return None
    bad = [k for k in t if k not in ("max", "min")]
    if bad:
        v.err(line, f"{where}: unknown bound {bad[0]!r}{hint(bad[0], ('max', 'min'))} "
                    f"(use max: and/or min:)")
        return None
    if not t:
        v.err(line, f"{where}: give max: and/or min:")
        return None
    th, ok = Threshold(), True
    for bound in ("max", "min"):
        if bound not in t:
            continue
        x = t[bound]
        if not _finite_number(x):
            v.err(line, f"{where}.{bound}: expected a finite number, got {x!r}")
            ok = False
        elif bound == "max":
            th.hi = float(x)
        else:
            th.lo = float(x)
    if not ok:
        return None
    if th.lo is not None and th.hi is not None and th.lo > th.hi:
        v.err(line, f"{where}: min {th.lo:g} is above max {th.hi:g}")
        return None
    return th


def overrides(v: Problems, d: LDict, where: str) -> list[str]:
    """``set:`` as ``key=value`` strings (a list of them, or a mapping)."""
    raw = d.get("set")
    if raw is None:
        return []
    line = d.line_of("set")
    if isinstance(raw, dict):  # set: {key: value}
        return [f"{k}={_yaml_scalar(x)}" for k, x in raw.items()]
    if not isinstance(raw, list) or not all(isinstance(x, str) for x in raw):
        v.err(line, f"{where}.set: expected a list of key=value strings or a mapping, got {raw!r}")
        return []
    bad = [x for x in raw if "=" not in x]
    if bad:
        v.err(line, f"{where}.set: expected key=value, got {bad[0]!r}")
        return []
    return list(raw)


def _yaml_scalar(x: Any) -> str:
    return str(yaml.safe_dump(x, default_flow_style=True)).strip().removesuffix("...").strip()
