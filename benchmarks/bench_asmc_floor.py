"""Where the paper's ASMC stops on Y: what its error is made of, and the best gains can do.

    python benchmarks/bench_asmc_floor.py [--experiment circle-10hz] [--axis y]

Issue 15 asks for ASMC with an identified model and tuned gains at most 0.7 times the RMS of
the paper's model and gains. This takes the model identification recovers (the simulator's
effective b0, a1 + viscous, a0 from firmware_sim/truth.yaml; ``pumhil identify --sim`` finds
them within 0.1 %, docs/identification.md) and simulates ASMC on the *true* stage over the
classic-CAN bus model (``compare.simulate`` with ``BusLockstep``: a lockstep run cycle for
cycle), so that nothing tune cannot know limits it:

1. the error spectrum of the paper's gains and of tune's (the axis' share of error power at
   the experiment's frequency, at its odd harmonics and elsewhere);
2. a grid over the gains ``pumhil tune`` and the stage file can set: the bandwidth, ks over
   w_c (``controllers.feedback.ks``), the friction rate and the a1/a0 rates of Gamma, every
   point on the true stage. Its best is a floor for gain tuning of this controller;
3. the other keys of the stage file that act on ASMC, one at a time from tune's gains: the
   switching gain beta (and its boundary layer), k2 apart from k1, and the delay compensation;
4. for contrast, ``asmc_plus`` (issue 17: friction on the desired velocity, a delay-aware
   feedforward...) with the identified model and tune's gains.

Prints each figure and the best ratio against the target.
"""

from __future__ import annotations

import argparse
import itertools
import math
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from firmware_sim.truth import load_truth  # noqa: E402
from pumhil.config import load_experiment, load_stage  # noqa: E402
from pumhil.offline.compare import BusLockstep, simulate, stage_truth  # noqa: E402

TARGET = 0.7
#: what tune chose on the simulated stage (docs/identification.md): 69 / 56 Hz, a1/a0 rates 1
TUNED = ["controllers.feedback.bandwidth_hz.x=69", "controllers.feedback.bandwidth_hz.y=56",
         "controllers.asmc.gamma_x=[1,1,1000,10,1]", "controllers.asmc.gamma_y=[1,1,1000,10]"]


def identified_model() -> list[str]:
    plant = load_truth(None).plant
    sets = []
    for axis in ("x", "y"):
        p = getattr(plant, axis)
        sets += [f"axes.{axis}.b0={p.b0_mm_s2_per_v * p.b0_factor:.6g}",
                 f"axes.{axis}.a1={p.a1_per_s * p.a1_factor + p.viscous_mm_s2_per_mm_s:.6g}",
                 f"axes.{axis}.a0={p.a0_per_s2 * p.a0_factor:.6g}"]
    return sets


def run(sets: list[str], experiment: str, axis: int, controller: str = "asmc"):
    stage = load_stage(None, sets)
    exp = load_experiment(experiment, stage.limits)
    truth = stage_truth(load_stage(None, []))    # the simulator's true stage, whatever the model
    r = simulate(exp, controller, stage, truth=truth, bus=BusLockstep.for_stage(stage))
    return r, (math.inf if r.diverged else r.metrics["xy"[axis]]["rms_um"])


def spectrum(r, axis: int, f0_hz: float) -> tuple[float, float, float]:
    """Shares of the error power after the first second: at f0, at its odd harmonics 3 f0
    and up, elsewhere."""
    keep = (r.t_s >= 1.0) & np.isfinite(r.pos_mm[:, axis])
    e = (r.pos_mm[keep, axis] - r.ref_mm[keep, axis]) * 1e3
    p = np.abs(np.fft.rfft(e - e.mean())) ** 2
    f = np.fft.rfftfreq(len(e), 1e-3)
    near = [np.abs(f - k * f0_hz) < 1.0 for k in range(1, int(500 / f0_hz), 2)]
    first = p[near[0]].sum()
    odd = sum(p[m].sum() for m in near[1:])
    return first / p.sum(), odd / p.sum(), 1.0 - (first + odd) / p.sum()


def gain_grid(model: list[str], experiment: str, axis: int) -> tuple[float, str, int]:
    name = "xy"[axis]
    other = 69.0 if name == "y" else 56.0
    best, best_label, n = math.inf, "", 0
    for hz, ks, fr, m in itertools.product((44, 48, 50, 52, 56, 60, 64), (1.0, 1.2, 1.4, 1.7),
                                           (500, 1000, 2000), (0, 1, 10)):
        w, wo = 2 * math.pi * hz, 2 * math.pi * other
        k = {name: (w, ks * w), "xy"[1 - axis]: (wo, wo)}
        sets = model + [f"controllers.feedback.bandwidth_hz.{name}={hz}",
                        f"controllers.feedback.bandwidth_hz.{'xy'[1 - axis]}={other}",
                        f"controllers.feedback.k1={{x: {k['x'][0]}, y: {k['y'][0]}}}",
                        f"controllers.feedback.ks={{x: {k['x'][1]}, y: {k['y'][1]}}}",
                        f"controllers.asmc.gamma_x=[{m},{m},{fr},10,1]",
                        f"controllers.asmc.gamma_y=[{m},{m},{fr},10]"]
        _, rms = run(sets, experiment, axis)
        n += 1
        if rms < best:
            best, best_label = rms, f"{hz} Hz, ks {ks:g} w_c, friction rate {fr}, a1/a0 rates {m}"
    return best, best_label, n


#: one key at a time from tune's gains (Y's; X keeps its own)
OTHER_KEYS = (
    ("beta_y 100 mm/s^2", ["controllers.feedback.beta={x: 0.001, y: 100}"]),
    ("beta_y 500 mm/s^2", ["controllers.feedback.beta={x: 0.001, y: 500}"]),
    ("beta_y 500, boundary layer 1 mm/s", ["controllers.feedback.beta={x: 0.001, y: 500}",
                                           "controllers.asmc.boundary_layer=1"]),
    ("k2_y 3000 1/s^2 (w_c: 352)", ["controllers.feedback.k2={x: 433.5, y: 3000}"]),
    ("k2_y 30000 1/s^2", ["controllers.feedback.k2={x: 433.5, y: 30000}"]),
    ("delay compensation 100 us", ["controllers.delay_compensation_s=0.0001"]),
    ("delay compensation 300 us", ["controllers.delay_compensation_s=0.0003"]),
)


def other_keys(model: list[str], experiment: str, axis: int, paper_rms: float) -> None:
    print("  other keys, one at a time from tune's gains:")
    for label, sets in OTHER_KEYS:
        _, rms = run(model + TUNED + sets, experiment, axis)
        print(f"    {label:36s} {rms:6.3f}  ({rms / paper_rms:.3f} of the paper's)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--experiment", default="circle-10hz")
    ap.add_argument("--axis", choices=("x", "y"), default="y")
    args = ap.parse_args()
    axis = "xy".index(args.axis)
    f0 = getattr(load_experiment(args.experiment).trajectory, "frequency_hz", None)
    if f0 is None:
        sys.exit(f"{args.experiment}: not a periodic trajectory (no frequency_hz)")
    model = identified_model()
    paper, paper_rms = run([], args.experiment, axis)
    tuned, tuned_rms = run(model + TUNED, args.experiment, axis)
    plus, plus_rms = run(model + TUNED, args.experiment, axis, "asmc_plus")
    print(f"ASMC on {args.experiment}, axis {args.axis.upper()}, the true simulated stage over the "
          f"classic-CAN bus model (µm RMS, eq (33)):")
    for label, r, rms in (("paper's model and gains", paper, paper_rms),
                          ("identified model, tune's gains", tuned, tuned_rms),
                          ("asmc_plus, the same", plus, plus_rms)):
        at, odd, rest = spectrum(r, axis, f0)
        print(f"  {label:32s} {rms:6.3f}  error power: {at:5.1%} at {f0:g} Hz, {odd:5.1%} at its "
              f"odd harmonics (3f and up), {rest:5.1%} elsewhere")
    other_keys(model, args.experiment, axis, paper_rms)
    best, label, n = gain_grid(model, args.experiment, axis)
    ratio = best / paper_rms
    print(f"  best of {n} gain sets on the true stage: {best:.3f} ({label})")
    print(f"  ratio to the paper's: tune's {tuned_rms / paper_rms:.3f}, the grid's best {ratio:.3f} "
          f"(target <= {TARGET}): {'pass' if ratio <= TARGET else 'fail'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
