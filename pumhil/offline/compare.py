"""Offline reproduction of the paper's experiments: controllers against the simulated stage.

In-process, no bus: the plant of ``firmware_sim`` is stepped directly. This is an offline tool,
so it may use the simulator's public plant API; the real-time path never does.

One control period of length T, sample at t_k:

1. the encoder is read (integer counts, noise and quantisation included) and turned into mm;
2. velocity is estimated, the reference evaluated, the controller updated;
3. the host adds the experiment's input disturbance (section 5.4) and saturates;
4. the previous command stays on the stage for the latency L, then the new one acts until
   t_k + T (zero-order hold).

With ``L`` = 50 µs this models the paper's dSPACE rig; with the CAN protocol's latency it
models a run over the bus: ``pumhil compare --latency-us X,Y`` (one latency per axis), or
``--bus-model`` (:class:`BusLockstep`: a ``pumhil run --sim --lockstep`` cycle for cycle).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from firmware_sim.plant import StagePlant
from firmware_sim.truth import TruthConfigError, load_truth
from pumhil.config import Experiment, StageConfig, list_experiments, load_experiment, load_stage
from pumhil.config.schema import ConfigError
from pumhil.controllers.assembly import build_controller, build_velocity_estimator
from pumhil.motion.metrics import windowed_metrics
from pumhil.offline.paper import CONTROLLER_NAMES, paper_cell
from pumhil.protocol.cia402 import STATUSWORD_BASE, State, apply_controlword
from pumhil.protocol.pdo_codec import command_units
from pumhil.protocol.pdo_layout import rpdo_layout
from pumhil.protocol.profiles import default_command_per_v, rpdo_entries
from pumhil.protocol.timing import lockstep_latency_s
from pumhil.rt.phases import Phase
from pumhil.rt.safety import Supervisor
from pumhil.rt.step import ControlStep

PERIOD_S = 0.001


@dataclass
class SimRun:
    experiment: str
    controller: str
    latency_s: float
    t_s: np.ndarray
    ref_mm: np.ndarray       # (N, 2) x, y
    pos_mm: np.ndarray       # (N, 2) measured
    u_v: np.ndarray          # (N, 2) commands sent (incl. disturbance)
    telemetry: dict[str, np.ndarray]
    metrics: dict
    diverged: bool = False
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class BusLockstep:
    """Model a ``pumhil run --sim --lockstep`` cycle for cycle, to show that the bus path
    changes nothing but the transport (tests/pumhil/rt/test_loop.py, benchmarks/
    bench_lockstep_vs_compare.py). With it, :func:`simulate` runs the loop's own control step
    (pumhil/rt/step.py: the CiA 402 enable sequence against the drives' state machine, the
    lead-in, the supervisor, 1 mV commands) against the plant, and

    * steps the plant from event to event on its own sub-step grid in integer microseconds
      (partial steps only to reach an event or a grid point), as the simulated drives do;
    * lets each axis' command act at its own latency (``latency_us``: bus time of both TPDOs
      + host time + the RPDOs up to the axis', each frame as long as the stage's profile maps
      it, see ``pumhil.protocol.timing.lockstep_latency_s``);
    * sends each command in the RPDO's set-point units (``command_per_v``, ``command_limit``
      per axis: the bridge's 1 mV up to 10 V, a CiA 401 module's 0x7FFF = 10 V) and lets the
      drive turn them back into volts with the same scaling;
    * starts the stage where the simulator's does (the truth's initial position).

    With stick-slip friction the loop is chaotic: a 1e-16 difference in one sub-step flips an
    encoder count sooner or later and the runs part (the metrics then differ like two noise
    seeds, 5-15 %). With this model they do not part at all.
    """

    latency_us: tuple[int, int]
    command_per_v: tuple[float, float] = (1000.0, 1000.0)
    command_limit: tuple[int, int] = (10000, 10000)

    @classmethod
    def for_stage(cls, stage: StageConfig) -> BusLockstep:
        """The bus of ``pumhil run --sim --lockstep`` with this stage config: its bit rate,
        host time and profile give each axis' latency, the profile and the scaling its
        set-points (``pumhil compare --bus-model``)."""
        lat = lockstep_latency_s(stage)
        d = stage.drives
        ks, lims = [], []
        for axis in ("x", "y"):  # as commissioning builds the RPDO layout (ops.commission.plan)
            given = getattr(d, axis).command_per_v
            k = given if given is not None else default_command_per_v(d.profile, d.setpoint)
            ks.append(k)
            lims.append(rpdo_layout(0x200, rpdo_entries(d.profile, d.setpoint), k).command_limit)
        return cls((round(lat[0] * 1e6), round(lat[1] * 1e6)), (ks[0], ks[1]), (lims[0], lims[1]))

    def command_quantizers(self) -> tuple[Callable[[float], float], Callable[[float], float]]:
        """Per axis, volts -> the volts the drive outputs: the RPDO's set-point over the scaling."""
        def quantizer(k: float, lim: int) -> Callable[[float], float]:
            units = command_units(k, lim)
            return lambda u: units(u) / k

        kx, ky = self.command_per_v
        return quantizer(kx, self.command_limit[0]), quantizer(ky, self.command_limit[1])


class _GridStepper:
    """Advance a plant in integer us, whole sub-steps where possible (the simulator's rule)."""

    def __init__(self, plant: StagePlant):
        self.plant = plant
        self.h_s = plant.h_s
        self.h_us = int(round(plant.h_s * 1e6))
        self.t = 0

    def to(self, target_us: int) -> None:
        t, h, adv = self.t, self.h_us, self.plant.advance
        while t < target_us:
            off = t % h
            if off:
                end = min(target_us, t - off + h)
            else:
                k = (target_us - t) // h
                end = t + k * h if k else target_us
            dt = end - t
            adv((dt // h) * self.h_s if dt % h == 0 else dt * 1e-6)
            t = end
        self.t = t


def _bus_step(plant: StagePlant, stepper: _GridStepper, bus: BusLockstep, ux: float, uy: float,
              T_us: int, lo_us: int, hi_us: int) -> None:
    """One period of a lockstep bus cycle: each axis' command (as the drive outputs it, see
    :meth:`BusLockstep.command_quantizers`) acts at its latency."""
    t0 = stepper.t
    stepper.to(t0 + lo_us)
    u_prev = plant.command_v
    plant.set_command((ux, u_prev[1]) if bus.latency_us[0] <= bus.latency_us[1]
                      else (u_prev[0], uy))
    stepper.to(t0 + hi_us)
    plant.set_command((ux, uy))
    stepper.to(t0 + T_us)


def stage_truth(stage: StageConfig, overrides: dict | None = None):
    """The simulator truth the stage names (``simulation.truth``); a bad one is a
    :class:`ConfigError` (exit 2) whose message names the truth file, key and value."""
    try:
        return load_truth(stage.simulation.truth, overrides=overrides or None)
    except TruthConfigError as exc:
        raise ConfigError("--truth-set" if overrides else "simulation.truth", "", str(exc)) from None


def controllers_for(exp: Experiment) -> list[str]:
    return list(CONTROLLER_NAMES) + list(exp.variants)


def simulate(exp: Experiment, controller: str, stage: StageConfig, *,
             latency_s: float | tuple[float, float] | None = None,
             truth=None, seed: int | None = None, duration_s: float | None = None,
             delay_compensation_s: float | None = None, bus: BusLockstep | None = None) -> SimRun:
    """Run one experiment with one controller on the simulated stage.

    ``latency_s`` is one latency for both axes, or ``(L_x, L_y)`` per axis (a run over the
    bus: each axis' RPDO arrives at its own time, see pumhil.protocol.timing.lockstep_latency_s).
    ``bus``: model a lockstep bus run exactly (:class:`BusLockstep`; overrides latency_s)."""
    if bus is not None:
        return _simulate_bus(exp, controller, stage, bus, truth=truth, seed=seed,
                             duration_s=duration_s, delay_compensation_s=delay_compensation_s)
    latency = stage.simulation.latency_s if latency_s is None else latency_s
    lat_x, lat_y = latency if isinstance(latency, tuple) else (latency, latency)
    for lat in (lat_x, lat_y):
        if not 0.0 <= lat <= PERIOD_S:
            raise ValueError(f"latency_s must be in [0, {PERIOD_S}] s, got {latency!r}")
    lat_lo, lat_hi = min(lat_x, lat_y), max(lat_x, lat_y)
    truth = truth if truth is not None else stage_truth(stage)
    plant = StagePlant(truth, seed=stage.simulation.seed if seed is None else seed)
    traj = exp.make_trajectory()
    ctrl = build_controller(controller, stage, delay_compensation_s=delay_compensation_s)
    vel = build_velocity_estimator(stage)
    T = PERIOD_S
    n = int(round((duration_s or exp.duration_s) / T))
    ax, ay = stage.axes.x, stage.axes.y
    u_max = stage.limits.command_v
    dist_x, dist_y = exp.disturbance.x, exp.disturbance.y

    plant.reset(traj.start_mm())
    cx, cy = plant.sample_counts()
    q0 = (ax.position_mm(cx), ay.position_mm(cy))
    ctrl.reset(q0)
    vel.reset(q0)
    names = ctrl.telemetry_names()
    tel = np.zeros((n, len(names)))
    t_arr = np.arange(n) * T
    ref = np.zeros((n, 2))
    pos = np.zeros((n, 2))
    u_log = np.zeros((n, 2))
    plant.set_command((0.0, 0.0))
    diverged = False
    hard = stage.limits.hard_stroke_mm
    for k in range(n):
        t = k * T
        cx, cy = plant.sample_counts()
        q = (ax.position_mm(cx), ay.position_mm(cy))
        qd = vel.update(q, T)
        r = traj.at(t)
        ux, uy = ctrl.update(q, qd, r, T)
        if dist_x is not None:
            ux += dist_x.at(t)
        if dist_y is not None:
            uy += dist_y.at(t)
        ux = min(max(ux, -u_max), u_max)
        uy = min(max(uy, -u_max), u_max)
        if lat_lo > 0.0:
            plant.advance(lat_lo)
        if lat_hi > lat_lo:
            # the earlier axis' command acts first, the other keeps its previous one
            u_prev = plant.command_v
            plant.set_command((ux, u_prev[1]) if lat_x <= lat_y else (u_prev[0], uy))
            plant.advance(lat_hi - lat_lo)
        plant.set_command((ux, uy))
        if lat_hi < T:
            plant.advance(T - lat_hi)
        ref[k] = r.pos_mm
        pos[k] = q
        u_log[k] = (ux, uy)
        if names:
            tv = ctrl.telemetry()
            tel[k] = [tv[nm] for nm in names]
        if abs(q[0]) >= hard - 0.05 or abs(q[1]) >= hard - 0.05:
            # An unstable loop runs into the end stop; the rest of the run would only repeat it.
            diverged = True
            n = k + 1
            break
    return _scored(exp, controller, latency, t_arr[:n], ref[:n], pos[:n], u_log[:n],
                   {nm: tel[:n, i] for i, nm in enumerate(names)}, diverged, u_max)


def _scored(exp: Experiment, controller: str, latency, t_arr: np.ndarray, ref: np.ndarray,
            pos: np.ndarray, u_log: np.ndarray, tel: dict[str, np.ndarray], diverged: bool,
            u_max: float, info: dict | None = None) -> SimRun:
    """eq (33) over the experiment's window, and whether the loop went unstable."""
    err = pos - ref
    end = exp.evaluation.end_s
    start = exp.evaluation.start_s
    if diverged or len(t_arr) == 0 or t_arr[-1] < start:
        # A diverged run, or one cut shorter than the window (--duration): score what there is.
        start, end = 0.0, None
    metrics = windowed_metrics(t_arr, err[:, 0], err[:, 1], start, end)
    # A loop that oscillates without hitting the stops is unstable too: its error grows
    # over the window, or the commands sit on the saturation.
    sat_share = float(np.mean(np.abs(u_log[t_arr >= start]) >= u_max * 0.999)) if not diverged else 1.0
    if sat_share > 0.05:
        diverged = True
    return SimRun(exp.name, controller, latency, t_arr, ref, pos, u_log, tel, metrics,
                  diverged, {"saturated_share": sat_share, **(info or {})})


class _BusSamples:
    """What the simulated drives' TPDOs carry, straight from the plant (the offline bus
    model): counts, the CiA 402 statusword of the controlwords received, the sample time."""

    def __init__(self) -> None:
        self.fresh = [True, True]
        self.counts = [0, 0]
        self.status = [0, 0]
        self.sample_us = [0, 0]
        self._state = [State.SWITCH_ON_DISABLED, State.SWITCH_ON_DISABLED]
        self._cw = [0, 0]

    def sample(self, counts: tuple[int, int], t_us: int) -> None:
        self.counts[0], self.counts[1] = counts
        for i in (0, 1):
            self.status[i] = STATUSWORD_BASE[self._state[i]]
        self.sample_us[0] = self.sample_us[1] = t_us & 0xFFFF

    def receive(self, cw_x: int, cw_y: int) -> None:
        """The RPDOs' controlwords: the drives move one transition each (docs/protocol.md)."""
        for i, cw in ((0, cw_x), (1, cw_y)):
            self._state[i] = apply_controlword(self._state[i], cw, self._cw[i])
            self._cw[i] = cw


def _simulate_bus(exp: Experiment, controller: str, stage: StageConfig, bus: BusLockstep, *,
                  truth=None, seed: int | None = None, duration_s: float | None = None,
                  delay_compensation_s: float | None = None) -> SimRun:
    """A lockstep run over the bus, cycle for cycle, with the loop's own control step
    (pumhil/rt/step.py): the enable sequence, the lead-in, the experiment, the supervisor."""
    truth = truth if truth is not None else stage_truth(stage)
    plant = StagePlant(truth, seed=stage.simulation.seed if seed is None else seed)
    plant.reset(None)  # the truth's initial position, as the simulator's
    plant.set_command((0.0, 0.0))
    ctrl = build_controller(controller, stage, delay_compensation_s=delay_compensation_s)
    sup = Supervisor(stage.limits, stage.safety, stage.loop.period_s)
    duration = exp.duration_s if duration_s is None else min(duration_s, exp.duration_s)
    step = ControlStep(stage, exp, ctrl, build_velocity_estimator(stage), sup, duration)
    names = ctrl.telemetry_names()
    stepper, src = _GridStepper(plant), _BusSamples()
    T_us = step.period_us
    lo_us, hi_us = min(bus.latency_us), max(bus.latency_us)
    qx, qy = bus.command_quantizers()
    rows: list[tuple] = []
    hard = stage.limits.hard_stroke_mm
    diverged = False
    stepper.to(T_us)  # the first SYNC: one period in
    while not step.done and step.phase <= Phase.EXPERIMENT:
        t_ns = (step.cycle_no + 1) * T_us * 1000
        src.sample(plant.sample_counts(), stepper.t)
        for axis in (0, 1):  # the drives' heartbeats: every cycle is as good as every 100th
            sup.on_heartbeat(t_ns, axis, 0x05)
        step.cycle(src, t_ns)
        if step.rec_phase == Phase.EXPERIMENT:
            tv = ctrl.telemetry() if names else {}
            rows.append((step.rec_t_exp_s, step.ref[0], step.ref[1], step.q_x, step.q_y,
                         step.u_x_v, step.u_y_v, *(tv[nm] for nm in names)))
        if step.send:
            src.receive(step.cw_x, step.cw_y)
            _bus_step(plant, stepper, bus, qx(step.u_x_v), qy(step.u_y_v), T_us, lo_us, hi_us)
        else:
            stepper.to(stepper.t + T_us)
        if abs(step.q_x) >= hard - 0.05 or abs(step.q_y) >= hard - 0.05:
            diverged = True  # an unstable loop runs into the end stop
            break
    a = np.array(rows, dtype=float).reshape(-1, 7 + len(names))
    info = {"trip": sup.trip.as_dict() if sup.trip is not None else None}
    return _scored(exp, controller, (bus.latency_us[0] * 1e-6, bus.latency_us[1] * 1e-6),
                   a[:, 0], a[:, 1:3], a[:, 3:5], a[:, 5:7],
                   {nm: a[:, 7 + i] for i, nm in enumerate(names)},
                   diverged or sup.trip is not None, stage.limits.command_v, info)


# --------------------------------------------------------------------------- the comparison


#: ``progress(done, total, item)``: called with 0 done before the first simulation, then once
#: per finished one (``item``: "experiment controller"), in the order they finish.
Progress = Callable[[int, int, str], None]


def _job(args):
    exp_path, controller, stage_path, overrides, latency_s, bus_model = args
    stage = load_stage(stage_path, overrides)
    exp = load_experiment(exp_path, stage.limits)
    bus = BusLockstep.for_stage(stage) if bus_model else None
    run = simulate(exp, controller, stage, latency_s=latency_s, bus=bus)
    return exp.name, controller, run.metrics, run.diverged


def run_jobs(fn, work: list, jobs: int, progress: Progress | None, label) -> list:
    """``[fn(w) for w in work]``, ``jobs`` processes at a time, in ``work``'s order; each
    finished one reported to ``progress`` as ``label(w)``."""
    n = len(work)
    if progress is not None:
        progress(0, n, "")
    if jobs > 1 and n > 1:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            futures = {pool.submit(fn, w): w for w in work}
            for i, fut in enumerate(as_completed(futures), 1):
                fut.result()  # a failed job fails here, as pool.map would
                if progress is not None:
                    progress(i, n, label(futures[fut]))
            return [f.result() for f in futures]
    out = []
    for i, w in enumerate(work, 1):
        out.append(fn(w))
        if progress is not None:
            progress(i, n, label(w))
    return out


def check_latency(latency_s: float | tuple[float, float] | None, flag: str = "--latency-us") -> None:
    """A latency (one, or per axis) the simulation can model: within one period, else a
    :class:`ConfigError` (exit 2) before any simulation starts."""
    if latency_s is None:
        return
    for lat in latency_s if isinstance(latency_s, tuple) else (latency_s,):
        if not 0.0 <= lat <= PERIOD_S:
            raise ConfigError(flag, f"{lat * 1e6:g}", f"a latency must be within one control period, "
                              f"0 to {PERIOD_S * 1e6:g} µs")


def compare(experiments: list[str] | None = None, stage_path: str | None = None,
            overrides: list[str] | None = None, latency_s: float | tuple[float, float] | None = None,
            jobs: int = 2, controllers: list[str] | None = None, *, bus_model: bool = False,
            progress: Progress | None = None) -> dict:
    """Every experiment with every controller (the paper's, or ``controllers``: any registered
    name, plug-ins too). Returns ``{experiment: {controller: metrics}}``.

    ``latency_s``: one sample-to-actuation latency, or ``(L_x, L_y)`` (default: the stage
    config's ``simulation.latency_s``). ``bus_model``: model a lockstep run over the bus
    exactly instead (:class:`BusLockstep` with the stage's bit rate and host time).

    Controllers, the latency, the truth and the experiments (limits included) are validated
    before any simulation starts.
    """
    if bus_model and latency_s is not None:
        raise ConfigError("--bus-model", "", "the bus model has its own latencies (the stage's bit "
                          "rate and loop.host_time_s): give --bus-model or --latency-us, not both")
    check_latency(latency_s)
    stage = load_stage(stage_path, overrides)
    names = list(dict.fromkeys(controllers or ()))
    for name in names:
        try:
            build_controller(name, stage)  # a plugin is imported and checked once, here
        except ValueError as exc:
            raise ConfigError("--controller", name, str(exc)) from None
    stage_truth(stage)  # a bad truth file: one clear error here, not one per worker
    if experiments:
        exps = [load_experiment(n, stage.limits) for n in experiments]
    else:
        # By default the paper's experiments: those that name a table to compare with.
        exps = [e for e in (load_experiment(n, stage.limits) for n in list_experiments()) if e.paper]
    work = [(e.source, c, stage_path, overrides, latency_s, bus_model) for e in exps
            for c in (names or controllers_for(e))]
    results = run_jobs(_job, work, jobs, progress, lambda w: f"{Path(w[0]).stem} {w[1]}")
    out: dict[str, dict] = {e.name: {} for e in exps}
    for name, controller, metrics, diverged in results:
        m = dict(metrics)
        m["diverged"] = diverged
        out[name][controller] = m
    return out


def paper_numbers(exp: Experiment) -> dict | None:
    if exp.paper is None:
        return None
    return paper_cell(exp.paper.table, exp.paper.key)


def with_paper(results: dict, stage_path: str | None = None, experiments: list[str] | None = None) -> dict:
    """The JSON document of ``pumhil compare --json``: ours and the paper's, side by side.

    ``experiments``: the names or paths the results came from (files outside
    ``configs/experiments`` are found by their path).
    """
    stage = load_stage(stage_path)
    where = {Path(e).stem: e for e in (experiments or [])}
    doc = {}
    for name, per_ctrl in results.items():
        exp = load_experiment(where.get(name, name), stage.limits)
        paper = paper_numbers(exp) or {}
        doc[name] = {c: {**m, "paper": paper.get(c)} for c, m in per_ctrl.items()}
    return doc


def ratio(ours: float | None, paper: float | None) -> float | None:
    if ours is None or paper is None or paper == 0:
        return None
    return ours / paper


def write_json(doc: dict, path: str | Path) -> None:
    Path(path).write_text(json.dumps(doc, indent=2, sort_keys=False) + "\n")


__all__ = ["simulate", "BusLockstep", "compare", "with_paper", "SimRun", "controllers_for", "ratio", "write_json",
           "Progress", "run_jobs", "check_latency"]
