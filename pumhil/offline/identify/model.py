"""The identified model in the stage config's format, and the record of the whole fit.

``model_section`` prints the ``axes:`` keys the controllers use (b0, a1, a0 of eq (1)) with
their intervals in comments, and friction and dead zone as comments (the controllers do not
take them; ``pumhil tune`` reads them from identification.json). ``with_model`` puts the
numbers into a stage file's text in place, keeping every comment and every other key, so the
written file is the operator's own stage file with the model identified.
"""

from __future__ import annotations

import re
from typing import Any

from pumhil.offline.identify.validate import AxisIdentification

__all__ = ["model_section", "with_model", "set_values", "record"]


def _g(v: float) -> str:
    return f"{v:.5g}"


def model_section(results: dict[str, AxisIdentification], header: str) -> str:
    lines = [f"# {header}", "axes:"]
    for axis, r in results.items():
        f = r.fit
        lines.append(f"  {axis}:")
        for key, unit in (("b0", "mm/(s^2 V)"), ("a1", "1/s"), ("a0", "1/s^2")):
            lo, hi = f.ci[key]
            lines.append(f"    {key}: {_g(getattr(f, key))}    # 95 % [{_g(lo)}, {_g(hi)}] {unit}")
        dz = (f"dead zone {f.dead_zone_v:.3f} V" if r.dead_zone_identified
              else "dead zone not separable from friction here: held at 0, F+- include b0 d")
        lines.append(f"    # Coulomb F+ {f.f_pos:.0f}, F- {f.f_neg:.0f} mm/s^2 ({f.f_pos / f.b0:.3f} / "
                     f"{f.f_neg / f.b0:.3f} V); {dz}; variance explained on the held-out segment "
                     f"{100 * r.vaf_holdout:.2f} %")
    return "\n".join(lines) + "\n"


def with_model(stage_text: str, results: dict[str, AxisIdentification]) -> str:
    """``stage_text`` with ``axes.<axis>.b0/a1/a0`` replaced (:func:`set_values`)."""
    return set_values(stage_text, {("axes", axis, key): _g(getattr(r.fit, key))
                                   for axis, r in results.items() for key in ("b0", "a1", "a0")},
                      "pumhil identify")


def set_values(text: str, values: dict[tuple[str, ...], str], tag: str) -> str:
    """Block-style YAML ``text`` (as the stage files are written) with the value of each key
    path replaced on its own line, the old value in a comment after ``tag``; every other line
    as it was. ``ValueError`` if a path is not a ``key: value`` line."""
    lines = text.splitlines(keepends=True)
    left = dict(values)
    stack: list[tuple[int, str]] = []
    for i, line in enumerate(lines):
        m = re.match(r"^(\s*)([A-Za-z_]\w*)\s*:(.*)$", line)
        if not m:
            continue
        indent = len(m.group(1))
        while stack and stack[-1][0] >= indent:
            stack.pop()
        stack.append((indent, m.group(2)))
        path = tuple(n for _, n in stack)
        if path in left:
            was = m.group(3).split("#", 1)[0].strip()
            lines[i] = f"{m.group(1)}{path[-1]}: {left.pop(path)}    # {tag} (was {was})\n"
    if left:
        raise ValueError(f"{'.'.join(next(iter(left)))}: not found as a 'key: value' line of the stage file")
    return "".join(lines)


def record(results: dict[str, AxisIdentification], latency_s: dict[str, float]) -> dict[str, Any]:
    """identification.json: every estimate, interval and figure of merit per axis."""
    doc: dict[str, Any] = {}
    for axis, r in results.items():
        f = r.fit
        doc[axis] = {
            "b0": f.b0, "a1": f.a1, "a0": f.a0, "coulomb_pos_mm_s2": f.f_pos, "coulomb_neg_mm_s2": f.f_neg,
            "dead_zone_v": f.dead_zone_v, "dead_zone_identified": r.dead_zone_identified,
            "dead_zone_halves_v": list(r.dead_zone_halves_v),
            "ci95": {k: list(v) for k, v in f.ci.items()},
            "vaf_holdout": r.vaf_holdout, "holdout_rows": r.holdout_rows,
            "rows": f.rows, "rows_total": f.rows_total, "lost_samples": r.lost_samples,
            "rms_residual_mm_s2": f.rms_residual_mm_s2,
            "latency_s": latency_s[axis], "smoothing_s": f.settings.smoothing_s,
            "min_velocity_mm_s": f.settings.min_velocity_mm_s,
        }
    return doc
