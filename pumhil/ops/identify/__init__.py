"""``pumhil identify``: identify each axis of the stage through the real loop, and report.

Every input is validated first (the stage file, the identification spec, the excitation
against the window, the command and velocity limits: exit 2 naming the key, nothing moves).
Then one run per axis (:mod:`pumhil.ops.identify.runs`), the fit and its validation
(:mod:`pumhil.offline.identify`), and the report folder: the ``model:`` section
(``model.yaml``), identification.json, summary.md and the figures. A run that does not end
well (a safety stop: exit 3, ...) ends the identification with its exit code; an excitation
that did not move the stage is an error naming the key to raise (exit 1: the stage moved,
but the result is not a model).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
from pathlib import Path

from pumhil.config import DEFAULT_STAGE, load_stage
from pumhil.config.schema import ConfigError
from pumhil.exitcodes import EXIT_FAILED, EXIT_OK

__all__ = ["main"]


def _latency(args: argparse.Namespace, stage) -> dict[str, float]:
    from pumhil.protocol.timing import lockstep_latency_s

    if args.latency_us is not None:
        lx, ly = args.latency_us if isinstance(args.latency_us, tuple) else (args.latency_us,) * 2
        return {"x": lx * 1e-6, "y": ly * 1e-6}
    lx, ly = lockstep_latency_s(stage)
    return {"x": lx, "y": ly}


def _plans(args: argparse.Namespace, stage):
    from pumhil.offline.identify.spec import DEFAULT_SPEC, load_spec, plan_axis

    source = str(args.spec or DEFAULT_SPEC)
    sp = load_spec(source, args.spec_set)
    return sp, [plan_axis(sp, stage, axis, source) for axis in args.axes]


def main(args: argparse.Namespace) -> int:
    from pumhil.offline.identify.model import model_section, record, with_model
    from pumhil.offline.identify.spec import fit_settings
    from pumhil.offline.identify.validate import identify_axis
    from pumhil.ops.identify.figures import write_figures
    from pumhil.ops.identify.runs import read_axis, run_axis

    stage = load_stage(args.stage, args.overrides)
    sp, plans = _plans(args, stage)
    latency = _latency(args, stage)
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=False)
    except FileExistsError:
        raise ConfigError("--out", str(out), "exists: an identification folder is never overwritten") from None
    results = {}
    for plan in plans:
        print(f"identify {plan.axis.upper()}: {len(plan.multisine.frequencies_hz)} lines "
              f"{plan.multisine.frequencies_hz[0]:g}-{plan.multisine.frequencies_hz[-1]:g} Hz, peak "
              f"{getattr(sp, plan.axis).peak_v:g} V, {plan.experiment['duration_s']:g} s (nominal model: "
              f"up to {plan.predicted_peak_mm:.2f} mm from the set point, {plan.predicted_peak_mm_s:.0f} mm/s)",
              flush=True)
        code, folder = run_axis(plan, args, out)
        if code != EXIT_OK:
            print(f"pumhil: identify: the run of {plan.axis.upper()} ended with exit {code} "
                  f"({folder}/summary.txt); nothing identified")
            return code
        rec = read_axis(folder, plan.axis, plan.transient_s, stage.limits.command_v)
        settings = fit_settings(sp, latency[plan.axis])
        try:
            r = identify_axis(plan.axis, rec.q_mm, rec.u_v, rec.period_s, settings, sp.fit.holdout_share,
                              plan.multisine.frequencies_hz, plan.multisine.period_s,
                              estimate_dead_zone=sp.fit.dead_zone == "estimate", gaps=rec.gaps)
        except ValueError as exc:
            print(f"pumhil: identify: {plan.axis.upper()}: {exc}: the excitation did not break friction; "
                  f"raise {plan.axis}.peak_v (now {getattr(sp, plan.axis).peak_v:g} V) in the spec")
            return EXIT_FAILED
        if r.fit.moving_share() < sp.fit.min_moving_share:
            print(f"pumhil: identify: {plan.axis.upper()} moved on only {100 * r.fit.moving_share():.1f} % of "
                  f"the samples (fit.min_moving_share = {sp.fit.min_moving_share:g}): the excitation is too "
                  f"small to break friction; raise {plan.axis}.peak_v (now {getattr(sp, plan.axis).peak_v:g} V)")
            return EXIT_FAILED
        if rec.saturated_share > 0.001:
            print(f"pumhil: identify: {plan.axis.upper()}: {100 * rec.saturated_share:.2f} % of the commands "
                  f"saturated at limits.command_v; lower {plan.axis}.peak_v")
            return EXIT_FAILED
        results[plan.axis] = r
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    section = model_section(results, f"pumhil identify, {stamp}, {out}")
    (out / "model.yaml").write_text(section)
    (out / "identification.json").write_text(json.dumps(record(results, latency), indent=2) + "\n")
    figures = write_figures(results, out)
    (out / "summary.md").write_text(_summary(results, section, figures))
    print(section, end="")
    print(f"report: {out}/summary.md ({len(figures)} figures)")
    # the stage file with the model, beside identification.json (pumhil tune reads both)
    staged = with_model(Path(args.stage or DEFAULT_STAGE).read_text(), results)
    for p in [out / "stage.yaml"] + ([Path(args.write)] if args.write else []):
        p.write_text(staged)
        load_stage(p)  # what was written must load
    print(f"wrote {out / 'stage.yaml'}" + (f" and {args.write}" if args.write else ""))
    return EXIT_OK


def _summary(results, section: str, figures: list[Path]) -> str:
    lines = ["# Identification", "", "```yaml", section.rstrip(), "```", "",
             "| axis | b0 | a1 | a0 | F+ mm/s^2 | F- mm/s^2 | dead zone V | VAF held out | samples used | lost |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    def ci(f, k: str) -> str:
        lo, hi = f.ci[k]
        return f"{getattr(f, k):.5g} [{lo:.5g}, {hi:.5g}]"

    for axis, r in results.items():
        f = r.fit
        dz = f"{f.dead_zone_v:.3f}" if r.dead_zone_identified else "not separable (0)"
        lines.append(f"| {axis.upper()} | {ci(f, 'b0')} | {ci(f, 'a1')} | {ci(f, 'a0')} | {f.f_pos:.0f} | "
                     f"{f.f_neg:.0f} | {dz} | {100 * r.vaf_holdout:.2f} % | {f.rows} of {f.rows_total} | "
                     f"{r.lost_samples} |")
    lines.append("")
    lines += [f"![{p.stem}]({p.name})" for p in figures]
    return "\n".join(lines) + "\n"
