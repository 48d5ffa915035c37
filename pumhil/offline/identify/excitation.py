"""Excitation design: a multisine on the command of one axis, and what it will do.

A multisine u(t) = sum_k A sin(2 pi k df t + phi_k) over the lines k df inside the band is
periodic in 1/df, so its peak and its frequency content are known exactly before anything
moves, and averaging whole periods gives the measured frequency response at exactly those lines.
The phases are chosen for a low crest factor (peak / RMS): Schroeder's phases, then the
clipping iteration of van der Ouderaa et al. (1988): clip the signal, keep the phases of its
lines, repeat. A low crest factor puts more RMS (more of the stage's motion above friction)
under the same command peak.

The predicted response is that of the host's nominal linear model (eq (1) without friction,
``q'' + a1 q' + a0 q = b0 u``) in the identification's closed loop with the low-bandwidth PID
(eq (30)): a bound-like estimate, since friction only takes motion away. It decides, before
anything moves, whether the excitation would leave the stroke window or the velocity limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Multisine", "design_multisine", "closed_loop_response", "predicted_peaks"]


@dataclass(frozen=True)
class Multisine:
    """``amplitude_v`` per line, ``frequencies_hz`` and ``phases_rad`` of its lines; it repeats
    every ``period_s`` = 1/df."""

    frequencies_hz: tuple[float, ...]
    amplitude_v: float
    phases_rad: tuple[float, ...]
    period_s: float

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """u(t), V."""
        t = np.asarray(t_s, dtype=float)[..., None]
        w = 2 * math.pi * np.asarray(self.frequencies_hz)
        return (self.amplitude_v * np.sin(w * t + np.asarray(self.phases_rad))).sum(axis=-1)

    def peak_v(self, sample_s: float = 1e-4) -> float:
        """The largest |u| over one period, on a grid 10x finer than the loop's."""
        t = np.arange(0.0, self.period_s, sample_s)
        return float(np.abs(self.at(t)).max())

    def rms_v(self) -> float:
        return self.amplitude_v * math.sqrt(len(self.frequencies_hz) / 2.0)

    def sines(self) -> list[dict[str, float]]:
        """The experiment file's ``disturbance.<axis>.sines``."""
        return [{"amplitude_v": float(self.amplitude_v), "frequency_hz": float(f), "phase_rad": float(p)}
                for f, p in zip(self.frequencies_hz, self.phases_rad)]


def line_indices(f_lo_hz: float, f_hi_hz: float, df_hz: float, lines: int) -> np.ndarray:
    """``lines`` distinct multiples of df, spaced about logarithmically over [f_lo, f_hi] (as
    many per decade, so the Bode plot is evenly covered), fewer if the band has fewer."""
    k_lo = max(1, math.ceil(f_lo_hz / df_hz - 1e-9))
    k_hi = math.floor(f_hi_hz / df_hz + 1e-9)
    if k_hi < k_lo:
        raise ValueError(f"no line of the {df_hz:g} Hz grid in the band [{f_lo_hz:g}, {f_hi_hz:g}] Hz")
    ks = np.unique(np.round(np.geomspace(k_lo, k_hi, lines)).astype(int))
    return ks


def design_multisine(f_lo_hz: float, f_hi_hz: float, df_hz: float, lines: int, peak_v: float,
                     iterations: int = 200) -> Multisine:
    """A multisine with lines in [f_lo, f_hi] on the df grid whose peak is ``peak_v``."""
    ks = line_indices(f_lo_hz, f_hi_hz, df_hz, lines)
    n = len(ks)
    # one period on a power-of-two-free grid fine enough for the highest line
    m = int(2 ** math.ceil(math.log2(max(64, 16 * ks[-1]))))
    phases = -math.pi * np.arange(n) * (np.arange(n) + 1) / n  # Schroeder
    best = (math.inf, phases)
    for _ in range(iterations):
        spec = np.zeros(m // 2 + 1, dtype=complex)
        spec[ks] = np.exp(1j * (phases - math.pi / 2))  # sin(x + phi) = Re e^{j(x + phi - pi/2)}
        x = np.fft.irfft(spec, n=m)
        crest = np.abs(x).max() / np.sqrt(np.mean(x * x))
        if crest < best[0]:
            best = (crest, phases.copy())
        lim = 0.9 * np.abs(x).max()
        phases = np.angle(np.fft.rfft(np.clip(x, -lim, lim))[ks]) + math.pi / 2
    phases = np.mod(best[1] + math.pi, 2 * math.pi) - math.pi
    unit = Multisine(tuple(float(k * df_hz) for k in ks), 1.0, tuple(float(p) for p in phases), 1.0 / df_hz)
    scale = peak_v / unit.peak_v()
    return Multisine(unit.frequencies_hz, scale, unit.phases_rad, unit.period_s)


def closed_loop_response(f_hz: np.ndarray, b0: float, a1: float, a0: float, wc_rad_s: float) -> np.ndarray:
    """Position per volt of input disturbance, mm/V, of the nominal model under the PID of
    eq (30) with k1 = k2 = ks = wc (kd = 2 wc, kp = wc + wc^2, ki = wc^2; pumhil/controllers/
    pid.py): ``P / (1 + P C)``, P = b0 / (s^2 + a1 s + a0), C = (kp + ki/s + kd s) / b0."""
    s = 2j * math.pi * np.asarray(f_hz, dtype=float)
    kd, kp, ki = 2 * wc_rad_s, wc_rad_s + wc_rad_s ** 2, wc_rad_s ** 2
    return b0 * s / (s ** 3 + (a1 + kd) * s ** 2 + (a0 + kp) * s + ki)


def predicted_peaks(ms: Multisine, b0: float, a1: float, a0: float, wc_rad_s: float) -> tuple[float, float]:
    """(position, velocity) peaks of the multisine's steady-state response, mm and mm/s: every
    line through :func:`closed_loop_response` with its phase, summed over one period on a fine
    grid (exact for the linear model)."""
    f = np.asarray(ms.frequencies_hz)
    h = closed_loop_response(f, b0, a1, a0, wc_rad_s) * ms.amplitude_v
    w = 2 * math.pi * f
    t = np.arange(0.0, ms.period_s, 1e-4)[:, None]
    arg = w * t + np.asarray(ms.phases_rad) + np.angle(h)
    q = (np.abs(h) * np.sin(arg)).sum(axis=1)
    v = (np.abs(h) * w * np.cos(arg)).sum(axis=1)
    return float(np.abs(q).max()), float(np.abs(v).max())
