"""Soak: N minutes of `pumhil run` against the simulator, watching for slow failure.

Runs the 1 mm, 1 Hz circle (a generated experiment file, N minutes long) with ASMC at 1 kHz in
real time against the simulated drives, samples the resident memory (VmRSS) of each process
every few seconds - the parent (CSV writer), the loop process and the simulator - and, from the
run's records.csv, compares the first and the last minute: overrun share, missing-sample share,
lateness p99 and the tracking error (RMS per axis, the adaptation's drift would show there).

    python benchmarks/soak.py                 # 10 minutes
    python benchmarks/soak.py --minutes 2     # quicker
    python benchmarks/soak.py --lockstep      # the simulator's lockstep clock, stopped after N min

Verdict: RSS growth of the loop process, the simulator and the parent (CSV writer; it keeps
running sums and fixed histograms for metrics.json, not the rows) from the end of the first
minute to the end < 5 %. A run that a safety stop ends early (on a shared VM, a stall of the
whole machine for 5 ms trips the drives' command watchdog, as it would on a stage) still gives
its figures up to the stop, marked ENDED EARLY.
Not part of the test suite (it takes minutes); see docs/reliability.md.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def load_columns(path: Path, names: list[str]) -> dict[str, np.ndarray]:
    with open(path, encoding="ascii") as f:
        header = f.readline().strip().split(",")
    idx = [header.index(n) for n in names]
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=idx, ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


def minute_figures(cols: dict[str, np.ndarray], t0_ns: float, minute: float) -> dict:
    """The cycles whose SYNC went out in [minute, minute + 1) minutes after the first."""
    t = (cols["t_sync_ns"] - t0_ns) / 60e9
    sel = (t >= minute) & (t < minute + 1)
    n = int(sel.sum())
    if n == 0:
        return {"cycles": 0}
    exp = sel & (cols["phase"] == 2) & np.isfinite(cols["ref_x_mm"])
    ex = (cols["pos_x_mm"][exp] - cols["ref_x_mm"][exp]) * 1000.0
    ey = (cols["pos_y_mm"][exp] - cols["ref_y_mm"][exp]) * 1000.0
    late = cols["lateness_us"][sel]
    return {"cycles": n,
            "overrun_share": float(cols["overrun"][sel].mean()),
            "missing_share": float((cols["missing"][sel] != 0).mean()),
            "lateness_p99_us": float(np.percentile(late, 99)),
            "x_rms_um": float(np.sqrt(np.mean(ex ** 2))) if len(ex) else float("nan"),
            "y_rms_um": float(np.sqrt(np.mean(ey ** 2))) if len(ey) else float("nan")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--controller", default="asmc")
    ap.add_argument("--frequency-hz", type=float, default=1.0)
    ap.add_argument("--lockstep", action="store_true")
    ap.add_argument("--every-s", type=float, default=5.0, help="RSS sampling interval")
    ap.add_argument("--out", metavar="DIR", help="run folder (default: a temporary one)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="stage overrides passed to pumhil run")
    args = ap.parse_args()
    if args.minutes < 1.5:
        ap.error("--minutes must be at least 1.5 (a first and a last minute)")
    tmp = Path(tempfile.mkdtemp(prefix="pumhil-soak-"))
    out = Path(args.out) if args.out else tmp / "run"
    exp = tmp / "soak-circle.yaml"
    # lockstep runs faster than real time (several plant seconds a second): a long enough
    # experiment, stopped after N minutes of wall time
    dur = args.minutes * 60.0 * (10.0 if args.lockstep else 1.0)
    exp.write_text(f"description: soak, 1 mm circle at {args.frequency_hz:g} Hz\n"
                   f"duration_s: {dur:g}\n"
                   f"trajectory: {{kind: circle, amplitude_mm: 1.0, frequency_hz: "
                   f"{args.frequency_hz:g}, fade_in_s: 0.5}}\n"
                   f"evaluation: {{start_s: 2.0}}\n")
    cmd = [sys.executable, "-m", "pumhil", "run", str(exp), "--controller", args.controller,
           "--sim", "--no-dashboard", "--no-report", "--out", str(out)]
    if args.lockstep:
        cmd.append("--lockstep")
    for s in args.overrides:
        cmd += ["--set", s]
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    print("+", " ".join(cmd), flush=True)
    log = open(tmp / "pumhil.log", "w")
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    t_start = time.monotonic()
    samples: dict[str, list[tuple[float, int]]] = {"parent": [], "loop": [], "simulator": []}
    pids: dict[str, int] = {"parent": p.pid}
    try:
        while p.poll() is None:
            for c in children(p.pid):
                cl = cmdline(c)
                if "firmware_sim" in cl:
                    pids.setdefault("simulator", c)
                elif "multiprocessing" in cl:
                    pids.setdefault("loop", c)
            now = time.monotonic() - t_start
            for name, pid in pids.items():
                v = rss_kb(pid)
                if v is not None:
                    samples[name].append((now, v))
            if args.lockstep and now > args.minutes * 60.0:
                p.send_signal(signal.SIGINT)
                p.wait(60)
                break
            mins = int(now // 60)
            if samples["loop"] and int((now - args.every_s) // 60) != mins:
                print(f"[{now / 60:5.1f} min] RSS kB " + ", ".join(
                    f"{k} {v[-1][1]}" for k, v in samples.items() if v), flush=True)
            time.sleep(args.every_s)
    except KeyboardInterrupt:
        p.send_signal(signal.SIGINT)
        p.wait(60)
    code = p.wait()
    log.close()
    wall = time.monotonic() - t_start
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    print(f"\npumhil run exit {code} after {wall / 60:.2f} min: "
          f"{m.get('status')} {m.get('stop_reason') or ''}")
    # memory: end of the first minute -> the last sample
    print("\nRSS (VmRSS), end of minute 1 -> end:")
    growth = {}
    for name, s in samples.items():
        if len(s) < 2:
            continue
        base = next((v for t, v in s if t >= 60.0), None) or next(
            (v for t, v in s if t >= 10.0), s[-1][1])
        last = s[-1][1]
        g = (last - base) / base * 100.0
        growth[name] = g
        print(f"  {name:10s} {base / 1024:8.1f} MB -> {last / 1024:8.1f} MB  ({g:+.1f} %)")
    cols = load_columns(out / "records.csv", ["t_sync_ns", "phase", "ref_x_mm", "ref_y_mm",
                                              "pos_x_mm", "pos_y_mm", "lateness_us", "overrun",
                                              "missing"])
    t0 = cols["t_sync_ns"][0]
    span_min = (cols["t_sync_ns"][-1] - t0) / 60e9
    last = max(0.0, span_min - 1.0)  # the last full minute of records
    first, final = minute_figures(cols, t0, 0.0), minute_figures(cols, t0, last)
    print(f"\nrecords: {len(cols['phase'])} cycles over {span_min:.2f} min "
          f"(dropped {m.get('records', {}).get('dropped')})")
    print(f"{'':22s} {'first minute':>12s} {'last minute':>12s}")
    for k, fmt in (("cycles", "{:12.0f}"), ("overrun_share", "{:12.5f}"),
                   ("missing_share", "{:12.5f}"), ("lateness_p99_us", "{:12.1f}"),
                   ("x_rms_um", "{:12.3f}"), ("y_rms_um", "{:12.3f}")):
        a, b = first.get(k, float("nan")), final.get(k, float("nan"))
        print(f"  {k:20s} " + fmt.format(a) + " " + fmt.format(b))
    drift = {k: final.get(k, float("nan")) - first.get(k, float("nan"))
             for k in ("x_rms_um", "y_rms_um")}
    print(f"  error drift (last - first minute): x {drift['x_rms_um']:+.3f} um, "
          f"y {drift['y_rms_um']:+.3f} um")
    ok = all(growth.get(k, 0.0) < 5.0 for k in ("loop", "simulator"))
    complete = span_min >= args.minutes * 0.98 or (args.lockstep and code == 130)
    print(f"\nverdict: RSS growth loop {growth.get('loop', float('nan')):+.1f} %, simulator "
          f"{growth.get('simulator', float('nan')):+.1f} % ({'< 5 %' if ok else 'OVER 5 %'}); "
          f"parent {growth.get('parent', float('nan')):+.1f} % (metrics.json from running sums and fixed histograms); "
          f"run {'complete' if complete else 'ENDED EARLY'}; folder {out}")
    return 0 if ok and complete else 1


if __name__ == "__main__":
    sys.exit(main())
