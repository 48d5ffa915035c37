"""Time one controller update (both axes) for PID, SMC-ESO and ASMC, ASMC+ (asmc_plus, issue 17,
as the stage config sets it), plus the velocity estimator.

20 000 updates each on a 1 mm / 5 Hz circle with encoder-quantised positions (precomputed, so
only the call is timed); ``time.perf_counter_ns`` around each call. Prints median and p99 in us.
Target: median <= 20 us per update. Run: ``python benchmarks/bench_controllers.py``.
"""

from __future__ import annotations

import gc
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pumhil.controllers import CONTROLLERS, Reference, VelocityEstimator, make_controller  # noqa: E402

N = 20_000
DT_S = 1e-3
COUNT_MM = 1e-4


def inputs(n: int) -> list[tuple[tuple[float, float], tuple[float, float], Reference]]:
    w = 2 * math.pi * 5.0
    vel = VelocityEstimator()
    vel.reset((0.0, 0.0))
    out = []
    for k in range(n):
        t = k * DT_S
        c, s = math.cos(w * t), math.sin(w * t)
        ref = Reference((1.0 - c, s), (w * s, w * c), (w * w * c, -w * w * s))
        # a measured position a few um off the reference, quantised to the encoder count
        q = tuple(round((p + 3e-3 * math.sin(7 * t + i)) / COUNT_MM) * COUNT_MM for i, p in enumerate(ref.pos_mm))
        out.append((q, vel.update(q, DT_S), ref))
    return out


def percentile(sorted_ns: list[int], p: float) -> float:
    return sorted_ns[min(len(sorted_ns) - 1, int(p / 100.0 * len(sorted_ns)))] / 1000.0


def bench(name: str, call, data) -> tuple[float, float]:
    """Time ``call(*args)`` for each of ``data``; prints and returns (median, p99) in us."""
    times = []
    perf = time.perf_counter_ns
    gc.disable()
    try:
        for args in data:
            t0 = perf()
            call(*args)
            times.append(perf() - t0)
    finally:
        gc.enable()
    times.sort()
    med, p99 = statistics.median(times) / 1000.0, percentile(times, 99.0)
    print(f"{name:<20} median {med:6.2f} us   p99 {p99:6.2f} us")
    return med, p99


def main() -> None:
    data = inputs(N)
    print(f"{N} updates each, both axes, python {sys.version.split()[0]}")
    for name in CONTROLLERS:
        c = make_controller(name)
        c.reset(data[0][0])
        bench(name, lambda q, v, ref, c=c: c.update(q, v, ref, DT_S), data)
    c = make_controller("asmc", delay_compensation_s=0.5e-3)
    bench("asmc (L = 0.5 ms)", lambda q, v, ref: c.update(q, v, ref, DT_S), data)
    c = make_controller("asmc")
    bench("asmc telemetry()", lambda q, v, ref: c.telemetry(), data)
    # ASMC+ with every change the stage config switches on (make_controller's defaults are ASMC's)
    from pumhil.config import load_stage
    from pumhil.controllers import registry

    c = registry.build("asmc_plus", load_stage(None))
    c.reset(data[0][0])
    bench("asmc_plus", lambda q, v, ref: c.update(q, v, ref, DT_S), data)
    bench("asmc_plus telemetry()", lambda q, v, ref: c.telemetry(), data)
    vel = VelocityEstimator()
    bench("velocity estimator", lambda q, v, ref: vel.update(q, DT_S), data)


if __name__ == "__main__":
    main()
