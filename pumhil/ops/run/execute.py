"""``pumhil run``'s execution: the processes and files of one validated :class:`RunPlan`.

Processes::

    pumhil run (this, the parent)         records.csv, trace.log, metrics.json, progress lines
      |-- pumhil-loop (spawned)           pumhil/rt/loop.py: the 1 kHz loop and nothing else
      |-- pumhil-records (spawned)        pumhil/ops/writer.py: the record ring into records.csv
      |-- python -m firmware_sim (--sim)  the simulated drives (its own session)

Order of events: the run folder's config.yaml, the simulator (``--sim``), the record and
snapshot rings, the CSV writer process, the trace logger, the loop process (its own session)
and the parent's beat thread. The writer drains the record ring into the CSV (flushed at least
every 100 ms); the parent prints one progress line per second from the snapshot ring, and passes stop signals
to the loop through the parent link (pumhil/rt/parentlink.py). Whatever ends the parent, the
loop is asked to stop first and its stop sequence runs. When the loop has exited:
metrics.json, summary.txt, the simulator stopped. The exit code is the loop's (0, 3, 4, 5, 130).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import signal
import time
from typing import TYPE_CHECKING, Any

import yaml

from pumhil.config.schema import to_plain
from pumhil.exitcodes import EXIT_BUS_FAILURE, EXIT_HOST_FAILURE, EXIT_OK, EXIT_OPERATOR_STOP
from pumhil.ops.run.plan import RunPlan
from pumhil.ops.run.signals import Output, StopSignals, os_error_text
from pumhil.rt.drives import first_line
from pumhil.rt.osrt import set_threads
from pumhil.rt.parentlink import Beater, ParentLink, encode_request
from pumhil.rt.safety import Reason

if TYPE_CHECKING:
    from pumhil.config.stage import LoopConfig

__all__ = ["execute", "STOP_GRACE_S"]

#: How long the loop gets for its stop sequence (0 V, disable, NMT stop) once asked, before
#: it is sent SIGTERM, and SIGKILL only after that: a loop that ignores both is broken, and
#: the drives' command watchdog is then the backstop.
STOP_GRACE_S = 5.0


#: Lockstep's busy-poll needs this many CPUs besides the loop's: the simulator polls on one,
#: and the CSV writer, the trace and this process need another (overridable for the A/B).
_POLL_MIN_OTHERS = int(os.environ.get("PUMHIL_POLL_MIN_OTHERS", "2"))


def sample_poll(lc: LoopConfig, lockstep: bool) -> bool:
    """loop.sample_poll resolved: whether the loop busy-polls for its TPDOs. ``auto``: in
    lockstep, where the loop runs SCHED_FIFO on a CPU of its own and two more are left (the
    simulator and the CSV writer work while the loop waits; on two CPUs a polling loop takes
    the writer's, whose records fell 4.5 s behind). Not in real time: on this project's VM a
    polling loop took its host time p50 down 2-17 % but its simulator's TPDOs came late more
    often (late TPDOs 22 against 2 in three alternated 20 s pairs, docs/benchmarks.md)."""
    if lc.sample_poll != "auto":
        return lc.sample_poll == "always"
    return lockstep and lc.realtime and len(_other_cpus(lc.cpu)) >= _POLL_MIN_OTHERS


def _other_cpus(cpu: int | None) -> set[int]:
    """The CPUs this process may use besides the loop's (``loop.cpu``; default the last)."""
    cpus = set(os.sched_getaffinity(0))
    return cpus - {max(cpus) if cpu is None else cpu}


#: The nice value of pumhil's own threads during a real-time run (see _make_way).
_OWN_NICE = 10


def _make_way(cpu: int | None, writer_pid: int) -> tuple[set[int], int] | None:
    """Make way for the loop: every thread of this process (trace logger, the dashboard
    process started after this) and of the CSV writer's off the loop's CPU, at nice 10. Without SCHED_FIFO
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
    set_threads(others, max(nice, _OWN_NICE))
    set_threads(others, max(nice, _OWN_NICE), writer_pid)
    return cpus, nice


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
        self.layouts: Any = None
        self.commissioned: Any = None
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

        text = what if exc is None else f"{what}: {os_error_text(exc)}"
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
        self._commission(bus_kwargs)
        # the loop's interpreter starts while the writer's does; it waits for the go
        self._start_loop(bus_kwargs)
        self._recording_ready()

    def _start_simulator(self) -> dict:
        from pumhil.ops.simproc import Simulator, SimulatorError

        plan, lc = self.plan, self.plan.stage.loop
        others = _other_cpus(lc.cpu) or None
        truth = plan.stage.simulation.truth
        self.sim = Simulator(lockstep=plan.lockstep,
                             node_ids=(plan.stage.axes.x.node_id, plan.stage.axes.y.node_id),
                             host_time_s=lc.host_time_s, log_path=plan.out_dir / "sim.log",
                             config_dir=plan.out_dir,
                             realtime_priority=(lc.priority - 1 if lc.sim_realtime and lc.realtime
                                                and lc.priority > 1 else None),
                             cpus=others if lc.realtime else None, seed=plan.stage.simulation.seed,
                             extra_args=(["--truth", truth] if truth else []) + list(plan.sim_args),
                             socketcan_channel=plan.sim_channel,
                             unixcan=lc.sim_transport == "unixcan")
        try:
            bus_kwargs = self.sim.start()
        except SimulatorError as exc:
            self.out.warn(f"error: {first_line(exc)}")
            self.log.append(str(exc))
            self.result = {"exit_code": EXIT_BUS_FAILURE, "status": "fault",
                           "stop": {"reason": "bus_lost", "text": first_line(exc)}}
            raise _Abort from None
        loop_bus = self.sim.unixcan_kwargs
        self.out.say(f"pumhil: simulator pid {self.sim.pid} "
                     f"({'lockstep' if plan.lockstep else 'real time'}), python-can: "
                     + " ".join(f"{k}={v}" for k, v in bus_kwargs.items())
                     + ("" if loop_bus is None else
                        "; the loop: " + " ".join(f"{k}={v}" for k, v in loop_bus.items())))
        return bus_kwargs

    def _start_recording(self, bus_kwargs: dict) -> None:
        from pumhil.ops.recorder import TraceLogger
        from pumhil.ops.writer import RecordWriter
        from pumhil.rt.records import record_columns
        from pumhil.rt.ring import ShmRing
        from pumhil.rt.snapshot import FIELDS, SNAPSHOT_ROWS

        plan, lc, ev = self.plan, self.plan.stage.loop, self.plan.experiment.evaluation
        columns = record_columns(plan.telemetry_names)
        self.rec_ring = ShmRing.create(len(columns), lc.record_ring_rows, "records")
        self.snap_ring = ShmRing.create(len(FIELDS), SNAPSHOT_ROWS, "snapshot")
        (plan.out_dir / "snapshot.json").write_text(json.dumps(
            {"shm": self.snap_ring.name, "fields": list(FIELDS)}) + "\n")
        writer = RecordWriter(plan.out_dir / "records.csv", columns, self.rec_ring,
                              lc.flush_interval_s, ev.start_s, ev.end_s)
        with self.signals.spawning():
            writer.start()
        self.recorder = writer
        try:  # while the writer's interpreter starts: the trace misses the fewest heartbeats
            self.trace = TraceLogger(bus_kwargs, plan.out_dir / "trace.log")
        except Exception as exc:  # noqa: BLE001 - the trace is a diagnostic, not the run
            self.out.warn(f"warning: no trace.log ({first_line(exc)})")

    def _commission(self, bus_kwargs: dict) -> None:
        """Standard CANopen devices: SDO before the loop starts, on a bus of its own (in the
        trace); the loop then decodes the mappings read back. A failure ends the run with
        nothing enabled (the loop never started)."""
        plan = self.plan.commission
        if plan is None:
            return
        from pumhil.ops.commission import CommissionError, commission
        from pumhil.rt.drives import open_bus

        try:
            bus = open_bus(bus_kwargs)
        except Exception as exc:  # noqa: BLE001 - any backend error: the bus is not there
            self._commission_failed(EXIT_BUS_FAILURE, f"commissioning: cannot open the bus: {first_line(exc)}")
        try:
            done = commission(plan, bus)
        except CommissionError as exc:
            self._commission_failed(exc.exit_code, f"commissioning: {exc}")
        finally:
            bus.shutdown()
        for line in done.lines:
            self.out.say(f"pumhil: commissioned {line}")
        self.layouts = done.layouts
        self.commissioned = (done, bus_kwargs)

    def _restore(self) -> None:
        """drives.restore_on_exit: the nodes back to pre-operational (SDO is not served when
        stopped, CiA 301), the values commissioning found written back, stopped again."""
        plan = self.plan.commission
        if plan is None or self.commissioned is None or not plan.restore:
            return
        import can

        from pumhil.ops.commission.sdo import restore
        from pumhil.protocol.codec import encode_nmt
        from pumhil.protocol.definitions import NmtCommand
        from pumhil.rt.drives import open_bus

        done, bus_kwargs = self.commissioned
        nodes = sorted({n for n, _ in done.saved})
        bus = open_bus(bus_kwargs)
        try:
            for n in nodes:
                bus.send(can.Message(arbitration_id=0, data=encode_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, n),
                                     is_extended_id=False))
            problems = restore(plan, done, bus)
            for n in nodes:
                bus.send(can.Message(arbitration_id=0, data=encode_nmt(NmtCommand.STOP, n), is_extended_id=False))
        finally:
            bus.shutdown()
        for p in problems:
            self.out.warn(f"warning: restore: {p}")
        if not problems:
            self.out.say(f"pumhil: restored {len(done.saved)} objects on nodes {', '.join(map(str, nodes))}")

    def _commission_failed(self, code: int, text: str) -> None:
        self.out.warn(f"error: {text}")
        self.log.append(text)
        self.result = {"exit_code": code, "status": "fault", "stop": {"reason": "commissioning", "text": text}}
        raise _Abort

    def _recording_ready(self) -> None:
        """Wait for the CSV writer, then give the loop its go; a writer that fails stops the
        loop before it opened the bus."""
        from pumhil.ops.writer import WriterFailed

        try:
            self.recorder.wait_ready()
        except WriterFailed as exc:
            self.recorder_ok = False
            self.host_failure(str(exc))
            self.out.warn(f"error: {exc}")
            raise _Abort from None
        assert self.link is not None
        self.link.go()

    def _start_loop(self, bus_kwargs: dict) -> None:

        from pumhil.ops import dashboard as dash_mod
        from pumhil.rt import loop as loop_mod

        plan, lc = self.plan, self.plan.stage.loop
        # --sim: the loop on the simulator's unixcan socket (loop.sim_transport), the trace and
        # everything else on its socketcand server, one bus
        unixcan = self.sim.unixcan_kwargs if self.sim is not None else None
        loop_bus = bus_kwargs if unixcan is None else unixcan
        if plan.host_faults:
            from pumhil.ops.faultbus import wrap_bus_kwargs

            loop_bus = wrap_bus_kwargs(loop_bus, plan.host_faults, plan.stage.simulation.seed)
        ctx = mp.get_context("spawn")
        self.link = ParentLink.create(ctx)
        spec = loop_mod.LoopSpec(stage=plan.stage, experiment=plan.experiment,
                                 controller=plan.controller, bus_kwargs=loop_bus,
                                 record_ring=self.rec_ring.name, snapshot_ring=self.snap_ring.name,
                                 lockstep=plan.lockstep, duration_s=plan.duration_s,
                                 parent=self.link, layouts=self.layouts,
                                 sample_poll=sample_poll(lc, plan.lockstep))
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
            self.made_way = _make_way(lc.cpu, self.recorder.proc.pid)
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
        if self.recorder_ok and self.recorder.check() is not None:
            self.recorder_ok = False  # a full disk, or a bug: the CSV stops, and so does the run
            self.host_failure(self.recorder.error)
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
            set_threads(*self.made_way)
        for step in (self._collect_result, self._restore, self._stop_helpers):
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
        if stop.get("reason") == Reason.OPERATOR.label and self.dash is not None:
            stop["text"] = self.dash.stop_text(stop.get("text", ""))  # the loop saw only SIGINT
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
                self.recorder.close()
            except Exception as exc:  # noqa: BLE001 - WriterFailed names the file and error
                if self.recorder_ok:
                    self.recorder_ok = False
                    self.host_failure(str(exc))

    @property
    def _recorded(self) -> bool:
        """Whether the CSV writer ran and sent its running metrics back."""
        return self.recorder is not None and self.recorder.running is not None

    def _metrics(self) -> dict:
        from pumhil.ops.recorder import compute_metrics
        from pumhil.protocol.timing import stage_heartbeats, stage_pdo_dlcs

        plan, lc, ev = self.plan, self.plan.stage.loop, self.plan.experiment.evaluation
        result = self.result or {}
        exit_code = int(result.get("exit_code", EXIT_BUS_FAILURE))
        if self._recorded:
            doc = compute_metrics(
                None, None, running=self.recorder.running, evaluation_start_s=ev.start_s,
                evaluation_end_s=ev.end_s, loop_result=result,
                records_written=self.recorder.written, records_dropped=self.recorder.dropped,
                lockstep=plan.lockstep, bitrate=plan.bitrate, pdo_dlcs=stage_pdo_dlcs(plan.stage),
                heartbeats=stage_heartbeats(plan.stage), period_s=lc.period_s,
                host_time_s=lc.host_time_s, exit_code=exit_code)
        else:
            doc = _metrics_without_records(result, exit_code)
        doc.update(mode=self.mode, experiment=plan.experiment.name, controller=plan.controller)
        if self.host_error:
            doc["host_error"] = self.host_error
        if self.sim is not None and self.sim.stats_line:
            doc["simulator"] = self.sim.stats_line
        if doc.get("stop") and not plan.lockstep and self._recorded:
            self._stop_kind(doc)
        return doc

    def _stop_kind(self, doc: dict) -> None:
        """A real-time stop's kind of lateness, from the records and the trace just closed."""
        from pumhil.ops.run.stopkind import Timing, classify_run

        st = self.plan.stage
        kind = classify_run(self.plan.out_dir,
                            Timing(st.loop.period_s, st.loop.sample_timeout_s,
                                   st.safety.late_threshold_s),
                            (st.axes.x.node_id, st.axes.y.node_id), simulated=self.sim is not None)
        if kind is not None:
            doc["stop"]["kind"] = kind.as_dict()
            doc["stop_kind"] = kind.text

    def _write_files(self, doc: dict) -> None:
        from pumhil.ops.dashboard.ending import stall_hint
        from pumhil.ops.recorder import summary_text, write_json

        plan, out_dir = self.plan, self.plan.out_dir
        name, ctrl = plan.experiment.name, plan.controller
        text = (summary_text(doc, experiment=name, controller=ctrl, run_dir=out_dir,
                             mode=self.mode) if self._recorded
                else f"pumhil run: {name} with {ctrl}: {doc.get('stop_reason')}\n")
        failed = []
        for fname, write in (("metrics.json", lambda p: write_json(p, doc)),
                             ("summary.txt", lambda p: p.write_text(text)),
                             ("run.log", lambda p: p.write_text("\n".join(self.log) + "\n")
                              if self.log else None)):
            try:
                write(out_dir / fname)
            except OSError as exc:
                failed.append(f"{fname} ({os_error_text(exc)})")
        if self.dash is not None:
            self.dash.finish(doc)  # its final frame and state line, before the summary
        self._close_shared()
        if self._recorded:
            self.out.say(text.rstrip("\n"))
            if doc["records"]["dropped"]:
                self.out.warn(f"warning: {doc['records']['dropped']} records dropped "
                              f"(the CSV writer fell behind)")
        if failed:
            self.out.warn(f"error: could not write {', '.join(failed)} in {out_dir}")
        expected = (doc.get("stop") or {}).get("reason") in plan.expected_stops  # an accept step's aim
        if doc.get("stop_reason") and int(doc["exit_code"]) != EXIT_OK and not expected:
            self.out.warn(f"{doc['status']}: {doc['stop_reason']}")
            if doc.get("stop_kind"):
                self.out.warn(f"timing: {doc['stop_kind']}")
            hint = stall_hint(doc)   # a stall's stop: what to try next
            if hint:
                self.out.warn(f"hint: {hint}")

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
