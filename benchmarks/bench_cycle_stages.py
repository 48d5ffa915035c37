"""One cycle's host time, stage by stage (issue 13), over each of the loop's two bus clients.

    python benchmarks/bench_cycle_stages.py [--experiment circle-10hz] [--controller asmc]
                                            [--rounds 2] [--transport unixcan,socketcand]

Runs the loop's own parts - :class:`pumhil.rt.drives.Drives` on the real python-can client, the
control step of pumhil/rt/step.py, the record ring of pumhil/rt/ring.py - against a real
lockstep simulator (``python -m firmware_sim --lockstep``, the one ``pumhil run --sim`` starts)
for the whole experiment, each transport in turn, ``--rounds`` times (alternated: the VM's
drift hits both alike). Each stage is timed with ``perf_counter_ns`` around the call that does
it, the timer's own cost (measured on an empty call in the same run) taken off:

* receive: ``bus.recv`` of a frame already queued (the benchmark waits for the simulator's
  TPDOs before it reads: the stage is the client's cost, not the wait for the other process);
* decode: ``Drives._dispatch`` (the TPDO's fields, the stale and late checks);
* safety: the supervisor's sample, heartbeat, motion, status and command-limit checks;
* reference, velocity, controller: the trajectory, the velocity estimate, the controller update;
* step, other: the rest of :meth:`ControlStep.cycle` (phases, positions, disturbance, ramp);
* encode: ``Drives.send_rpdos`` without its bus writes; send: those (two ``bus.send``, or one
  ``send_batch`` where the client has it: unixcan);
* look-ahead: :meth:`ControlStep.look_ahead`, the next cycle's reference (after the RPDOs, as
  in the loop: not in the host time; a cycle whose sample came a period on finds its
  reference ready, and its "reference" stage is then only the lookup);
* record push: ``step.fields()`` and the ring push (after the RPDOs: not in the host time).

Host time is what ``pumhil run`` records as ``host_us``: the last TPDO received to both RPDOs
sent (decode's tail, the step, encode, send). Only experiment-phase cycles count. Medians and
p99 per stage, per transport; the uninstrumented step of the same cycles is measured in a
second pass of the same run (``--rounds``) so the sum can be checked against it.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pumhil.config import load_experiment, load_stage  # noqa: E402
from pumhil.controllers.assembly import build_controller, build_velocity_estimator  # noqa: E402
from pumhil.ops.simproc import Simulator  # noqa: E402
from pumhil.protocol.codec import next_sync_counter  # noqa: E402
from pumhil.protocol.definitions import NmtCommand  # noqa: E402
from pumhil.rt.drives import Drives, open_bus, quiet_python_can  # noqa: E402
from pumhil.rt.phases import Phase  # noqa: E402
from pumhil.rt.records import BASE_COLUMNS  # noqa: E402
from pumhil.rt.ring import ShmRing  # noqa: E402
from pumhil.rt.safety import Supervisor  # noqa: E402
from pumhil.rt.step import ControlStep  # noqa: E402

_pc = time.perf_counter_ns
STAGES = ("receive", "decode", "safety", "reference", "velocity", "controller", "step, other",
          "encode", "send", "look-ahead", "record push")
HOST = ("decode", "safety", "reference", "velocity", "controller", "step, other", "encode",
        "send")


class Timers:
    """Per-cycle nanosecond sums per stage, and the calls timed (for the timer's own cost)."""

    def __init__(self) -> None:
        self.ns = dict.fromkeys(STAGES, 0)
        self.calls = dict.fromkeys(STAGES, 0)

    def timed(self, f: Callable[..., Any], stage: str) -> Callable[..., Any]:
        ns, calls = self.ns, self.calls

        def timed(*a: Any) -> Any:
            t0 = _pc()
            r = f(*a)
            ns[stage] += _pc() - t0
            calls[stage] += 1
            return r

        return timed

    def wrap(self, obj: Any, name: str, stage: str) -> None:
        setattr(obj, name, self.timed(getattr(obj, name), stage))

    def reset(self) -> None:
        for k in STAGES:
            self.ns[k] = 0
            self.calls[k] = 0


class _Proxy:
    """An object with slots (no instance attribute to replace): one method timed, the rest
    its own."""

    def __init__(self, obj: Any, name: str, timed: Callable[..., Any]):
        self._obj = obj
        setattr(self, name, timed)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._obj, name)


def timer_cost_ns(n: int = 20000) -> float:
    """One timed call's own cost: a wrapped empty method against the bare one."""

    class Empty:
        def f(self, *a: Any) -> None:
            return None

    bare, wrapped = Empty(), Empty()
    t = Timers()
    t.wrap(wrapped, "f", "send")
    best = []
    for obj in (bare, wrapped) * 3:
        f = obj.f
        t0 = _pc()
        for _ in range(n):
            f(1)
        best.append((_pc() - t0) / n)
    return max(0.0, min(best[1::2]) - min(best[0::2]))


def _instrument(tm: Timers, drives: Drives, step: ControlStep) -> None:
    tm.wrap(drives, "_dispatch", "decode")
    tm.wrap(drives.bus, "send", "send")
    if drives._send_batch is not None:  # both RPDOs in one write (unixcan): that write is the send
        tm.wrap(drives, "_send_batch", "send")
    for name in ("check_samples", "check_heartbeats", "check_motion", "check_status",
                 "limit_command"):
        tm.wrap(step.sup, name, "safety")
    tm.wrap(step.traj, "at", "reference")
    for attr, stage in (("vel", "velocity"), ("ctrl", "controller")):
        obj = getattr(step, attr)
        try:
            tm.wrap(obj, "update", stage)
        except AttributeError:  # __slots__
            setattr(step, attr, _Proxy(obj, "update", tm.timed(obj.update, stage)))


def _receive_queued(drives: Drives, tm: Timers, deadline_s: float) -> None:
    """Both TPDOs, each read once it is queued in the socket: the stage is the client's read,
    not the wait for the other process."""
    fresh = drives.fresh
    fresh[0] = fresh[1] = False
    recv, end = drives.bus.recv, time.monotonic() + deadline_s
    while not (fresh[0] and fresh[1]):
        t0 = _pc()
        msg = recv(0.0)
        t1 = _pc()
        if msg is None:
            if time.monotonic() > end:
                raise RuntimeError("the simulator sent no TPDOs within the window")
            time.sleep(0.0002)
            continue
        tm.ns["receive"] += t1 - t0
        tm.calls["receive"] += 1
        drives._dispatch(msg, time.monotonic_ns())


def run_once(transport: str, exp_name: str, controller: str, instrument: bool,
             tmp: Path, cost_ns: float) -> dict[str, list[float]]:
    """The whole experiment over ``transport``; per experiment cycle, each stage's µs."""
    stage = load_stage(None, [])
    exp = load_experiment(exp_name, stage.limits)
    sim = Simulator(lockstep=True, node_ids=(stage.axes.x.node_id, stage.axes.y.node_id),
                    host_time_s=stage.loop.host_time_s, log_path=tmp / f"sim-{transport}.log",
                    config_dir=tmp, seed=stage.simulation.seed, unixcan=True)
    kwargs = sim.start()
    if transport == "unixcan":
        assert sim.unixcan_kwargs is not None
        kwargs = sim.unixcan_kwargs
    bus = open_bus(kwargs)
    ring = ShmRing.create(len(BASE_COLUMNS) + 64, 1 << 16, "bench")
    try:
        return _cycles(stage, exp, controller, bus, ring, instrument, cost_ns)
    except RuntimeError:
        sim.stop()
        print((tmp / f"sim-{transport}.log").read_text()[-3000:], file=sys.stderr)
        raise
    finally:
        bus.shutdown()
        ring.close()
        sim.stop()


def _cycles(stage: Any, exp: Any, controller: str, bus: can.BusABC, ring: ShmRing,
            instrument: bool, cost_ns: float) -> dict[str, list[float]]:
    drives = Drives(bus, (stage.axes.x.node_id, stage.axes.y.node_id))
    ctrl = build_controller(controller, stage)
    sup = Supervisor(stage.limits, stage.safety, stage.loop.period_s)
    step = ControlStep(stage, exp, ctrl, build_velocity_estimator(stage), sup, exp.duration_s)
    ntel = len(ctrl.telemetry_names())
    tel_fn: Callable[[], dict[str, float]] | None = ctrl.telemetry if ntel else None
    pad = (0.0,) * (ring.width - len(step.fields()) - ntel)
    drives.on_heartbeat = sup.on_heartbeat
    drives.on_emcy = sup.on_emcy
    tm = Timers()
    if instrument:
        _instrument(tm, drives, step)
    if drives.wait_heartbeats(10.0, lambda: False):
        raise RuntimeError("no heartbeats from the simulator")
    for n in drives.node_ids:
        drives.send_nmt(NmtCommand.START, n)
    out: dict[str, list[float]] = {k: [] for k in (*STAGES, "step", "host")}
    P = int(stage.loop.period_s * 1e9)
    counter, cycle, t0_ns = 1, 0, time.monotonic_ns()
    sim_ns = [t0_ns]
    drives.event_clock = lambda: sim_ns[0]  # lockstep: heartbeats on the simulated clock
    half = cost_ns / 2  # the timer's cost: half inside the timed span, half outside (assumed)
    while not step.done:
        sim_ns[0] = t0_ns + cycle * P
        drives.drain()
        drives.send_sync(counter)
        counter = next_sync_counter(counter)
        tm.reset()  # the stages from here: the heartbeats and the SYNC are not the host time
        _receive_queued(drives, tm, 5.0)
        t_rx = _pc()
        step.cycle(drives, sim_ns[0])
        t_step = _pc()
        if step.send:
            drives.send_rpdos(step.cw_x, step.u_x_v, step.cw_y, step.u_y_v)
        t_sent = _pc()
        # the loop's look-ahead, after the RPDOs; its trajectory call is not this cycle's
        ref_ns, ref_calls = tm.ns["reference"], tm.calls["reference"]
        step.look_ahead()
        t_ahead = _pc()
        tm.ns["reference"], tm.calls["reference"] = ref_ns, ref_calls
        tel = tuple(tel_fn().values()) if step.tel_due and tel_fn is not None else (0.0,) * ntel
        t_rec = _pc()
        ring.push(step.fields() + pad + tel)
        t_end = _pc()
        if ring.pending() > ring.capacity // 2:
            ring.pop_all()
        cycle += 1
        if step.rec_phase != Phase.EXPERIMENT or step.missing:
            continue
        ns, calls = tm.ns, tm.calls
        for k in ("receive", "decode", "safety", "reference", "velocity", "controller", "send"):
            ns[k] -= half * calls[k]
        inner = ("safety", "reference", "velocity", "controller")
        ns["step, other"] = ((t_step - t_rx) - sum(ns[k] for k in inner)
                             - cost_ns * sum(calls[k] for k in inner))
        ns["encode"] = (t_sent - t_step) - ns["send"] - cost_ns * calls["send"]
        ns["look-ahead"] = t_ahead - t_sent
        ns["record push"] = t_end - t_rec
        for k in STAGES:
            out[k].append(ns[k] * 1e-3)
        overhead = cost_ns * sum(calls[k] for k in HOST if k in calls)
        out["step"].append((t_step - t_rx) * 1e-3)
        out["host"].append((t_sent - t_rx - (overhead if instrument else 0)) * 1e-3)
    if sup.trip is not None:
        raise RuntimeError(f"the run stopped: {sup.trip.text}")
    return out


def _q(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))] if s else float("nan")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--experiment", default="circle-10hz")
    ap.add_argument("--controller", default="asmc")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--transport", default="unixcan,socketcand")
    a = ap.parse_args(argv)
    quiet_python_can()
    transports = a.transport.split(",")
    cost = timer_cost_ns()
    print(f"timer's own cost {cost:.0f} ns a timed call (taken off each stage)")
    stages: dict[str, dict[str, list[float]]] = {t: {} for t in transports}
    bare: dict[str, list[float]] = {t: [] for t in transports}
    with tempfile.TemporaryDirectory(prefix="bench-stages-") as d:
        for r in range(a.rounds):
            for t in transports if r % 2 == 0 else transports[::-1]:
                o = run_once(t, a.experiment, a.controller, True, Path(d), cost)
                for k, v in o.items():
                    stages[t].setdefault(k, []).extend(v)
                u = run_once(t, a.experiment, a.controller, False, Path(d), cost)
                bare[t].extend(u["host"])
                print(f"round {r + 1}: {t}: {len(o['host'])} experiment cycles", flush=True)
    _report(transports, stages, bare, cost)
    return 0


def _report(transports: list[str], stages: dict[str, dict[str, list[float]]],
            bare: dict[str, list[float]], cost_ns: float) -> None:
    print(f"\nper stage, µs a cycle, median (p99); the timer's cost ({cost_ns:.0f} ns) taken off "
          "per call")
    print(f"{'stage':<14}" + "".join(f"{t:>24}" for t in transports))
    for k in (*STAGES, "host"):
        cells = []
        for t in transports:
            xs = stages[t][k]
            cells.append(f"{statistics.median(xs):8.2f} ({_q(xs, 0.99):7.2f})")
        print(f"{k:<14}" + "".join(f"{c:>24}" for c in cells))
    for t in transports:
        host = statistics.median(stages[t]["host"])
        parts = sum(statistics.median(stages[t][k]) for k in HOST)
        print(f"{t}: host time uninstrumented median {statistics.median(bare[t]):.2f} µs, "
              f"p99 {_q(bare[t], 0.99):.2f} (instrumented {host:.2f}; the stages' medians sum "
              f"to {parts:.2f})")


if __name__ == "__main__":
    sys.exit(main())
