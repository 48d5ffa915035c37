"""``pumhil tune MODEL --controller NAME``: gains for an identified model and the bus's latency.

1. The bus's latency per axis: the bus model of the stage (``pumhil.protocol.timing``: its bit
   rate and ``loop.host_time_s``, as ``pumhil check`` and ``budget`` model it), or given.
2. The largest feedback bandwidth per axis that the exact sampled-loop check proves stable on
   the identified model at that latency (:mod:`pumhil.offline.budget`, the check of ``pumhil
   check``); the candidates are ``FRACTIONS`` of it (the check knows no friction and no
   adaptation: the best is found by simulation, below the edge).
3. Each candidate simulated on the identified stage over the bus model (``compare.simulate``
   with ``BusLockstep``: a ``pumhil run --sim --lockstep`` cycle for cycle) on the target
   experiment; per axis the bandwidth with the lowest RMS error (eq (33)). Then, at those
   bandwidths, ASMC's friction adaptation rate (``FRICTION_RATES``, the f_x1/f_y1 entries of
   Gamma, eqs (18), (20)) and then its a1/a0 rates (``MODEL_RATES``), or SMC-ESO's observer
   bandwidth (``ESO_BANDWIDTHS_HZ``).
4. The chosen gains' prediction of every experiment's errors.

The identified stage is a simulator truth made of the fit (identification.json of ``pumhil
identify``): b0, a1, a0 with mismatch factors 1, Coulomb friction per direction at the fitted
levels (dead zone included there unless it was separated), no Stribeck hump, no coupling, no
offset (what the fit does not know), the simulator's encoder. Without the fit's friction the
prediction is of the linear model alone.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pumhil.config import StageConfig, list_experiments, load_experiment, load_stage
from pumhil.config.schema import ConfigError
from pumhil.controllers import registry
from pumhil.exitcodes import EXIT_SAFETY_STOP
from pumhil.offline import budget
from pumhil.offline.compare import BusLockstep, simulate, stage_truth

__all__ = ["TuneResult", "tune", "identified_truth_overrides", "gains_section", "FRACTIONS",
           "FRICTION_RATES", "MODEL_RATES", "ESO_BANDWIDTHS_HZ"]

#: shares of the largest stable bandwidth tried
FRACTIONS = (0.5, 0.6, 0.7, 0.8, 0.9)
#: ASMC's friction adaptation rates tried (the stated range: 300 to 3000; the paper's 1000)
FRICTION_RATES = (300.0, 1000.0, 3000.0)
#: ASMC's a1 and a0 adaptation rates tried (the stated range: 0 to 10; the paper's 10): with an
#: identified model there is less to adapt
MODEL_RATES = (0.0, 1.0, 10.0)
#: SMC-ESO's observer bandwidths tried, Hz (the paper's 150)
ESO_BANDWIDTHS_HZ = (100.0, 150.0, 250.0, 400.0)


def identified_truth_overrides(fit: dict[str, Any] | None, stage: StageConfig) -> dict[str, Any]:
    """Dotted overrides of firmware_sim's truth that make it the identified stage."""
    o: dict[str, Any] = {"plant.coupling_y_to_x.c1_mm_s2": 0.0, "plant.coupling_y_to_x.c2_mm_s2": 0.0,
                         "plant.coupling_y_to_x.k_acc": 0.0, "plant.coupling_y_to_x.k_vel_per_s": 0.0}
    for axis in ("x", "y"):
        a = getattr(stage.axes, axis)
        p = f"plant.{axis}."
        o.update({p + "b0_mm_s2_per_v": a.b0, p + "b0_factor": 1.0, p + "a1_per_s": a.a1, p + "a1_factor": 1.0,
                  p + "a0_per_s2": a.a0, p + "a0_factor": 1.0, p + "viscous_mm_s2_per_mm_s": 0.0,
                  p + "offset_mm_s2": 0.0, p + "stribeck_enabled": False})
        f = (fit or {}).get(axis)
        if f is None:
            o.update({p + "friction_enabled": False, p + "dead_zone_enabled": False})
            continue
        fp, fn = max(f["coulomb_pos_mm_s2"], 0.0), max(f["coulomb_neg_mm_s2"], 0.0)
        o.update({p + "friction_enabled": True, p + "coulomb_pos_mm_s2": fp, p + "coulomb_neg_mm_s2": fn,
                  p + "static_mm_s2": max(fp, fn), p + "dead_zone_enabled": bool(f["dead_zone_identified"]),
                  p + "dead_zone_v": float(f["dead_zone_v"])})
    return o


@dataclass
class TuneResult:
    controller: str
    latency_s: tuple[float, float]
    max_stable_hz: tuple[float, float]
    bandwidth_hz: tuple[float, float]
    overrides: list[str]                      # the chosen gains as --set lines
    tried: list[tuple[str, float, float]] = field(default_factory=list)   # (what, x rms, y rms)
    predictions: dict[str, dict[str, float]] = field(default_factory=dict)


def _rms(stage: StageConfig, controller: str, exp, truth, bus: BusLockstep) -> tuple[float, float]:
    r = simulate(exp, controller, stage, truth=truth, bus=bus)
    if r.diverged:
        return math.inf, math.inf
    return r.metrics["x"]["rms_um"], r.metrics["y"]["rms_um"]


def _bandwidth_sets(hz: tuple[float, float]) -> list[str]:
    return [f"controllers.feedback.bandwidth_hz.x={hz[0]:g}", f"controllers.feedback.bandwidth_hz.y={hz[1]:g}"]


def tune(stage_path: str, overrides: list[str], controller: str, *, fit: dict[str, Any] | None,
         target: str = "circle-10hz", latency_s: tuple[float, float] | None = None,
         say=print) -> TuneResult:
    """See the module doc. ``ConfigError`` for a controller the exact check does not model."""
    stage = load_stage(stage_path, overrides)
    fam = registry.info(controller).family if controller in registry.names() else None
    if fam is None:
        raise ConfigError("--controller", controller, "the exact check models the built-in controllers' linear "
                          "parts only (pid, smc_eso, asmc)")
    bus = BusLockstep.for_stage(stage)
    if latency_s is not None:
        bus = BusLockstep((round(latency_s[0] * 1e6), round(latency_s[1] * 1e6)))
    lat = (bus.latency_us[0] * 1e-6, bus.latency_us[1] * 1e-6)
    edge: list[float] = []
    for axis, L in zip(("x", "y"), lat):
        top = budget._max_stable_bandwidth_hz(getattr(stage.axes, axis), L, fam, stage.loop.period_s, 400.0)
        if top is None:
            raise ConfigError(stage_path, f"axes.{axis}", f"no feedback bandwidth from 1 Hz is stable at "
                                                          f"{L * 1e6:.0f} µs on this model")
        edge.append(top)
    truth = stage_truth(stage, identified_truth_overrides(fit, stage))
    exp = load_experiment(target, stage.limits)
    res = TuneResult(controller, lat, (edge[0], edge[1]), (0.0, 0.0), [])
    best = [(math.inf, 0.0), (math.inf, 0.0)]
    for frac in FRACTIONS:
        hz = (float(math.floor(frac * edge[0])), float(math.floor(frac * edge[1])))
        rx, ry = _rms(load_stage(stage_path, overrides + _bandwidth_sets(hz)), controller, exp, truth, bus)
        res.tried.append((f"bandwidth {hz[0]:g}/{hz[1]:g} Hz ({frac:.0%} of the edge)", rx, ry))
        say(f"  tried {res.tried[-1][0]}: RMS X {rx:.2f} Y {ry:.2f} µm")
        for i, (r, h) in enumerate(((rx, hz[0]), (ry, hz[1]))):
            if r < best[i][0]:
                best[i] = (r, h)
    res.bandwidth_hz = (best[0][1], best[1][1])
    sets = _bandwidth_sets(res.bandwidth_hz)
    sets += _second_stage(stage_path, overrides + sets, controller, exp, truth, bus, res, say)
    res.overrides = sets
    return res


def _gammas(gx: tuple[float, ...], gy: tuple[float, ...], model: float | None, friction: float) -> list[str]:
    """Gamma_x and Gamma_y as --set lines: the friction entry (f1) set, and the a1, a0 entries
    too unless ``model`` is None."""
    def one(g: tuple[float, ...]) -> str:
        head = g[:2] if model is None else (model, model)
        return "[" + ",".join(f"{v:g}" for v in (*head, friction, *g[3:])) + "]"

    return [f"controllers.asmc.gamma_x={one(gx)}", f"controllers.asmc.gamma_y={one(gy)}"]


def _best(stage_path: str, overrides: list[str], controller: str, exp, truth, bus: BusLockstep,
          res: TuneResult, say, options: list[tuple[str, list[str]]]) -> list[str]:
    """The option with the lowest RMS error over both axes (their root sum of squares)."""
    scored = []
    for label, sets in options:
        rx, ry = _rms(load_stage(stage_path, overrides + sets), controller, exp, truth, bus)
        res.tried.append((label, rx, ry))
        say(f"  tried {label}: RMS X {rx:.2f} Y {ry:.2f} µm")
        scored.append((math.hypot(rx, ry), sets))
    return min(scored, key=lambda s: s[0])[1]


def _second_stage(stage_path: str, overrides: list[str], controller: str, exp, truth, bus: BusLockstep,
                  res: TuneResult, say) -> list[str]:
    """At the chosen bandwidths: ASMC's friction rate, then its a1/a0 rates at that friction
    rate; or SMC-ESO's observer bandwidth."""
    stage = load_stage(stage_path, overrides)
    run = (stage_path, overrides, controller, exp, truth, bus, res, say)
    if controller == "smc_eso":
        return _best(*run, [(f"observer {hz:g} Hz", [f"controllers.smc_eso.observer_bandwidth_hz={hz:g}"])
                            for hz in ESO_BANDWIDTHS_HZ])
    if controller != "asmc":
        return []
    gx, gy = stage.controllers.asmc.gamma_x, stage.controllers.asmc.gamma_y
    options = [(f"friction rate {g:g}", _gammas(gx, gy, None, g)) for g in FRICTION_RATES]
    sets = _best(*run, options)
    g = FRICTION_RATES[[o[1] for o in options].index(sets)]
    return _best(*run, [(f"a1/a0 rates {m:g} (friction {g:g})", _gammas(gx, gy, m, g)) for m in MODEL_RATES])


def predict(stage_path: str, overrides: list[str], controller: str, fit: dict[str, Any] | None,
            experiments: list[str] | None, res: TuneResult) -> None:
    """Every experiment's errors with the chosen gains, on the identified stage over the bus."""
    stage = load_stage(stage_path, overrides + res.overrides)
    truth = stage_truth(stage, identified_truth_overrides(fit, stage))
    bus = BusLockstep((round(res.latency_s[0] * 1e6), round(res.latency_s[1] * 1e6)))
    for name in experiments or [n for n in list_experiments() if load_experiment(n).paper]:
        exp = load_experiment(name, stage.limits)
        r = simulate(exp, controller, stage, truth=truth, bus=bus)
        res.predictions[exp.name] = {"x_rms_um": r.metrics["x"]["rms_um"], "y_rms_um": r.metrics["y"]["rms_um"],
                                     "x_max_um": r.metrics["x"]["max_um"], "y_max_um": r.metrics["y"]["max_um"],
                                     "diverged": r.diverged}


def gains_section(res: TuneResult, header: str) -> str:
    """The chosen gains as the stage file's keys."""
    lines = [f"# {header}", "controllers:", "  feedback:",
             f"    bandwidth_hz: {{x: {res.bandwidth_hz[0]:g}, y: {res.bandwidth_hz[1]:g}}}    # stable up to "
             f"{res.max_stable_hz[0]:.0f} / {res.max_stable_hz[1]:.0f} Hz at {res.latency_s[0] * 1e6:.0f} / "
             f"{res.latency_s[1] * 1e6:.0f} µs"]
    for s in res.overrides:
        key, value = s.split("=", 1)
        if key.startswith("controllers.asmc."):
            lines += ["  asmc:", f"    {key.rsplit('.', 1)[1]}: {value.replace(',', ', ')}"]
        elif key.startswith("controllers.smc_eso."):
            lines += ["  smc_eso:", f"    {key.rsplit('.', 1)[1]}: {value}"]
    # one asmc: block, not one per key
    out: list[str] = []
    for ln in lines:
        if ln in ("  asmc:", "  smc_eso:") and ln in out:
            continue
        out.append(ln)
    return "\n".join(out) + "\n"


def stage_values(res: TuneResult) -> dict[tuple[str, ...], str]:
    """The chosen gains as key paths of the stage file and their YAML text."""
    vals: dict[tuple[str, ...], str] = {
        ("controllers", "feedback", "bandwidth_hz"): f"{{x: {res.bandwidth_hz[0]:g}, y: {res.bandwidth_hz[1]:g}}}"}
    for s in res.overrides:
        key, value = s.split("=", 1)
        if not key.startswith("controllers.feedback.bandwidth_hz"):
            vals[tuple(key.split("."))] = value.replace(",", ", ")
    return vals


def read_fit(model: str, given: str | None) -> dict[str, Any] | None:
    """The identification: given, or beside MODEL as ``pumhil identify`` writes it
    (identification.json) or under MODEL's own name (``simulated-stage.json`` beside
    ``simulated-stage.yaml``); None when there is none."""
    if given:
        p = Path(given)
        if not p.exists():
            raise ConfigError("--identification", given, "file not found")
    else:
        beside = [Path(model).parent / "identification.json", Path(model).with_suffix(".json")]
        found = [c for c in beside if c.exists()]
        if not found:
            return None
        p = found[0]
    try:
        doc = json.loads(p.read_text())
    except ValueError as exc:
        raise ConfigError(str(p), "", f"not JSON: {exc}") from None
    return doc if isinstance(doc, dict) else None


def main(args) -> int:
    from pumhil.offline.identify.model import set_values

    fit = read_fit(args.model, args.identification)
    lat = None
    if args.latency_us is not None:
        lat = args.latency_us if isinstance(args.latency_us, tuple) else (args.latency_us, args.latency_us)
        lat = (lat[0] * 1e-6, lat[1] * 1e-6)
    print(f"tune {args.controller} on {args.model} ({'with' if fit else 'without'} the fit's friction), "
          f"target {args.target}:", flush=True)
    res = tune(args.model, args.overrides, args.controller, fit=fit, target=args.target, latency_s=lat,
               say=lambda s: print(s, flush=True))
    predict(args.model, args.overrides, args.controller, fit, args.experiment, res)
    print(f"largest stable bandwidth (exact check, {res.latency_s[0] * 1e6:.0f} / {res.latency_s[1] * 1e6:.0f} µs): "
          f"X {res.max_stable_hz[0]:.0f} Hz, Y {res.max_stable_hz[1]:.0f} Hz")
    print("predicted on the identified stage over the bus (µm):")
    for name, p in res.predictions.items():
        print(f"  {name:18s} X rms {p['x_rms_um']:7.2f} max {p['x_max_um']:7.2f}   Y rms {p['y_rms_um']:7.2f} "
              f"max {p['y_max_um']:7.2f}" + ("  DIVERGED" if p["diverged"] else ""))
    print(gains_section(res, f"pumhil tune {args.model} --controller {args.controller}"), end="")
    print("as --set: " + " ".join(f"--set {s}" for s in res.overrides))
    diverged = [name for name, p in res.predictions.items() if p["diverged"]]
    if diverged:
        # gains that run into the end stop in their own prediction are no recommendation
        hint = "" if fit else " (without the fit's friction: give --identification)"
        written = "not written, " if args.write else ""
        print(f"pumhil tune: error: with these gains {', '.join(diverged)} diverge on the identified "
              f"stage{hint}; {written}choose gains by hand", file=sys.stderr)
        return EXIT_SAFETY_STOP
    if args.write:
        text = Path(args.model).read_text()
        Path(args.write).write_text(set_values(text, stage_values(res), f"pumhil tune --controller {args.controller}"))
        load_stage(args.write)  # what was written must load
        print(f"wrote {args.write}")
    return 0
