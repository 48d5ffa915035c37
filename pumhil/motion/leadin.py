"""The minimum-jerk move from where the stage rests to the trajectory's start."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["min_jerk", "lead_in_us"]

Pair = tuple[float, float]


def min_jerk(p0: Pair, p1: Pair, t_s: float, T_s: float) -> tuple[Pair, Pair, Pair]:
    """Minimum-jerk move from ``p0`` to ``p1`` in ``T_s``: (pos, vel, acc) per axis at ``t_s``."""
    if T_s <= 0.0 or t_s >= T_s:
        return p1, (0.0, 0.0), (0.0, 0.0)
    tau = t_s / T_s if t_s > 0.0 else 0.0
    t2 = tau * tau
    s = t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2) / T_s
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2) / (T_s * T_s)
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    return ((p0[0] + s * dx, p0[1] + s * dy), (ds * dx, ds * dy), (dds * dx, dds * dy))


def lead_in_us(dist_mm: float, loop_cfg: Any, period_us: int) -> int:
    """Duration of the move to the trajectory's start, whole periods in us (0: no move).

    ``dist_mm``: the larger axis distance from where the stage is to the start. The move
    takes ``dist / lead_in_speed_mm_s`` (at least ``lead_in_min_s``), rounded up to a period."""
    if dist_mm <= loop_cfg.lead_in_tolerance_mm:
        return 0
    T = max(loop_cfg.lead_in_min_s, dist_mm / loop_cfg.lead_in_speed_mm_s)
    return int(math.ceil(T * 1e6 / period_us - 1e-9)) * period_us
