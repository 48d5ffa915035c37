"""Lockstep over the bus vs the in-process simulation, every experiment of the paper.

    python benchmarks/bench_lockstep_vs_compare.py [--controller asmc] [-e NAME ...]

For each experiment: ``pumhil run EXP --sim --lockstep`` (real processes, the userspace
socketcand bus, python-can) and ``pumhil.offline.compare.simulate`` in-process with the same latency,
per axis (bus time of both TPDOs + the configured host time + the RPDOs up to the axis:
``pumhil.ops.run.lockstep_latency_s``). Two references:

* ``exact``: ``compare.BusLockstep`` - compare models the lockstep run cycle for cycle (the
  enable-sequence samples, 1 mV commands, the simulator's event-to-event sub-stepping);
* ``latency``: the plain per-axis latency, everything else as compare always does.

Prints bus/compare ratios of x/y RMS and max and of AE (target: within 5 %), and the lockstep
speed: simulated time (cycles x period) over the wall time of those cycles, metrics.json's
``timing.lockstep_speed_x`` (target >= 5x). Also the same over the loop process's whole life,
which adds connecting and the wait for the drives' first heartbeats (a protocol constant of up
to one heartbeat period, 0.1 s, that no speed-up of the stepping shortens). Experiments whose reference
does not start where the stage rests need a lead-in move on the bus that compare does not
model: the exact reference is then only as close as two noise seeds.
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

from pumhil.config import list_experiments, load_experiment, load_stage  # noqa: E402
from pumhil.offline.compare import BusLockstep, simulate  # noqa: E402
from pumhil.ops.run import lockstep_latency_s  # noqa: E402

KEYS = (("x", "rms_um"), ("y", "rms_um"), ("x", "max_um"), ("y", "max_um"), (None, "ae_um"))


def _get(m: dict, ax, k):
    return m[k] if ax is None else m[ax][k]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="asmc")
    ap.add_argument("-e", "--experiment", action="append")
    args = ap.parse_args()
    stage = load_stage()
    lat = lockstep_latency_s(stage)
    bus = BusLockstep((round(lat[0] * 1e6), round(lat[1] * 1e6)))
    names = args.experiment or list_experiments()
    print(f"lockstep bus run vs compare.simulate, controller {args.controller}, latency "
          f"x {lat[0] * 1e6:.0f} us, y {lat[1] * 1e6:.0f} us (host time "
          f"{stage.loop.host_time_s * 1e6:.0f} us)")
    print(f"{'experiment':18s} {'ref':8s} " + " ".join(f"{(a or '') + ' ' + k[:-3]:>9s}" for a, k in KEYS)
          + f" {'worst':>7s} {'speed':>7s}")
    worst_exact = worst_latency = 0.0
    speeds: list[float] = []
    overall: list[float] = []
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            exp = load_experiment(name, stage.limits)
            out = Path(tmp) / name
            t0 = time.monotonic()
            p = subprocess.run([sys.executable, "-m", "pumhil", "run", name, "--controller",
                                args.controller, "--sim", "--lockstep", "--no-dashboard",
                                "--out", str(out), "--quiet"], cwd=ROOT, env=env,
                               capture_output=True, text=True)
            if p.returncode != 0:
                print(f"{name:18s} bus run failed (exit {p.returncode}): {p.stderr.strip()[-300:]}")
                continue
            m = json.loads((out / "metrics.json").read_text())
            speed = m["timing"]["lockstep_speed_x"]
            speeds.append(speed)
            overall.append(m["timing"]["cycles"] * stage.loop.period_s / m["timing"]["wall_s"])
            lead = m.get("lead_in_s") or 0.0
            for label, kw in (("exact", {"bus": bus}), ("latency", {"latency_s": lat})):
                ref = simulate(exp, args.controller, stage, **kw).metrics
                ratios = [_get(m, a, k) / _get(ref, a, k) for a, k in KEYS]
                worst = max(abs(r - 1.0) for r in ratios)
                if label == "exact":
                    worst_exact = max(worst_exact, worst)
                else:
                    worst_latency = max(worst_latency, worst)
                note = f"  (lead-in {lead:.2f} s)" if lead and label == "exact" else ""
                print(f"{name if label == 'exact' else '':18s} {label:8s} "
                      + " ".join(f"{r:9.4f}" for r in ratios)
                      + f" {worst * 100:6.2f}%"
                      + (f" {speed:6.2f}x" if label == "exact" else "") + note)
            print(f"{'':18s} {'':8s} bus run: x rms {m['x']['rms_um']:.3f} um, y rms "
                  f"{m['y']['rms_um']:.3f} um, {m['timing']['cycles']} cycles in "
                  f"{m['timing']['cycles_wall_s']:.2f} s; loop process {m['timing']['wall_s']:.2f} s "
                  f"with connect and heartbeat wait ({overall[-1]:.2f}x); command "
                  f"{time.monotonic() - t0:.1f} s with start-up")
    if speeds:
        print(f"worst deviation: exact model {worst_exact * 100:.2f} % "
              f"({'PASS' if worst_exact <= 0.05 else 'FAIL'} <= 5 %), plain latency model "
              f"{worst_latency * 100:.2f} %")
        print(f"lockstep speed (cycles x period / their wall time): min {min(speeds):.2f}x, mean "
              f"{sum(speeds) / len(speeds):.2f}x real time "
              f"({'PASS' if min(speeds) >= 5 else 'FAIL'} >= 5x)")
        print(f"  with connecting and the wait for the first heartbeats (up to 0.1 s): min "
              f"{min(overall):.2f}x, mean {sum(overall) / len(overall):.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
