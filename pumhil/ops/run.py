"""``pumhil run``: one experiment at 1 kHz over the CAN bus, leaving a run folder.

Processes::

    pumhil run (this, the parent)         records.csv, trace.log, metrics.json, progress lines
      |-- pumhil-loop (spawned)           pumhil/rt/loop.py: the 1 kHz loop and nothing else
      |-- python -m firmware_sim (--sim)  the simulated drives (its own session)

Order of events: everything is validated first (stage config with ``--set``, experiment and its
trajectory against the limits, controller, bus settings, output folder) - a bad input exits 2
before any process starts or any frame is sent. Then the run folder, the simulator (``--sim``),
the record and snapshot rings, the CSV writer, the trace logger and the loop process. The
parent drains the record ring into the CSV (flushed at least every 100 ms), prints one
progress line per second from the snapshot ring, and forwards SIGINT/SIGTERM to the loop,
which stops the drives within a period or two. When the loop has exited: metrics.json,
summary.txt, the simulator stopped. The exit code is the loop's (0, 3, 4, 130).
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import multiprocessing as mp
import os
import signal
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pumhil.config import Experiment, StageConfig, load_experiment, load_stage
from pumhil.config.schema import ConfigError, to_plain
from pumhil.exitcodes import (
    EXIT_BAD_INPUT,
    EXIT_BUS_FAILURE,
    EXIT_HOST_FAILURE,
    EXIT_OK,
    EXIT_OPERATOR_STOP,
    EXIT_SAFETY_STOP,
)
from pumhil.rt.drives import first_line
from pumhil.rt.parentlink import Beater, ParentLink, encode_request
from pumhil.rt.safety import Reason

__all__ = ["RunPlan", "prepare", "execute", "resolve_bus_kwargs", "lockstep_latency_s",
           "StopSignals", "Interrupted", "EXIT_BAD_INPUT", "EXIT_SAFETY_STOP"]


@dataclass
class RunPlan:
    stage: StageConfig
    experiment: Experiment
    controller: str
    telemetry_names: tuple[str, ...]
    sim: bool
    lockstep: bool
    duration_s: float | None
    out_dir: Path
    bus_kwargs: dict[str, Any] | None    # None with --sim: the simulator's, known once started
    bitrate: float
    dashboard: bool
    quiet: bool = False
    #: --sim: extra flags of ``python -m firmware_sim`` (fault injection: --fault, --faults)
    sim_args: tuple[str, ...] = ()
    #: host-side fault injection: the loop's bus wrapped in pumhil.ops.faultbus with these specs
    host_faults: tuple[str, ...] = ()
    #: --sim --sim-bus socketcan: the kernel CAN channel of the simulated drives (None: the
    #: userspace hub)
    sim_channel: str | None = None


def lockstep_latency_s(stage: StageConfig) -> tuple[float, float]:
    """Sample-to-actuation latency per axis of a lockstep run: the bus time of the cycle's
    frames (both TPDOs, then the RPDOs up to the axis') plus the configured host time."""
    from pumhil.protocol.timing import cycle_budget

    bitrate = stage.bus.bitrate or 1_000_000
    b = cycle_budget(bitrate, 2, stage.loop.host_time_s, period_s=stage.loop.period_s)
    return b.latency_s[0], b.latency_s[1]


# ---------------------------------------------------------------------------- validation


def resolve_bus_kwargs(stage: StageConfig, args: Any) -> dict[str, Any]:
    """The python-can kwargs without --sim: command line > stage config ``bus:`` >
    python-can's own config (~/.canrc, CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE)."""
    import can
    import can.util

    b = stage.bus
    given: dict[str, Any] = {}
    for key in ("interface", "channel", "bitrate", "host", "port"):
        v = getattr(b, key)
        if v is not None:
            given[key] = v
    given.update(b.kwargs)
    for key in ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing"):
        if key in vars(args):
            given[key] = getattr(args, key)
    given.update(getattr(args, "bus_kwargs", None) or {})
    try:
        cfg = dict(can.util.load_config(config=given))
    except (can.CanInterfaceNotImplementedError, ValueError, TypeError) as exc:
        if given.get("interface") is None:
            raise ConfigError("bus", "bus.interface",
                              "no CAN interface configured: use --sim for the simulator, or "
                              "-i/--interface, bus.interface in the stage config, or "
                              "CAN_INTERFACE") from None
        raise ConfigError("bus", "bus", str(exc)) from None
    if cfg.get("interface") == "socketcand":
        for key in ("host", "port", "channel"):
            if cfg.get(key) is None:
                raise ConfigError("bus", f"bus.{key}", "interface socketcand needs host, port "
                                  "and channel (bus.host/bus.port/bus.channel or --bus-kwargs)")
        cfg.setdefault("tcp_tune", True)
    return {k: v for k, v in cfg.items() if v is not None}


def _default_out(exp: str, controller: str) -> Path:
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{stamp}-{exp}-{controller}"


#: The file whose exclusive creation claims a run folder (written in full at the start).
_CLAIM = "config.yaml"


def claim_run_folder(out: Path, default: bool) -> Path:
    """Create the run folder for this run alone: ``mkdir`` without ``exist_ok``, or - for an
    empty folder the user made - the exclusive creation of its config.yaml. Two runs given
    the same ``--out`` cannot both get it; a default name taken in the same second gets a
    ``-2``, ``-3``, ... suffix."""
    base = out
    for n in range(2, 1000):
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            try:
                out.mkdir()
            except FileExistsError:
                if not out.is_dir() or any(p.name != _CLAIM for p in out.iterdir()):
                    raise
            with open(out / _CLAIM, "x", encoding="utf-8"):
                pass
            return out
        except FileExistsError:
            if not default:
                raise ConfigError("--out", str(base), "exists and is not an empty folder (or "
                                  "another run has just claimed it): a run folder is never "
                                  "overwritten or shared") from None
            out = base.with_name(f"{base.name}-{n}")
        except OSError as exc:
            raise ConfigError("--out", str(base), f"cannot create the run folder: "
                              f"{_os_error_text(exc)}") from None
    raise ConfigError("--out", str(base), "no free run folder name")


def prepare(args: Any) -> RunPlan:
    """Validate every input; :class:`ConfigError` (exit 2) before anything is started."""
    from pumhil.controllers.assembly import build_controller

    stage = load_stage(args.stage, args.overrides)
    exp = load_experiment(args.experiment, stage.limits)
    try:
        ctrl = build_controller(args.controller, stage)
    except ValueError as exc:
        raise ConfigError("--controller", args.controller, str(exc)) from None
    if args.duration is not None and not (args.duration > 0):
        raise ConfigError("--duration", str(args.duration), "must be > 0 s")
    if args.lockstep and not args.sim:
        raise ConfigError("--lockstep", "", "lockstep is for the simulator only: add --sim")
    bus_kwargs = None
    bitrate = float(stage.bus.bitrate or 1_000_000)
    if not args.sim:
        bus_kwargs = resolve_bus_kwargs(stage, args)
        if bus_kwargs.get("bitrate"):
            bitrate = float(bus_kwargs["bitrate"])
    sim_args = sim_fault_args(args, stage.simulation.truth)
    from pumhil.ops.simproc import sim_socketcan_channel

    sim_channel = sim_socketcan_channel(args)
    host_faults = tuple(getattr(args, "host_fault", None) or ())
    if host_faults:
        from pumhil.ops.faultbus import HostFaultError, parse_host_faults

        try:
            parse_host_faults(list(host_faults))
        except HostFaultError as exc:
            raise ConfigError("--host-fault", "", str(exc)) from None
    if not args.sim and bus_kwargs is not None:
        probe_bus(bus_kwargs, bus_source(stage, args))
    out = claim_run_folder(Path(args.out) if args.out else _default_out(exp.name, args.controller),
                           default=not args.out)
    return RunPlan(stage=stage, experiment=exp, controller=args.controller,
                   telemetry_names=tuple(ctrl.telemetry_names()), sim=args.sim,
                   lockstep=args.lockstep, duration_s=args.duration, out_dir=out,
                   bus_kwargs=bus_kwargs, bitrate=bitrate, dashboard=not args.no_dashboard,
                   quiet=getattr(args, "quiet", False), sim_args=sim_args,
                   host_faults=host_faults, sim_channel=sim_channel)


def bus_source(stage: StageConfig, args: Any) -> str:
    """Where the bus settings of a run came from, for messages."""
    from pumhil.config import DEFAULT_STAGE

    if any(k in vars(args) for k in ("interface", "channel", "bitrate")) \
            or getattr(args, "bus_kwargs", None):
        return "command line (-i/-c/-b/--bus-kwargs)"
    if stage.bus.interface is not None:
        return str(args.stage) if getattr(args, "stage", None) else str(DEFAULT_STAGE)
    return "python-can config (~/.canrc, CAN_INTERFACE, CAN_CHANNEL)"


def sim_fault_args(args: Any, truth: str | None = None) -> tuple[str, ...]:
    """``--sim-fault``/``--sim-faults`` as flags of ``python -m firmware_sim``, validated by the
    simulator itself with the ``truth`` file (``--check``: it parses them and exits) - pumhil
    never imports it. A bad truth file is blamed on ``simulation.truth``."""
    from pumhil.ops.simproc import SimulatorError, check_sim_inputs, input_error

    faults = list(getattr(args, "sim_fault", None) or ())
    ffile = getattr(args, "sim_faults", None)
    key = "--sim-fault" if faults else "--sim-faults"
    if (faults or ffile) and not args.sim:
        raise ConfigError(key, faults[0] if faults else str(ffile),
                          "fault injection is the simulator's: add --sim")
    out: list[str] = []
    if ffile:  # the simulator reads it (a missing file, a FIFO...: its message)
        out += ["--faults", str(Path(ffile).resolve())]
    for f in faults:
        out += ["--fault", f]
    if not args.sim or not (out or truth):
        return ()
    try:
        check_sim_inputs(out + (["--truth", truth] if truth else []))
    except SimulatorError as exc:
        raise input_error(exc, key) from None
    return tuple(out)


def probe_bus(bus_kwargs: dict[str, Any], source: str) -> None:
    """Open the configured bus once and close it: a bus that cannot be opened (no such
    interface or channel, nothing listening at a socketcand address) is a bad input, reported
    before anything starts. Opening sends no frame."""
    import socket

    from pumhil.rt.drives import open_bus

    shown = " ".join(f"{k}={v}" for k, v in bus_kwargs.items()
                     if k in ("interface", "inner_interface", "channel", "host", "port"))
    inner = bus_kwargs.get("inner_interface") or bus_kwargs.get("interface")
    if inner == "socketcand" and bus_kwargs.get("host") and bus_kwargs.get("port"):
        # python-can's socketcand client retries a refused connection for 10 s: ask first
        try:
            socket.create_connection((bus_kwargs["host"], int(bus_kwargs["port"])), 2.0).close()
        except OSError as exc:
            raise ConfigError(source, "bus", f"cannot open the CAN bus ({shown}): no "
                              f"socketcand server there ({exc.strerror or exc})") from None
    try:
        bus = open_bus(bus_kwargs)
    except Exception as exc:  # noqa: BLE001 - any backend's error: the bus is not there
        raise ConfigError(source, "bus", f"cannot open the CAN bus ({shown}): "
                          f"{type(exc).__name__}: {exc}") from None
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001
        pass


# ---------------------------------------------------------------------------- the run


#: The nice value of pumhil's own threads during a real-time run (see _make_way).
_OWN_NICE = 10


def _set_threads(cpus: set[int], nice: int) -> None:
    """CPU affinity and nice value of every thread of this process (on Linux both are per
    thread; threads started later inherit the starting thread's)."""
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setaffinity(int(tid), cpus)
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except OSError:
            pass  # a thread that just ended, or a nice value only root may lower again


def _make_way(cpu: int | None) -> tuple[set[int], int] | None:
    """Make way for the loop: every thread of this process (CSV writer, trace logger, the
    dashboard process started after this) off the loop's CPU, at nice 10. Without SCHED_FIFO
    the scheduler would otherwise share the loop's CPU between them and the spinning loop;
    niced, they still get a share under load (the records ring holds 16 s), where SCHED_IDLE
    would starve them behind any busy process. Needs no privilege. Returns what to restore
    afterwards (None: nothing changed)."""
    try:
        cpus = set(os.sched_getaffinity(0))
        nice = os.getpriority(os.PRIO_PROCESS, 0)
    except (AttributeError, OSError):
        return None
    loop_cpu = max(cpus) if cpu is None else cpu
    others = cpus - {loop_cpu}
    if not others or loop_cpu not in cpus:
        return None
    _set_threads(others, max(nice, _OWN_NICE))
    return cpus, nice


# ---------------------------------------------------------------------------- signals, output

#: The signals that stop a run safely, from the start of ``pumhil run`` to its last line.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)
#: How long the loop gets for its stop sequence (0 V, disable, NMT stop) once asked, before
#: it is sent SIGTERM, and SIGKILL only after that: a loop that ignores both is broken, and
#: the drives' command watchdog is then the backstop.
STOP_GRACE_S = 5.0


class Interrupted(Exception):
    """A stop signal while the inputs were being validated: nothing was started."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopSignals:
    """The stop signals' handlers of one ``pumhil run``. Until :meth:`arm` a signal raises
    :class:`Interrupted` (validation only, nothing to stop). Armed, a signal is recorded and
    passed to the loop through the parent link: a handler that raised could break off the
    stop sequence itself."""

    def __init__(self) -> None:
        self.received: list[int] = []
        self._link: ParentLink | None = None
        self._armed = False
        self._prev: dict[int, Any] = {}
        self._wake_r = self._wake_w = -1
        self._prev_wake = -1

    def install(self) -> StopSignals:
        for sig in STOP_SIGNALS:
            self._prev[sig] = signal.signal(sig, self._on_signal)
        # Python runs a handler in the main thread only; a signal the kernel hands to another
        # thread (the trace logger's, say) would wait for the main thread's next wake-up. The
        # wake-up fd makes that immediate: the supervision waits on it (:attr:`wakeup_fd`).
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._prev_wake = signal.set_wakeup_fd(self._wake_w, warn_on_full_buffer=False)
        return self

    @property
    def wakeup_fd(self) -> int:
        return self._wake_r

    def drain_wakeup(self) -> None:
        try:
            while os.read(self._wake_r, 64):
                pass
        except OSError:
            pass

    def restore(self) -> None:
        for sig, handler in self._prev.items():
            signal.signal(sig, handler)
        self._prev.clear()
        if self._wake_w >= 0:
            signal.set_wakeup_fd(self._prev_wake)
            os.close(self._wake_r)
            os.close(self._wake_w)
            self._wake_r = self._wake_w = -1

    def arm(self) -> None:
        self._armed = True

    @contextlib.contextmanager
    def spawning(self) -> Iterator[None]:
        """Around the start of a child process: the child inherits the stop signals ignored
        (until it installs its own handlers, a Ctrl-C to the terminal's group would kill its
        interpreter start-up with a traceback), while here they are blocked, not lost: Linux
        keeps a blocked signal pending even when ignored, and it is delivered to this run's
        handler once the block ends."""
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        saved = {sig: signal.signal(sig, signal.SIG_IGN) for sig in STOP_SIGNALS}
        try:
            yield
        finally:
            for sig, handler in saved.items():
                signal.signal(sig, handler)
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)

    def attach(self, link: ParentLink) -> None:
        """From now on signals reach the loop; one received before is passed on at once."""
        self._link = link
        if self.received:
            link.request_stop(encode_request(Reason.OPERATOR, self.received[0]))

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.received.append(signum)
        if not self._armed:
            raise Interrupted(signum)
        if self._link is not None:
            self._link.request_stop(encode_request(Reason.OPERATOR, signum))


class Output:
    """The run's lines on stdout and stderr. A failed write to stdout (a closed pipe, a full
    disk, a hung-up terminal) must not raise into the run: it is recorded in :attr:`failed`
    and the run stops safely; stdout then goes to /dev/null so that the interpreter's last
    flush cannot fail either."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.failed: str | None = None

    def say(self, msg: str) -> None:
        if self.quiet or self.failed:
            return
        try:
            print(msg, flush=True)
        except (OSError, ValueError) as exc:
            self.failed = f"stdout: {_os_error_text(exc)}"
            _silence(sys.stdout)

    @staticmethod
    def warn(msg: str) -> None:
        try:
            print(f"pumhil: {msg}", file=sys.stderr, flush=True)
        except (OSError, ValueError):
            _silence(sys.stderr)


def _os_error_text(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror} (errno {exc.errno})"
    return first_line(exc)


def _silence(stream: Any) -> None:
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, stream.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):
        pass


def _progress_line(s: dict, t_wall: float) -> str:
    from pumhil.rt.snapshot import PHASES

    ph = PHASES[int(s["phase"])] if 0 <= int(s["phase"]) < len(PHASES) else "?"
    t = s["t_s"]
    t_txt = f"t={t:6.3f} s" if t == t else "t=   -   "

    def num(v: float, fmt: str) -> str:
        return format(v, fmt) if v == v else "-"

    return (f"[{t_wall:6.1f} s] {ph:10s} {t_txt}  x {num(s['pos_x_mm'], '+.4f')} mm "
            f"(err {num(s['err_x_um'], '+.1f')} um)  y {num(s['pos_y_mm'], '+.4f')} mm "
            f"(err {num(s['err_y_um'], '+.1f')} um)  u {num(s['u_x_v'], '+.3f')}/"
            f"{num(s['u_y_v'], '+.3f')} V  late max {num(s['lateness_max_us'], '.0f')} us  "
            f"host max {num(s['host_max_us'], '.0f')} us  overruns {int(s['overruns'])}  "
            f"missing {int(s['missing_samples'])}  dropped {int(s['records_dropped'])}")


def execute(plan: RunPlan, signals: StopSignals | None = None) -> int:
    """Run a validated plan; returns the exit code. Whatever ends it - the experiment, a
    trip, a signal, an error of this process - the loop is asked to stop first and its stop
    sequence runs before anything is torn down."""
    own = signals is None
    if signals is None:
        signals = StopSignals().install()
    signals.arm()
    run = _Run(plan, signals)
    try:
        run.start()
        run.monitor()
    except _Abort:
        pass
    except BaseException as exc:  # noqa: BLE001 - any failure of ours: stop the loop first
        run.host_failure("pumhil run failed", exc)
    finally:
        try:
            run.stop_loop()
        finally:
            code = run.finish()
            if own:
                signals.restore()
    return code


class _Abort(Exception):
    """The run ends before the loop started (the simulator failed, a stop signal)."""


class _Run:
    """One run's processes and files, from start to the last line (see the module doc)."""

    def __init__(self, plan: RunPlan, signals: StopSignals):
        self.plan = plan
        self.signals = signals
        self.out = Output(plan.quiet)
        self.mode = ("simulator, lockstep" if plan.lockstep
                     else ("simulator" if plan.sim else "bus"))
        self.proc: Any = None
        self.conn: Any = None
        self.link: ParentLink | None = None
        self.beater: Beater | None = None
        self.sim: Any = None
        self.rec_ring: Any = None
        self.snap_ring: Any = None
        self.recorder: Any = None
        self.recorder_ok = True
        self.trace: Any = None
        self.made_way: tuple[set[int], int] | None = None
        self.dash: Any = None
        self.result: dict | None = None
        self.host_error: str | None = None
        self.log: list[str] = []     # the run folder's run.log: full error texts
        self.t0 = time.monotonic()

    # ------------------------------------------------------------------ failures
    def host_failure(self, what: str, exc: BaseException | None = None) -> None:
        """A failure on pumhil's side: recorded, and the loop asked to stop (exit 5)."""
        import traceback

        text = what if exc is None else f"{what}: {_os_error_text(exc)}"
        if self.host_error is None:
            self.host_error = text
        if exc is not None:
            self.log.append(f"{text}\n" + "".join(traceback.format_exception(exc)))
        else:
            self.log.append(text)
        if self.link is not None:
            self.link.request_stop(encode_request(Reason.HOST_FAILURE))

    # ------------------------------------------------------------------ start
    def start(self) -> None:
        plan = self.plan
        _write_config(plan, self.mode)
        bus_kwargs = self._start_simulator() if plan.sim else plan.bus_kwargs
        if self.signals.received:
            raise _Abort
        if self.out.failed:  # nobody could see this run: it does not start
            self.host_failure(self.out.failed)
            raise _Abort
        assert bus_kwargs is not None
        self._start_recording(bus_kwargs)
        self._start_loop(bus_kwargs)

    def _start_simulator(self) -> dict:
        from pumhil.ops.simproc import Simulator, SimulatorError

        plan, lc = self.plan, self.plan.stage.loop
        cpus = sorted(os.sched_getaffinity(0))
        loop_cpu = lc.cpu if lc.cpu is not None else cpus[-1]
        others = {c for c in cpus if c != loop_cpu} or None
        truth = plan.stage.simulation.truth
        self.sim = Simulator(lockstep=plan.lockstep,
                             node_ids=(plan.stage.axes.x.node_id, plan.stage.axes.y.node_id),
                             host_time_s=lc.host_time_s, log_path=plan.out_dir / "sim.log",
                             config_dir=plan.out_dir,
                             realtime_priority=(lc.priority - 1 if lc.sim_realtime and lc.realtime
                                                and lc.priority > 1 else None),
                             cpus=others if lc.realtime else None, seed=plan.stage.simulation.seed,
                             extra_args=(["--truth", truth] if truth else []) + list(plan.sim_args),
                             socketcan_channel=plan.sim_channel)
        try:
            bus_kwargs = self.sim.start()
        except SimulatorError as exc:
            self.out.warn(f"error: {first_line(exc)}")
            self.log.append(str(exc))
            self.result = {"exit_code": EXIT_BUS_FAILURE, "status": "fault",
                           "stop": {"reason": "bus_lost", "text": first_line(exc)}}
            raise _Abort from None
        self.out.say(f"pumhil: simulator pid {self.sim.pid} "
                     f"({'lockstep' if plan.lockstep else 'real time'}), python-can: "
                     + " ".join(f"{k}={v}" for k, v in bus_kwargs.items()))
        return bus_kwargs

    def _start_recording(self, bus_kwargs: dict) -> None:
        from pumhil.ops.recorder import Recorder, RunningMetrics, TraceLogger
        from pumhil.rt.records import record_columns
        from pumhil.rt.ring import ShmRing
        from pumhil.rt.snapshot import FIELDS, SNAPSHOT_ROWS

        plan, lc, ev = self.plan, self.plan.stage.loop, self.plan.experiment.evaluation
        columns = record_columns(plan.telemetry_names)
        self.rec_ring = ShmRing.create(len(columns), lc.record_ring_rows, "records")
        self.snap_ring = ShmRing.create(len(FIELDS), SNAPSHOT_ROWS, "snapshot")
        (plan.out_dir / "snapshot.json").write_text(json.dumps(
            {"shm": self.snap_ring.name, "fields": list(FIELDS)}) + "\n")
        self.recorder = Recorder(plan.out_dir / "records.csv", columns, self.rec_ring,
                                 lc.flush_interval_s,
                                 RunningMetrics(columns, ev.start_s, ev.end_s))
        try:
            self.trace = TraceLogger(bus_kwargs, plan.out_dir / "trace.log")
        except Exception as exc:  # noqa: BLE001 - the trace is a diagnostic, not the run
            self.out.warn(f"warning: no trace.log ({first_line(exc)})")

    def _start_loop(self, bus_kwargs: dict) -> None:

        from pumhil.ops import dashboard as dash_mod
        from pumhil.rt import loop as loop_mod

        plan, lc = self.plan, self.plan.stage.loop
        loop_bus = bus_kwargs
        if plan.host_faults:
            from pumhil.ops.faultbus import wrap_bus_kwargs

            loop_bus = wrap_bus_kwargs(bus_kwargs, plan.host_faults, plan.stage.simulation.seed)
        ctx = mp.get_context("spawn")
        self.link = ParentLink.create(ctx)
        spec = loop_mod.LoopSpec(stage=plan.stage, experiment=plan.experiment,
                                 controller=plan.controller, bus_kwargs=loop_bus,
                                 record_ring=self.rec_ring.name, snapshot_ring=self.snap_ring.name,
                                 lockstep=plan.lockstep, duration_s=plan.duration_s,
                                 parent=self.link)
        r_conn, w_conn = ctx.Pipe(duplex=False)
        self.conn = r_conn
        self.proc = ctx.Process(target=loop_mod.process_main, args=(spec, w_conn),
                                name="pumhil-loop")
        self.t0 = time.monotonic()
        with self.signals.spawning():
            self.proc.start()
            self.signals.attach(self.link)
        w_conn.close()
        if lc.realtime and not plan.lockstep:
            self.made_way = _make_way(lc.cpu)
        self.beater = Beater(self.link, wakeup_fd=self.signals.wakeup_fd,  # off the loop's CPU
                             stop_code=int(Reason.OPERATOR)).start()
        self.out.say(f"pumhil: {plan.experiment.name} with {plan.controller} ({self.mode}), "
                     f"loop pid {self.proc.pid}, folder {plan.out_dir}")
        self.dash = dash_mod.maybe_start(plan, self.snap_ring.name, self.proc.pid)

    # ------------------------------------------------------------------ while it runs
    def _tend(self) -> None:
        """One beat of supervision: the link's heartbeat, the CSV, the loop's result."""
        if self.beater is not None:
            self.beater.progress()
        elif self.link is not None:
            self.link.beat()
        if self.recorder_ok:
            try:
                self.recorder.poll()
            except Exception as exc:  # noqa: BLE001 - a full disk, or a bug: the CSV stops
                self.recorder_ok = False
                self.host_failure(f"cannot write {self.plan.out_dir / 'records.csv'}", exc)
        if self.out.failed and self.host_error is None:
            self.host_failure(self.out.failed)
        if self.result is None and self.conn.poll(0):
            try:
                self.result = self.conn.recv()
            except (EOFError, OSError):
                pass

    def monitor(self) -> None:
        from pumhil.rt.snapshot import FIELDS

        next_line = self.t0 + 1.0
        while True:
            self._tend()
            if self.proc.exitcode is not None:
                return
            now = time.monotonic()
            if self.dash is None and now >= next_line:
                row = self.snap_ring.latest()
                if row is not None:
                    self.out.say(_progress_line(dict(zip(FIELDS, row.tolist())), now - self.t0))
                next_line = max(next_line + 1.0, now)
            self._wait(0.02)

    def _wait(self, timeout_s: float) -> None:
        """Until the loop exits, a signal arrives, or ``timeout_s``."""
        from multiprocessing.connection import wait

        fds = [self.proc.sentinel]
        if self.signals.wakeup_fd >= 0:
            fds.append(self.signals.wakeup_fd)
        if wait(fds, timeout_s):
            self.signals.drain_wakeup()

    def stop_loop(self) -> None:
        """Make sure the loop has ended, by its own stop sequence whenever it can."""
        proc = self.proc
        if proc is None or proc.pid is None or proc.exitcode is not None:
            return
        assert self.link is not None
        if self.host_error is None and not self.signals.received:
            self.host_error = "pumhil run ended before its loop"
        self.link.request_stop(encode_request(Reason.HOST_FAILURE))
        end = time.monotonic() + STOP_GRACE_S
        while proc.exitcode is None and time.monotonic() < end:
            try:
                self._tend()
            except Exception as exc:  # noqa: BLE001 - keep waiting for the loop's stop
                self.log.append(f"while stopping: {first_line(exc)}")
            proc.join(0.02)
        for sig, wait_s in ((signal.SIGTERM, 2.0), (signal.SIGKILL, 2.0)):
            if proc.exitcode is not None:
                return
            self.log.append(f"the loop did not stop within {STOP_GRACE_S:g} s of the request: "
                            f"{signal.Signals(sig).name}")
            try:
                os.kill(proc.pid, sig)
            except ProcessLookupError:
                return
            proc.join(wait_s)

    # ------------------------------------------------------------------ the end
    def finish(self) -> int:
        """Everything that can still be written is; returns the exit code. Each step runs
        whatever failed before it."""
        if self.beater is not None:
            self.beater.stop()
        if self.made_way is not None:
            _set_threads(*self.made_way)
        for step in (self._collect_result, self._stop_helpers):
            try:
                step()
            except Exception as exc:  # noqa: BLE001 - the next step still runs
                self.host_failure(f"pumhil run failed while finishing ({step.__name__})", exc)
        try:
            doc = self._metrics()
        except Exception as exc:  # noqa: BLE001
            self.host_failure("pumhil run failed computing the metrics", exc)
            doc = _metrics_without_records(self.result or {}, EXIT_HOST_FAILURE)
        try:
            self._write_files(doc)
        except Exception as exc:  # noqa: BLE001
            self.host_failure("pumhil run failed writing the run folder", exc)
            self.out.warn(f"error: {self.host_error}")
        code = doc.get("exit_code")
        exit_code = EXIT_HOST_FAILURE if code is None else int(code)
        if self.signals.received and exit_code == EXIT_OK:
            exit_code = EXIT_OPERATOR_STOP
        return exit_code

    def _collect_result(self) -> None:
        if self.result is None and self.conn is not None and self.conn.poll(0.5):
            try:
                self.result = self.conn.recv()
            except (EOFError, OSError):
                pass
        if self.result is None:
            stopped = bool(self.signals.received)
            if self.proc is None:
                text = "stopped before the loop started" if stopped else (self.host_error or "")
                reason = "operator" if stopped else "host_failure"
            else:
                text = f"the loop process ended (exit {self.proc.exitcode}) without a result"
                reason = "operator" if stopped else "internal_error"
            code = (EXIT_OPERATOR_STOP if stopped
                    else EXIT_HOST_FAILURE if self.host_error else EXIT_BUS_FAILURE)
            self.result = {"exit_code": code, "status": "stopped" if stopped else "fault",
                           "stop": {"reason": reason, "code": int(Reason[reason.upper()]),
                                    "text": text, "exit_code": code}}
        stop = self.result.get("stop") or {}
        if stop.get("reason") == Reason.HOST_FAILURE.label and self.host_error:
            stop["text"] = self.host_error  # the loop knows only that it was asked
        for key in ("error", "error_detail"):
            if self.result.get(key):
                self.log.append(f"loop {key}: {self.result[key]}")

    def _stop_helpers(self) -> None:
        if self.trace is not None:
            time.sleep(0.05)  # the last frames of the loop reach the trace connection
            try:
                self.trace.stop()
            except Exception as exc:  # noqa: BLE001
                self.out.warn(f"warning: trace.log: {first_line(exc)}")
        if self.sim is not None:
            self.sim.stop()
        if self.recorder is not None:
            try:
                if self.recorder_ok:
                    self.recorder.close()
            except Exception as exc:  # noqa: BLE001
                self.recorder_ok = False
                self.host_failure(f"cannot write {self.plan.out_dir / 'records.csv'}", exc)

    def _metrics(self) -> dict:
        from pumhil.ops.recorder import compute_metrics

        plan, lc, ev = self.plan, self.plan.stage.loop, self.plan.experiment.evaluation
        result = self.result or {}
        exit_code = int(result.get("exit_code", EXIT_BUS_FAILURE))
        if self.recorder is not None:
            doc = compute_metrics(
                None, None, running=self.recorder.running, evaluation_start_s=ev.start_s,
                evaluation_end_s=ev.end_s, loop_result=result,
                records_written=self.recorder.written, records_dropped=self.recorder.dropped,
                lockstep=plan.lockstep, bitrate=plan.bitrate, period_s=lc.period_s,
                host_time_s=lc.host_time_s, exit_code=exit_code)
        else:
            doc = _metrics_without_records(result, exit_code)
        doc.update(mode=self.mode, experiment=plan.experiment.name, controller=plan.controller)
        if self.host_error:
            doc["host_error"] = self.host_error
        if self.sim is not None and self.sim.stats_line:
            doc["simulator"] = self.sim.stats_line
        return doc

    def _write_files(self, doc: dict) -> None:
        from pumhil.ops.recorder import summary_text, write_json

        plan, out_dir = self.plan, self.plan.out_dir
        name, ctrl = plan.experiment.name, plan.controller
        text = (summary_text(doc, experiment=name, controller=ctrl, run_dir=out_dir,
                             mode=self.mode) if self.recorder is not None
                else f"pumhil run: {name} with {ctrl}: {doc.get('stop_reason')}\n")
        failed = []
        for fname, write in (("metrics.json", lambda p: write_json(p, doc)),
                             ("summary.txt", lambda p: p.write_text(text)),
                             ("run.log", lambda p: p.write_text("\n".join(self.log) + "\n")
                              if self.log else None)):
            try:
                write(out_dir / fname)
            except OSError as exc:
                failed.append(f"{fname} ({_os_error_text(exc)})")
        if self.dash is not None:
            self.dash.finish(doc)  # its final frame and state line, before the summary
        self._close_shared()
        if self.recorder is not None:
            self.out.say(text.rstrip("\n"))
            if doc["records"]["dropped"]:
                self.out.warn(f"warning: {doc['records']['dropped']} records dropped "
                              f"(the CSV writer fell behind)")
        if failed:
            self.out.warn(f"error: could not write {', '.join(failed)} in {out_dir}")
        if doc.get("stop_reason") and int(doc["exit_code"]) != EXIT_OK:
            self.out.warn(f"{doc['status']}: {doc['stop_reason']}")

    def _close_shared(self) -> None:
        for ring in (self.rec_ring, self.snap_ring):
            if ring is not None:
                ring.close()


def _write_config(plan: RunPlan, mode: str) -> None:
    exp = plan.experiment
    (plan.out_dir / "config.yaml").write_text(yaml.safe_dump(
        {"mode": mode, "controller": plan.controller, "duration_s": plan.duration_s,
         "experiment": {"name": exp.name, "source": exp.source, **to_plain(exp)},
         "stage": to_plain(plan.stage)}, sort_keys=False))


def _metrics_without_records(result: dict, exit_code: int) -> dict:
    stop = result.get("stop")
    return {"x": {"rms_um": None, "max_um": None}, "y": {"rms_um": None, "max_um": None},
            "ae_um": None, "timing": {}, "bus": {}, "records": {"written": 0, "dropped": 0},
            "status": result.get("status", "fault"),
            "stop_reason": None if not stop else f"{stop.get('reason')}: {stop.get('text')}",
            "stop": stop, "drives_disabled_confirmed": False, "exit_code": exit_code}
