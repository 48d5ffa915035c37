"""The fit: eq (1)'s model of one axis, with Coulomb friction and the drive's dead zone.

Per axis (q in mm, u in V; the paper's eqs (1)-(3), the model the controllers use plus the
friction and dead zone they do not)::

    q'' = -a1 q' - a0 q + b0 dz(u(t - L)) - F+ [q' > 0] + F- [q' < 0]
    dz(u) = u - sign(u) d   for |u| > d,   0 otherwise

u is the command sent each sample, held (zero-order hold) from the sample plus the bus latency L
to the next; d is the dead zone. A constant acceleration (eq (3)'s f_2, cable drag) is not
separable from the two friction levels (on moving samples [q' > 0] + [q' < 0] = 1), so F+ and
F- hold it: F+ = Fc+ - f2, F- = Fc- + f2.

Continuous-time, by equation error on smoothed signals (a state-variable filter): both sides
are convolved with one Gaussian kernel g of width ``smoothing_s``, so that the derivatives of
q are those of g (``g' * q``, ``g'' * q``) and the held, delayed command is integrated exactly
against g (``u_k`` times the integral of g over its hold interval). The equation then holds for
the smoothed signals exactly wherever it holds for the true ones: in the samples whose kernel
window sees the axis moving faster than ``min_velocity_mm_s`` throughout (no reversal, no stick
phase, no Stribeck hump). Those are the rows of the regression; the rest is left out.

Linear least squares in (a1, a0, b0, F+, F-) for a given d, and d by minimising the residual
over [0, ``dead_zone_max_v``] (golden section on a bracket found on a grid), or d held at a
given value. The split between d and F+- shows only where the command reverses while the axis
still moves (braking harder than friction and damping do): elsewhere sign(u) = sign(q') and
only F+- + b0 d is determined (:mod:`pumhil.offline.identify.validate` checks which). The confidence
intervals are 95 % from the heteroscedasticity and autocorrelation consistent covariance
(Newey-West, lags over the kernel's width: the smoothing correlates neighbouring residuals),
and for d from the profile of the residual (the rise of chi^2(1) = 3.84 over the effective
number of samples).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["FitSettings", "AxisFit", "Regressors", "fit_axis", "regressors", "dead_zone"]

NAMES = ("a1", "a0", "b0", "f_pos", "f_neg")
Z95 = 1.959963984540054
CHI2_1_95 = 3.841458820694124


@dataclass(frozen=True)
class FitSettings:
    smoothing_s: float = 0.003        # the Gaussian's standard deviation
    min_velocity_mm_s: float = 4.0    # rows whose window moves slower somewhere are left out
    dead_zone_max_v: float = 0.5      # the dead zone is searched in [0, this]
    latency_s: float = 0.0            # sample to actuation (the bus model's, or measured)
    dead_zone_v: float | None = None  # None: estimated; a number: held there


@dataclass(frozen=True)
class AxisFit:
    """The estimates (a1 1/s, a0 1/s^2, b0 mm/(s^2 V), F+ and F- mm/s^2, dead zone V), their
    95 % intervals (lo, hi), and how much of the data they rest on."""

    a1: float
    a0: float
    b0: float
    f_pos: float
    f_neg: float
    dead_zone_v: float
    ci: dict[str, tuple[float, float]]
    rows: int              # samples in the regression
    rows_total: int        # samples offered
    rms_residual_mm_s2: float
    settings: FitSettings

    @property
    def theta(self) -> np.ndarray:
        return np.array([self.a1, self.a0, self.b0, self.f_pos, self.f_neg])

    def moving_share(self) -> float:
        return self.rows / self.rows_total if self.rows_total else 0.0


def dead_zone(u_v: np.ndarray, d_v: float) -> np.ndarray:
    """The drive's dead zone on the held command: 0 inside ±d, shifted by d outside."""
    return np.where(np.abs(u_v) > d_v, u_v - np.sign(u_v) * d_v, 0.0)


def _kernels(sigma_s: float, period_s: float, latency_s: float) -> tuple[np.ndarray, ...]:
    """Sampled g, g', g'' (times the period: sums approximate the convolution integrals) on
    -M..M, and the hold kernel on -M..M+2: the integral of g over a command's hold interval
    [kT + L, (k+1)T + L] seen from sample n = k + m."""
    # out to 7 sigma: a truncated g'' sums to -2 g'(cut) instead of 0, a leak of q into q''
    # (at 4 sigma, 15 1/s^2 for sigma = 3 ms: 6 % of X's a0)
    m = int(math.ceil(7 * sigma_s / period_s)) + 1
    tau = np.arange(-m, m + 1) * period_s
    g = np.exp(-0.5 * (tau / sigma_s) ** 2) / (sigma_s * math.sqrt(2 * math.pi))
    g1 = -tau / sigma_s ** 2 * g
    g2 = (tau ** 2 / sigma_s ** 4 - 1 / sigma_s ** 2) * g
    mh = np.arange(-m, m + 3)
    erf = np.vectorize(math.erf)

    def cdf(x: np.ndarray) -> np.ndarray:
        return 0.5 * (1 + erf(x / (sigma_s * math.sqrt(2))))

    hold = cdf(mh * period_s - latency_s) - cdf(mh * period_s - latency_s - period_s)
    return g * period_s, g1 * period_s, g2 * period_s, hold, np.array([m])


def _smooth(x: np.ndarray, kernel: np.ndarray, first: int) -> np.ndarray:
    """y[n] = sum_j kernel[j] x[n - (first + j)]: the kernel's index j is the lag first + j."""
    full = np.convolve(x, kernel)
    # full[i] = sum_j kernel[j] x[i - j]; y[n] = full[n - first]
    out = np.full(len(x), np.nan)
    lo = max(0, first)
    hi = min(len(x), len(full) + first)
    out[lo:hi] = full[lo - first:hi - first]
    return out


@dataclass(frozen=True)
class Regressors:
    """The smoothed signals of one axis: acceleration, velocity, position, the friction
    indicators, the held command (before the dead zone), the rows that count."""

    acc: np.ndarray
    vel: np.ndarray
    pos: np.ndarray
    s_pos: np.ndarray
    s_neg: np.ndarray
    u_v: np.ndarray          # the raw commands, for the dead zone
    hold: np.ndarray          # the hold kernel
    first_hold: int
    rows: np.ndarray          # bool mask
    lags: int

    def command(self, d_v: float) -> np.ndarray:
        """The smoothed, held, delayed command after a dead zone of ``d_v``."""
        return _smooth(dead_zone(self.u_v, d_v), self.hold, self.first_hold)

    def matrix(self, d_v: float) -> np.ndarray:
        """Columns of (a1, a0, b0, F+, F-): -q', -q, dz(u), -[q' > 0], [q' < 0]."""
        return np.column_stack([-self.vel, -self.pos, self.command(d_v), -self.s_pos, self.s_neg])


def regressors(q_mm: np.ndarray, u_v: np.ndarray, period_s: float, s: FitSettings) -> Regressors:
    """The smoothed signals of samples ``q_mm`` (position at sample k) and ``u_v`` (command
    computed at sample k, acting from kT + L to (k+1)T + L), uniformly ``period_s`` apart."""
    q = np.asarray(q_mm, dtype=float)
    u = np.asarray(u_v, dtype=float)
    if q.shape != u.shape or q.ndim != 1:
        raise ValueError(f"q and u must be 1-D of one length, got {q.shape} and {u.shape}")
    if not 0 <= s.latency_s < period_s:
        raise ValueError(f"latency_s must be in [0, {period_s}) s, got {s.latency_s!r}")
    g0, g1, g2, hold, (m,) = _kernels(s.smoothing_s, period_s, s.latency_s)
    first = -m
    vel = _smooth(q, g1, first)
    acc = _smooth(q, g2, first)
    pos = _smooth(q, g0, first)
    s_pos = _smooth((vel > 0).astype(float), g0, first)
    s_neg = _smooth((vel < 0).astype(float), g0, first)
    # a row counts when its window (±3 sigma: 99.7 % of the kernel's weight) moves one way,
    # fast: a running minimum of |q'|
    w = int(math.ceil(3 * s.smoothing_s / period_s))
    speed = np.where(np.isfinite(vel), np.abs(vel), 0.0)
    win = np.lib.stride_tricks.sliding_window_view(np.pad(speed, w, constant_values=0.0), 2 * w + 1)
    rows = win.min(axis=1) >= s.min_velocity_mm_s
    rows[: 2 * m + 3] = False
    rows[-(2 * m + 3):] = False
    return Regressors(acc, vel, pos, s_pos, s_neg, u, hold, -m, rows, 2 * m + 1)


def _solve(r: Regressors, d_v: float, rows: np.ndarray) -> tuple[np.ndarray, float, np.ndarray]:
    x = r.matrix(d_v)[rows]
    y = r.acc[rows]
    theta, *_ = np.linalg.lstsq(x, y, rcond=None)
    e = y - x @ theta
    return theta, float(e @ e), e


def _bracket(r: Regressors, rows: np.ndarray, d_max: float) -> float:
    """The dead zone minimising the residual: the best of a grid, refined by golden section."""
    grid = np.linspace(0.0, d_max, 21)
    rss = [_solve(r, d, rows)[1] for d in grid]
    i = int(np.argmin(rss))
    lo, hi = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    phi = (math.sqrt(5) - 1) / 2
    a, b = hi - phi * (hi - lo), lo + phi * (hi - lo)
    fa, fb = _solve(r, a, rows)[1], _solve(r, b, rows)[1]
    for _ in range(40):
        if fa < fb:
            hi, b, fb = b, a, fa
            a = hi - phi * (hi - lo)
            fa = _solve(r, a, rows)[1]
        else:
            lo, a, fa = a, b, fb
            b = lo + phi * (hi - lo)
            fb = _solve(r, b, rows)[1]
    return 0.5 * (lo + hi)


def _hac_cov(x: np.ndarray, e: np.ndarray, lags: int) -> tuple[np.ndarray, float]:
    """Newey-West covariance of the least-squares estimate, and the variance inflation of the
    residual's mean (long-run over plain variance: the effective-sample divisor)."""
    xtx_inv = np.linalg.inv(x.T @ x)
    xe = x * e[:, None]
    s = xe.T @ xe
    lr = float(e @ e)
    for lag in range(1, lags + 1):
        w = 1.0 - lag / (lags + 1)
        c = xe[lag:].T @ xe[:-lag]
        s += w * (c + c.T)
        lr += 2 * w * float(e[lag:] @ e[:-lag])
    return xtx_inv @ s @ xtx_inv, max(lr / float(e @ e), 1.0)


def _dead_zone_interval(r: Regressors, rows: np.ndarray, d: float, rss: float, inflation: float,
                        d_max: float) -> tuple[float, float]:
    """Where the profile residual stays within chi^2(1) of its minimum (on the effective
    number of samples), searched on a grid around d."""
    n_eff = rows.sum() / inflation
    limit = rss * (1 + CHI2_1_95 / n_eff)
    grid = np.linspace(0.0, d_max, 201)
    inside = [g for g in grid if _solve(r, g, rows)[1] <= limit] or [d]
    return min(min(inside), d), max(max(inside), d)


def fit_axis(q_mm: np.ndarray, u_v: np.ndarray, period_s: float, settings: FitSettings,
             use: np.ndarray | None = None) -> AxisFit:
    """Fit one axis on the samples ``use`` (bool mask, default all): see the module doc.
    ``ValueError`` when too few samples move (the excitation did not break friction)."""
    r = regressors(q_mm, u_v, period_s, settings)
    rows = r.rows if use is None else r.rows & np.asarray(use, dtype=bool)
    offered = len(q_mm) if use is None else int(np.sum(use))
    if rows.sum() < 200:
        raise ValueError(f"only {int(rows.sum())} of {offered} samples moved faster than "
                         f"{settings.min_velocity_mm_s:g} mm/s in one direction: too few to fit")
    fixed = settings.dead_zone_v
    d = _bracket(r, rows, settings.dead_zone_max_v) if fixed is None else fixed
    theta, rss, e = _solve(r, d, rows)
    # the residual as a series (zeros where left out) for the autocorrelation
    x = r.matrix(d)[rows]
    cov, inflation = _hac_cov(x, e, r.lags)
    half = Z95 * np.sqrt(np.diag(cov))
    ci = {n: (float(t - h), float(t + h)) for n, t, h in zip(NAMES, theta, half)}
    ci["dead_zone_v"] = ((d, d) if fixed is not None
                         else _dead_zone_interval(r, rows, d, rss, inflation, settings.dead_zone_max_v))
    return AxisFit(a1=float(theta[0]), a0=float(theta[1]), b0=float(theta[2]), f_pos=float(theta[3]),
                   f_neg=float(theta[4]), dead_zone_v=float(d), ci=ci, rows=int(rows.sum()),
                   rows_total=offered, rms_residual_mm_s2=math.sqrt(rss / rows.sum()),
                   settings=settings)
