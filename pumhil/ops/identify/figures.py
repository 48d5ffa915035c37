"""The identification report's figures (matplotlib, Agg): per axis the measured frequency
response against the fit (Bode), the held-out segment's acceleration against the model
(time-domain validation), and the residuals."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pumhil.offline.identify.validate import AxisIdentification

__all__ = ["bode", "time_domain", "write_figures"]


def _figure(rows: int, height: float):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    fig = Figure(figsize=(8, height), layout="constrained")
    return fig, fig.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]


def bode(r: AxisIdentification):
    """Magnitude (dB, mm/V) and phase (deg) of the measured response and the fit."""
    fig, (mag, ph) = _figure(2, 6.0)
    f = r.frf_f_hz
    for h, style, label in ((r.frf_measured, "o", "measured (friction and dead zone taken out)"),
                            (r.frf_model, "-", "fit b0 / (s^2 + a1 s + a0)")):
        mag.semilogx(f, 20 * np.log10(np.abs(h)), style, label=label, ms=4)
        ph.semilogx(f, np.degrees(np.unwrap(np.angle(h))), style, ms=4)
    fit = r.fit
    mag.set_title(f"{r.axis.upper()}: b0 = {fit.b0:.4g}, a1 = {fit.a1:.4g}, a0 = {fit.a0:.4g}")
    mag.set_ylabel("|Q/U| (dB, mm/V)")
    ph.set_ylabel("phase (deg)")
    ph.set_xlabel("frequency (Hz)")
    mag.legend()
    for a in (mag, ph):
        a.grid(True, which="both", alpha=0.3)
    return fig


def time_domain(r: AxisIdentification):
    """One second of the held-out segment: the smoothed acceleration, the model's, their
    difference (gaps: samples left out, reversals and sticking)."""
    fig, (top, bottom) = _figure(2, 6.0)
    t = r.holdout_t_s - r.holdout_t_s[0]
    top.plot(t, r.holdout_acc, label="measured (smoothed)", lw=1.2)
    top.plot(t, r.holdout_model, label="model", lw=0.8)
    top.set_ylabel("q'' (mm/s^2)")
    top.set_title(f"{r.axis.upper()}: held-out segment, variance explained {100 * r.vaf_holdout:.2f} % "
                  f"({r.holdout_rows} samples)")
    top.legend()
    bottom.plot(t, r.holdout_acc - r.holdout_model, lw=0.8, color="C3")
    bottom.set_ylabel("residual (mm/s^2)")
    bottom.set_xlabel("time in the held-out segment (s)")
    for a in (top, bottom):
        a.grid(True, alpha=0.3)
    return fig


def residuals(r: AxisIdentification):
    """The held-out residuals' histogram."""
    fig, (ax,) = _figure(1, 3.5)
    e = (r.holdout_acc - r.holdout_model)
    e = e[np.isfinite(e)]
    ax.hist(e, bins=60)
    ax.set_xlabel("residual q'' (mm/s^2)")
    ax.set_ylabel("samples")
    ax.set_title(f"{r.axis.upper()}: residuals, RMS {np.sqrt(np.mean(e * e)):.1f} mm/s^2 (training "
                 f"{r.fit.rms_residual_mm_s2:.1f})")
    return fig


def write_figures(results: dict[str, AxisIdentification], out: Path) -> list[Path]:
    made = []
    for axis, r in results.items():
        for name, make in (("bode", bode), ("time", time_domain), ("residuals", residuals)):
            p = out / f"{name}-{axis}.png"
            make(r).savefig(p, dpi=110)
            made.append(p)
    return made
