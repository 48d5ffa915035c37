"""Tracking metrics of the paper's eq (33), in micrometres.

    mu_e = sqrt(1/N sum e_i^2)          RMS error per axis
    M_e  = max |e|                       maximum absolute error per axis
    A_e  = 1/N sum sqrt(e_x^2 + e_y^2)   average composite error

over the N samples of the evaluation window. Every experiment states its window
(``evaluation.start_s`` to ``evaluation.end_s``, default to the end): it starts after the
reference's fade-in and the controllers' first transient, as the paper's tables describe steady
tracking. The same function produces every ``metrics.json`` of the project.
"""

from __future__ import annotations

import numpy as np

MM_TO_UM = 1000.0


def tracking_metrics(e_x_mm: np.ndarray, e_y_mm: np.ndarray) -> dict:
    """Eq (33) over the given samples; errors in mm in, metrics in µm out.

    Returns ``{"x": {"rms_um", "max_um"}, "y": {"rms_um", "max_um"}, "ae_um", "n_samples"}``.
    """
    ex = np.asarray(e_x_mm, dtype=float) * MM_TO_UM
    ey = np.asarray(e_y_mm, dtype=float) * MM_TO_UM
    if ex.shape != ey.shape or ex.ndim != 1:
        raise ValueError(f"error series must be 1-D and of equal length, got {ex.shape} and {ey.shape}")
    if ex.size == 0:
        raise ValueError("no samples in the evaluation window")
    return {
        "x": {"rms_um": float(np.sqrt(np.mean(ex * ex))), "max_um": float(np.max(np.abs(ex)))},
        "y": {"rms_um": float(np.sqrt(np.mean(ey * ey))), "max_um": float(np.max(np.abs(ey)))},
        "ae_um": float(np.mean(np.hypot(ex, ey))),
        "n_samples": int(ex.size),
    }


def window_mask(t_s: np.ndarray, start_s: float, end_s: float | None = None) -> np.ndarray:
    """Samples with ``start_s <= t < end_s`` (``end_s`` None: to the end)."""
    t = np.asarray(t_s)
    m = t >= start_s
    if end_s is not None:
        m &= t < end_s
    return m


def windowed_metrics(t_s, e_x_mm, e_y_mm, start_s: float, end_s: float | None = None) -> dict:
    m = window_mask(t_s, start_s, end_s)
    return tracking_metrics(np.asarray(e_x_mm)[m], np.asarray(e_y_mm)[m])
