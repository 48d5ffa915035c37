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

__all__ = ["model_section", "with_model", "record"]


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
    """``stage_text`` with ``axes.<axis>.b0/a1/a0`` replaced, block-style YAML as the stage
    files are written; ``ValueError`` if a key is not found as ``key: value`` in its block."""
    out = stage_text.splitlines(keepends=True)
    for axis, r in results.items():
        for key in ("b0", "a1", "a0"):
            _replace(out, axis, key, _g(getattr(r.fit, key)))
    return "".join(out)


def _replace(lines: list[str], axis: str, key: str, value: str) -> None:
    section, axis_indent, current = None, None, None
    for i, line in enumerate(lines):
        m = re.match(r"^(\s*)([A-Za-z_]\w*)\s*:(.*)$", line)
        if not m:
            continue
        indent, name = len(m.group(1)), m.group(2)
        if indent == 0:
            section, axis_indent, current = name, None, None
        elif section != "axes":
            continue
        elif axis_indent is None or indent <= axis_indent:
            axis_indent, current = indent, name
        elif current == axis and name == key:
            was = m.group(3).split("#", 1)[0].strip()
            lines[i] = f"{m.group(1)}{key}: {value}    # pumhil identify (was {was})\n"
            return
    raise ValueError(f"axes.{axis}.{key}: not found as a 'key: value' line of the stage file")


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
            "rows": f.rows, "rows_total": f.rows_total, "rms_residual_mm_s2": f.rms_residual_mm_s2,
            "latency_s": latency_s[axis], "smoothing_s": f.settings.smoothing_s,
            "min_velocity_mm_s": f.settings.min_velocity_mm_s,
        }
    return doc
