"""The 1 kHz loop in real time on the simulated drives, with and without SCHED_FIFO.

    python benchmarks/bench_realtime.py [--seconds 60] [--controller asmc] [--only fifo|normal|plain]
                                        [--repeat N] [--tolerant] [--set KEY=VALUE ...]
                                        [--transport unixcan,socketcand]

Runs ``pumhil run --sim`` on a 10 Hz, 1 mm circle of ``--seconds`` (the paper's Table 1
experiment, made longer), twice: with the stage config's real-time settings (loop SCHED_FIFO
at loop.priority on the last CPU, mlockall; the simulator SCHED_FIFO one below on the other
CPUs) and with ``loop.scheduler=other``: the loop without SCHED_FIFO (still pinned to its CPU,
memory locked, no timer slack; pumhil's other threads niced on the other CPUs) - what a
lab user without real-time priority gets. The simulator keeps its SCHED_FIFO in both runs: it
stands for the drives, whose firmware answers on time whatever the host's scheduling, and the
figures are the loop's. ``--only plain`` runs ``loop.realtime=false`` and
``loop.sim_realtime=false`` (nothing of it: every process where the scheduler puts it). The
lockstep run of the same experiment is the reference for the tracking.

Prints per run: cycle lateness (SYNC sent - deadline) p50/p99/p99.9/max, overrun share, host
time (last TPDO received -> both RPDOs sent) p50/p99, missing-sample cycles, dropped records,
X/Y RMS against the lockstep run, and for a run that lateness stopped its kind (metrics.json's
``stop.kind``: the loop late, the simulator late, a sample late, with the numbers). Targets:
lateness p99 < 50 us with FIFO (< 150 us without), p99.9 < 500 us, overruns < 0.1 %, host time
p99 <= 100 us (issue 13), RMS within 1.5x lockstep. ``--repeat N``: each mode N times in a row,
then one line per run (how it ended). ``--transport``: the loop's bus clients to run each mode
with (``loop.sim_transport``, default unixcan); with both, the runs alternate, and the modelled
sample-to-actuation latency per axis (``pumhil.protocol.timing.lockstep_latency_s``, the model
of ``--lockstep`` and ``compare --bus-model``) is printed with each client's measured host time
p99 (median over its runs) as ``loop.host_time_s``: what the model's latency would come down
by if the host time saved were the budget's.

``--tolerant``: sample window 0.9 ms and 4 missing samples in a row (the defaults are 0.6 ms
and 3; the drives' watchdog trips at 5 SYNCs without an RPDO either way). A Python simulator
on a shared VM answers later than 0.6 ms now and then; with the defaults such a stretch ends
the run (exit 4), which is the supervisor doing its job but leaves no 60 s of timing data.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

EXPERIMENT = """description: "bench_realtime: Table 1's 10 Hz circle, {seconds} s"
duration_s: {seconds}
trajectory: {{kind: circle, amplitude_mm: 1.0, frequency_hz: 10, fade_in_s: 0.5}}
evaluation: {{start_s: 2.0}}
"""


def run(exp: Path, out: Path, controller: str, extra: list[str], env: dict) -> tuple[int, dict, str]:
    p = subprocess.run([sys.executable, "-m", "pumhil", "run", str(exp), "--controller", controller,
                        "--sim", "--no-dashboard", "--out", str(out), "--quiet", *extra],
                       cwd=ROOT, env=env, capture_output=True, text=True)
    m = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    return p.returncode, m, p.stderr


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


LABELS = {"fifo": "SCHED_FIFO", "normal": "no SCHED_FIFO (loop.scheduler: other)",
          "plain": "nothing real-time (loop.realtime: false)"}
MODES = [("fifo", []), ("normal", ["--set", "loop.scheduler=other"]),
         ("plain", ["--set", "loop.realtime=false", "--set", "loop.sim_realtime=false"])]


def parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--controller", default="asmc")
    ap.add_argument("--only", choices=("fifo", "normal", "plain"))
    ap.add_argument("--repeat", type=int, default=1, help="runs of each mode in a row")
    ap.add_argument("--tolerant", action="store_true",
                    help="sample window 0.9 ms, 4 missing samples in a row (see the doc)")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                    help="stage config override for the real-time runs")
    ap.add_argument("--transport", default="unixcan",
                    help="comma-separated loop.sim_transport values to run (unixcan, socketcand)")
    args = ap.parse_args()
    args.transports = [t.strip() for t in args.transport.split(",") if t.strip()]
    if args.tolerant:
        args.sets += ["loop.sample_timeout_s=0.0009", "safety.missing_samples_limit=4"]
    return args


def report(name: str, label: str, code: int, m: dict, ref: dict) -> None:
    """One real-time run's figures against its targets and the lockstep reference."""
    t = m["timing"]
    lat, host = t["lateness_us"], t["host_us"]
    p99_target = 50.0 if name == "fifo" else 150.0
    share = t["overrun_share"]
    why = f": {m['stop_reason']}" if m.get("stop_reason") else ""
    print(f"\n{label}: exit {code} ({m['status']}{why})")
    if m.get("stop_kind"):
        print(f"  timing: {m['stop_kind']}")
    for w in m.get("warnings", []):
        print(f"  warning: {w}")
    print(f"  cycles {t['cycles']} in {t['wall_s']:.1f} s, missing-sample cycles "
          f"{t['missing_sample_cycles']}, late TPDOs {m['bus']['late_tpdos']}, records "
          f"dropped {m['records']['dropped']}")
    print(f"  lateness us: p50 {lat['p50']}  p99 {lat['p99']}  p99.9 {lat['p99_9']}  max {lat['max']}"
          f"   [p99 < {p99_target:g}: {verdict(lat['p99'] is not None and lat['p99'] < p99_target)},"
          f" p99.9 < 500: {verdict(lat['p99_9'] is not None and lat['p99_9'] < 500)}]")
    print(f"  overruns {t['overruns']} ({share * 100:.4f} %)   [< 0.1 %: {verdict(share < 0.001)}]")
    print(f"  host time us: p50 {host['p50']}  p99 {host['p99']}  max {host['max']}"
          f"   [p99 <= 100: {verdict(host['p99'] is not None and host['p99'] <= 100)}]")
    if m["x"]["rms_um"] is not None:
        rx = m["x"]["rms_um"] / ref["x"]["rms_um"]
        ry = m["y"]["rms_um"] / ref["y"]["rms_um"]
        print(f"  rms x {m['x']['rms_um']:.3f} um ({rx:.2f}x lockstep), y {m['y']['rms_um']:.3f} um "
              f"({ry:.2f}x)   [within 1.5x: {verdict(max(rx, ry) <= 1.5)}]")


def main() -> int:
    args = parse_args()
    common = [a for kv in args.sets for a in ("--set", kv)]
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory() as tmp:
        exp = Path(tmp) / "circle-10hz-long.yaml"
        exp.write_text(EXPERIMENT.format(seconds=args.seconds))
        code, ref, err = run(exp, Path(tmp) / "lockstep", args.controller, ["--lockstep"], env)
        if code != 0:
            print(f"lockstep reference failed (exit {code}): {err.strip()[-400:]}")
            return 1
        if args.sets:
            print("real-time runs with --set " + " --set ".join(args.sets))
        print(f"{args.controller}, 10 Hz circle, {args.seconds:g} s, on {os.cpu_count()} CPUs; "
              f"lockstep reference: x rms {ref['x']['rms_um']:.3f} um, y rms "
              f"{ref['y']['rms_um']:.3f} um ({ref['timing']['cycles'] / 1000 / ref['timing']['wall_s']:.1f}x "
              f"real time)")
        ends: list[str] = []
        host_p99: dict[str, list[float]] = {t: [] for t in args.transports}
        for name, extra, k, tr in [(n, e, k, tr) for n, e in MODES for k in range(args.repeat)
                                   for tr in args.transports]:
            if (args.only and name != args.only) or (name == "plain" and not args.only):
                continue
            code, m, err = run(exp, Path(tmp) / f"{name}-{tr}-{k}", args.controller,
                               extra + ["--set", f"loop.sim_transport={tr}"] + common, env)
            label = f"{LABELS[name]}, {tr}, run {k + 1}"
            if not m:
                print(f"{label}: no metrics (exit {code}): {err.strip()[-400:]}")
                continue
            report(name, label, code, m, ref)
            ends.append(f"{name} {tr} run {k + 1}: exit {code}, {t_end(m)}")
            if m["timing"]["host_us"]["p99"] is not None:
                host_p99[tr].append(m["timing"]["host_us"]["p99"])
        if len(ends) > 1:
            print("\nhow each run ended:")
            for e in ends:
                print(f"  {e}")
        modelled_latency(host_p99, args.sets)
    return 0


def modelled_latency(host_p99: dict[str, list[float]], sets: list[str]) -> None:
    """The lockstep model's latency per axis with each client's measured host time p99."""
    sys.path.insert(0, str(ROOT))
    from pumhil.config import load_stage
    from pumhil.protocol.timing import lockstep_latency_s

    base = load_stage(None, sets)
    lx, ly = lockstep_latency_s(base)
    print(f"\nmodelled latency per axis (lockstep_latency_s), the config's loop.host_time_s "
          f"{base.loop.host_time_s * 1e6:.0f} us: x {lx * 1e6:.0f} us, y {ly * 1e6:.0f} us")
    for tr, xs in host_p99.items():
        if not xs:
            continue
        h = sorted(xs)[len(xs) // 2]
        st = load_stage(None, sets + [f"loop.host_time_s={min(h, 1000.0) * 1e-6}"])
        hx, hy = lockstep_latency_s(st)
        print(f"  {tr}: host time p99 {h:.1f} us (median of {len(xs)} runs): x {hx * 1e6:.0f} us, "
              f"y {hy * 1e6:.0f} us")


def t_end(m: dict) -> str:
    """How a run ended: its cycles and, if it stopped, the reason and the kind of lateness."""
    t = m["timing"]
    if not m.get("stop_reason"):
        return f"{t['cycles']} cycles, completed"
    kind = (m.get("stop") or {}).get("kind") or {}
    return (f"{t['cycles']} cycles, {m['stop_reason']}"
            + (f"; {kind['kind']}: {kind['text']}" if kind else "; no lateness before it"))


if __name__ == "__main__":
    raise SystemExit(main())
