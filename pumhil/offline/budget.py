"""Do the configured gains survive the configured bus? Answered before any run.

The bus gives a sample-to-actuation latency per axis (``pumhil.protocol.timing.cycle_budget``:
bus time of the cycle's frames plus the host time). The sampled loop of the controllers'
linear part on the host's *nominal* model (the only model the host has) is then checked
exactly (``loop_spectral_radius``): a spectral radius below 1 is stable. The largest latency
that keeps it below 1 is the margin.

This is the host's own verdict and it is deliberately conservative: it knows nothing of the
real stage's gain (the simulated stage has 0.6 of the nominal gain on X, and is stable with
more latency: ``docs/latency-sweep.md``), nor of delay compensation, which it does not model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pumhil.config import StageConfig
from pumhil.controllers import registry
from pumhil.offline.paper import CONTROLLER_NAMES
from pumhil.protocol import timing


def family(controller: str) -> str | None:
    """The linear part the exact check models for ``controller`` (``pid`` or ``smc``, from the
    registry); None for a controller it does not know (a plugin)."""
    return registry.info(controller).family


@dataclass(frozen=True)
class AxisVerdict:
    axis: str
    latency_s: float
    spectral_radius: float
    max_latency_s: float | None   # largest stable latency (None: unstable even at 0)

    @property
    def stable(self) -> bool:
        return self.spectral_radius < 1.0

    def margin_s(self) -> float | None:
        return None if self.max_latency_s is None else self.max_latency_s - self.latency_s


def _rho(axis_cfg, wc, latency_s, family, period_s):
    return timing.loop_spectral_radius(axis_cfg.a1, axis_cfg.a0, axis_cfg.b0, wc, latency_s,
                                       period_s=period_s, controller=family, velocity="backward")


def _max_stable_latency(axis_cfg, wc, family, period_s, hi_s=2e-3) -> float | None:
    if _rho(axis_cfg, wc, 0.0, family, period_s) >= 1.0:
        return None
    lo, hi = 0.0, hi_s
    if _rho(axis_cfg, wc, hi, family, period_s) < 1.0:
        return hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _rho(axis_cfg, wc, mid, family, period_s) < 1.0:
            lo = mid
        else:
            hi = mid
    return lo


def verdict(stage: StageConfig, controller: str, *, bitrate_bps: float = 1_000_000, fd: bool = False,
            data_bitrate_bps: float | None = None, host_time_s: float = 100e-6,
            period_s: float = 1e-3) -> list[AxisVerdict]:
    """Per axis (x, y): latency on this bus, spectral radius, largest stable latency.
    ``ValueError`` for a controller whose linear part the check does not model (a plugin)."""
    fam = family(controller)
    if fam is None:
        raise ValueError(f"the latency check models the built-in controllers' linear parts only, "
                         f"not {controller!r}")
    budget = timing.cycle_budget(bitrate_bps, n_axes=2, host_time_s=host_time_s, fd=fd,
                                 data_bitrate_bps=data_bitrate_bps)
    out = []
    for i, (name, axis_cfg) in enumerate((("x", stage.axes.x), ("y", stage.axes.y))):
        wc = 2 * math.pi * (stage.controllers.feedback.bandwidth_hz.x if name == "x"
                            else stage.controllers.feedback.bandwidth_hz.y)
        L = budget.latency_s[i]
        out.append(AxisVerdict(name, L, _rho(axis_cfg, wc, L, fam, period_s),
                               _max_stable_latency(axis_cfg, wc, fam, period_s)))
    return out


def describe(stage: StageConfig, controller: str, verdicts: list[AxisVerdict], bus_label: str) -> list[str]:
    lines = []
    fb = stage.controllers.feedback
    if fb.k1 is not None or fb.k2 is not None or fb.ks is not None:
        lines.append("note: k1/k2/ks are set individually; the check assumes k1 = k2 = ks = 2 pi bandwidth_hz")
    for v in verdicts:
        m = "unstable at any latency" if v.max_latency_s is None else f"stable up to {v.max_latency_s * 1e6:.0f} µs"
        state = "ok" if v.stable else "UNSTABLE"
        lines.append(f"{state}: {controller} axis {v.axis.upper()} on {bus_label}: latency {v.latency_s * 1e6:.0f} µs, "
                     f"spectral radius {v.spectral_radius:.3f} (nominal model; {m})")
    if not all(v.stable for v in verdicts):
        lines.append("  fix: a faster bus (--fd: CAN FD 1/5 Mbit/s), lower gains (controllers.feedback.bandwidth_hz), "
                     "or controllers.delay_compensation_s set to the latency (not modelled by this check; "
                     "see docs/latency-sweep.md)")
    if stage.controllers.delay_compensation_s > 0:
        lines.append(f"  note: delay compensation of {stage.controllers.delay_compensation_s * 1e6:.0f} µs is on; "
                     "this check does not model it")
    return lines


def main(args) -> int:
    from pumhil.config import load_stage

    stage = load_stage(args.stage, args.overrides)
    b = timing.cycle_budget(args.bitrate, n_axes=2, host_time_s=args.host_time_us * 1e-6, fd=args.fd,
                            data_bitrate_bps=args.data_bitrate if args.fd else None)
    print(timing.render_markdown([b]))
    label = (f"CAN FD {args.bitrate / 1e6:g}/{args.data_bitrate / 1e6:g} Mbit/s" if args.fd
             else f"classic CAN {args.bitrate / 1e6:g} Mbit/s")
    controllers = [args.controller] if args.controller else list(CONTROLLER_NAMES)
    any_unstable = False
    for c in controllers:
        vs = verdict(stage, c, bitrate_bps=args.bitrate, fd=args.fd,
                     data_bitrate_bps=args.data_bitrate if args.fd else None,
                     host_time_s=args.host_time_us * 1e-6)
        any_unstable |= not all(v.stable for v in vs)
        for line in describe(stage, c, vs, label):
            print(line)
    return 1 if (any_unstable and args.strict) else 0
