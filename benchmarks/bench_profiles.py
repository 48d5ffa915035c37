"""Standard CANopen profiles against the bridge (issue 16): the paper's experiments in
lockstep per profile, and the cost of the host's PDO work per cycle.

    python benchmarks/bench_profiles.py                 # both parts
    python benchmarks/bench_profiles.py --codec-only    # the per-cycle cost only
    python benchmarks/bench_profiles.py --experiments circle-10hz,triangle-2hz --controller asmc

Runs: ``pumhil run EXPERIMENT --sim --lockstep`` once per profile (pumhil-bridge, cia402,
cia401+cia406) on the same simulated plant and seed, and prints eq (33)'s metrics and each
profile's ratios to the bridge's: on the profile's own bus timing (the verdict: exit 1 if a
ratio is off by more than --tolerance, 5 %) and on the bridge's own. A profile's PDOs are
shorter than the bridge's (docs/hardware.md, "Bus time"), so its commands act 40-100 us sooner
and on the bridge's bus the comparison measures the bus, not the profile. The bridge on the
profile's timing is compare's exact model of a bridge lockstep run
(``compare.simulate(..., bus=BusLockstep(latency_us))``, held equal to the lockstep run by
tests/pumhil/rt/test_loop.py), with the profile's latencies. A metric over the tolerance is
set against the bridge's range over --seeds noise seeds (5) on the same timing: a 401 module's
0.305 mV steps, not the bridge's 1 mV, give a different sample path, as another seed does.

The verdict (exit 1 if off by more than --tolerance) is on the means over --mean-seeds noise
seeds (20), the profile's (compare's exact model of its lockstep run) against the bridge's on
the same timing. One run's maximum error is one sample path's, and the bridge's own maxima move
by up to 133 % from seed to seed (printed beside them): 5 seeds' means still differ by up to 13 %.

Cost: one cycle's bus work of pumhil.rt.drives.Drives with a bus that discards what is sent
(SYNC, both TPDOs dispatched, both RPDOs encoded and sent), median ns, for the Drives of
--before (a git revision; default the commit before issue 16's) and of the working tree, with
the bridge's layout and the standard profiles'.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import statistics
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PROFILES = ("pumhil-bridge", "cia402", "cia401+cia406")
PAPER = ("circle-1hz", "circle-5hz", "circle-10hz", "triangle-1hz", "triangle-2hz", "robustness-1hz",
         "robustness-5hz", "robustness-10hz", "specified-motion", "coupling")
METRICS = (("x", "rms_um"), ("x", "max_um"), ("y", "rms_um"), ("y", "max_um"), ("ae_um", None))


# ------------------------------------------------------------------------------ the runs

def run_one(experiment: str, controller: str, profile: str, out: Path, tries: int = 3) -> dict:
    """One lockstep run; again (up to ``tries``) if a cycle missed its samples: a stall of the
    shared machine longer than loop.lockstep_sample_timeout_s makes a lockstep run differ."""
    for k in range(tries):
        doc, code, text = _run_once(experiment, controller, profile, out.with_name(f"{out.name}-{k}"))
        missing = doc.get("timing", {}).get("missing_sample_cycles", 0)
        if not missing:
            if code != 0:
                raise SystemExit(text)
            return doc
        print(f"  ({experiment} {profile}: {missing} cycles without samples, exit {code}: run again)", flush=True)
    raise SystemExit(f"{experiment} {profile}: cycles without samples in {tries} runs: the machine is too loaded")


def _run_once(experiment: str, controller: str, profile: str, out: Path) -> tuple[dict, int, str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "pumhil", "run", experiment, "--controller", controller, "--sim",
           "--lockstep", "--no-dashboard", "--no-report", "--out", str(out),
           "--set", f"drives.profile={profile}"]
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    doc = json.loads((out / "metrics.json").read_text()) if (out / "metrics.json").exists() else {}
    return doc, p.returncode, f"{' '.join(cmd)}: exit {p.returncode}\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}"


def metric(doc: dict, axis: str, name: str | None) -> float:
    m = doc.get("metrics", doc)
    return float(m[axis] if name is None else m[axis][name])


def bridge_at(experiment: str, controller: str, profile: str, seed: int | None = None) -> list[float]:
    """The bridge's metrics on the same plant with ``profile``'s bus timing (compare's model);
    ``seed``: the plant's noise seed (default the stage's, as the lockstep runs)."""
    from pumhil.config import load_experiment, load_stage
    from pumhil.offline.compare import BusLockstep, simulate

    bridge = load_stage()
    exp = load_experiment(experiment, bridge.limits)
    lat = BusLockstep.for_stage(load_stage(None, [f"drives.profile={profile}"])).latency_us
    m = simulate(exp, controller, bridge, bus=BusLockstep(lat), seed=seed).metrics
    return [metric(m, a, n) for a, n in METRICS]


def seed_ranges(experiment: str, controller: str, profile: str, seeds: int) -> list[tuple[float, float]]:
    """Per metric, the bridge's min and max over noise seeds 0..seeds-1 on ``profile``'s timing:
    how far a metric moves when nothing but the encoder's noise changes."""
    rows = [bridge_at(experiment, controller, profile, seed=k) for k in range(seeds)]
    return [(min(col), max(col)) for col in zip(*rows)]


def model_of(experiment: str, controller: str, profile: str, seed: int | None = None) -> list[float]:
    """``profile``'s metrics by compare's model of its lockstep run; ``seed``: the plant's noise
    seed (default the stage's, as the lockstep runs)."""
    from pumhil.config import load_experiment, load_stage
    from pumhil.offline.compare import BusLockstep, simulate

    stage = load_stage(None, [f"drives.profile={profile}"])
    m = simulate(load_experiment(experiment, stage.limits), controller, stage,
                 bus=BusLockstep.for_stage(stage), seed=seed).metrics
    return [metric(m, a, n) for a, n in METRICS]


def seed_means(experiment: str, controller: str, profile: str,
               seeds: int) -> tuple[list[float], list[float], list[float]]:
    """Per metric, the mean over noise seeds 0..seeds-1 of ``profile``'s lockstep run (compare's
    exact model of it, held equal by tests/pumhil/rt/test_loop.py) and of the bridge's on the
    same timing, and the bridge's spread over those seeds (max / min - 1)."""
    own = [model_of(experiment, controller, profile, seed=k) for k in range(seeds)]
    bridge = [bridge_at(experiment, controller, profile, seed=k) for k in range(seeds)]
    spread = [max(col) / min(col) - 1.0 if min(col) else 0.0 for col in zip(*bridge)]
    return ([statistics.fmean(col) for col in zip(*own)], [statistics.fmean(col) for col in zip(*bridge)],
            spread)




def means(experiments: list[str], controller: str, tolerance: float, seeds: int) -> bool:
    """The verdict: each standard profile's seed means against the bridge's on the same timing.
    One run's maximum is one noise path's: the bridge's own moves by up to 133 % from seed to
    seed (printed beside each)."""
    print(f"means over noise seeds 0-{seeds - 1}, each profile against the bridge on its timing "
          f"(ratios {', '.join(a + '.' + (n or '') for a, n in METRICS)}; then the bridge's own "
          f"max / min - 1 over the seeds):")
    worst = 0.0
    for exp in experiments:
        for p in PROFILES[1:]:
            mine, base, spread = seed_means(exp, controller, p, seeds)
            r = _ratios(mine, base)
            off = max(abs(x - 1.0) for x in r)
            worst = max(worst, off)
            print(f"  {exp:18} {p:15} " + " ".join(f"{x:.3f}" for x in r) + ("  OVER" if off > tolerance else "    ")
                  + "   bridge: " + " ".join(f"{x:.3f}" for x in spread), flush=True)
    print(f"largest deviation of a seed mean from the bridge's: {100 * worst:.2f} % "
          f"(tolerance {100 * tolerance:.0f} %)")
    return worst <= tolerance


def _ratios(vals: list[float], base: list[float]) -> list[float]:
    return [v / b if b else float("nan") for v, b in zip(vals, base)]


def runs(experiments: list[str], controller: str, tolerance: float, seeds: int) -> bool:
    worst = 0.0
    over = in_spread = 0
    exact = True
    with tempfile.TemporaryDirectory(prefix="bench-profiles-") as tmp:
        print(f"{'experiment':18} {'profile':15} " + " ".join(f"{a + '.' + (n or ''):>10}" for a, n in METRICS)
              + "   ratios to the bridge: on this bus timing | on the bridge's own bus")
        for exp in experiments:
            docs = {p: run_one(exp, controller, p, Path(tmp) / f"{exp}-{p.replace('+', '-')}") for p in PROFILES}
            own = [metric(docs[PROFILES[0]], a, n) for a, n in METRICS]
            for p in PROFILES:
                vals = [metric(docs[p], a, n) for a, n in METRICS]
                line = f"{exp:18} {p:15} " + " ".join(f"{v:10.3f}" for v in vals)
                if p != PROFILES[0]:
                    # the seed means below use this model of the run: it must be the run
                    model = model_of(exp, controller, p)
                    exact = exact and all(abs(m - v) <= 1e-9 * max(1.0, abs(v)) for m, v in zip(model, vals))
                    same = _ratios(vals, bridge_at(exp, controller, p))
                    off = max(abs(r - 1.0) for r in same)
                    worst = max(worst, off)
                    line += ("   " + " ".join(f"{r:.3f}" for r in same) + ("  OVER" if off > tolerance else "")
                             + " | " + " ".join(f"{r:.3f}" for r in _ratios(vals, own)))
                    if off > tolerance and seeds > 1:
                        n, k, text = _spread(exp, controller, p, seeds, vals, same, tolerance)
                        over, in_spread = over + n, in_spread + k
                        line += "\n" + " " * 34 + text
                print(line, flush=True)
    print(f"largest deviation from the bridge on the same bus timing: {100 * worst:.2f} % "
          f"(tolerance {100 * tolerance:.0f} %)")
    print(f"compare's model of each standard profile's run gives its metrics (to 1e-9): {exact}")
    if over:
        print(f"of the {over} metrics over the tolerance, {in_spread} are within the bridge's own range "
              f"over noise seeds 0-{seeds - 1} on the same timing (the metric's printed digits)")
    return exact


def _spread(exp: str, controller: str, profile: str, seeds: int, vals: list[float],
            same: list[float], tolerance: float) -> tuple[int, int, str]:
    """The metrics over the tolerance against the bridge's seed range: (over, inside, text)."""
    ranges = seed_ranges(exp, controller, profile, seeds)
    parts, n, k = [], 0, 0
    for (a, name), v, r, (lo, hi) in zip(METRICS, vals, same, ranges):
        if abs(r - 1.0) <= tolerance:
            continue
        inside = round(lo, 3) <= round(v, 3) <= round(hi, 3)
        n, k = n + 1, k + inside
        parts.append(f"{a}.{name or ''} {v:.3f} {'in' if inside else 'outside'} [{lo:.3f}, {hi:.3f}]")
    return n, k, f"bridge over seeds 0-{seeds - 1}: " + "; ".join(parts)


# ------------------------------------------------------------------------------ the cost

class _NullBus:
    def send(self, msg: object) -> None:
        pass

    def recv(self, timeout: float | None = None) -> None:
        return None


def _drives_module(revision: str | None):
    if revision is None:
        from pumhil.rt import drives
        return drives
    src = subprocess.run(["git", "show", f"{revision}:pumhil/rt/drives.py"], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    path = Path(tempfile.mkdtemp()) / "drives_before.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("drives_before", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _cycle_ns(drives_mod, layouts, calls: int, repeats: int) -> float:
    import can

    d = drives_mod.Drives(_NullBus(), (1, 2)) if layouts is None else drives_mod.Drives(_NullBus(), (1, 2),
                                                                                       layouts=layouts)
    lx, ly = d.layouts if hasattr(d, "layouts") else (None, None)
    fmt_x = lx.tpdo.struct_format if lx else "<iHH"
    fmt_y = ly.tpdo.struct_format if ly else "<iHH"
    vals = {"<iHH": (123456, 0x0237, 1000), "<iH": (123456, 0x0237), "<i": (123456,)}
    tx = can.Message(arbitration_id=lx.tpdo.cob_id if lx else 0x181, data=struct.pack(fmt_x, *vals[fmt_x]),
                     is_extended_id=False)
    ty = can.Message(arbitration_id=ly.tpdo.cob_id if ly else 0x182, data=struct.pack(fmt_y, *vals[fmt_y]),
                     is_extended_id=False)
    dispatch, sync, rpdos = d._dispatch, d.send_sync, d.send_rpdos

    def cycle() -> None:
        sync(1)
        dispatch(tx, 0)
        dispatch(ty, 0)
        rpdos(0x000F, 1.234, 0x000F, -2.5)

    per = []
    for _ in range(repeats):
        t0 = time.perf_counter_ns()
        for _ in range(calls):
            cycle()
        per.append((time.perf_counter_ns() - t0) / calls)
    return statistics.median(per)


def cost(before: str, calls: int, repeats: int) -> None:
    from pumhil.protocol.pdo_layout import AxisLayout, rpdo_layout, tpdo_layout
    from pumhil.protocol.profiles import CIA401_RPDO, CIA402_RPDO, CIA402_TPDO, CIA406_TPDO

    def std(tp, rp, k):
        return tuple(AxisLayout(tpdo_layout(0x180 + n, tp), rpdo_layout(0x200 + n, rp, k), (n,)) for n in (1, 2))

    old, new = _drives_module(before), _drives_module(None)
    rows = [(f"Drives of {before}, bridge", old, None), ("Drives now, bridge", new, None),
            ("Drives now, cia402 torque", new, std(CIA402_TPDO, CIA402_RPDO["torque"], 100.0)),
            ("Drives now, cia401+cia406", new, std(CIA406_TPDO, CIA401_RPDO, 3276.7))]
    # alternated, so a change in the machine's load hits every row alike
    results: dict[str, list[float]] = {name: [] for name, _, _ in rows}
    for _ in range(5):
        for name, mod, lay in rows:
            results[name].append(_cycle_ns(mod, lay, calls, repeats))
    base = statistics.median(results[rows[0][0]])
    print("one cycle's bus work (SYNC, 2 TPDOs dispatched, 2 RPDOs sent), median ns:")
    for name, _, _ in rows:
        v = statistics.median(results[name])
        print(f"  {name:32} {v:8.0f} ns   x{v / base:.3f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--experiments", default=",".join(PAPER))
    p.add_argument("--controller", default="asmc")
    p.add_argument("--tolerance", type=float, default=0.05)
    p.add_argument("--codec-only", action="store_true")
    p.add_argument("--before", default="4f5ee51", help="git revision of the Drives to compare with")
    p.add_argument("--calls", type=int, default=2000)
    p.add_argument("--repeats", type=int, default=11)
    p.add_argument("--seeds", type=int, default=5,
                   help="a metric over the tolerance: the bridge's range over this many noise seeds")
    p.add_argument("--mean-seeds", type=int, default=20,
                   help="the verdict: means over this many noise seeds (5 do not resolve 5 %% on "
                        "a maximum)")
    a = p.parse_args(argv)
    cost(a.before, a.calls, a.repeats)
    if a.codec_only:
        return 0
    exps = a.experiments.split(",")
    exact = runs(exps, a.controller, a.tolerance, a.seeds)
    return 0 if means(exps, a.controller, a.tolerance, a.mean_seeds) and exact else 1


if __name__ == "__main__":
    sys.exit(main())
