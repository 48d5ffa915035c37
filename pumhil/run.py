"""``pumhil run``: one experiment at 1 kHz over the CAN bus, leaving a run folder.

Processes::

    pumhil run (this, the parent)         records.csv, trace.log, metrics.json, progress lines
      |-- pumhil-loop (spawned)           pumhil/loop.py: the 1 kHz loop and nothing else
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

import datetime as _dt
import json
import multiprocessing as mp
import os
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from pumhil.config import Experiment, StageConfig, load_experiment, load_stage
from pumhil.schema import ConfigError, to_plain

__all__ = ["RunPlan", "prepare", "execute", "resolve_bus_kwargs", "lockstep_latency_s"]

EXIT_OK, EXIT_BAD_INPUT, EXIT_SAFETY_STOP, EXIT_BUS_FAILURE, EXIT_OPERATOR_STOP = 0, 2, 3, 4, 130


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
    #: host-side fault injection: the loop's bus wrapped in pumhil.faultbus with these specs
    host_faults: tuple[str, ...] = ()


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
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{stamp}-{exp}-{controller}"


def prepare(args: Any) -> RunPlan:
    """Validate every input; :class:`ConfigError` (exit 2) before anything is started."""
    from pumhil.assembly import build_controller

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
    sim_args = sim_fault_args(args)
    host_faults = tuple(getattr(args, "host_fault", None) or ())
    if host_faults:
        from pumhil.faultbus import HostFaultError, parse_host_faults

        try:
            parse_host_faults(list(host_faults))
        except HostFaultError as exc:
            raise ConfigError("--host-fault", "", str(exc)) from None
    if not args.sim and bus_kwargs is not None:
        probe_bus(bus_kwargs, bus_source(stage, args))
    out = Path(args.out) if args.out else _default_out(exp.name, args.controller)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError("--out", str(out), "exists and is not an empty folder: a run "
                          "folder is never overwritten")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError("--out", str(out), f"cannot create the run folder: {exc}") from None
    return RunPlan(stage=stage, experiment=exp, controller=args.controller,
                   telemetry_names=tuple(ctrl.telemetry_names()), sim=args.sim,
                   lockstep=args.lockstep, duration_s=args.duration, out_dir=out,
                   bus_kwargs=bus_kwargs, bitrate=bitrate, dashboard=not args.no_dashboard,
                   quiet=getattr(args, "quiet", False), sim_args=sim_args,
                   host_faults=host_faults)


def bus_source(stage: StageConfig, args: Any) -> str:
    """Where the bus settings of a run came from, for messages."""
    from pumhil.config import DEFAULT_STAGE

    if any(k in vars(args) for k in ("interface", "channel", "bitrate")) \
            or getattr(args, "bus_kwargs", None):
        return "command line (-i/-c/-b/--bus-kwargs)"
    if stage.bus.interface is not None:
        return str(args.stage) if getattr(args, "stage", None) else str(DEFAULT_STAGE)
    return "python-can config (~/.canrc, CAN_INTERFACE, CAN_CHANNEL)"


def sim_fault_args(args: Any) -> tuple[str, ...]:
    """``--sim-fault``/``--sim-faults`` as flags of ``python -m firmware_sim``, validated by the
    simulator itself (``--check``: it parses them and exits) - pumhil never imports it."""
    faults = list(getattr(args, "sim_fault", None) or ())
    ffile = getattr(args, "sim_faults", None)
    if not faults and not ffile:
        return ()
    key = "--sim-fault" if faults else "--sim-faults"
    if not args.sim:
        raise ConfigError(key, faults[0] if faults else ffile,
                          "fault injection is the simulator's: add --sim")
    out: list[str] = []
    if ffile:
        if not Path(ffile).is_file():
            raise ConfigError("--sim-faults", ffile, "file not found")
        out += ["--faults", str(Path(ffile).resolve())]
    for f in faults:
        out += ["--fault", f]
    import subprocess

    r = subprocess.run([sys.executable, "-m", "firmware_sim", "--check", *out],
                       capture_output=True, text=True, timeout=60)
    if r.returncode != 0:
        msg = (r.stderr.strip() or r.stdout.strip()).removeprefix("firmware_sim: ")
        raise ConfigError(key, "", msg)
    return tuple(out)


def probe_bus(bus_kwargs: dict[str, Any], source: str) -> None:
    """Open the configured bus once and close it: a bus that cannot be opened (no such
    interface or channel, nothing listening at a socketcand address) is a bad input, reported
    before anything starts. Opening sends no frame."""
    import socket

    from pumhil.drives import open_bus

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


def _say(msg: str, quiet: bool = False) -> None:
    if not quiet:
        print(msg, flush=True)


def _progress_line(s: dict, t_wall: float) -> str:
    from pumhil.snapshot import PHASES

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


def execute(plan: RunPlan) -> int:
    from pumhil import loop as loop_mod
    from pumhil.recorder import (Recorder, RunningMetrics, TraceLogger, compute_metrics, summary_text,
                                 write_json)
    from pumhil.records import record_columns
    from pumhil.ring import ShmRing
    from pumhil.simproc import Simulator, SimulatorError
    from pumhil.snapshot import FIELDS, SNAPSHOT_ROWS

    stage, exp, out, q = plan.stage, plan.experiment, plan.out_dir, plan.quiet
    lc = stage.loop
    mode = "simulator, lockstep" if plan.lockstep else ("simulator" if plan.sim else "bus")
    (out / "config.yaml").write_text(yaml.safe_dump(
        {"mode": mode, "controller": plan.controller, "duration_s": plan.duration_s,
         "experiment": {"name": exp.name, "source": exp.source, **to_plain(exp)},
         "stage": to_plain(stage)}, sort_keys=False))

    stop_signals: list[int] = []
    proc = None
    sim = None
    rec_ring = snap_ring = None
    recorder = None
    trace = None
    made_way = None  # this process's CPUs and nice value before it made way for the loop
    dash = None  # the live dashboard (pumhil/dashboard.py), on a terminal only
    result: dict | None = None
    exit_code = EXIT_BUS_FAILURE
    prev_handlers = {}

    def on_signal(signum, frame):
        stop_signals.append(signum)
        if proc is not None and proc.pid is not None and proc.exitcode is None:
            try:
                os.kill(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    for sig in (signal.SIGINT, signal.SIGTERM):
        prev_handlers[sig] = signal.signal(sig, on_signal)
    try:
        bus_kwargs = plan.bus_kwargs
        if plan.sim:
            cpus = sorted(os.sched_getaffinity(0))
            loop_cpu = lc.cpu if lc.cpu is not None else cpus[-1]
            others = {c for c in cpus if c != loop_cpu} or None
            sim = Simulator(lockstep=plan.lockstep, node_ids=(stage.axes.x.node_id,
                                                              stage.axes.y.node_id),
                            host_time_s=lc.host_time_s, log_path=out / "sim.log",
                            config_dir=out,
                            realtime_priority=(lc.priority - 1 if lc.sim_realtime and lc.realtime
                                               and lc.priority > 1 else None),
                            cpus=others if lc.realtime else None,
                            seed=stage.simulation.seed,
                            extra_args=(["--truth", stage.simulation.truth]
                                        if stage.simulation.truth else [])
                            + list(plan.sim_args))
            try:
                bus_kwargs = sim.start()
            except SimulatorError as exc:
                print(f"pumhil: error: {exc}", file=sys.stderr, flush=True)
                result = {"exit_code": EXIT_BUS_FAILURE, "status": "fault",
                          "stop": {"reason": "bus_lost", "text": str(exc)}}
                raise _Abort from None
            _say(f"pumhil: simulator pid {sim.pid} ({'lockstep' if plan.lockstep else 'real time'})"
                 f", python-can: " + " ".join(f"{k}={v}" for k, v in bus_kwargs.items()), q)
        if stop_signals:
            raise _Abort
        assert bus_kwargs is not None
        columns = record_columns(plan.telemetry_names)
        rec_ring = ShmRing.create(len(columns), lc.record_ring_rows)
        snap_ring = ShmRing.create(len(FIELDS), SNAPSHOT_ROWS)
        (out / "snapshot.json").write_text(json.dumps({"shm": snap_ring.name,
                                                       "fields": list(FIELDS)}) + "\n")
        recorder = Recorder(out / "records.csv", columns, rec_ring, lc.flush_interval_s,
                            RunningMetrics(columns, exp.evaluation.start_s, exp.evaluation.end_s))
        try:
            trace = TraceLogger(bus_kwargs, out / "trace.log")
        except Exception as exc:  # noqa: BLE001 - the trace is a diagnostic, not the run
            print(f"pumhil: warning: no trace.log ({exc})", file=sys.stderr, flush=True)
        loop_bus = bus_kwargs
        if plan.host_faults:
            from pumhil.faultbus import wrap_bus_kwargs

            loop_bus = wrap_bus_kwargs(bus_kwargs, plan.host_faults, stage.simulation.seed)
        spec = loop_mod.LoopSpec(stage=stage, experiment=exp, controller=plan.controller,
                                 bus_kwargs=loop_bus, record_ring=rec_ring.name,
                                 snapshot_ring=snap_ring.name, lockstep=plan.lockstep,
                                 duration_s=plan.duration_s)
        ctx = mp.get_context("spawn")
        r_conn, w_conn = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=loop_mod.process_main, args=(spec, w_conn), name="pumhil-loop")
        t0 = time.monotonic()
        proc.start()
        w_conn.close()
        if lc.realtime and not plan.lockstep:
            made_way = _make_way(lc.cpu)
        _say(f"pumhil: {exp.name} with {plan.controller} ({mode}), loop pid {proc.pid}, "
             f"folder {out}", q)
        from pumhil.snapshot import SnapshotReader  # noqa: F401 (the same layout)
        from pumhil import dashboard as dash_mod

        dash = dash_mod.maybe_start(plan, snap_ring.name, proc.pid)  # None: progress lines

        next_line = t0 + 1.0
        while True:
            recorder.poll()
            if r_conn.poll(0):
                try:
                    result = r_conn.recv()
                except (EOFError, OSError):
                    pass
            if proc.exitcode is not None:
                break
            now = time.monotonic()
            if dash is None and now >= next_line:
                row = snap_ring.latest()
                if row is not None:
                    _say(_progress_line(dict(zip(FIELDS, row.tolist())), now - t0), q)
                next_line += 1.0
                if next_line < now:
                    next_line = now + 1.0
            proc.join(0.02)
        if result is None and r_conn.poll(0.5):
            try:
                result = r_conn.recv()
            except (EOFError, OSError):
                pass
        if result is None:
            code = proc.exitcode
            result = {"exit_code": EXIT_OPERATOR_STOP if stop_signals else EXIT_BUS_FAILURE,
                      "status": "stopped" if stop_signals else "fault",
                      "stop": {"reason": "internal_error", "code": 17,
                               "text": f"the loop process ended (exit {code}) without a result",
                               "exit_code": EXIT_BUS_FAILURE}}
        exit_code = int(result.get("exit_code", EXIT_BUS_FAILURE))
    except _Abort:
        if result is None:
            result = {"exit_code": EXIT_OPERATOR_STOP, "status": "stopped",
                      "stop": {"reason": "operator", "text": "stopped before the loop started"}}
        exit_code = int(result["exit_code"])
    finally:
        if made_way is not None:
            _set_threads(*made_way)
        if proc is not None and proc.exitcode is None:
            proc.join(3.0)
            if proc.exitcode is None:
                proc.kill()
                proc.join(2.0)
        if trace is not None:
            time.sleep(0.05)  # the last frames of the loop reach the trace connection
            try:
                trace.stop()
            except Exception as exc:  # noqa: BLE001
                print(f"pumhil: warning: trace.log: {exc}", file=sys.stderr, flush=True)
        if sim is not None:
            sim.stop()
        try:
            if recorder is not None:
                recorder.close()
                doc = compute_metrics(
                    None, None, running=recorder.running, evaluation_start_s=exp.evaluation.start_s,
                    evaluation_end_s=exp.evaluation.end_s, loop_result=result or {},
                    records_written=recorder.written, records_dropped=recorder.dropped,
                    lockstep=plan.lockstep, bitrate=plan.bitrate, period_s=lc.period_s,
                    host_time_s=lc.host_time_s, exit_code=exit_code)
            else:
                doc = _metrics_without_records(result or {}, exit_code)
            doc["mode"] = mode
            doc["experiment"] = exp.name
            doc["controller"] = plan.controller
            if sim is not None and sim.stats_line:
                doc["simulator"] = sim.stats_line
            write_json(out / "metrics.json", doc)
            if dash is not None:
                dash.finish(doc)  # its final frame and state line, before the summary
                dash = None
            if recorder is not None:
                text = summary_text(doc, experiment=exp.name, controller=plan.controller,
                                    run_dir=out, mode=mode)
                (out / "summary.txt").write_text(text)
                _say(text.rstrip("\n"), q)
                if doc["records"]["dropped"]:
                    print(f"pumhil: warning: {doc['records']['dropped']} records dropped "
                          f"(the CSV writer fell behind)", file=sys.stderr, flush=True)
            else:
                (out / "summary.txt").write_text(f"pumhil run: {exp.name} with "
                                                 f"{plan.controller}: {doc.get('stop_reason')}\n")
            if doc.get("stop_reason") and exit_code != EXIT_OK:
                print(f"pumhil: {doc['status']}: {doc['stop_reason']}", file=sys.stderr,
                      flush=True)
        finally:
            if dash is not None:
                dash.close()
            for r in (rec_ring, snap_ring):
                if r is not None:
                    r.close()
            for sig, h in prev_handlers.items():
                signal.signal(sig, h)
    if stop_signals and exit_code == EXIT_OK:
        exit_code = EXIT_OPERATOR_STOP
    return exit_code


class _Abort(Exception):
    pass


def _metrics_without_records(result: dict, exit_code: int) -> dict:
    stop = result.get("stop")
    return {"x": {"rms_um": None, "max_um": None}, "y": {"rms_um": None, "max_um": None},
            "ae_um": None, "timing": {}, "bus": {}, "records": {"written": 0, "dropped": 0},
            "status": result.get("status", "fault"),
            "stop_reason": None if not stop else f"{stop.get('reason')}: {stop.get('text')}",
            "exit_code": exit_code}
