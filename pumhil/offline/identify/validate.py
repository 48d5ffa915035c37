"""One axis from its record to a validated model: the fit on a training segment, the dead zone
only where the data separates it, the variance explained on a held-out segment, and the
measured frequency response at the multisine's lines against the fit.

Variance explained (VAF) is that of the smoothed acceleration on the held-out samples that
move (:func:`pumhil.offline.identify.fit.regressors`' rows): 1 - sum(e^2) / sum((a - mean a)^2),
with the model fitted on the training segment only.

The dead zone d and the friction levels F+- are told apart only where the command reverses
while the axis moves. Under a hold with a multisine that is rare: on the simulated stage the
residual is nearly flat in d, and the profile's minimum wanders between 0 and the bound with
the smoothing width (a few mm/s^2 of model error decide it). So by default d is held at 0 and
F+- are the friction plus b0 d: the stage needs F+-/b0 volts to move, however that splits. On
request (``estimate_dead_zone``) d is estimated and kept only when the profile's interval is
narrow and the two halves of the training data agree.

The frequency response is measured as Q / U at each line (whole periods, averaged), with U the
effective input: the held, delayed command (zero-order hold and latency taken out) minus the
fitted friction over b0, i.e. the linear part of eq (1) alone, ``b0 / (s^2 + a1 s + a0)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pumhil.offline.identify.fit import AxisFit, FitSettings, dead_zone, fit_axis, regressors

__all__ = ["AxisIdentification", "identify_axis", "model_response", "DEAD_ZONE_TOLERANCE_V"]

#: the dead zone counts as identified when its 95 % half-width and the two training halves'
#: disagreement are both within this
DEAD_ZONE_TOLERANCE_V = 0.05


@dataclass(frozen=True)
class AxisIdentification:
    axis: str
    fit: AxisFit
    dead_zone_identified: bool
    dead_zone_halves_v: tuple[float, float]
    vaf_holdout: float
    holdout_rows: int
    #: a stretch of the held-out segment: time (s), measured and model acceleration (mm/s^2)
    holdout_t_s: np.ndarray
    holdout_acc: np.ndarray
    holdout_model: np.ndarray
    #: frequency response at the lines: f (Hz), measured and fitted (mm/V, complex)
    frf_f_hz: np.ndarray
    frf_measured: np.ndarray
    frf_model: np.ndarray
    #: slots of the sample grid without a sample (lost or late TPDOs), left out
    lost_samples: int = 0


def model_response(f_hz: np.ndarray, b0: float, a1: float, a0: float) -> np.ndarray:
    """Eq (1)'s linear part, ``b0 / (s^2 + a1 s + a0)`` at s = j 2 pi f, mm/V."""
    s = 2j * math.pi * np.asarray(f_hz, dtype=float)
    return b0 / (s * s + a1 * s + a0)


def _vaf(acc: np.ndarray, model: np.ndarray) -> float:
    e = acc - model
    dev = acc - acc.mean()
    return 1.0 - float(e @ e) / float(dev @ dev)


def _dead_zone(q: np.ndarray, u: np.ndarray, period_s: float, s: FitSettings,
               train: np.ndarray, estimate: bool) -> tuple[AxisFit, bool, tuple[float, float]]:
    """With ``estimate``, the fit with d estimated if the data separates it; else (or if it
    does not) with d = 0, F+- the friction plus b0 d."""
    if not estimate:
        return fit_axis(q, u, period_s, dataclasses.replace(s, dead_zone_v=0.0), use=train), False, \
            (math.nan, math.nan)
    full = fit_axis(q, u, period_s, s, use=train)
    idx = np.flatnonzero(train)
    mid = idx[len(idx) // 2]
    halves = []
    for part in (train & (np.arange(len(q)) < mid), train & (np.arange(len(q)) >= mid)):
        try:
            halves.append(fit_axis(q, u, period_s, s, use=part).dead_zone_v)
        except ValueError:
            halves.append(math.nan)
    lo, hi = full.ci["dead_zone_v"]
    ok = (hi - lo) / 2 <= DEAD_ZONE_TOLERANCE_V and abs(halves[0] - halves[1]) <= DEAD_ZONE_TOLERANCE_V
    if ok:
        return full, True, (halves[0], halves[1])
    lumped = fit_axis(q, u, period_s, dataclasses.replace(s, dead_zone_v=0.0), use=train)
    return lumped, False, (halves[0], halves[1])


def _frf(q: np.ndarray, u: np.ndarray, f: AxisFit, period_s: float, lines_hz: np.ndarray,
         excitation_period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Q / U_eff at the lines, averaged over the record's whole excitation periods."""
    n = int(round(excitation_period_s / period_s))
    p = len(q) // n
    if p < 1:
        raise ValueError("the record is shorter than one excitation period")
    sl = slice(len(q) - p * n, len(q))
    r = regressors(q, u, period_s, f.settings)
    fric = np.where(r.vel > 0, f.f_pos, 0.0) - np.where(r.vel < 0, f.f_neg, 0.0)
    k = np.round(lines_hz * excitation_period_s).astype(int)

    def lines(x: np.ndarray) -> np.ndarray:
        return np.fft.rfft(x[sl].reshape(p, n).mean(axis=0))[k]

    w = 2 * math.pi * lines_hz
    hold = (1 - np.exp(-1j * w * period_s)) / (1j * w * period_s) * np.exp(-1j * w * f.settings.latency_s)
    u_eff = lines(dead_zone(u, f.dead_zone_v)) * hold - lines(fric) / f.b0
    return lines(q) / u_eff, model_response(lines_hz, f.b0, f.a1, f.a0)


def identify_axis(axis: str, q_mm: np.ndarray, u_v: np.ndarray, period_s: float, settings: FitSettings,
                  holdout_share: float, lines_hz: np.ndarray, excitation_period_s: float,
                  estimate_dead_zone: bool = False, gaps: np.ndarray | None = None) -> AxisIdentification:
    """Fit on the first ``1 - holdout_share`` of the samples, validate on the rest; the dead
    zone lumped into F+- unless ``estimate_dead_zone``. ``gaps``: slots without a sample,
    left out with the smoothing kernel's reach on either side."""
    q = np.asarray(q_mm, dtype=float)
    u = np.asarray(u_v, dtype=float)
    n = len(q)
    cut = int(round(n * (1 - holdout_share)))
    ok = np.ones(n, dtype=bool)
    if gaps is not None and np.any(gaps):
        reach = int(math.ceil(7 * settings.smoothing_s / period_s)) + 2
        for i in np.flatnonzero(gaps):
            ok[max(0, i - reach):i + reach] = False
    train = (np.arange(n) < cut) & ok
    f, identified, halves = _dead_zone(q, u, period_s, settings, train, estimate_dead_zone)
    r = regressors(q, u, period_s, f.settings)
    hold_rows = r.rows & (np.arange(n) >= cut) & ok
    model = r.matrix(f.dead_zone_v) @ f.theta
    if hold_rows.sum() < 50:
        raise ValueError(f"only {int(hold_rows.sum())} held-out samples move: lengthen the experiment")
    vaf = _vaf(r.acc[hold_rows], model[hold_rows])
    show = slice(cut, min(n, cut + int(round(1.0 / period_s))))  # one second of it
    t = np.arange(n) * period_s
    acc_show = np.where(r.rows[show], r.acc[show], np.nan)
    frf_meas, frf_model = _frf(q, u, f, period_s, np.asarray(lines_hz, dtype=float), excitation_period_s)
    return AxisIdentification(axis=axis, fit=f, dead_zone_identified=identified, dead_zone_halves_v=halves,
                              vaf_holdout=vaf, holdout_rows=int(hold_rows.sum()), holdout_t_s=t[show],
                              holdout_acc=acc_show, holdout_model=np.where(r.rows[show], model[show], np.nan),
                              frf_f_hz=np.asarray(lines_hz, dtype=float), frf_measured=frf_meas,
                              frf_model=frf_model,
                              lost_samples=0 if gaps is None else int(np.count_nonzero(gaps)))
