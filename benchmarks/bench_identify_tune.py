"""Identify, tune, run: the simulated stage with its own model against the paper's.

    python benchmarks/bench_identify_tune.py [--out DIR] [--seeds 0,1]

1. ``pumhil identify --sim --lockstep --out DIR/identify``: both axes through the loop over the
   simulated classic-CAN bus (1 Mbit/s), the fit against the simulator's truth
   (firmware_sim/truth.yaml: the effective b0, a1 + viscous, a0 and the Coulomb levels), each
   estimate's error printed;
2. ``pumhil tune DIR/identify/stage.yaml --controller asmc --write DIR/tuned.yaml``;
3. ``pumhil run circle-10hz --controller asmc --sim --lockstep`` with the paper's model and
   gains (configs/stage.yaml) and with the identified model and tuned gains (DIR/tuned.yaml),
   the same seed (``simulation.seed``, per ``--seeds``), one after the other in this run.

Prints both RMS errors per axis (eq (33), the runs' metrics.json) and their ratio, tuned over
paper, against the target of issue 15: at most 0.7.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from firmware_sim.truth import load_truth  # noqa: E402

TARGET = 0.7


def pumhil(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "pumhil", *args], cwd=ROOT, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"pumhil {' '.join(args)}: exit {r.returncode}\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return r


def identification_errors(doc: dict) -> None:
    truth = load_truth(None).plant
    print("identification against the truth (relative error):")
    for axis in ("x", "y"):
        t = getattr(truth, axis)
        want = {"b0": t.b0_mm_s2_per_v * t.b0_factor, "a1": t.a1_per_s * t.a1_factor + t.viscous_mm_s2_per_mm_s,
                "a0": t.a0_per_s2 * t.a0_factor, "coulomb_pos_mm_s2": t.coulomb_pos_mm_s2,
                "coulomb_neg_mm_s2": t.coulomb_neg_mm_s2}
        parts = [f"{k} {doc[axis][k]:.5g} vs {v:.5g} ({doc[axis][k] / v - 1:+.2%})" for k, v in want.items()]
        print(f"  {axis.upper()}: " + ", ".join(parts) + f"; VAF held out {100 * doc[axis]['vaf_holdout']:.2f} %")


def run(stage: str, seed: int, out: Path) -> dict:
    pumhil("run", "circle-10hz", "--controller", "asmc", "--sim", "--lockstep", "--no-dashboard", "--no-report",
           "--stage", stage, "--set", f"simulation.seed={seed}", "--out", str(out))
    return json.loads((out / "metrics.json").read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="keep everything here (default: a temporary folder)")
    ap.add_argument("--seeds", default="0", help="simulation seeds, comma-separated (default 0)")
    a = ap.parse_args()
    base = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench-identify-"))
    base.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    pumhil("identify", "--sim", "--lockstep", "--out", str(base / "identify"))
    print(f"identify: {time.monotonic() - t0:.0f} s, {base / 'identify'}")
    identification_errors(json.loads((base / "identify" / "identification.json").read_text()))
    t1 = time.monotonic()
    r = pumhil("tune", str(base / "identify" / "stage.yaml"), "--controller", "asmc", "-e", "circle-10hz",
               "--write", str(base / "tuned.yaml"))
    print(f"tune: {time.monotonic() - t1:.0f} s")
    print("\n".join("  " + ln for ln in r.stdout.splitlines() if not ln.startswith("  tried")))
    worst = 0.0
    print("ASMC on circle-10hz over the simulated classic-CAN bus (lockstep), RMS µm:")
    print("  seed  paper X  tuned X  ratio X   paper Y  tuned Y  ratio Y")
    for seed in (int(s) for s in a.seeds.split(",")):
        paper = run(str(ROOT / "configs" / "stage.yaml"), seed, base / f"paper-{seed}")
        tuned = run(str(base / "tuned.yaml"), seed, base / f"tuned-{seed}")
        ratios = [tuned[ax]["rms_um"] / paper[ax]["rms_um"] for ax in ("x", "y")]
        worst = max(worst, *ratios)
        print(f"  {seed:4d}  {paper['x']['rms_um']:7.2f}  {tuned['x']['rms_um']:7.2f}  {ratios[0]:7.2f}   "
              f"{paper['y']['rms_um']:7.2f}  {tuned['y']['rms_um']:7.2f}  {ratios[1]:7.2f}")
    verdict = "met" if worst <= TARGET else "NOT met"
    print(f"largest ratio {worst:.2f}: target <= {TARGET} {verdict} (total {time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
