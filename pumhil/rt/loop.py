"""The 1 kHz loop: SYNC, both drives' TPDOs, the control step, both RPDOs. Once per period.

Runs in a process of its own that does nothing else (``multiprocessing`` spawn context,
:func:`process_main`); the parent (pumhil/ops/run.py) writes the files. The CAN protocol is the
only contract with the drives: this module never imports the simulator.

One cycle (:func:`_cycles`; times are ``time.monotonic_ns``, all recorded in the cycle's row):

1. wait for the absolute deadline (:class:`_Clock`: sleep until ``spin_s`` before it, then
   spin); a stop request or a silent parent stops the run here;
2. handle what arrived since the last cycle (heartbeats, EMCYs), send SYNC;
3. receive both TPDOs within ``sample_timeout_s``;
4. the control step (pumhil/rt/step.py): samples to positions, phases, safety, controller,
   limits - the same code ``pumhil compare`` runs against the plant;
5. both RPDOs (X first); the next cycle's reference (:meth:`ControlStep.look_ahead`); the row
   to the recorder ring; every ~1/15 s a snapshot.

A late cycle is counted and timestamped; the next deadline is then the first future multiple
of the period (no burst of catch-up cycles). With ``lockstep`` there is no waiting at all: the
simulator advances one period per SYNC, so the loop runs as fast as the two processes can
exchange frames, and every protocol time is on that simulated clock; there the next cycle's
SYNC goes out right after the RPDOs (step 5 overlaps the simulator's next period).

Lifecycle: connect; every configured node's heartbeat; NMT start; the cycles (enable, lead-in,
experiment, ramp-down, disable); NMT stop; close. Any stop (safety trip, signal, the parent's
request) sends zero commands with the disable controlword in the same cycle, waits up to
``disable_wait_s`` for the drives to report disabled, then NMT stop.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from pumhil.config import Experiment, StageConfig
from pumhil.controllers.base import Controller
from pumhil.motion.leadin import lead_in_us, min_jerk
from pumhil.protocol.codec import next_sync_counter
from pumhil.protocol.definitions import Controlword, NmtCommand
from pumhil.protocol.pdo_layout import AxisLayout
from pumhil.rt.drives import CLOSED_BY_PEER, BusLost, BusStats, Drives, first_line, open_bus
from pumhil.rt.osrt import set_parent_death_signal, set_timer_slack_ns, setup_realtime
from pumhil.rt.parentlink import ParentLink, StopWatch, await_go
from pumhil.rt.records import BASE_COLUMNS
from pumhil.rt.ring import ShmRing
from pumhil.rt.safety import Reason, Supervisor
from pumhil.rt.snapshot import FIELDS as SNAPSHOT_FIELDS
from pumhil.rt.step import ControlStep

if TYPE_CHECKING:
    from multiprocessing.connection import Connection
    from types import FrameType

__all__ = ["LoopSpec", "LoopResult", "process_main", "run_loop", "setup_realtime",
           "set_timer_slack_ns", "min_jerk", "lead_in_us"]

_mono = time.monotonic_ns
_NAN = float("nan")
#: The bus load is measured over windows of this many cycles (50 ms at 1 kHz).
LOAD_WINDOW_CYCLES = 50
#: Lockstep: the most rows the loop runs ahead of the CSV writer (1 s of simulated time).
LOCKSTEP_BACKLOG_ROWS = 1000
_CW_DISABLE = int(Controlword.DISABLE_VOLTAGE)


@dataclass
class LoopSpec:
    """Everything the loop process needs (pickled to the spawned process)."""

    stage: StageConfig
    experiment: Experiment
    controller: str
    bus_kwargs: dict[str, Any]
    record_ring: str
    snapshot_ring: str
    lockstep: bool = False
    duration_s: float | None = None
    #: the parent's stop request and heartbeat (pumhil/rt/parentlink.py); None: no parent watch
    parent: ParentLink | None = None
    #: each axis's PDOs as commissioning configured them (pumhil.protocol.pdo_layout); None:
    #: docs/protocol.md's bridge
    layouts: tuple[AxisLayout, AxisLayout] | None = None
    #: busy-poll for the TPDOs after each SYNC (loop.sample_poll, decided by pumhil run)
    sample_poll: bool = False


#: The longest the loop busy-polls for a cycle's TPDOs before its wait sleeps.
SAMPLE_POLL_S = 0.001


@dataclass
class LoopResult:
    exit_code: int = 0
    status: str = "ok"                 # ok | stopped | fault
    stop: dict[str, object] | None = None  # pumhil.rt.safety.Trip.as_dict()
    cycles: int = 0
    experiment_cycles: int = 0
    overruns: int = 0
    overrun_t_ns: list[int] = field(default_factory=list)
    missing_cycles: int = 0
    bus: BusStats = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    events: list[str] = field(default_factory=list)
    t_start_ns: int = 0
    t_end_ns: int = 0
    t_cycles_start_ns: int = 0         # the first cycle's start (after connect, heartbeats)
    t_cycles_end_ns: int = 0           # the last cycle's end
    lead_in_s: float = 0.0
    disabled_confirmed: bool = False
    error: str = ""
    #: the full text of a library's error whose first line is in ``stop`` (for the run's log)
    error_detail: str = ""

    def as_dict(self) -> dict[str, object]:
        return dict(self.__dict__)


class _Stop(Exception):
    pass


# ---------------------------------------------------------------------------- the lifecycle


def run_loop(spec: LoopSpec, stop_flag: list[str | None]) -> LoopResult:
    """The whole lifecycle in this process. ``stop_flag[0]`` is set by the signal handlers
    (the signal's name); checked every cycle and in every wait."""
    from pumhil.controllers.assembly import build_controller, build_velocity_estimator

    stage, sc = spec.stage, spec.stage.safety
    res = LoopResult(t_start_ns=_mono())
    sup = Supervisor(stage.limits, sc, stage.loop.period_s)
    ctrl = build_controller(spec.controller, stage)
    duration = (spec.experiment.duration_s if spec.duration_s is None
                else min(spec.duration_s, spec.experiment.duration_s))
    step = ControlStep(stage, spec.experiment, ctrl, build_velocity_estimator(stage), sup,
                       duration)
    # a silent parent in lockstep endangers no hardware: only a long silence stops it there
    parent_timeout_s = sc.parent_timeout_s if not spec.lockstep else max(sc.parent_timeout_s, 2.0)
    watch = StopWatch(stop_flag, spec.parent, parent_timeout_s)
    rec, snap = _attach_rings(spec, len(ctrl.telemetry_names()))
    early = await_go(watch)  # nothing on the bus before the recording is ready
    if early is not None:
        sup.stop(Reason(early[0]), f"{early[1]}, before the bus was opened", _mono())
        return _finish(res, sup)
    drives = _connect(spec, res, sup)
    if drives is None:
        return _finish(res, sup)
    try:
        _start_nodes(spec, drives, sup, watch)
        # also in lockstep: there it steps 2.3x faster (4.7x real time against 2.0x, 30 s
        # circle, same hour), and it cannot starve the parent of its records any more: it
        # waits for the CSV writer when the ring is full (_RoomForARow)
        res.warnings += setup_realtime(stage.loop.priority, stage.loop.cpu, stage.loop.realtime,
                                       stage.loop.scheduler == "fifo")
        for w in res.warnings:
            print(f"pumhil loop: warning: {w}", file=sys.stderr, flush=True)
        gc.collect()
        gc.freeze()
        gc.disable()
        res.t_cycles_start_ns = _mono()
        _cycles(spec, res, sup, drives, step, ctrl, rec, snap, watch)
    except _Stop:
        pass
    except BusLost as exc:
        res.error_detail = drives.last_error_detail
        sup.bus_lost(f"bus lost: {exc}", _mono())
    except Exception as exc:  # noqa: BLE001 - a bug in the loop: stop the drives, report it
        _internal_error(res, sup, drives, exc)
    finally:
        if res.t_cycles_start_ns:
            res.t_cycles_end_ns = _mono()
        gc.enable()
        res.warnings += step.warnings
        res.lead_in_s = step.T_lead_us * 1e-6
        res.disabled_confirmed = step.disabled_confirmed
        res.experiment_cycles = step.experiment_cycles
        res.missing_cycles = step.missing_cycles
    _shut_down(spec, drives, sup, res)
    rec.mark_closed()
    rec.close()
    snap.close()
    return _finish(res, sup)


def _attach_rings(spec: LoopSpec, n_tel: int) -> tuple[ShmRing, ShmRing]:
    rec = ShmRing.attach(spec.record_ring)
    snap = ShmRing.attach(spec.snapshot_ring)
    width = len(BASE_COLUMNS) + n_tel
    if rec.width != width or snap.width != len(SNAPSHOT_FIELDS):
        raise RuntimeError(f"ring widths {rec.width}/{snap.width} do not match the record "
                           f"layout {width}/{len(SNAPSHOT_FIELDS)}")
    return rec, snap


def _who(spec: LoopSpec, axis: int) -> str:
    node = (spec.stage.axes.x.node_id, spec.stage.axes.y.node_id)[axis]
    return f"node {node} (axis {'xy'[axis]})"


def _connect(spec: LoopSpec, res: LoopResult, sup: Supervisor) -> Drives | None:
    """Open the bus; the drives' EMCYs, heartbeats and foreign frames go to the supervisor."""
    try:
        bus = open_bus(spec.bus_kwargs)
    except Exception as exc:  # noqa: BLE001 - any backend error: the bus is not there
        shown = {k: v for k, v in spec.bus_kwargs.items()
                 if k in ("interface", "channel", "host", "port")}
        res.error_detail = f"{type(exc).__name__}: {exc}"
        sup.stop(Reason.BUS_LOST, f"cannot open the CAN bus {shown}: {first_line(exc)}", _mono())
        return None
    ax, ay = spec.stage.axes.x, spec.stage.axes.y
    # a transient send error (ENOBUFS: the transmit queue is full) drops that frame; more than
    # missing_samples_limit of them in a row is a lost bus (the drives' watchdog trips at 5)
    drives = Drives(bus, (ax.node_id, ay.node_id),
                    transient_send_errors=spec.stage.safety.missing_samples_limit,
                    layouts=spec.layouts, poll_s=SAMPLE_POLL_S if spec.sample_poll else 0.0,
                    lockstep=spec.lockstep)

    def on_emcy(t_ns: int, axis: int, code: int, register: int, detail: int) -> None:
        sup.on_emcy(t_ns, axis, code, register, detail)
        res.events.append(f"{_who(spec, axis)}: EMCY 0x{code:04X} register 0x{register:02X} "
                          f"detail {detail}")

    drives.on_emcy = on_emcy
    drives.on_heartbeat = sup.on_heartbeat
    drives.on_foreign = sup.on_foreign_frame
    return drives


def _start_nodes(spec: LoopSpec, drives: Drives, sup: Supervisor, watch: StopWatch) -> None:
    """Every configured node's heartbeat, then NMT start."""
    sc = spec.stage.safety
    # in lockstep this waits for a process to come up, not a protocol timeout: a loaded
    # machine may take longer than the drives' boot-up would
    wait_s = sc.heartbeat_timeout_s if not spec.lockstep else max(sc.heartbeat_timeout_s, 10.0)
    stopped: list[tuple[int, str] | None] = [None]

    def should_stop() -> bool:
        stopped[0] = watch.cause(_mono())
        return stopped[0] is not None

    silent = drives.wait_heartbeats(wait_s, should_stop)
    if stopped[0] is not None:
        code, text = stopped[0]
        sup.stop(Reason(code), f"{text}, while waiting for the drives' heartbeats", _mono())
        raise _Stop
    if silent:
        names = ", ".join(_who(spec, a) for a in silent)
        sup.stop(Reason.NODE_MISSING, f"no heartbeat from {names} within "
                                      f"{sc.heartbeat_timeout_s:g} s: check power, wiring, "
                                      f"node ids and bit rate", _mono(), silent[0])
        raise _Stop
    for n in drives.node_ids:
        drives.send_nmt(NmtCommand.START, n)


def _internal_error(res: LoopResult, sup: Supervisor, drives: Drives, exc: Exception) -> None:
    res.error = traceback.format_exc()
    print(f"pumhil loop: error:\n{res.error}", file=sys.stderr, flush=True)
    sup.stop(Reason.INTERNAL_ERROR, f"loop error: {type(exc).__name__}: {first_line(exc)}",
             _mono())
    try:
        for _ in range(3):
            drives.send_rpdos(_CW_DISABLE, 0.0, _CW_DISABLE, 0.0)
    except BusLost:
        pass


def _shut_down(spec: LoopSpec, drives: Drives, sup: Supervisor, res: LoopResult) -> None:
    if sup.trip is not None and drives.closed():
        sup.bus_lost(f"bus lost: {CLOSED_BY_PEER}", _mono())
    if sup.trip is None or sup.trip.reason is not Reason.BUS_LOST:
        try:
            for n in drives.node_ids:
                drives.send_nmt(NmtCommand.STOP, n)
        except BusLost:
            pass
    res.bus = drives.stats()
    drives.shutdown()


def _finish(res: LoopResult, sup: Supervisor) -> LoopResult:
    res.t_end_ns = _mono()
    trip = sup.trip
    res.events += [text for _, text in sup.events]
    if trip is None:
        res.exit_code, res.status, res.stop = 0, "ok", None
    else:
        res.stop = trip.as_dict()
        res.exit_code = trip.exit_code
        res.status = "stopped" if trip.reason is Reason.OPERATOR else "fault"
    return res


# ---------------------------------------------------------------------------- the cycles


class _Clock:
    """The loop's time: absolute deadlines on the monotonic clock in real time; in lockstep no
    waiting and a simulated clock (one period per SYNC) for every protocol time."""

    def __init__(self, spec: LoopSpec, drives: Drives):
        lc, sc = spec.stage.loop, spec.stage.safety
        self.lockstep = spec.lockstep
        self.P = int(round(lc.period_s * 1e9))
        self.spin_ns = int(lc.spin_s * 1e9)
        self.late_ns = int(sc.late_threshold_s * 1e9)
        self.deadline = _mono() + self.P
        self.sim0 = self.deadline
        self.sim_ns = self.sim0
        if self.lockstep:
            drives.event_clock = lambda: self.sim_ns

    def wait(self, cycle: int) -> int:
        """Until this cycle's deadline; returns it (wall clock)."""
        if self.lockstep:
            self.sim_ns = self.sim0 + cycle * self.P
            self.deadline = _mono()
            return self.deadline
        now = _mono()
        wake = self.deadline - self.spin_ns
        if now < wake:
            time.sleep((wake - now) * 1e-9)
        while _mono() < self.deadline:
            pass
        return self.deadline

    def now(self) -> int:
        """The protocol clock: simulated in lockstep."""
        return self.sim_ns if self.lockstep else _mono()

    def finish(self, t_deadline: int, t_sync: int, t_done: int) -> bool:
        """The next deadline (no catch-up burst after a late cycle); whether this one was late."""
        if self.lockstep:
            return False
        late = t_sync - t_deadline > self.late_ns
        self.deadline = t_deadline + self.P
        if t_done >= self.deadline:
            late = True
            self.deadline = t_deadline + self.P * ((t_done - t_deadline) // self.P + 1)
        return late


class _Meter:
    """The cycle's statistics beyond the record: overruns, the bus load from the traffic, the
    maxima between snapshots."""

    def __init__(self, spec: LoopSpec, res: LoopResult, sup: Supervisor, t0_ns: int):
        self.res, self.sup = res, sup
        self.bitrate = float(spec.bus_kwargs.get("bitrate") or spec.stage.bus.bitrate or 1_000_000)
        self.load_bits, self.load_t = 0, t0_ns
        self.load = _NAN   # the latest window's, for the snapshots
        self.lat_max = self.host_max = 0.0

    def bus_load(self, cycle: int, t_ns: int, drives: Drives) -> None:
        if cycle % LOAD_WINDOW_CYCLES == 0 and t_ns > self.load_t:
            bits = drives.bits_sent + drives.bits_received
            self.load = (bits - self.load_bits) / (self.bitrate * (t_ns - self.load_t) * 1e-9)
            self.sup.check_bus_load(t_ns, self.load)
            self.load_bits, self.load_t = bits, t_ns

    def cycle(self, t_sync: int, late: bool, lateness_us: float, host_us: float) -> None:
        if late:
            self.res.overruns += 1
            if len(self.res.overrun_t_ns) < 10000:
                self.res.overrun_t_ns.append(t_sync)
        if lateness_us > self.lat_max:
            self.lat_max = lateness_us
        if host_us > self.host_max:
            self.host_max = host_us


def _cycles(spec: LoopSpec, res: LoopResult, sup: Supervisor, drives: Drives, step: ControlStep,
            ctrl: Controller, rec: ShmRing, snap: ShmRing, watch: StopWatch) -> None:
    """The cycle loop proper: wait, read, step, write, record."""
    lc = spec.stage.loop
    clock = _Clock(spec, drives)
    meter = _Meter(spec, res, sup, clock.now())
    win_ns = int((lc.lockstep_sample_timeout_s if spec.lockstep else lc.sample_timeout_s) * 1e9)
    snap_every = max(1, int(round(1.0 / (lc.snapshot_hz * lc.period_s))))
    tel_fn = ctrl.telemetry if ctrl.telemetry_names() else None
    tel: tuple[float, ...] = (_NAN,) * len(ctrl.telemetry_names())
    fresh, t_rx = drives.fresh, drives.t_rx_ns
    room = _RoomForARow(rec, watch) if spec.lockstep else None
    # Lockstep: the next SYNC goes out right after this cycle's RPDOs, so that the simulator
    # steps the next period while this process records this one (the bus carries the same
    # frames in the same order: RPDOs, then SYNC). Its cycle then starts at that SYNC, and
    # what arrives before its TPDOs is handled in its sample window (there is no drain).
    presync = spec.lockstep
    counter, cycle, t_next_sync = 1, 0, 0
    while not step.done:
        t_deadline = clock.wait(cycle)
        if sup.trip is None:
            cause = watch.cause(_mono())
            if cause is not None:
                sup.stop(Reason(cause[0]), cause[1], clock.now())
        if t_next_sync:
            t_deadline = t_sync = t_next_sync
            t_next_sync = 0
            # the window from now: the loop's own recording since that SYNC (it may wait for
            # the CSV writer, _RoomForARow) must not count against the simulator's answer
            t_window = _mono()
        else:
            drives.drain()
            t_window = t_sync = _mono()
            drives.send_sync(counter)
            counter = next_sync_counter(counter)
        drives.receive_samples(t_window + win_ns)
        t_now = clock.now()
        if not (fresh[0] and fresh[1]) and drives.closed():
            raise BusLost(CLOSED_BY_PEER)
        meter.bus_load(cycle, t_now, drives)  # before the step: a trip zeroes this cycle's command
        step.cycle(drives, t_now)
        t_ctrl = _mono()
        lost, t_rpdo = _send(drives, step)
        if presync and not step.done and lost is None:
            t_next_sync = _mono()
            try:
                drives.send_sync(counter)
            except BusLost as exc:
                lost, t_next_sync = exc, 0
            counter = next_sync_counter(counter)
        # after the RPDOs: off the sample-to-command path
        step.look_ahead()
        if step.tel_due and tel_fn is not None:
            tel = tuple(tel_fn().values())
        late = clock.finish(t_deadline, t_sync, t_rpdo or _mono())
        if not spec.lockstep:
            sup.on_cycle(t_rpdo or _mono(), late)
        lateness_us = (t_sync - t_deadline) * 1e-3
        host_us = _NAN if step.missing else (t_rpdo - max(t_rx[0], t_rx[1])) * 1e-3
        meter.cycle(t_sync, late, lateness_us, host_us)
        code = int(sup.trip.reason) if sup.trip is not None else 0
        if room is not None:
            room()
        rec.push(step.fields() + (t_deadline, t_sync, t_rx[0] if fresh[0] else 0,
                                  t_rx[1] if fresh[1] else 0, t_ctrl, t_rpdo, lateness_us,
                                  host_us, 1 if late else 0, code) + tel)
        if cycle % snap_every == 0:
            _snapshot(snap, step, drives, sup, meter, rec, res, code, lateness_us)
        cycle += 1
        res.cycles = cycle
        if lost is not None:
            raise lost


class _RoomForARow:
    """Lockstep is a simulation: rather than drop a record, it waits for the CSV writer (a
    real-time loop never waits: there a full ring drops and counts the row), and it keeps
    records.csv at most :data:`LOCKSTEP_BACKLOG_ROWS` behind, so that whoever watches the
    file (an operator's script, a test) sees the run as it goes. Also during the stop
    sequence, whose rows show the stop: only a lost parent, or a stop whose wait outlasts
    the parent timeout (the writer has failed), ends the waiting for good."""

    def __init__(self, rec: ShmRing, watch: StopWatch):
        self.rec, self.watch = rec, watch
        self.limit = min(rec.capacity - 1, LOCKSTEP_BACKLOG_ROWS)
        self.gave_up = False

    def __call__(self) -> None:
        rec, watch = self.rec, self.watch
        t0 = _mono()
        while not self.gave_up and rec.pending() >= self.limit:
            now = _mono()
            if not watch.parent_ok(now) or (now - t0 > watch.timeout_ns
                                            and watch.cause(now) is not None):
                self.gave_up = True
            else:
                time.sleep(0.0005)


def _send(drives: Drives, step: ControlStep) -> tuple[BusLost | None, int]:
    """This cycle's RPDOs, if it sends; a lost bus is raised after the cycle is recorded."""
    if not step.send:
        return None, 0
    try:
        drives.send_rpdos(step.cw_x, step.u_x_v, step.cw_y, step.u_y_v)
    except BusLost as exc:
        return exc, _mono()
    return None, _mono()


def _snapshot(snap: ShmRing, step: ControlStep, drives: Drives, sup: Supervisor, meter: _Meter,
              rec: ShmRing, res: LoopResult, code: int, lateness_us: float) -> None:
    r = step.ref
    hb = sup.heartbeat_state
    snap.push((step.cycle_no, step.rec_phase, step.rec_t_exp_s, step.q_x, step.q_y, r[0], r[1],
               (step.q_x - r[0]) * 1000.0, (step.q_y - r[1]) * 1000.0, step.u_x_v, step.u_y_v,
               lateness_us, meter.lat_max, meter.host_max, res.overruns, rec.dropped,
               step.missing_cycles, code, step.sw[0], step.sw[1], hb[0], hb[1],
               drives.frames_sent, drives.frames_received, meter.load, res.t_start_ns))
    meter.lat_max = meter.host_max = 0.0


# ---------------------------------------------------------------------------- process entry


#: Signals that stop the loop safely (the same set pumhil run handles).
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


def process_main(spec: LoopSpec, conn: Connection[dict[str, object], object]) -> None:
    """Entry of the spawned loop process: runs the loop, sends the :class:`LoopResult` as a
    dict through ``conn``, exits with its exit code."""
    stop_flag: list[str | None] = [None]

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop_flag[0] = signal.Signals(signum).name

    for sig in _STOP_SIGNALS:
        signal.signal(sig, on_signal)
    # pumhil run starts this process with them blocked (run.StopSignals.spawning): one sent
    # while it started is handled now
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    # Job control must never freeze a loop that commands the drives: a session of its own
    # takes it out of the terminal's process group (Ctrl-C, Ctrl-Z, a hang-up reach only
    # pumhil run, which asks it to stop through the parent link), and the stop signals of
    # job control are ignored should one be sent to it directly.
    for sig in (signal.SIGTSTP, signal.SIGTTIN, signal.SIGTTOU):
        signal.signal(sig, signal.SIG_IGN)
    try:
        os.setsid()
    except OSError:
        pass  # already a session leader
    set_parent_death_signal()
    if spec.parent is not None and not spec.parent.parent_alive():
        stop_flag[0] = "parent gone"  # it died before the death signal was armed
    try:
        res = run_loop(spec, stop_flag)
    except BaseException as exc:  # noqa: BLE001 - report whatever happened to the parent
        res = LoopResult(exit_code=3, status="fault", error=traceback.format_exc())
        res.stop = {"reason": Reason.INTERNAL_ERROR.label, "code": int(Reason.INTERNAL_ERROR),
                    "text": f"loop error: {exc!r}", "t_ns": _mono(), "axis": None,
                    "value": None, "exit_code": 3}
        print(f"pumhil loop: error:\n{res.error}", file=sys.stderr, flush=True)
    try:
        conn.send(res.as_dict())
        conn.close()
    except (OSError, EOFError, BrokenPipeError):
        pass
    sys.exit(res.exit_code)
