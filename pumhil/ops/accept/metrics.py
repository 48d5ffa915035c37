"""The metrics of a run's metrics.json that a script may put thresholds on."""

from __future__ import annotations

from typing import Any

__all__ = ["EXPERIMENT_METRICS", "Metrics", "experiment_units", "dig", "as_float"]

#: A step kind's metrics: name -> (unit, what).
Metrics = dict[str, tuple[str, str]]

#: experiment metrics: name -> (path in metrics.json, unit, what)
EXPERIMENT_METRICS: dict[str, tuple[tuple[str, ...], str, str]] = {
    "x.rms_um": (("x", "rms_um"), "µm", "X RMS error, eq (33)"),
    "x.max_um": (("x", "max_um"), "µm", "X maximum error, eq (33)"),
    "y.rms_um": (("y", "rms_um"), "µm", "Y RMS error, eq (33)"),
    "y.max_um": (("y", "max_um"), "µm", "Y maximum error, eq (33)"),
    "ae_um": (("ae_um",), "µm", "average composite error, eq (33)"),
    "timing.lateness_p50_us": (("timing", "lateness_us", "p50"), "µs", "SYNC lateness, median"),
    "timing.lateness_p99_us": (("timing", "lateness_us", "p99"), "µs", "SYNC lateness, 99th percentile"),
    "timing.lateness_p99_9_us": (("timing", "lateness_us", "p99_9"), "µs", "SYNC lateness, 99.9th percentile"),
    "timing.lateness_max_us": (("timing", "lateness_us", "max"), "µs", "SYNC lateness, maximum"),
    "timing.host_p50_us": (("timing", "host_us", "p50"), "µs", "host time, median"),
    "timing.host_p99_us": (("timing", "host_us", "p99"), "µs", "host time, 99th percentile"),
    "timing.host_max_us": (("timing", "host_us", "max"), "µs", "host time, maximum"),
    "timing.overruns": (("timing", "overruns"), "", "late cycles"),
    "timing.overrun_share": (("timing", "overrun_share"), "", "share of late cycles"),
    "timing.missing_sample_cycles": (("timing", "missing_sample_cycles"), "", "cycles with a missing sample"),
    "bus.errors": (("bus", "errors"), "", "malformed frames + send errors"),
    "bus.late_tpdos": (("bus", "late_tpdos"), "", "TPDOs after their cycle's window"),
    "bus.frames_dropped": (("bus", "frames_dropped"), "", "frames lost to transient send errors"),
    "bus.load_measured": (("bus", "load_measured"), "", "bus load from the frames exchanged"),
    "records.dropped": (("records", "dropped"), "", "records the CSV writer lost"),
}


def experiment_units() -> Metrics:
    """:data:`EXPERIMENT_METRICS` as a step kind's metrics table (unit, what)."""
    return {k: (v[1], v[2]) for k, v in EXPERIMENT_METRICS.items()}


def dig(d: Any, path: tuple[str, ...]) -> Any:
    """``d[path[0]][path[1]]...``, None where a level is missing."""
    for k in path:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


def as_float(v: Any) -> float | None:
    """A measured value as a float (None stays None; anything else not a number is None)."""
    if v is None:
        return None
    if isinstance(v, bool):
        return float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return None
