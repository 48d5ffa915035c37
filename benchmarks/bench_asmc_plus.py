"""ASMC+ against the paper's ASMC (issue 17): every figure the issue asks, both controllers in
the same run, the stage config as shipped (configs/stage.yaml).

    python benchmarks/bench_asmc_plus.py [-j 2] [--long-s 60] [--ablation] [--set KEY=VALUE ...]

The tracking figures come from the offline simulation through the loop's own control step:
``pumhil.offline.compare.simulate`` with compare's lockstep bus model
(``BusLockstep.for_stage``: pumhil/rt/step.py's ControlStep against the simulator's plant, the
CiA 402 enable sequence, the lead-in, the supervisor, 1 mV commands, each axis' command acting
at its bus latency). tests/pumhil/rt/test_loop.py::test_lockstep_bus_run_gives_the_metrics_of_compare
holds that model equal to ``pumhil run --sim --lockstep`` over the simulated bus (to 1e-9), so
these are the lockstep-over-the-bus figures. The window is each experiment's evaluation window
(eq (33)).

1. A long circle (the 10 Hz, 1 mm circle for ``--long-s`` seconds): every ASMC+ estimate
   inside its box (controllers.asmc_plus.box_x/box_y); ASMC's estimates, which have no box,
   next to them. RMS per 10 s.
2. The paper's experiments: Table 1's circles, Table 2's triangles, Table 3's circles with the
   disturbance of section 5.4, Table 4's specified motion. Target: ASMC+'s RMS <= 0.7 x ASMC's
   on X and Y, and its maximum never above ASMC's.
3. A stage unlike its model (configs/truth-mismatched.yaml through simulation.truth: b0 -25 %
   on X, +25 % on Y, Coulomb friction x1.5 against firmware_sim/truth.yaml), the 5 Hz circle
   and the 2 Hz triangle: ASMC+'s RMS <= 0.6 x ASMC's on each axis, no safety stop.
4. One update (both axes), as benchmarks/bench_controllers.py times it: median <= 20 us.

``--ablation`` adds each change of ASMC+ switched off in turn, on the experiments of 2 (no
target: the argument for each change in docs/controllers.md). ``--set`` overrides the stage
config of every simulation, as ``pumhil compare --set`` does (a key of controllers.asmc_plus
changes ASMC+ alone: e.g. its sensitivity to a rate). Every verdict is computed from the figure
printed next to it; the exit code is 1 if any target fails.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402

from firmware_sim.truth import load_truth  # noqa: E402
from pumhil.config import load_experiment, load_stage  # noqa: E402
from pumhil.controllers import registry  # noqa: E402
from pumhil.offline.compare import BusLockstep, run_jobs, simulate  # noqa: E402

MISMATCHED = ROOT / "configs" / "truth-mismatched.yaml"
PAPER = [("circle-1hz", "Table 1"), ("circle-5hz", "Table 1"), ("circle-10hz", "Table 1"),
         ("triangle-1hz", "Table 2"), ("triangle-2hz", "Table 2"),
         ("robustness-1hz", "Table 3"), ("robustness-5hz", "Table 3"), ("robustness-10hz", "Table 3"),
         ("specified-motion", "Table 4")]
MISMATCHED_EXPS = ["circle-5hz", "triangle-2hz"]
LONG_EXP = "circle-10hz"
RMS_PAPER, RMS_MISMATCHED, UPDATE_US = 0.7, 0.6, 20.0
P = "controllers.asmc_plus."
#: each change off in turn (--ablation)
ABLATION = {
    "(P1) projection": [P + "projection=false"],
    "(P3) gain adaptation": [P + "gain_adaptation=false"],
    "(P4) friction feedforward": [P + "friction_feedforward=false"],
    "(P4) tanh, v_c = 0.3 mm/s": [P + "friction_velocity_scale_mm_s=0.3"],
    "(P5) break-away": [P + "breakaway=false"],
    "(P6) feedforward lead": [P + "feedforward_lead_s={x: 0, y: 0}"],
    "(P7) matched velocity error": [P + "matched_velocity_error=false"],
    "(P8) desired regressor": [P + "desired_regressor=false"],
    "ASMC's rates (gamma null)": [P + "gamma_x=null", P + "gamma_y=null"],
}


def _job(job: tuple) -> dict:
    """One simulation; what the report needs of it (estimates as start/min/max/end)."""
    key, exp_name, controller, overrides, duration_s = job
    stage = load_stage(None, list(overrides))
    exp = load_experiment(exp_name, stage.limits, [f"duration_s={duration_s}"] if duration_s else None)
    t0 = time.perf_counter()
    run = simulate(exp, controller, stage, bus=BusLockstep.for_stage(stage))
    wall = time.perf_counter() - t0
    err = (run.pos_mm - run.ref_mm) * 1000.0
    windows = []
    if duration_s:
        for a in range(0, int(duration_s), 10):
            w = (run.t_s >= a) & (run.t_s < a + 10)
            windows.append(tuple(float(np.sqrt(np.mean(err[w, i] ** 2))) for i in (0, 1)))
    est = {k: (float(v[0]), float(v.min()), float(v.max()), float(v[-1]))
           for k, v in run.telemetry.items() if k.startswith("theta_") and len(v)}
    return {"key": key, "metrics": run.metrics, "diverged": run.diverged, "trip": run.info.get("trip"),
            "estimates": est, "windows": windows, "wall_s": wall, "sim_s": float(run.t_s[-1]) if len(run.t_s) else 0.0}


class Verdicts:
    def __init__(self) -> None:
        self.rows: list[tuple[str, str, bool]] = []

    def add(self, what: str, figure: str, ok: bool) -> str:
        self.rows.append((what, figure, ok))
        return "PASS" if ok else "FAIL"


def _noise_floor_um(truth) -> float:
    """RMS of the measured error of an axis that does not move: the encoder's noise and its
    quantisation (uniform, res^2/12)."""
    enc = truth.encoder
    return math.sqrt(enc.noise_um ** 2 + enc.resolution_um ** 2 / 12.0)


def update_times(v: Verdicts, overrides: list[str]) -> None:
    import bench_controllers as bc

    stage = load_stage(None, overrides)
    data = bc.inputs(bc.N)
    print(f"\n4. One update, both axes ({bc.N} updates each, benchmarks/bench_controllers.py's inputs, "
          f"python {sys.version.split()[0]}), built from the stage config")
    out = {}
    for name in ("asmc", "asmc_plus"):
        c = registry.build(name, stage)
        c.reset(data[0][0])
        out[name] = bc.bench(name, lambda q, vel, ref, c=c: c.update(q, vel, ref, bc.DT_S), data)
    med = out["asmc_plus"][0]
    verdict = v.add("update time", f"asmc_plus median {med:.2f} us (asmc {out['asmc'][0]:.2f} us)",
                    med <= UPDATE_US)
    print(f"   asmc_plus median {med:.2f} us, {med / out['asmc'][0]:.2f} x asmc's: target <= {UPDATE_US:g} us "
          f"{verdict}")


def long_run(res: dict, long_s: float, v: Verdicts, stage) -> None:
    a, p = res[("long", "asmc")], res[("long", "asmc_plus")]
    print(f"\n1. {LONG_EXP} for {long_s:g} s: the estimates (start, min, max, end); ASMC+'s box from "
          f"controllers.asmc_plus (ASMC has none)")
    print(f"   {'estimate':26} {'box':>18} | {'ASMC+ start':>11} {'min':>9} {'max':>9} {'end':>9} {'in box':>6} | "
          f"{'ASMC start':>10} {'min':>9} {'max':>9} {'end':>9} {'in the box':>10}")
    o = stage.controllers.asmc_plus
    all_in = True
    for axis, box in (("x", o.box_x), ("y", o.box_y)):
        for name in box.__dataclass_fields__:
            lo, hi = getattr(box, name)
            k = f"theta_{axis}_{name}"
            s0, mn, mx, end = p["estimates"][k]
            slack = 1e-9 * max(abs(lo), abs(hi))  # b0_hat = 1/rho_hat: rounding either side
            inside = lo - slack <= mn and mx <= hi + slack
            all_in &= inside
            line = (f"   {k:26} [{lo:7g}, {hi:7g}] | {s0:11.1f} {mn:9.1f} {mx:9.1f} {end:9.1f} "
                    f"{'yes' if inside else 'NO':>6} | ")
            if k in a["estimates"]:
                s0, mn, mx, end = a["estimates"][k]
                line += (f"{s0:10.1f} {mn:9.1f} {mx:9.1f} {end:9.1f} "
                         f"{'yes' if lo <= mn and mx <= hi else 'left it':>10}")
            else:
                line += f"{'(not adapted: the nominal value)':>52}"
            print(line)
    for name, r in (("ASMC", a), ("ASMC+", p)):
        ws = " ".join(f"{wx:.2f}/{wy:.2f}" for wx, wy in r["windows"])
        print(f"   {name:5} RMS x/y per 10 s (um): {ws}; stop: {(r['trip'] or {}).get('reason', 'none')}; "
              f"{r['sim_s'] / r['wall_s']:.1f}x real time")
    print(f"   every ASMC+ estimate inside its box for {long_s:g} s: "
          f"{v.add('long circle: estimates in their boxes', f'{long_s:g} s', all_in)}")


def ratios_table(title: str, res: dict, rows: list[tuple[str, str]], prefix: str, target: float,
                 v: Verdicts, floor_um: float, check_max: bool, check_stop: bool) -> None:
    print(f"\n{title}")
    head = f"(<={target:g})"
    print(f"   {'experiment':17} {'':8} ax | {'ASMC rms':>8} {'ASMC+ rms':>9} {'ratio':>6} {head:>7} | "
          f"{'ASMC max':>8} {'ASMC+ max':>9} {'ratio':>6}" + (" (<=1)" if check_max else "") +
          (" | ASMC+ stop" if check_stop else ""))
    for exp, where in rows:
        a, p = res[(prefix, exp, "asmc")], res[(prefix, exp, "asmc_plus")]
        for ax in ("x", "y"):
            ar, pr = a["metrics"][ax]["rms_um"], p["metrics"][ax]["rms_um"]
            am, pm = a["metrics"][ax]["max_um"], p["metrics"][ax]["max_um"]
            ok_rms = pr <= target * ar
            vr = v.add(f"{prefix} {exp} {ax} rms", f"{pr:.3f}/{ar:.3f} = {pr / ar:.2f}", ok_rms)
            line = (f"   {exp:17} {where:8} {ax}  | {ar:8.3f} {pr:9.3f} {pr / ar:6.2f} {vr:>7} | "
                    f"{am:8.3f} {pm:9.3f} {pm / am:6.2f}")
            if check_max:
                line += f" {v.add(f'{prefix} {exp} {ax} max', f'{pm:.3f}/{am:.3f}', pm <= am):>5}"
            if check_stop and ax == "x":
                stopped = p["diverged"] or p["trip"] is not None
                why = (p["trip"] or {}).get("reason", "diverged") if stopped else "none"
                line += f" | {why} {v.add(f'{prefix} {exp} no safety stop', why, not stopped)}"
                if a["diverged"] or a["trip"] is not None:
                    line += f" (ASMC: {(a['trip'] or {}).get('reason', 'diverged')})"
            if not ok_rms and ar < 1.5 * floor_um:
                line += f"   <- the axis holds 0: ASMC's {ar:.3f} um is the encoder's noise floor ({floor_um:.3f} um)"
            print(line)


def ablation(res: dict, v: Verdicts) -> None:
    print("\n5. Each change off in turn (no target): ASMC+'s RMS / ASMC's, x/y; '*' where above "
          f"{RMS_PAPER:g}")
    names = [e for e, _ in PAPER]
    print(f"   {'':30} " + " ".join(f"{n.replace('robustness', 'rob').replace('specified-motion', 'spec'):>12}"
                                      for n in names))
    for label in ["ASMC+ (all on)", *ABLATION]:
        cells = []
        for e in names:
            a = res[("paper", e, "asmc")]
            p = res[("paper", e, "asmc_plus")] if label == "ASMC+ (all on)" else res[("ablation", label, e)]
            rx = p["metrics"]["x"]["rms_um"] / a["metrics"]["x"]["rms_um"]
            ry = p["metrics"]["y"]["rms_um"] / a["metrics"]["y"]["rms_um"]
            stop = "!" if p["diverged"] or p["trip"] is not None else ""
            cells.append(f"{rx:.2f}{'*' if rx > RMS_PAPER else ' '}/{ry:.2f}{'*' if ry > RMS_PAPER else ' '}{stop}")
        print(f"   {label:30} " + " ".join(f"{c:>12}" for c in cells))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-j", "--jobs", type=int, default=1, help="processes (default 1)")
    ap.add_argument("--long-s", type=float, default=60.0, help="length of the long circle, s (default 60)")
    ap.add_argument("--ablation", action="store_true", help="also each change off in turn")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override the stage config (repeatable)")
    args = ap.parse_args(argv)

    base = tuple(args.overrides)
    stage = load_stage(None, list(base))
    if base:
        print(f"Stage config overridden: {', '.join(base)}")
    truth, mism = load_truth(stage.simulation.truth), load_truth(MISMATCHED)
    bus_us = BusLockstep.for_stage(stage).latency_us
    print("ASMC+ (asmc_plus) against the paper's ASMC (asmc), the stage config as shipped. Figures from "
          "pumhil.offline.compare.simulate with its lockstep bus model (the loop's ControlStep; bus latency "
          f"x {bus_us[0]} us, y {bus_us[1]} us), which "
          "tests/pumhil/rt/test_loop.py::test_lockstep_bus_run_gives_the_metrics_of_compare holds equal to "
          "`pumhil run --sim --lockstep` over the simulated bus: these are the lockstep-over-the-bus figures.")
    factors = []
    for ax in ("x", "y"):
        a, b = getattr(mism.plant, ax), getattr(truth.plant, ax)
        factors.append(f"{ax}: b0 x{a.b0 / b.b0:.2f}, Coulomb x{a.coulomb_pos_mm_s2 / b.coulomb_pos_mm_s2:.2f}"
                       f"/x{a.coulomb_neg_mm_s2 / b.coulomb_neg_mm_s2:.2f}, "
                       f"static x{a.static_mm_s2 / b.static_mm_s2:.2f}")
    print(f"Mismatched stage {MISMATCHED.relative_to(ROOT)} against {Path(truth.source).relative_to(ROOT)}: "
          + "; ".join(factors))

    v = Verdicts()
    update_times(v, list(base))  # first, while no simulation competes for the CPU

    mism_set = [f"simulation.truth={MISMATCHED}"]
    work: list[tuple] = []
    for c in ("asmc", "asmc_plus"):
        work.append((("long", c), LONG_EXP, c, base, args.long_s))
    for e, _ in PAPER:
        for c in ("asmc", "asmc_plus"):
            work.append((("paper", e, c), e, c, base, None))
    for e in MISMATCHED_EXPS:
        for c in ("asmc", "asmc_plus"):
            work.append((("mismatched", e, c), e, c, base + tuple(mism_set), None))
    if args.ablation:
        for label, ov in ABLATION.items():
            for e, _ in PAPER:
                work.append((("ablation", label, e), e, "asmc_plus", base + tuple(ov), None))
    t0 = time.perf_counter()
    done = run_jobs(_job, work, args.jobs, None, lambda w: str(w[0]))
    res = {r["key"]: r for r in done}
    print(f"\n({len(work)} simulations in {time.perf_counter() - t0:.0f} s on {args.jobs} process(es))")

    long_run(res, args.long_s, v, stage)
    ratios_table(f"2. The paper's experiments: RMS target <= {RMS_PAPER:g} x ASMC's on X and Y, maximum never "
                 f"above ASMC's (um, over each experiment's evaluation window)",
                 res, PAPER, "paper", RMS_PAPER, v, _noise_floor_um(truth), check_max=True, check_stop=False)
    ratios_table(f"3. The mismatched stage ({MISMATCHED.name}): RMS target <= {RMS_MISMATCHED:g} x ASMC's on "
                 f"each axis, no safety stop", res, [(e, "") for e in MISMATCHED_EXPS], "mismatched",
                 RMS_MISMATCHED, v, _noise_floor_um(mism), check_max=False, check_stop=True)
    if args.ablation:
        ablation(res, v)

    failed = [r for r in v.rows if not r[2]]
    print(f"\nTargets: {len(v.rows) - len(failed)} of {len(v.rows)} pass.")
    for what, figure, _ in failed:
        print(f"   FAIL {what}: {figure}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
