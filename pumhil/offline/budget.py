"""Do the configured gains survive the configured bus? Answered before any run.

The bus gives a sample-to-actuation latency per axis (``pumhil.protocol.timing.stage_cycle_budget``:
bus time of the cycle's frames, as long as the stage's profile maps them, plus the host time).
The sampled loop of the controllers' linear part on the host's *nominal* model (the only model
the host has) is then checked exactly (``loop_spectral_radius``): a spectral radius below 1 is
stable. The largest latency that keeps it below 1 is the margin.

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


#: (k1, k2, ks) over w_c: section 4.3's k1 = k2 = ks = w_c
PAPER_SHAPE = (1.0, 1.0, 1.0)
_GAINS = ("k1", "k2", "ks")


def gain_shape(stage: StageConfig, axis: str) -> tuple[float, tuple[float, float, float]]:
    """An axis' w_c (rad/s, of ``bandwidth_hz``) and its (k1, k2, ks) over w_c: the gains set
    individually keep their ratio to w_c when the bandwidth changes."""
    fb = stage.controllers.feedback
    i = "xy".index(axis)
    wc = 2 * math.pi * (fb.bandwidth_hz.x, fb.bandwidth_hz.y)[i]
    k1, k2, ks = (g[i] / wc for g in fb.resolved())
    return wc, (k1, k2, ks)


def _rho(axis_cfg, wc, latency_s, family, period_s, shape=PAPER_SHAPE):
    gains = None if shape == PAPER_SHAPE else (shape[0] * wc, shape[1] * wc, shape[2] * wc)
    return timing.loop_spectral_radius(axis_cfg.a1, axis_cfg.a0, axis_cfg.b0, wc, latency_s,
                                       period_s=period_s, controller=family, velocity="backward",
                                       gains=gains)


def _max_stable_latency(axis_cfg, wc, family, period_s, hi_s=2e-3,
                        shape=PAPER_SHAPE) -> float | None:
    if _rho(axis_cfg, wc, 0.0, family, period_s, shape) >= 1.0:
        return None
    lo, hi = 0.0, hi_s
    if _rho(axis_cfg, wc, hi, family, period_s, shape) < 1.0:
        return hi
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if _rho(axis_cfg, wc, mid, family, period_s, shape) < 1.0:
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
    budget = timing.stage_cycle_budget(stage, bitrate_bps, host_time_s, fd, data_bitrate_bps)
    out = []
    for i, (name, axis_cfg) in enumerate((("x", stage.axes.x), ("y", stage.axes.y))):
        wc, shape = gain_shape(stage, name)
        L = budget.latency_s[i]
        out.append(AxisVerdict(name, L, _rho(axis_cfg, wc, L, fam, period_s, shape),
                               _max_stable_latency(axis_cfg, wc, fam, period_s, shape=shape)))
    return out


def _max_stable_bandwidth_hz(axis_cfg, latency_s, family, period_s, hi_hz,
                             shape=PAPER_SHAPE) -> float | None:
    """The largest feedback bandwidth (Hz, up to ``hi_hz``) whose sampled loop is stable at
    ``latency_s`` on the nominal model, with the gains in ``shape`` to w_c; None if none from
    1 Hz is."""
    def stable(hz: float) -> bool:
        return _rho(axis_cfg, 2 * math.pi * hz, latency_s, family, period_s, shape) < 1.0

    lo, hi = 1.0, hi_hz
    if not stable(lo):
        return None
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        if stable(mid):
            lo = mid
        else:
            hi = mid
    return lo


def fixes(stage: StageConfig, controller: str, verdicts: list[AxisVerdict], *,
          bitrate_bps: float, fd: bool, host_time_s: float, period_s: float) -> list[str]:
    """What makes unstable gains survive the bus, best first, each computed by the same exact
    check (pumhil check and pumhil budget print these): CAN FD, the largest stable bandwidths,
    then delay compensation, which the check does not model and which the simulated sweep
    shows to be worse up to ~800 µs on the calibrated stage (docs/latency-sweep.md)."""
    if all(v.stable for v in verdicts):
        return []
    fam = family(controller)
    proven, not_enough = [], []
    if not fd:
        fvs = verdict(stage, controller, bitrate_bps=bitrate_bps, fd=True,
                      data_bitrate_bps=5_000_000, host_time_s=host_time_s, period_s=period_s)
        lat = ", ".join(f"{v.axis.upper()} {v.latency_s * 1e6:.0f} µs" for v in fvs)
        if all(v.stable for v in fvs):
            proven.append(f"CAN FD 1/5 Mbit/s (latency {lat}): stable")
        else:
            not_enough.append(f"CAN FD 1/5 Mbit/s (latency {lat}) is not enough")
    bw = stage.controllers.feedback.bandwidth_hz
    now = {"x": bw.x, "y": bw.y}
    sets, parts = [], []
    for v, axis_cfg in zip(verdicts, (stage.axes.x, stage.axes.y), strict=True):
        if v.stable:
            continue
        _, shape = gain_shape(stage, v.axis)
        hz = _max_stable_bandwidth_hz(axis_cfg, v.latency_s, fam, period_s, now[v.axis], shape)
        if hz is not None:
            # 5 % below the edge: the nominal model is a model
            new_hz = math.floor(0.95 * hz)
            sets.append(f"controllers.feedback.bandwidth_hz.{v.axis}={new_hz}")
            # a gain set on its own keeps its ratio to w_c
            sets += [f"controllers.feedback.{name}.{v.axis}={k * 2 * math.pi * new_hz:.6g}"
                     for name, k in zip(_GAINS, shape, strict=True)
                     if getattr(stage.controllers.feedback, name) is not None]
            parts.append(f"{v.axis.upper()} stable up to {hz:.0f} Hz, now {now[v.axis]:g} Hz")
    if sets:
        proven.append("lower gains: " + " ".join(f"--set {x}" for x in sets) + f" ({'; '.join(parts)})")
    worst = max(v.latency_s for v in verdicts if not v.stable)
    rest = [f"--set controllers.delay_compensation_s={worst:.5f} (the latency; not modelled by this "
            f"check, and worse than none up to ~800 µs on the calibrated simulated stage: "
            f"docs/latency-sweep.md)"]
    return proven + rest + not_enough


def describe(stage: StageConfig, controller: str, verdicts: list[AxisVerdict], bus_label: str, *,
             bitrate_bps: float = 1_000_000, fd: bool = False, host_time_s: float = 100e-6,
             period_s: float = 1e-3) -> list[str]:
    lines = []
    for v in verdicts:
        m = "unstable at any latency" if v.max_latency_s is None else f"stable up to {v.max_latency_s * 1e6:.0f} µs"
        state = "ok" if v.stable else "UNSTABLE"
        _, shape = gain_shape(stage, v.axis)
        gains = "" if shape == PAPER_SHAPE else ("; k1, k2, ks = " + ", ".join(f"{k:.3g}" for k in shape)
                                                 + " w_c")
        lines.append(f"{state}: {controller} axis {v.axis.upper()} on {bus_label}: latency {v.latency_s * 1e6:.0f} µs, "
                     f"spectral radius {v.spectral_radius:.3f} (nominal model{gains}; {m})")
    for i, fix in enumerate(fixes(stage, controller, verdicts, bitrate_bps=bitrate_bps, fd=fd,
                                  host_time_s=host_time_s, period_s=period_s)):
        lines.append(f"  {'fix:' if i == 0 else 'or: '} {fix}")
    if stage.controllers.delay_compensation_s > 0:
        lines.append(f"  note: delay compensation of {stage.controllers.delay_compensation_s * 1e6:.0f} µs is on; "
                     "this check does not model it")
    return lines


def main(args) -> int:
    from pumhil.config import load_stage

    stage = load_stage(args.stage, args.overrides)
    # the stage's host time by default: check and budget then judge the same loop
    host_time_s = stage.loop.host_time_s if args.host_time_us is None else args.host_time_us * 1e-6
    b = timing.stage_cycle_budget(stage, args.bitrate, host_time_s, args.fd,
                                  args.data_bitrate if args.fd else None)
    print(timing.render_markdown([b]))
    label = (f"CAN FD {args.bitrate / 1e6:g}/{args.data_bitrate / 1e6:g} Mbit/s" if args.fd
             else f"classic CAN {args.bitrate / 1e6:g} Mbit/s")
    controllers = [args.controller] if args.controller else list(CONTROLLER_NAMES)
    any_unstable = False
    for c in controllers:
        vs = verdict(stage, c, bitrate_bps=args.bitrate, fd=args.fd,
                     data_bitrate_bps=args.data_bitrate if args.fd else None,
                     host_time_s=host_time_s, period_s=stage.loop.period_s)
        any_unstable |= not all(v.stable for v in vs)
        for line in describe(stage, c, vs, label, bitrate_bps=args.bitrate, fd=args.fd,
                             host_time_s=host_time_s, period_s=stage.loop.period_s):
            print(line)
    return 1 if (any_unstable and args.strict) else 0
