"""The 1 kHz loop: SYNC, both drives' TPDOs, controller, safety, both RPDOs. Once per period.

Runs in a process of its own that does nothing else (``multiprocessing`` spawn context,
:func:`process_main`); the parent (pumhil/run.py) writes the files. The CAN protocol is the
only contract with the drives: this module never imports the simulator.

One cycle (times are ``time.monotonic_ns``, all recorded in the cycle's row):

1. wait for the absolute deadline: sleep until ``spin_s`` before it, then spin;
2. handle what arrived since the last cycle (heartbeats, EMCYs), send SYNC;
3. receive both TPDOs within ``sample_timeout_s`` (EMCY -> safety, heartbeat -> last seen);
4. counts -> mm (wrap-safe unwrap, direction, offset, resolution), the true period from the
   drives' ``sample_time_us`` (the controller sees that dt), velocity estimate;
5. safety supervisor, controller, the experiment's input disturbance, saturation + slew;
6. both RPDOs (X first); the row to the recorder ring; every ~1/15 s a snapshot.

A late cycle is counted and timestamped; the next deadline is then the first future multiple
of the period (no burst of catch-up cycles). With ``lockstep`` there is no waiting at all: the
simulator advances one period per SYNC, so the loop runs as fast as the two processes can
exchange frames, and the controller still sees the period from the drives' sample times.

Lifecycle: connect; every configured node's heartbeat; NMT start; CiA 402 enable (timeout);
a minimum-jerk move from where the stage is to the trajectory's start (controller running);
the experiment; commands ramped down; disable; NMT stop; close. Any stop (safety trip,
SIGINT/SIGTERM) sends zero commands with the disable controlword in the same cycle, waits up
to ``disable_wait_s`` for the drives to report disabled, then NMT stop.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import math
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass, field
from typing import Any

from pumhil.config import Experiment, StageConfig
from pumhil.drives import BusLost, Drives, first_line, open_bus
from pumhil.protocol.cia402 import next_controlword_to_enable, state_of
from pumhil.protocol.codec import next_sync_counter, unwrap_counts, wrap_delta_u16
from pumhil.protocol.definitions import Controlword, NmtCommand, State
from pumhil.parentlink import ParentLink, StopWatch
from pumhil.records import BASE_COLUMNS
from pumhil.ring import ShmRing
from pumhil.safety import Reason, Supervisor
from pumhil.snapshot import FIELDS as SNAPSHOT_FIELDS

__all__ = ["LoopSpec", "LoopResult", "process_main", "run_loop", "setup_realtime", "STARTUP_SAMPLES",
           "ENABLE", "LEAD_IN", "EXPERIMENT", "RAMP_DOWN", "DISABLE", "STOPPING",
           "min_jerk", "lead_in_us"]

ENABLE, LEAD_IN, EXPERIMENT, RAMP_DOWN, DISABLE, STOPPING = range(6)

#: Samples a drive takes before the first control cycle when it starts in SWITCH_ON_DISABLED:
#: the enable sequence sends shutdown, switch on and enable operation in three cycles, and the
#: fourth sample is the first with both drives in OPERATION_ENABLED (the controller starts
#: there). compare.BusLockstep uses it to model a lockstep run exactly.
STARTUP_SAMPLES = 3

_mono = time.monotonic_ns
_NAN = float("nan")
#: The bus load is measured over windows of this many cycles (50 ms at 1 kHz).
LOAD_WINDOW_CYCLES = 50
_CW_DISABLE = int(Controlword.DISABLE_VOLTAGE)
_CW_ENABLED = int(Controlword.ENABLE_OPERATION)
_SOD_MASK, _SOD_VALUE = State.SWITCH_ON_DISABLED.value
_FAULT_MASK, _FAULT_VALUE = State.FAULT.value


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
    #: the parent's stop request and heartbeat (pumhil/parentlink.py); None: no parent watch
    parent: ParentLink | None = None


@dataclass
class LoopResult:
    exit_code: int = 0
    status: str = "ok"                 # ok | stopped | fault
    stop: dict | None = None           # pumhil.safety.Trip.as_dict()
    cycles: int = 0
    experiment_cycles: int = 0
    overruns: int = 0
    overrun_t_ns: list[int] = field(default_factory=list)
    missing_cycles: int = 0
    bus: dict = field(default_factory=dict)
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

    def as_dict(self) -> dict:
        return dict(self.__dict__)


# ---------------------------------------------------------------------------- process set-up

_GRANT = ("run as root, or `sudo setcap cap_sys_nice,cap_ipc_lock+ep "
          "$(readlink -f $(which python3))`, or raise `ulimit -r` / `ulimit -l`")


def set_timer_slack_ns(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK) for the calling thread; False where it is not there."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        return libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        return False


def setup_realtime(priority: int, cpu: int | None, enable: bool = True,
                   fifo: bool = True) -> list[str]:
    """SCHED_FIFO at ``priority`` (unless not ``fifo``), pinned to ``cpu`` (default: the last
    CPU), mlockall, no timer slack. Each step that is not permitted adds a one-line warning
    and the loop carries on."""
    warnings: list[str] = []
    if not enable:
        return ["real-time scheduling off (loop.realtime: false)"]
    try:
        cpus = sorted(os.sched_getaffinity(0))
        target = cpus[-1] if cpu is None else cpu
        os.sched_setaffinity(0, {target})
    except (OSError, AttributeError, ValueError) as exc:
        warnings.append(f"CPU affinity not set ({exc}); the loop may migrate between CPUs")
    # A normal task's sleeps end up to 50 us late by default (timer slack, merged wake-ups);
    # SCHED_FIFO tasks have none. Asking for 1 ns needs no privilege.
    set_timer_slack_ns(1)
    if fifo:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except (PermissionError, OSError, AttributeError) as exc:
            warnings.append(f"SCHED_FIFO priority {priority} not permitted ({exc}): the loop "
                            f"runs at normal priority; to grant it: {_GRANT}")
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if os.geteuid() != 0 and soft != resource.RLIM_INFINITY and soft < (1 << 30):
            raise PermissionError(f"RLIMIT_MEMLOCK is {soft} bytes")
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(1 | 2) != 0:  # MCL_CURRENT | MCL_FUTURE
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
    except (OSError, AttributeError, ImportError) as exc:
        warnings.append(f"mlockall not done ({exc}): page faults may delay cycles; "
                        f"to grant it: {_GRANT}")
    return warnings


def _set_parent_death_signal() -> None:
    """If the parent dies (even by SIGKILL) this process gets SIGTERM: a clean stop."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


# ---------------------------------------------------------------------------- references


def min_jerk(p0: tuple[float, float], p1: tuple[float, float], t_s: float, T_s: float):
    """Minimum-jerk move from ``p0`` to ``p1`` in ``T_s``: (pos, vel, acc) per axis at ``t_s``."""
    if T_s <= 0.0 or t_s >= T_s:
        return p1, (0.0, 0.0), (0.0, 0.0)
    tau = t_s / T_s if t_s > 0.0 else 0.0
    t2 = tau * tau
    s = t2 * tau * (10.0 - 15.0 * tau + 6.0 * t2)
    ds = 30.0 * t2 * (1.0 - 2.0 * tau + t2) / T_s
    dds = 60.0 * tau * (1.0 - 3.0 * tau + 2.0 * t2) / (T_s * T_s)
    dx, dy = p1[0] - p0[0], p1[1] - p0[1]
    return ((p0[0] + s * dx, p0[1] + s * dy), (ds * dx, ds * dy), (dds * dx, dds * dy))


def lead_in_us(dist_mm: float, loop_cfg, period_us: int) -> int:
    """Duration of the move to the trajectory's start, whole periods in us (0: no move).

    ``dist_mm``: the larger axis distance from where the stage is to the start. The move
    takes ``dist / lead_in_speed_mm_s`` (at least ``lead_in_min_s``), rounded up to a period."""
    if dist_mm <= loop_cfg.lead_in_tolerance_mm:
        return 0
    T = max(loop_cfg.lead_in_min_s, dist_mm / loop_cfg.lead_in_speed_mm_s)
    return int(math.ceil(T * 1e6 / period_us - 1e-9)) * period_us


# ---------------------------------------------------------------------------- the loop


class _Stop(Exception):
    pass


def run_loop(spec: LoopSpec, stop_flag: list) -> LoopResult:
    """The whole lifecycle in this process. ``stop_flag[0]`` is set by the signal handlers
    (the signal's name); checked every cycle and in every wait."""
    from pumhil.assembly import build_controller, build_velocity_estimator
    from pumhil.controllers.base import Reference

    stage = spec.stage
    lc, sc, lim = stage.loop, stage.safety, stage.limits
    exp = spec.experiment
    res = LoopResult()
    res.t_start_ns = _mono()

    ctrl = build_controller(spec.controller, stage)
    vel = build_velocity_estimator(stage)
    traj = exp.make_trajectory()
    tel_names = ctrl.telemetry_names()
    duration = exp.duration_s if spec.duration_s is None else min(spec.duration_s, exp.duration_s)
    dist_x, dist_y = exp.disturbance.x, exp.disturbance.y
    sup = Supervisor(lim, sc, lc.period_s)

    # a silent parent in lockstep endangers no hardware: only a long silence stops it there
    parent_timeout_s = sc.parent_timeout_s if not spec.lockstep else max(sc.parent_timeout_s, 2.0)
    watch = StopWatch(stop_flag, spec.parent, parent_timeout_s)

    rec = ShmRing.attach(spec.record_ring)
    snap = ShmRing.attach(spec.snapshot_ring)
    width = len(BASE_COLUMNS) + len(tel_names)
    if rec.width != width or snap.width != len(SNAPSHOT_FIELDS):
        raise RuntimeError(f"ring widths {rec.width}/{snap.width} do not match the record "
                           f"layout {width}/{len(SNAPSHOT_FIELDS)}")

    ax, ay = stage.axes.x, stage.axes.y
    node_ids = (ax.node_id, ay.node_id)
    mm_x = ax.resolution_um * 1e-3 * ax.direction
    mm_y = ay.resolution_um * 1e-3 * ay.direction
    off_x, off_y = ax.offset_mm, ay.offset_mm

    def who(axis: int) -> str:
        return f"node {node_ids[axis]} (axis {'xy'[axis]})"

    # ------------------------------------------------------------------ connect
    try:
        bus = open_bus(spec.bus_kwargs)
    except Exception as exc:  # noqa: BLE001 - any backend error: the bus is not there
        t = _mono()
        shown = {k: v for k, v in spec.bus_kwargs.items() if k in ("interface", "channel", "host", "port")}
        res.error_detail = f"{type(exc).__name__}: {exc}"
        sup.stop(Reason.BUS_LOST, f"cannot open the CAN bus {shown}: {first_line(exc)}", t)
        return _finish(res, sup, None)
    # a transient send error (ENOBUFS: the transmit queue is full) drops that frame; more than
    # missing_samples_limit of them in a row is a lost bus (the drives' watchdog trips at 5)
    drives = Drives(bus, node_ids, transient_send_errors=sc.missing_samples_limit)

    def on_emcy(t_ns, axis, code, register, detail):
        sup.on_emcy(t_ns, axis, code, register, detail)
        res.events.append(f"{who(axis)}: EMCY 0x{code:04X} register 0x{register:02X} "
                          f"detail {detail}")

    drives.on_emcy = on_emcy
    drives.on_heartbeat = sup.on_heartbeat
    drives.on_foreign = sup.on_foreign_frame

    try:
        # -------------------------------------------------------------- heartbeats, NMT
        # in lockstep this waits for a process to come up, not a protocol timeout: a loaded
        # machine may take longer than the drives' boot-up would
        hb_wait_s = sc.heartbeat_timeout_s if not spec.lockstep else max(sc.heartbeat_timeout_s, 10.0)
        stopped: list = [None]

        def should_stop() -> bool:
            stopped[0] = watch.cause(_mono())
            return stopped[0] is not None

        silent = drives.wait_heartbeats(hb_wait_s, should_stop)
        if stopped[0] is not None:
            code, text = stopped[0]
            sup.stop(Reason(code), f"{text}, while waiting for the drives' heartbeats", _mono())
            raise _Stop
        if silent:
            names = ", ".join(who(a) for a in silent)
            sup.stop(Reason.NODE_MISSING, f"no heartbeat from {names} within "
                                          f"{sc.heartbeat_timeout_s:g} s: check power, wiring, "
                                          f"node ids and bit rate", _mono(), silent[0])
            raise _Stop
        for n in node_ids:
            drives.send_nmt(NmtCommand.START, n)

        # -------------------------------------------------------------- real time
        res.warnings += setup_realtime(lc.priority, lc.cpu, lc.realtime, lc.scheduler == "fifo")
        for w in res.warnings:
            print(f"pumhil loop: warning: {w}", file=sys.stderr, flush=True)
        gc.collect()
        gc.freeze()
        gc.disable()
        res.t_cycles_start_ns = _mono()
        _cycles(spec, res, sup, drives, ctrl, vel, traj, tel_names, duration, dist_x, dist_y,
                rec, snap, watch, (mm_x, mm_y), (off_x, off_y), Reference)
    except _Stop:
        pass
    except BusLost as exc:
        res.error_detail = drives.last_error_detail
        sup.stop(Reason.BUS_LOST, f"bus lost: {exc}", _mono())
    except Exception as exc:  # noqa: BLE001 - a bug in the loop: stop the drives, report it
        res.error = traceback.format_exc()
        print(f"pumhil loop: error:\n{res.error}", file=sys.stderr, flush=True)
        sup.stop(Reason.INTERNAL_ERROR, f"loop error: {type(exc).__name__}: {first_line(exc)}",
                 _mono())
        try:
            for _ in range(3):
                drives.send_rpdos(_CW_DISABLE, 0.0, _CW_DISABLE, 0.0)
        except BusLost:
            pass
    finally:
        if res.t_cycles_start_ns:
            res.t_cycles_end_ns = _mono()
        gc.enable()
    # -------------------------------------------------------------- shut down
    if sup.trip is None or sup.trip.reason is not Reason.BUS_LOST:
        try:
            for n in node_ids:
                drives.send_nmt(NmtCommand.STOP, n)
        except BusLost:
            pass
    res.bus = drives.stats()
    drives.shutdown()
    rec.mark_closed()
    rec.close()
    snap.close()
    return _finish(res, sup, drives)


def _finish(res: LoopResult, sup: Supervisor, drives: Drives | None) -> LoopResult:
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


def _cycles(spec, res, sup, drives, ctrl, vel, traj, tel_names, duration, dist_x, dist_y,
            rec, snap, watch, mm, off, Reference) -> None:
    """The cycle loop proper. Everything is a local: attribute lookups cost at 1 kHz.

    Phase clocks (lead-in, experiment, ramp-down) are integer microseconds of the drives'
    sample clock: each control sample advances them by its true period."""
    lc = spec.stage.loop
    sc = spec.stage.safety
    lockstep = spec.lockstep
    P = int(round(lc.period_s * 1e9))
    period_s = P * 1e-9
    period_us = P // 1000
    spin_ns = int(lc.spin_s * 1e9)
    win_ns = int((lc.lockstep_sample_timeout_s if lockstep else lc.sample_timeout_s) * 1e9)
    late_ns = int(sc.late_threshold_s * 1e9)
    enable_timeout_ns = int(lc.enable_timeout_s * 1e9)
    disable_wait_ns = int(lc.disable_wait_s * 1e9)
    snap_every = max(1, int(round(1.0 / (lc.snapshot_hz * lc.period_s))))
    ramp_us = int(round(lc.ramp_down_s * 1e6))
    duration_us = int(round(duration * 1e6))
    exp_end_us = duration_us - period_us // 2
    mm_x, mm_y = mm
    off_x, off_y = off
    start_pos = traj.start_mm()
    end_ref = Reference(traj.at(duration).pos_mm, (0.0, 0.0), (0.0, 0.0))
    reset_faults = sc.reset_faults_on_start

    sleep = time.sleep
    mono = _mono
    recv_samples = drives.receive_samples
    send_sync = drives.send_sync
    send_rpdos = drives.send_rpdos
    drain = drives.drain
    closed = drives.closed
    fresh = drives.fresh
    counts = drives.counts
    status = drives.status
    sample_us = drives.sample_us
    t_rx = drives.t_rx_ns
    traj_at = traj.at
    ctrl_update = ctrl.update
    ctrl_tel = ctrl.telemetry
    vel_update = vel.update
    push = rec.push
    snap_push = snap.push
    hb_state = sup.heartbeat_state
    check_motion = sup.check_motion
    check_samples = sup.check_samples
    check_status = sup.check_status
    check_hb = sup.check_heartbeats
    on_cycle = sup.on_cycle
    limit_command = sup.limit_command
    has_tel = bool(tel_names)
    tel_nan = (_NAN,) * len(tel_names)
    overrun_t = res.overrun_t_ns

    phase = ENABLE
    counter = 1
    cycle = 0
    deadline = mono() + P
    # Lockstep is a pure simulation: every protocol time (heartbeat loss, enable timeout,
    # disable wait, the supervisor's stamps) is on the simulated clock, one period per SYNC,
    # so a loaded machine changes nothing. Real time: the monotonic clock.
    sim0 = deadline
    sim_t = [sim0]
    if lockstep:
        drives.event_clock = lambda: sim_t[0]
    t_enable_start = deadline
    t_stop_start = 0
    seen = [False, False]          # a sample seen per axis
    seen_st = [0, 0]               # last sample time seen per axis (stale check)
    have_ctrl = False              # a control sample taken (both axes fresh)
    ux_c = uy_c = 0                # unwrapped counts at the last control sample
    st_x = 0                       # X sample time at the last control sample
    qx = qy = 0.0
    vx = vy = 0.0
    dqx = dqy = 0.0
    dt_us = period_us
    dt = period_s
    cw_x = cw_y = _CW_DISABLE
    u_x = u_y = uc_x = uc_y = 0.0
    rpx = rpy = rvx = rvy = rax = ray = _NAN
    t_run_us = 0
    t_ph_us = 0                    # time in the current phase (lead-in, experiment, ramp)
    T_lead_us = 0
    lead_from = (0.0, 0.0)
    exp_cycles = 0
    missing_cycles = 0
    overruns = 0
    lat_max = host_max = 0.0
    warned_fault = [False, False]
    tel = tel_nan
    tel_due = False
    cycle_entry_done = False
    # bus load from the traffic, every id, over windows of LOAD_WINDOW_CYCLES
    bitrate = float(spec.bus_kwargs.get("bitrate") or spec.stage.bus.bitrate or 1_000_000)
    load_bits = 0
    load_t = sim0

    while True:
        # ---------------------------------------------------------- 1. the deadline
        if lockstep:
            deadline = mono()
        else:
            now = mono()
            wake = deadline - spin_ns
            if now < wake:
                sleep((wake - now) * 1e-9)
            while mono() < deadline:
                pass
        t_deadline = deadline
        if lockstep:
            sim_t[0] = sim0 + cycle * P
        if sup.trip is None:
            cause = watch.cause(mono())
            if cause is not None:
                sup.stop(Reason(cause[0]), cause[1], sim_t[0] if lockstep else mono())

        # ---------------------------------------------------------- 2. SYNC
        drain()
        t_sync = mono()
        send_sync(counter)
        counter = next_sync_counter(counter)

        # ---------------------------------------------------------- 3. samples
        recv_samples(t_sync + win_ns)
        fx, fy = fresh[0], fresh[1]
        stale_x = stale_y = False
        if fx:
            st = sample_us[0]
            if seen[0] and st == seen_st[0]:
                fx, stale_x = False, True
            seen[0], seen_st[0] = True, st
        if fy:
            st = sample_us[1]
            if seen[1] and st == seen_st[1]:
                fy, stale_y = False, True
            seen[1], seen_st[1] = True, st
        missing = (0 if fx else 1) | (0 if fy else 2)
        t_now = sim_t[0] if lockstep else mono()
        if missing:
            missing_cycles += 1
            if closed():
                raise BusLost("the bus connection was closed by the other end")
        if phase != ENABLE:
            check_samples(t_now, fx, fy, stale_x, stale_y)
        check_hb(t_now)
        if cycle % LOAD_WINDOW_CYCLES == 0 and t_now > load_t:
            bits = drives.bits_sent + drives.bits_received
            sup.check_bus_load(t_now, (bits - load_bits) / (bitrate * (t_now - load_t) * 1e-9))
            load_bits, load_t = bits, t_now
        sw_x, sw_y = status[0], status[1]

        # ---------------------------------------------------------- 4. positions, dt
        control = not missing
        if control:
            raw_x, raw_y = counts[0], counts[1]
            if have_ctrl:
                nx_c = unwrap_counts(ux_c, raw_x)
                ny_c = unwrap_counts(uy_c, raw_y)
                dt_us = wrap_delta_u16(st_x, sample_us[0]) or period_us
            else:
                nx_c, ny_c = raw_x, raw_y
                dt_us = period_us
            q_x = nx_c * mm_x + off_x
            q_y = ny_c * mm_y + off_y
            if have_ctrl:
                dqx, dqy = q_x - qx, q_y - qy
                t_run_us += dt_us
            ux_c, uy_c, st_x = nx_c, ny_c, sample_us[0]
            qx, qy = q_x, q_y
            dt = dt_us * 1e-6
            have_ctrl = True

        # ---------------------------------------------------------- 5. phases, safety, control
        if sup.trip is not None and phase < DISABLE:
            phase, t_stop_start = STOPPING, t_now
        if phase == ENABLE:
            if control:
                sx, sy = state_of(sw_x), state_of(sw_y)
                if sx is State.OPERATION_ENABLED and sy is State.OPERATION_ENABLED:
                    # the first control cycle: controller and estimators start here
                    ctrl.reset((qx, qy))
                    vel.reset((qx, qy))
                    sup.arm(t_now)
                    sup.reset_command()
                    dqx = dqy = 0.0
                    dt_us, dt = period_us, period_s
                    dist = max(abs(start_pos[0] - qx), abs(start_pos[1] - qy))
                    lead_from = (qx, qy)
                    t_ph_us = 0
                    T_lead_us = lead_in_us(dist, lc, period_us)
                    res.lead_in_s = T_lead_us * 1e-6
                    phase = LEAD_IN if T_lead_us else EXPERIMENT
                else:
                    for i, s in ((0, sx), (1, sy)):
                        if s is State.FAULT:
                            if not reset_faults:
                                sup.stop(Reason.DRIVE_FAULT, f"axis {'xy'[i]}: the drive is in "
                                         f"FAULT at start-up (statusword 0x{status[i]:04X}) and "
                                         f"safety.reset_faults_on_start is false", t_now, i)
                            elif not warned_fault[i]:
                                warned_fault[i] = True
                                msg = (f"axis {'xy'[i]}: drive in FAULT at start-up "
                                       f"(statusword 0x{status[i]:04X}): sending fault reset")
                                res.warnings.append(msg)
                                print(f"pumhil loop: warning: {msg}", file=sys.stderr,
                                      flush=True)
                    cw_x = next_controlword_to_enable(sx, cw_x)
                    cw_y = next_controlword_to_enable(sy, cw_y)
            if phase == ENABLE and sup.trip is None and t_now - t_enable_start > enable_timeout_ns:
                sup.stop(Reason.ENABLE_TIMEOUT,
                         f"drives not in operation enabled after {lc.enable_timeout_s:g} s "
                         f"(statuswords x 0x{sw_x:04X}, y 0x{sw_y:04X}"
                         f"{', samples missing' if missing else ''})", t_now)
            u_x = u_y = uc_x = uc_y = 0.0
        if control and LEAD_IN <= phase <= RAMP_DOWN:
            # phase clock on the drives' sample time; the entry cycle of a phase is its t = 0
            if cycle_entry_done:
                t_ph_us += dt_us
            if phase == LEAD_IN and t_ph_us >= T_lead_us:
                phase, t_ph_us = EXPERIMENT, t_ph_us - T_lead_us
            if phase == EXPERIMENT and t_ph_us > exp_end_us:
                phase, t_ph_us = RAMP_DOWN, t_ph_us - duration_us
            t_ph = t_ph_us * 1e-6
            if phase == EXPERIMENT:
                ref = traj_at(t_ph)
            elif phase == LEAD_IN:
                p, v, a = min_jerk(lead_from, start_pos, t_ph, T_lead_us * 1e-6)
                ref = Reference(p, v, a)
            else:
                ref = end_ref
            (rpx, rpy), (rvx, rvy), (rax, ray) = ref.pos_mm, ref.vel_mm_s, ref.acc_mm_s2
            vx, vy = vel_update((qx, qy), dt)
            tr = check_motion(t_now, qx, qy, vx, vy, dqx, dqy, dt_us / period_us,
                              rpx if phase != RAMP_DOWN else None, rpy)
            if tr is None:
                tr = check_status(t_now, 0, sw_x, True) or check_status(t_now, 1, sw_y, True)
            if tr is None:
                uc_x, uc_y = ctrl_update((qx, qy), (vx, vy), ref, dt)
                ux, uy = uc_x, uc_y
                if phase == EXPERIMENT:
                    if dist_x is not None:
                        ux += dist_x.at(t_ph)
                    if dist_y is not None:
                        uy += dist_y.at(t_ph)
                    exp_cycles += 1
                elif phase == RAMP_DOWN:
                    k = 1.0 - t_ph_us / ramp_us if ramp_us > 0 else 0.0
                    if k < 0.0:
                        k = 0.0
                    ux *= k
                    uy *= k
                u_x, u_y = limit_command(t_now, ux, uy, dt)
                tel_due = has_tel  # read after the RPDOs: not on the sample-to-command path
            cw_x = cw_y = _CW_ENABLED
        # A cycle without both samples sends no RPDO (below): the drives hold their outputs
        # for it, and their command watchdog (5 SYNCs without an RPDO) stays a real backstop
        # - re-sending a held command while blind would feed it. check_samples trips after
        # missing_samples_limit such cycles (3 < 5: the host stops first).
        if sup.trip is not None and phase < DISABLE:
            phase, t_stop_start = STOPPING, t_now
        if phase >= DISABLE:
            u_x = u_y = 0.0
            cw_x = cw_y = _CW_DISABLE
        cycle_entry_done = LEAD_IN <= phase <= RAMP_DOWN
        t_ctrl = mono()

        # ---------------------------------------------------------- 6. RPDOs, record
        lost = None
        if control or phase >= DISABLE:  # the stop's disable goes out blind too
            try:
                send_rpdos(cw_x, u_x, cw_y, u_y)
            except BusLost as exc:  # this cycle (often the stop's) is recorded first
                lost = exc
            t_rpdo = mono()
        else:
            t_rpdo = 0
        if tel_due:
            tel = tuple(ctrl_tel().values())
            tel_due = False
        lateness_us = (t_sync - t_deadline) * 1e-3
        if missing:
            host_us = _NAN
        else:
            host_us = (t_rpdo - (t_rx[0] if t_rx[0] > t_rx[1] else t_rx[1])) * 1e-3
        late = False
        if not lockstep:
            late = t_sync - t_deadline > late_ns
            deadline = t_deadline + P
            t_done = t_rpdo or mono()
            if t_done >= deadline:
                late = True
                deadline = t_deadline + P * ((t_done - t_deadline) // P + 1)
            if late:
                overruns += 1
                if len(overrun_t) < 10000:
                    overrun_t.append(t_sync)
            on_cycle(t_done, late)
        if lateness_us > lat_max:
            lat_max = lateness_us
        if host_us > host_max:
            host_max = host_us
        trip = sup.trip
        code = int(trip.reason) if trip is not None else 0
        in_exp = phase == EXPERIMENT or phase == RAMP_DOWN
        t_exp = t_ph_us * 1e-6 if in_exp else _NAN
        push((cycle, phase, t_exp, t_run_us * 1e-6, dt,
              rpx, rpy, rvx, rvy, rax, ray,
              ux_c, uy_c, qx, qy, vx, vy, uc_x, uc_y, u_x, u_y, cw_x, cw_y,
              sw_x, sw_y, sample_us[0], sample_us[1], missing,
              t_deadline, t_sync, t_rx[0] if fx else 0, t_rx[1] if fy else 0, t_ctrl, t_rpdo,
              lateness_us, host_us, 1 if late else 0, code) + tel)
        if cycle % snap_every == 0:
            snap_push((cycle, phase, t_exp, qx, qy, rpx, rpy, (qx - rpx) * 1000.0,
                       (qy - rpy) * 1000.0, u_x, u_y, lateness_us, lat_max, host_max,
                       overruns, rec.dropped, missing_cycles, code, sw_x, sw_y,
                       hb_state[0], hb_state[1], drives.frames_sent, drives.frames_received))
            lat_max = host_max = 0.0
        cycle += 1
        if lost is not None:
            res.cycles = cycle
            raise lost

        # ---------------------------------------------------------- the end of a run
        if phase == RAMP_DOWN and t_ph_us >= ramp_us:
            phase, t_stop_start = DISABLE, t_now
        elif phase >= DISABLE:
            if t_stop_start == 0:
                t_stop_start = t_now
            # docs/protocol.md section 8: disabled once both report SWITCH_ON_DISABLED or
            # FAULT (0 V either way)
            disabled = (not missing and t_now > t_stop_start
                        and ((sw_x & _SOD_MASK) == _SOD_VALUE or (sw_x & _FAULT_MASK) == _FAULT_VALUE)
                        and ((sw_y & _SOD_MASK) == _SOD_VALUE or (sw_y & _FAULT_MASK) == _FAULT_VALUE))
            if disabled:
                res.disabled_confirmed = True
            if disabled or t_now - t_stop_start > disable_wait_ns:
                break
        res.cycles = cycle
        res.experiment_cycles = exp_cycles
        res.overruns = overruns
        res.missing_cycles = missing_cycles

    res.cycles = cycle
    res.experiment_cycles = exp_cycles
    res.overruns = overruns
    res.missing_cycles = missing_cycles


# ---------------------------------------------------------------------------- process entry


#: Signals that stop the loop safely (the same set pumhil run handles).
_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)


def process_main(spec: LoopSpec, conn) -> None:
    """Entry of the spawned loop process: runs the loop, sends the :class:`LoopResult` as a
    dict through ``conn``, exits with its exit code."""
    stop_flag: list = [None]

    def on_signal(signum, frame):
        stop_flag[0] = signal.Signals(signum).name

    for sig in _STOP_SIGNALS:
        signal.signal(sig, on_signal)
    # pumhil run starts this process with them ignored and blocked (run.StopSignals.spawning)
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
    _set_parent_death_signal()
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
