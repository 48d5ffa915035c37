"""``pumhil latency`` next to cyclictest (Debian rt-tests) on the same machine, one after the
other in the same minute, at the same period, CPU and priority.

    python benchmarks/bench_latency.py [--seconds 30]

Both run a periodic loop and report how late each wake-up is. cyclictest (C, clock_nanosleep,
SCHED_FIFO) is the reference for what the kernel and the VM allow; pumhil's check runs the
loop's own Python code (sleep until spin_s before the deadline, then spin), so its p50 is lower
(the spin absorbs the wake-up) and its tail shows the same stalls. Prints both rows.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def pumhil_row(seconds: float) -> dict:
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "lat.json"
        subprocess.run([sys.executable, "-m", "pumhil", "latency", "--seconds", str(seconds),
                        "--json", str(out)], cwd=ROOT, capture_output=True, text=True,
                       timeout=seconds + 60)
        doc = json.loads(out.read_text())
    return {**doc["lateness_us"], "steal_%": round(doc["steal_share"] * 100, 2)}


def cyclictest_row(seconds: float, cpu: int, priority: int) -> dict | None:
    exe = shutil.which("cyclictest")
    if exe is None:
        return None
    loops = int(seconds * 1000)
    r = subprocess.run([exe, "-q", "-m", "-p", str(priority), "-a", str(cpu), "-t", "1",
                        "-i", "1000", "-l", str(loops), "-h", "20000"],
                       capture_output=True, text=True, timeout=seconds + 60)
    hist: dict[int, int] = {}
    for line in r.stdout.splitlines():
        m = re.match(r"^(\d+)\s+(\d+)$", line.strip())
        if m:
            hist[int(m.group(1))] = int(m.group(2))
    mx = re.search(r"# Max Latencies:\s+(\d+)", r.stdout)
    total = sum(hist.values())
    if not total:
        return {"error": (r.stderr or r.stdout).strip()[:200]}

    def pct(q: float) -> float:
        acc, need = 0, q * total
        for us in sorted(hist):
            acc += hist[us]
            if acc >= need:
                return float(us)
        return float(max(hist))

    return {"p50": pct(0.5), "p99": pct(0.99), "p99_9": pct(0.999),
            "max": float(mx.group(1)) if mx else float(max(hist))}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    cpu = max(os.sched_getaffinity(0))
    rows = {"pumhil latency": pumhil_row(args.seconds),
            "cyclictest": cyclictest_row(args.seconds, cpu, 80)}
    print(f"wake-up lateness over {args.seconds:g} s at 1 kHz, CPU {cpu}, SCHED_FIFO 80, us")
    print(f"{'tool':16s} {'p50':>8s} {'p99':>8s} {'p99.9':>8s} {'max':>8s}  steal")
    for name, row in rows.items():
        if row is None:
            print(f"{name:16s} not installed (apt-get install rt-tests)")
        elif "error" in row:
            print(f"{name:16s} failed: {row['error']}")
        else:
            print(f"{name:16s} {row['p50']:8.1f} {row['p99']:8.1f} {row['p99_9']:8.1f} "
                  f"{row['max']:8.0f}  {row.get('steal_%', '-')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
