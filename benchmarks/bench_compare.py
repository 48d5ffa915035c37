"""Offline comparison speed: real-time factor of one experiment, and the full `pumhil compare`.

    python benchmarks/bench_compare.py

Targets (issue "Stage model..."): one experiment >= 20x faster than real time; the full
comparison (every experiment, every controller) under 60 s.
"""

import statistics
import time

from firmware_sim.truth import load_truth
from pumhil.config import load_experiment, load_stage
from pumhil.offline.compare import compare, simulate
from pumhil.offline.paper import CONTROLLER_NAMES


def main():
    stage = load_stage()
    truth = load_truth()
    exp = load_experiment("circle-10hz", stage.limits)
    for controller in CONTROLLER_NAMES:
        factors = []
        for _ in range(5):
            t0 = time.perf_counter()
            simulate(exp, controller, stage, truth=truth)
            factors.append(exp.duration_s / (time.perf_counter() - t0))
        print(f"circle-10hz {controller:8s}: {statistics.median(factors):6.1f}x real time "
              f"(median of 5, min {min(factors):.1f}x; target >= 20x)")
    for jobs in (1, 2):
        t0 = time.perf_counter()
        res = compare(jobs=jobs)
        wall = time.perf_counter() - t0
        runs = sum(len(v) for v in res.values())
        print(f"full comparison, {runs} runs, {jobs} process(es): {wall:.1f} s (target < 60 s)")


if __name__ == "__main__":
    main()
