"""Lockstep over the bus vs the in-process simulation, every experiment of the paper.

    python benchmarks/bench_lockstep_vs_compare.py [--controller asmc] [-e NAME ...]
        [--profile NAME[,NAME] ...] [--set KEY=VALUE ...]

For each device profile (``--profile``, repeatable or a comma list: pumhil-bridge, cia402,
cia401+cia406; default pumhil-bridge) and each experiment: ``pumhil run EXP --sim --lockstep
--set drives.profile=NAME`` (real processes, the simulated bus, python-can) and
``pumhil.offline.compare.simulate`` in-process with the same latency, per axis (bus time of
both TPDOs + the configured host time + the RPDOs up to the axis, each frame as long as the
profile's mapping makes it: ``pumhil.ops.run.lockstep_latency_s``). ``--set`` applies stage
overrides to both sides of every profile (e.g. ``drives.x.encoder_node_id=3
drives.y.encoder_node_id=4``: two nodes per axis, for cia401+cia406 only). Two references:

* ``exact``: ``compare.BusLockstep.for_stage(stage)`` - compare models the lockstep run cycle for
  cycle (the enable-sequence samples, the profile's set-point units, the simulator's
  event-to-event sub-stepping);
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
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pumhil.config import StageConfig, list_experiments, load_experiment, load_stage  # noqa: E402
from pumhil.offline.compare import BusLockstep, simulate  # noqa: E402
from pumhil.ops.run import lockstep_latency_s  # noqa: E402
from pumhil.protocol.timing import stage_pdo_dlcs  # noqa: E402

KEYS = (("x", "rms_um"), ("y", "rms_um"), ("x", "max_um"), ("y", "max_um"), (None, "ae_um"))


def _get(m: dict, ax, k):
    return m[k] if ax is None else m[ax][k]


PROFILES = ("pumhil-bridge", "cia402", "cia401+cia406")


@dataclass
class Tally:
    """Worst deviations and speeds over one profile's experiments."""

    worst_exact: float = 0.0
    worst_latency: float = 0.0
    speeds: list[float] = field(default_factory=list)
    overall: list[float] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)


def _profiles(values: list[str] | None) -> list[str]:
    """``--profile`` values, repeated or comma-separated, in the order given, each once."""
    names = [n.strip() for v in (values or ["pumhil-bridge"]) for n in v.split(",") if n.strip()]
    for n in names:
        if n not in PROFILES:
            raise SystemExit(f"--profile: unknown profile {n!r} (one of {', '.join(PROFILES)})")
    return list(dict.fromkeys(names))


def _bus_run(name: str, controller: str, sets: list[str], out: Path) -> dict | str:
    """metrics.json of ``pumhil run NAME --sim --lockstep`` with the overrides, or the failure."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "pumhil", "run", name, "--controller", controller, "--sim",
           "--lockstep", "--no-dashboard", "--out", str(out), "--quiet"]
    p = subprocess.run(cmd + [a for s in sets for a in ("--set", s)], cwd=ROOT, env=env,
                       capture_output=True, text=True)
    if p.returncode != 0:
        return f"bus run failed (exit {p.returncode}): {p.stderr.strip()[-300:]}"
    return json.loads((out / "metrics.json").read_text())


def _compare_rows(name: str, m: dict, refs: dict[str, dict], speed: float, tally: Tally) -> None:
    """One row per reference: the bus run's metrics over the reference's."""
    lead = m.get("lead_in_s") or 0.0
    for label, ref in refs.items():
        ratios = [_get(m, a, k) / _get(ref, a, k) for a, k in KEYS]
        worst = max(abs(r - 1.0) for r in ratios)
        if label == "exact":
            tally.worst_exact = max(tally.worst_exact, worst)
        else:
            tally.worst_latency = max(tally.worst_latency, worst)
        note = f"  (lead-in {lead:.2f} s)" if lead and label == "exact" else ""
        print(f"{name if label == 'exact' else '':18s} {label:8s} "
              + " ".join(f"{r:9.4f}" for r in ratios) + f" {worst * 100:6.2f}%"
              + (f" {speed:6.2f}x" if label == "exact" else "") + note)


def _experiment(name: str, args: argparse.Namespace, stage: StageConfig, sets: list[str],
                out: Path, tally: Tally) -> None:
    """The bus run of one experiment against both references, printed, counted in ``tally``."""
    t0 = time.monotonic()
    m = _bus_run(name, args.controller, sets, out)
    if isinstance(m, str):
        print(f"{name:18s} {m}")
        tally.failed.append(name)
        return
    speed = m["timing"]["lockstep_speed_x"]
    tally.speeds.append(speed)
    tally.overall.append(m["timing"]["cycles"] * stage.loop.period_s / m["timing"]["wall_s"])
    exp = load_experiment(name, stage.limits)
    refs = {"exact": simulate(exp, args.controller, stage, bus=BusLockstep.for_stage(stage)).metrics,
            "latency": simulate(exp, args.controller, stage, latency_s=lockstep_latency_s(stage)).metrics}
    _compare_rows(name, m, refs, speed, tally)
    print(f"{'':18s} {'':8s} bus run: x rms {m['x']['rms_um']:.3f} um, y rms "
          f"{m['y']['rms_um']:.3f} um, {m['timing']['cycles']} cycles in "
          f"{m['timing']['cycles_wall_s']:.2f} s; loop process {m['timing']['wall_s']:.2f} s "
          f"with connect and heartbeat wait ({tally.overall[-1]:.2f}x); command "
          f"{time.monotonic() - t0:.1f} s with start-up")


def _summary(profile: str, t: Tally) -> None:
    if t.failed:
        print(f"{profile}: bus run failed for {', '.join(t.failed)}")
    if not t.speeds:
        return
    print(f"{profile}: worst deviation: exact model {t.worst_exact * 100:.2f} % "
          f"({'PASS' if t.worst_exact <= 0.05 else 'FAIL'} <= 5 %), plain latency model "
          f"{t.worst_latency * 100:.2f} %")
    print(f"{profile}: lockstep speed (cycles x period / their wall time): min {min(t.speeds):.2f}x, "
          f"mean {sum(t.speeds) / len(t.speeds):.2f}x real time "
          f"({'PASS' if min(t.speeds) >= 5 else 'FAIL'} >= 5x)")
    print(f"  with connecting and the wait for the first heartbeats (up to 0.1 s): min "
          f"{min(t.overall):.2f}x, mean {sum(t.overall) / len(t.overall):.2f}x")


def _profile(profile: str, args: argparse.Namespace, names: list[str], tmp: Path) -> Tally:
    """Every experiment on one profile; both sides get the same stage (profile + ``--set``)."""
    sets = [f"drives.profile={profile}", *(args.set or [])]
    stage = load_stage(None, sets)
    lat = lockstep_latency_s(stage)
    print(f"\nprofile {profile}: lockstep bus run vs compare.simulate, controller {args.controller}, "
          f"latency x {lat[0] * 1e6:.0f} us, y {lat[1] * 1e6:.0f} us (host time "
          f"{stage.loop.host_time_s * 1e6:.0f} us, TPDO1/RPDO1 {'/'.join(map(str, stage_pdo_dlcs(stage)))} "
          f"bytes)" + (f", --set {' '.join(args.set)}" if args.set else ""))
    print(f"{'experiment':18s} {'ref':8s} " + " ".join(f"{(a or '') + ' ' + k[:-3]:>9s}" for a, k in KEYS)
          + f" {'worst':>7s} {'speed':>7s}")
    tally = Tally()
    for name in names:
        _experiment(name, args, stage, sets, tmp / profile / name, tally)
    _summary(profile, tally)
    return tally


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--controller", default="asmc")
    ap.add_argument("-e", "--experiment", action="append")
    ap.add_argument("--profile", action="append", metavar="NAME[,NAME]",
                    help=f"device profile(s), repeatable or a comma list ({', '.join(PROFILES)}); "
                         "default pumhil-bridge")
    ap.add_argument("--set", action="append", metavar="KEY=VALUE",
                    help="stage override for the bus run and compare alike (repeatable)")
    args = ap.parse_args()
    names = args.experiment or list_experiments()
    with tempfile.TemporaryDirectory() as tmp:
        tallies = {p: _profile(p, args, names, Path(tmp)) for p in _profiles(args.profile)}
    worst = max((t.worst_exact for t in tallies.values() if t.speeds), default=None)
    if len(tallies) > 1 and worst is not None:
        print(f"\nall profiles: worst deviation from the exact model {worst * 100:.2f} % "
              f"({'PASS' if worst <= 0.05 else 'FAIL'} <= 5 %)")
    return 1 if any(t.failed for t in tallies.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
