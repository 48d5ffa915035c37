"""The paper's published numbers (Ming et al., Mechatronics 2021), vendored as project data.

``paper_cell(experiment)`` returns, per controller, the metrics in the same shape as ours
(``{"x": {"rms_um", "max_um"}, "y": {...}, "ae_um"}``), with ``None`` where the paper gives no
number (Tables 2 and 3 report the X axis only; section 5.1 reports only X's RMS for ASMC with
and without coupling adaptation).
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources

CONTROLLER_NAMES = ("pid", "smc_eso", "asmc")
COUPLING_VARIANT = "asmc_no_coupling"


@lru_cache(maxsize=1)
def tables() -> dict:
    return json.loads(resources.files("pumhil").joinpath("data/paper_tables.json").read_text())


def _axis_only(cell: dict) -> dict:
    return {"x": {"rms_um": cell["rms_um"], "max_um": cell["max_um"]}, "y": None, "ae_um": None}


def paper_cell(table: str, key: str | None) -> dict[str, dict]:
    """The paper's metrics for one experiment, keyed by controller (and variant)."""
    t = tables()
    if table == "table1_circle":
        return {c: t[table][key][c] for c in CONTROLLER_NAMES}
    if table in ("table2_triangle", "table3_robustness"):
        return {c: _axis_only(t[table][key][c]) for c in CONTROLLER_NAMES}
    if table == "table4_specified_motion":
        return {c: t[table][c] for c in CONTROLLER_NAMES}
    if table == "section51_coupling":
        s = t[table]
        return {
            "asmc": {"x": {"rms_um": s["x_rms_um_with_coupling_adaptation"], "max_um": None}, "y": None, "ae_um": None},
            COUPLING_VARIANT: {"x": {"rms_um": s["x_rms_um_without_coupling_adaptation"], "max_um": None},
                               "y": None, "ae_um": None},
        }
    raise KeyError(table)
