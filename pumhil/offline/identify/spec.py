"""The identification experiment of ``configs/identification/*.yaml``, validated before
anything moves.

Per axis, one run through the real loop: the PID of eq (30) at a low bandwidth holds a slow
set-point sine (the static a0 q term needs positions across the window), and a multisine of
``peak_v`` in ``band_hz`` is added to the command as the experiment's input disturbance. The
other axis holds 0 at its own low bandwidth. The run's safety limits are the window: the soft
stroke is ``window_mm`` (the supervisor's stop, with its stopping-distance check), the
following-error limit too (the excitation moves the axis off the set point on purpose).

Before anything moves, on the host's nominal model (the stage file: what it knows before the
identification; friction left out, so motion is over-estimated): the command's peak (the
multisine's plus ``command_margin_v`` for the hold) within ``limits.command_v``, the predicted
peak position (set point plus the multisine's closed-loop response plus the stopping distance
at the predicted peak velocity) within the window, the peak velocity within the limit. Each
refusal names the key and its value (exit 2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pumhil.config import StageConfig
from pumhil.config.schema import ConfigError, FieldError, build_with_overrides, read_yaml, spec
from pumhil.offline.identify.excitation import Multisine, design_multisine, predicted_peaks
from pumhil.offline.identify.fit import FitSettings

__all__ = ["AxisExcitation", "FitSpec", "IdentificationSpec", "AxisPlan", "load_spec", "plan_axis",
           "DEFAULT_SPEC"]

DEFAULT_SPEC = Path(__file__).resolve().parents[3] / "configs" / "identification" / "default.yaml"


@dataclass(frozen=True, kw_only=True)
class AxisExcitation:
    peak_v: float = spec(4.0, min=0, exclusive_min=True, max=10.0,
                         doc="the multisine's peak, V (must break friction: most of the time above the break-away)")
    band_hz: tuple[float, float] = spec((1.0, 20.0), doc="its lines' band [low, high], Hz")
    lines: int = spec(20, min=2, max=500, doc="number of lines, spaced about logarithmically over the band")
    resolution_hz: float = spec(0.2, min=0.01, max=10.0, doc="line spacing grid df, Hz: the period is 1/df")
    periods: int = spec(4, min=2, max=100, doc="periods of the multisine; the first is left out (transient)")
    setpoint_amplitude_mm: float = spec(1.5, min=0, exclusive_min=True, doc="the held set point's sine, mm")
    setpoint_frequency_hz: float = spec(0.1, min=0, exclusive_min=True, max=1.0, doc="its frequency, Hz")
    hold_bandwidth_hz: float = spec(10.0, min=0.5, max=50.0,
                                    doc="controllers.feedback.bandwidth_hz of the hold (the PID), Hz")

    def validate(self):
        lo, hi = self.band_hz
        if not 0 < lo < hi:
            raise FieldError("band_hz", f"must be [low, high] with 0 < low < high, got {list(self.band_hz)!r}")
        if hi >= 200.0:
            raise FieldError("band_hz", f"high must be below 200 Hz (the 1 kHz loop), got {hi!r}")


@dataclass(frozen=True, kw_only=True)
class FitSpec:
    smoothing_ms: float = spec(2.0, min=0.75, max=20.0, doc="standard deviation of the smoothing Gaussian, ms")
    min_velocity_mm_s: float = spec(2.5, min=0, exclusive_min=True,
                                    doc="samples whose window moves slower are left out (reversals, sticking)")
    dead_zone: Literal["lumped", "estimate"] = spec("lumped", doc="lumped: the dead zone held at 0, the friction "
                                                         "levels include b0 d; estimate: fitted where the data "
                                                         "separate it (docs/identification.md)")
    dead_zone_max_v: float = spec(0.5, min=0, max=2.0, doc="the dead zone is searched in [0, this], V")
    holdout_share: float = spec(0.25, min=0.1, max=0.5, doc="the last share of the samples, held out for validation")
    min_moving_share: float = spec(0.15, min=0.01, max=0.9,
                                   doc="fewer moving samples than this share: the excitation did not break friction")


@dataclass(frozen=True, kw_only=True)
class IdentificationSpec:
    window_mm: float = spec(5.0, min=0, exclusive_min=True, doc="stroke window ±mm around 0 (the run's soft stroke)")
    command_margin_v: float = spec(2.0, min=0, doc="command left for the hold on top of the multisine's peak, V")
    x: AxisExcitation = spec(default_factory=AxisExcitation, doc="the X axis' experiment")
    y: AxisExcitation = spec(default_factory=AxisExcitation, doc="the Y axis' experiment")
    fit: FitSpec = spec(default_factory=FitSpec, doc="the fit")


def load_spec(path: str | Path | None = None, overrides: list[str] | None = None) -> IdentificationSpec:
    p = Path(path) if path is not None else DEFAULT_SPEC
    return build_with_overrides(IdentificationSpec, read_yaml(p), overrides, str(p))


@dataclass(frozen=True)
class AxisPlan:
    """One axis' run: its multisine, the experiment file's content, the stage overrides, and
    what the nominal model predicts."""

    axis: str
    multisine: Multisine
    experiment: dict[str, Any]
    overrides: list[str]
    predicted_peak_mm: float
    predicted_peak_mm_s: float
    transient_s: float


def _axis_model(stage: StageConfig, axis: str) -> tuple[float, float, float]:
    a = getattr(stage.axes, axis)
    return a.b0, a.a1, a.a0


def plan_axis(sp: IdentificationSpec, stage: StageConfig, axis: str, source: str) -> AxisPlan:
    """The run of ``axis``, or :class:`ConfigError` naming the key (file ``source``) when
    the excitation would saturate, leave the window or the velocity limit."""
    ex: AxisExcitation = getattr(sp, axis)
    lim = stage.limits
    if sp.window_mm > lim.soft_stroke_mm:
        raise ConfigError(source, "window_mm", f"must be inside the soft stroke ±{lim.soft_stroke_mm:g} mm "
                                               f"(limits.soft_stroke_mm), got {sp.window_mm!r}")
    if ex.band_hz[1] >= 0.25 / stage.loop.period_s:
        raise ConfigError(source, f"{axis}.band_hz", f"high must be below a quarter of the loop's rate "
                                                     f"({0.25 / stage.loop.period_s:g} Hz), got {ex.band_hz[1]!r}")
    try:
        ms = design_multisine(ex.band_hz[0], ex.band_hz[1], ex.resolution_hz, ex.lines, ex.peak_v)
    except ValueError as exc:
        raise ConfigError(source, f"{axis}.band_hz", str(exc)) from None
    if ex.peak_v <= sp.fit.dead_zone_max_v:
        raise ConfigError(source, f"{axis}.peak_v", f"{ex.peak_v:g} V is within the dead zone searched "
                                                    f"(fit.dead_zone_max_v = {sp.fit.dead_zone_max_v:g} V): it "
                                                    f"cannot move the stage")
    if ex.peak_v + sp.command_margin_v > lim.command_v:
        raise ConfigError(source, f"{axis}.peak_v", f"{ex.peak_v:g} V plus command_margin_v "
                                                    f"{sp.command_margin_v:g} V for the hold would saturate the "
                                                    f"command (limits.command_v = {lim.command_v:g} V)")
    b0, a1, a0 = _axis_model(stage, axis)
    wc = 2 * math.pi * ex.hold_bandwidth_hz
    q_pk, v_pk = predicted_peaks(ms, b0, a1, a0, wc)
    v_pk += 2 * math.pi * ex.setpoint_frequency_hz * ex.setpoint_amplitude_mm
    reach = ex.setpoint_amplitude_mm + q_pk + v_pk ** 2 / (2 * lim.braking_mm_s2)
    if reach > sp.window_mm:
        raise ConfigError(source, f"{axis}.peak_v", f"{ex.peak_v:g} V would leave the window: the nominal model "
                                                    f"(axes.{axis}, no friction) predicts {reach:.2f} mm (set point "
                                                    f"{ex.setpoint_amplitude_mm:g} + excitation {q_pk:.2f} + "
                                                    f"stopping distance at {v_pk:.0f} mm/s) beyond window_mm = "
                                                    f"{sp.window_mm:g} mm; lower it, or raise the band")
    if v_pk > lim.velocity_mm_s:
        raise ConfigError(source, f"{axis}.peak_v", f"{ex.peak_v:g} V would exceed the velocity limit: the "
                                                    f"nominal model predicts {v_pk:.0f} mm/s, limits.velocity_mm_s "
                                                    f"= {lim.velocity_mm_s:g}")
    duration = ex.periods * ms.period_s
    traj = {"kind": "sine", "axis": axis, "amplitude_mm": ex.setpoint_amplitude_mm,
            "frequency_hz": ex.setpoint_frequency_hz, "fade_in_s": min(1.0, ms.period_s)}
    exp = {"description": f"identification of {axis.upper()}: PID hold at {ex.hold_bandwidth_hz:g} Hz, "
                          f"multisine {ex.band_hz[0]:g}-{ex.band_hz[1]:g} Hz, {ex.peak_v:g} V peak",
           "duration_s": duration, "trajectory": traj, "evaluation": {"start_s": ms.period_s},
           "disturbance": {axis: {"offset_v": 0.0, "sines": ms.sines()}}}
    overrides = [f"limits.soft_stroke_mm={sp.window_mm}", f"limits.following_error_mm={sp.window_mm}"]
    for ax in ("x", "y"):
        overrides.append(f"controllers.feedback.bandwidth_hz.{ax}={getattr(sp, ax).hold_bandwidth_hz}")
    return AxisPlan(axis, ms, exp, overrides, q_pk, v_pk, ms.period_s)


def fit_settings(sp: IdentificationSpec, latency_s: float) -> FitSettings:
    f = sp.fit
    return FitSettings(smoothing_s=f.smoothing_ms * 1e-3, min_velocity_mm_s=f.min_velocity_mm_s,
                       dead_zone_max_v=f.dead_zone_max_v, latency_s=latency_s)
