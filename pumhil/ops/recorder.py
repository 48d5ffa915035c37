"""The run folder: per-cycle CSV, metrics.json, trace.log, config.yaml, summary.txt.

Runs in the parent process, never in the loop process. The loop pushes one fixed-width row
per cycle into a :class:`pumhil.rt.ring.ShmRing` and never waits for it; :meth:`Recorder.poll`
drains the ring into ``records.csv`` and flushes at least every ``loop.flush_interval_s``
(<= 100 ms), so a crash or a kill loses at most a fraction of a second. Rows the loop could
not store because the ring was full are counted in the ring and reported in metrics.json and
on screen.

Why CSV: no extra dependency, appendable row by row, readable by everything (numpy, pandas,
a spreadsheet, awk), and a file killed mid-run is still valid up to its last flushed line.
Parquet would need pyarrow and writes its footer (the schema and the row-group index) at
close: a crash before that loses the whole file.

Columns: :data:`pumhil.rt.records.BASE_COLUMNS` then the controller's telemetry (``tel_*``).
Integer columns are written as integers, the rest with ``repr`` (shortest round-trip), NaN as
``nan``. ``records.json`` next to it (:func:`records_legend`, written with the CSV's header)
names the codes of its integer columns: ``phase`` (:class:`pumhil.rt.phases.Phase`), ``safety``
(:class:`pumhil.rt.safety.Reason`) and the bits of ``missing``; :func:`read_legend` finds it
(or, for a folder without one, gives this version's).

metrics.json::

    {"x": {"rms_um", "max_um"}, "y": {...}, "ae_um",        # eq (33) over the experiment's
                                                            # evaluation window (pumhil.motion.metrics)
     "evaluation": {"start_s", "end_s", "n_samples"},
     "timing": {"lateness_us": {"p50", "p99", "p99_9", "max"}, "overruns", "overrun_share",
                "host_us": {"p50", "p99", "max"}, "cycles", "lockstep"},
     "bus": {"frames_sent", "frames_received", "errors", "load_estimate", ...},
     "records": {"written", "dropped"},
     "status": "ok" | "stopped" | "fault", "stop_reason", "exit_code"}
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from pumhil.motion.metrics import windowed_metrics
from pumhil.protocol.cobid import from_master
from pumhil.rt.osrt import start_without_stop_signals
from pumhil.rt.records import INT_COLUMNS
from pumhil.rt.ring import ShmRing

__all__ = ["Recorder", "compute_metrics", "write_json", "summary_text", "load_records",
           "TraceLogger", "records_legend", "read_legend", "code_labels"]

EXPERIMENT_PHASE = 2


class ExactSum:
    """A running sum whose result is the correctly rounded sum of every value added, however
    they came in batches (Shewchuk's partials, math.fsum's algorithm kept open): the CSV
    writer drains the ring in batches the wall clock sets, and the same lockstep run must
    give the same metrics to the last bit."""

    def __init__(self) -> None:
        self.partials: list[float] = []

    def add(self, values: Iterable[float]) -> None:
        partials = self.partials
        for x in values:
            i = 0
            for y in partials:
                if abs(x) < abs(y):
                    x, y = y, x
                hi = x + y
                lo = y - (hi - x)
                if lo:
                    partials[i] = lo
                    i += 1
                x = hi
            partials[i:] = [x]

    @property
    def value(self) -> float:
        return math.fsum(self.partials)


class RunningMetrics:
    """What metrics.json needs, kept in constant memory while a run goes.

    Eq (33) as running sums over the evaluation window of the experiment phase (RMS and Ae
    exact sums, correctly rounded whatever the batches; maxima exact), and the timing percentiles from fixed
    histograms of 0.1 µs bins up to 20 ms (exact maxima kept aside). A long run's parent
    process does not grow with it; the CSV on disk keeps every value.
    """

    BIN_US = 0.1
    N_BINS = 200_000

    def __init__(self, columns: tuple[str, ...], evaluation_start_s: float, evaluation_end_s: float | None):
        c = {name: i for i, name in enumerate(columns)}
        self._i = [c[k] for k in ("phase", "t_s", "pos_x_mm", "ref_x_mm", "pos_y_mm", "ref_y_mm",
                                  "lateness_us", "host_us")]
        self.start_s, self.end_s = evaluation_start_s, evaluation_end_s
        self.n = 0
        self.sx2, self.sy2, self.sae = ExactSum(), ExactSum(), ExactSum()
        self.mx = self.my = 0.0
        self.hist = {"lateness_us": np.zeros(self.N_BINS + 1, np.int64),
                     "host_us": np.zeros(self.N_BINS + 1, np.int64)}
        self.vmax = {"lateness_us": -math.inf, "host_us": -math.inf}

    def add(self, rows: np.ndarray) -> None:
        ip, it, ipx, irx, ipy, iry, il, ih = self._i
        exp = rows[rows[:, ip] == EXPERIMENT_PHASE]
        if len(exp):
            t = exp[:, it]
            ex = (exp[:, ipx] - exp[:, irx]) * 1e3
            ey = (exp[:, ipy] - exp[:, iry]) * 1e3
            m = (t >= self.start_s) & np.isfinite(ex) & np.isfinite(ey)
            if self.end_s is not None:
                m &= t < self.end_s
            if m.any():
                ex, ey = ex[m], ey[m]
                self.n += int(m.sum())
                self.sx2.add((ex * ex).tolist())
                self.sy2.add((ey * ey).tolist())
                self.sae.add(np.hypot(ex, ey).tolist())
                self.mx = max(self.mx, float(np.abs(ex).max()))
                self.my = max(self.my, float(np.abs(ey).max()))
        for name, i in (("lateness_us", il), ("host_us", ih)):
            v = rows[:, i]
            v = v[np.isfinite(v)]
            if v.size:
                b = np.clip((v / self.BIN_US).astype(np.int64), 0, self.N_BINS)
                self.hist[name] += np.bincount(b, minlength=self.N_BINS + 1)
                self.vmax[name] = max(self.vmax[name], float(v.max()))

    def eq33(self) -> dict | None:
        if self.n == 0:
            return None
        return {"x": {"rms_um": math.sqrt(self.sx2.value / self.n), "max_um": self.mx},
                "y": {"rms_um": math.sqrt(self.sy2.value / self.n), "max_um": self.my},
                "ae_um": self.sae.value / self.n, "n_samples": self.n}

    def percentiles(self, name: str, qs: tuple[float, ...]) -> list[float | None]:
        h = self.hist[name]
        n = int(h.sum())
        if n == 0:
            return [None for _ in qs]
        cum = np.cumsum(h)
        out: list[float | None] = []
        for q in qs:
            if q >= 100:
                out.append(round(self.vmax[name], 2))
                continue
            # numpy's linear interpolation between the order statistics around the rank,
            # each read as its bin's centre.
            r = q / 100.0 * (n - 1)
            lo, hi = math.floor(r), math.ceil(r)
            v_lo = (int(np.searchsorted(cum, lo + 1)) + 0.5) * self.BIN_US
            v_hi = (int(np.searchsorted(cum, hi + 1)) + 0.5) * self.BIN_US
            v = v_lo + (r - lo) * (v_hi - v_lo)
            out.append(round(min(v, self.vmax[name]), 2))
        return out


def records_legend(columns: tuple[str, ...], csv_name: str = "records.csv") -> dict[str, Any]:
    """``records.json``: what the integer codes of records.csv mean, by column."""
    from pumhil.rt.phases import Phase
    from pumhil.rt.safety import Reason

    return {
        "about": "the codes of records.csv's integer columns (pumhil.rt.phases.Phase, "
                 "pumhil.rt.safety.Reason; docs: README, 'The run folder')",
        "csv": csv_name,
        "columns": list(columns),
        "codes": {
            "phase": {str(int(ph)): ph.label for ph in Phase},
            "safety": {str(int(r)): r.label for r in Reason},
        },
        "bits": {"missing": {"1": "no fresh X sample this cycle", "2": "no fresh Y sample this cycle"},
                 "overrun": {"1": "a late cycle"}},
    }


def legend_path(csv_path: str | Path) -> Path:
    """Where the legend of a records CSV is: ``records.csv`` -> ``records.json``."""
    return Path(csv_path).with_suffix(".json")


def read_legend(where: str | Path) -> dict[str, Any]:
    """The legend of a run folder's records.csv (``where``: the folder or the CSV); for a
    folder without one (an older pumhil's), this version's codes."""
    p = Path(where)
    csv = p / "records.csv" if p.is_dir() else p
    try:
        return json.loads(legend_path(csv).read_text())
    except FileNotFoundError:
        from pumhil.rt.records import BASE_COLUMNS

        return records_legend(BASE_COLUMNS)


def code_labels(legend: dict[str, Any], column: str) -> dict[int, str]:
    """``{code: label}`` of one coded column (``phase``, ``safety``) of a legend."""
    return {int(k): v for k, v in (legend.get("codes") or {}).get(column, {}).items()}


class Recorder:
    """Drains a record ring into ``path`` (CSV) and feeds a :class:`RunningMetrics`; the
    CSV's legend (:func:`records_legend`) goes next to it."""

    def __init__(self, path: Path, columns: tuple[str, ...], ring: ShmRing,
                 flush_interval_s: float = 0.1, running: RunningMetrics | None = None):
        self.path = Path(path)
        self.columns = columns
        self.ring = ring
        self.flush_interval_s = min(flush_interval_s, 0.1)
        self._f = open(self.path, "w", encoding="ascii", newline="")
        self._f.write(",".join(columns) + "\n")
        self._f.flush()
        write_json(legend_path(self.path), records_legend(columns, self.path.name))
        self._is_int = [c in INT_COLUMNS for c in columns]
        # one %-format a row: a third faster than a value at a time (%r is repr: exact floats)
        self._fmt = ",".join("%d" if i else "%r" for i in self._is_int)
        self.running = running
        self.written = 0
        self._last_flush = time.monotonic()

    def poll(self, limit: int | None = None) -> int:
        """Write what the loop pushed since the last call (at most ``limit`` rows); returns
        the number of rows."""
        rows = self.ring.pop_all(limit)
        n = len(rows)
        if n:
            if self.running is not None:
                self.running.add(rows)
            self._f.write("\n".join([self._line(r) for r in map(tuple, rows.tolist())]) + "\n")
            self.written += n
        now = time.monotonic()
        if n or now - self._last_flush >= self.flush_interval_s:
            self._f.flush()
            self._last_flush = now
        return n

    def _line(self, row: tuple[float, ...]) -> str:
        try:
            return self._fmt % row
        except ValueError:  # a NaN in an integer column (%d refuses it)
            return ",".join("nan" if v != v else str(int(v)) if i else repr(v)
                            for v, i in zip(row, self._is_int))

    @property
    def dropped(self) -> int:
        return self.ring.dropped

    def close(self) -> None:
        self.poll()
        if not self._f.closed:
            self._f.flush()
            self._f.close()


def load_records(path: str | Path) -> tuple[tuple[str, ...], np.ndarray]:
    """Read a records.csv back: ``(columns, data)``."""
    p = Path(path)
    with open(p, encoding="ascii") as f:
        header = f.readline().strip().split(",")
    data = np.loadtxt(p, delimiter=",", skiprows=1, ndmin=2)
    return tuple(header), data


def _pct(a: np.ndarray, qs: tuple[float, ...]) -> list[float | None]:
    a = a[np.isfinite(a)]
    if a.size == 0:
        return [None for _ in qs]
    return [round(float(v), 2) for v in np.percentile(a, qs)]


def compute_metrics(columns: tuple[str, ...] | None, data: np.ndarray | None, *, evaluation_start_s: float,
                    evaluation_end_s: float | None, loop_result: dict, records_written: int,
                    records_dropped: int, lockstep: bool, bitrate: float, pdo_dlcs: tuple[int, int],
                    heartbeats: int, period_s: float = 0.001, host_time_s: float = 200e-6,
                    exit_code: int | None = None, running: RunningMetrics | None = None) -> dict:
    """metrics.json from the loop's result and either the recorded rows (``columns``, ``data``:
    a records.csv read back) or the :class:`RunningMetrics` a run kept (``running``).

    ``pdo_dlcs``: the data bytes of each axis' (TPDO1, RPDO1) on this run's bus
    (``pumhil.protocol.timing.stage_pdo_dlcs`` of the stage, as ``pumhil check`` counts them);
    no default, so that no caller counts the bridge's 8 and 4 for another profile; and
    ``heartbeats``, its nodes (``stage_heartbeats``)."""
    if running is not None:
        c: dict[str, int] = {}
        data = np.empty((0, 0))
        n = records_written
    else:
        if columns is None or data is None:
            raise ValueError("compute_metrics needs the recorded rows (columns, data) or running")
        c = {name: i for i, name in enumerate(columns)}
        n = len(data)
    doc = _tracking(c, data, n, evaluation_start_s, evaluation_end_s, running)
    cycles = int(loop_result.get("cycles", n))
    doc["timing"], t_cyc = _timing(c, data, n, cycles, loop_result, lockstep, period_s, running)
    span_s = cycles * period_s if lockstep else t_cyc
    doc["bus"] = _bus(dict(loop_result.get("bus") or {}), bitrate, pdo_dlcs, heartbeats, period_s,
                      host_time_s, span_s)
    doc["records"] = {"written": records_written, "dropped": records_dropped}
    doc["status"] = loop_result.get("status", "fault")
    stop = loop_result.get("stop")
    doc["stop_reason"] = None if not stop else f"{stop['reason']}: {stop['text']}"
    doc["stop"] = stop
    doc["exit_code"] = loop_result.get("exit_code") if exit_code is None else exit_code
    doc["lead_in_s"] = loop_result.get("lead_in_s", 0.0)
    doc["drives_disabled_confirmed"] = bool(loop_result.get("disabled_confirmed", False))
    doc["warnings"] = list(loop_result.get("warnings", []))
    doc["events"] = list(loop_result.get("events", []))[:200]
    return doc


def _tracking(c: dict[str, int], data: np.ndarray, n: int, start_s: float, end: float | None,
              running: RunningMetrics | None) -> dict[str, Any]:
    """Eq (33) over the evaluation window: x, y, ae_um and the window itself."""
    window: dict[str, float | str | None] = {"start_s": start_s, "end_s": end, "n_samples": 0}
    if running is not None:
        m = running.eq33()
        exp = data
    else:
        phase = data[:, c["phase"]] if n else np.empty(0)
        exp = data[phase == EXPERIMENT_PHASE] if n else data
        m = None
    if len(exp):
        t = exp[:, c["t_s"]]
        ex = exp[:, c["pos_x_mm"]] - exp[:, c["ref_x_mm"]]
        ey = exp[:, c["pos_y_mm"]] - exp[:, c["ref_y_mm"]]
        mask = (t >= start_s) & np.isfinite(ex) & np.isfinite(ey)
        if end is not None:
            mask &= t < end
        if mask.any():
            m = windowed_metrics(t[mask], ex[mask], ey[mask], start_s, end)
    doc: dict[str, Any] = {}
    if m is None:
        doc["x"] = {"rms_um": None, "max_um": None}
        doc["y"] = {"rms_um": None, "max_um": None}
        doc["ae_um"] = None
        window["note"] = "no samples in the evaluation window (the run ended before it)"
    else:
        doc["x"], doc["y"], doc["ae_um"] = m["x"], m["y"], m["ae_um"]
        window["n_samples"] = m["n_samples"]
    doc["evaluation"] = window
    return doc


def _timing(c: dict[str, int], data: np.ndarray, n: int, cycles: int, loop_result: dict,
            lockstep: bool, period_s: float, running: RunningMetrics | None) -> tuple[dict[str, Any], float]:
    """The cycles' lateness, host time, overruns and wall time; and the cycles' own time, s."""
    over = int(loop_result.get("overruns", 0))
    if running is not None:
        lp = running.percentiles("lateness_us", (50, 99, 99.9, 100))
        hp = running.percentiles("host_us", (50, 99, 100))
    else:
        late = data[:, c["lateness_us"]] if n else np.empty(0)
        host = data[:, c["host_us"]] if n else np.empty(0)
        lp = _pct(late, (50, 99, 99.9, 100))
        hp = _pct(host, (50, 99, 100))
    timing: dict[str, Any] = {
        "lockstep": lockstep,
        "cycles": cycles,
        "experiment_cycles": int(loop_result.get("experiment_cycles", 0)),
        "lateness_us": {"p50": lp[0], "p99": lp[1], "p99_9": lp[2], "max": lp[3]},
        "overruns": over,
        "overrun_share": (over / cycles) if cycles else 0.0,
        "host_us": {"p50": hp[0], "p99": hp[1], "max": hp[2]},
        "missing_sample_cycles": int(loop_result.get("missing_cycles", 0)),
        "wall_s": round((loop_result.get("t_end_ns", 0) - loop_result.get("t_start_ns", 0))
                        * 1e-9, 3),
    }
    # The cycles alone, without connecting and the wait for the drives' heartbeats (up to one
    # heartbeat period, a protocol constant): in lockstep, the speed of the stepping.
    t_cyc = (loop_result.get("t_cycles_end_ns", 0) - loop_result.get("t_cycles_start_ns", 0)) * 1e-9
    if t_cyc > 0:
        timing["cycles_wall_s"] = round(t_cyc, 4)
        if lockstep:
            timing["lockstep_speed_x"] = round(cycles * period_s / t_cyc, 3)
    return timing, t_cyc


def _bus(bus: dict, bitrate: float, pdo_dlcs: tuple[int, int], heartbeats: int, period_s: float,
         host_time_s: float, span_s: float) -> dict[str, Any]:
    """The bus's counters, the load the cycle's frames imply and, over ``span_s`` (simulated
    time in lockstep, wall time in real time), the load the traffic seen had."""
    from pumhil.protocol.timing import cycle_budget

    budget = cycle_budget(bitrate, 2, host_time_s, period_s=period_s,
                          tpdo_dlc=pdo_dlcs[0], rpdo_dlc=pdo_dlcs[1], heartbeats=heartbeats)
    errors = sum(int(bus.get(k, 0)) for k in ("malformed", "send_errors"))
    sent = int(bus.get("frames_sent", 0))
    received = int(bus.get("frames_received", 0))
    bus_doc = {
        "frames_sent": sent, "frames_received": received, "errors": errors,
        "late_tpdos": int(bus.get("late_tpdos", 0)),
        # lockstep over unixcan: windows the simulator's echo ended, its TPDOs not sent
        "echo_windows": int(bus.get("echo_windows", 0)),
        "send_errors": int(bus.get("send_errors", 0)),
        "frames_dropped": int(bus.get("frames_dropped", 0)),
        "frames_other": int(bus.get("frames_other", 0)),
        "bitrate": bitrate,
        "load_estimate": round(budget.total_load, 4),
        "load_estimate_note": (f"worst-case bits of the 1 kHz cycle (TPDO1 {pdo_dlcs[0]} and RPDO1 "
                               f"{pdo_dlcs[1]} bytes per axis, the profile's mapping) + {heartbeats} "
                               "nodes' heartbeats / bit rate (pumhil.protocol.timing.cycle_budget)"),
        "last_error": bus.get("last_error", ""),
    }
    bits = int(bus.get("bits_sent", 0)) + int(bus.get("bits_received", 0))
    if span_s > 0 and bits:
        bus_doc["frames_per_s"] = round((sent + received) / span_s, 1)
        bus_doc["bits_per_s"] = round(bits / span_s, 1)
        bus_doc["load_measured"] = round(bits / (bitrate * span_s), 4)
        bus_doc["load_measured_note"] = ("worst-case bits of every frame sent and seen / "
                                         "bit rate, over the cycles' time")
    bus_doc["foreign_own_id_frames"] = int(bus.get("foreign_own_id_frames", 0))
    if bus.get("other_ids"):
        bus_doc["other_ids"] = dict(bus["other_ids"])
    return bus_doc


def write_json(path: Path, doc: dict) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(json.dumps(doc, indent=2, default=_json_default) + "\n")
    tmp.replace(path)


def _json_default(o: Any) -> Any:
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.integer,)):
        return int(o)
    return str(o)


def _fmt(v: float | None, unit: str = "", digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return f"{v:.{digits}f}{unit}"


def summary_text(doc: dict, *, experiment: str, controller: str, run_dir: Path,
                 mode: str) -> str:
    t = doc["timing"]
    lines = [
        f"pumhil run: {experiment} with {controller} ({mode})",
        f"status: {doc['status']} (exit {doc['exit_code']})"
        + (f" - {doc['stop_reason']}" if doc.get("stop_reason") else ""),
        *([f"timing: {doc['stop_kind']}"] if doc.get("stop_kind") else []),
        f"tracking (eq 33, t >= {doc['evaluation']['start_s']:g} s, "
        f"{doc['evaluation']['n_samples']} samples): "
        f"x rms {_fmt(doc['x']['rms_um'], ' um')} max {_fmt(doc['x']['max_um'], ' um')}, "
        f"y rms {_fmt(doc['y']['rms_um'], ' um')} max {_fmt(doc['y']['max_um'], ' um')}, "
        f"ae {_fmt(doc['ae_um'], ' um')}",
        f"cycles: {t['cycles']} ({t['experiment_cycles']} in the experiment), "
        f"wall {t['wall_s']:.2f} s, overruns {t['overruns']} "
        f"({t['overrun_share'] * 100:.3f} %), missing-sample cycles {t['missing_sample_cycles']}",
        f"lateness us: p50 {_fmt(t['lateness_us']['p50'])} p99 {_fmt(t['lateness_us']['p99'])} "
        f"p99.9 {_fmt(t['lateness_us']['p99_9'])} max {_fmt(t['lateness_us']['max'])}",
        f"host time us (last TPDO -> RPDOs sent): p50 {_fmt(t['host_us']['p50'])} "
        f"p99 {_fmt(t['host_us']['p99'])}",
        f"bus: {doc['bus']['frames_sent']} frames sent, {doc['bus']['frames_received']} "
        f"received, {doc['bus']['errors']} errors, load estimate "
        f"{doc['bus']['load_estimate'] * 100:.1f} %",
        f"records: {doc['records']['written']} written, {doc['records']['dropped']} dropped",
        f"folder: {run_dir}",
    ]
    for w in doc.get("warnings", []):
        lines.append(f"warning: {w}")
    return "\n".join(lines) + "\n"


#: TraceLogger.stop waits at most this long for the trace to catch up with the bus...
TRACE_DRAIN_TIMEOUT_S = 60.0
#: ... and gives up sooner if nothing arrives for this long (a frozen or vanished bus).
TRACE_STALL_S = 2.0
#: Without socketcand's echo (SocketCAN): the trace is complete once a frame stamped after
#: the stop has arrived, or the bus has been quiet this long.
TRACE_QUIET_S = 0.25


class TraceIncomplete(RuntimeError):
    """TraceLogger.stop gave up before it had every frame the bus carried before the stop."""


def _direction(can_id: bytes, cache: dict[bytes, bytes]) -> bytes:
    """`` T`` for a frame the host sent (SYNC, RPDO, NMT: ``pumhil.protocol.cobid.from_master``),
    `` R`` for the others; ``can_id`` as socketcand writes it (3 hex digits, 8 for a 29-bit id)."""
    d = cache.get(can_id)
    if d is None:
        try:
            d = b" T\n" if from_master(int(can_id, 16), extended=len(can_id) > 3) else b" R\n"
        except ValueError:
            d = b" R\n"
        cache[can_id] = d
    return d


class TraceLogger:
    """The raw CAN trace, off the hot path: a second bus connection in this (the parent)
    process, read by a thread of its own, written in candump's log format as python-can's
    ``can.Logger`` writes a ``.log`` (``(time) channel ID#DATA T|R``). On socketcand every
    client sees every frame the others send; on SocketCAN a second socket sees all too.

    The direction is the host's view (python-can's ``is_rx``; candump -L, SavvyCAN, cantools
    read it): the frames the master sends - SYNC, the RPDOs, NMT (``protocol.cobid.
    from_master``) - are ``T`` (transmitted, ``is_rx`` False), the drives' ``R``. Decided by
    the id, because the trace's own connection received them all.

    :meth:`stop` drains: everything the bus carried before the call is in the file when it
    returns (or it raises :class:`TraceIncomplete`, the file complete up to where it got)."""

    def __init__(self, bus_kwargs: dict, path: Path,
                 drain_timeout_s: float = TRACE_DRAIN_TIMEOUT_S):
        self.path = Path(path)
        self.drain_timeout_s = drain_timeout_s
        if bus_kwargs.get("interface") == "socketcand":
            self._trace: _SocketcandTrace | _NotifierTrace = _SocketcandTrace(bus_kwargs,
                                                                              self.path)
        else:
            self._trace = _NotifierTrace(bus_kwargs, self.path)

    @property
    def frames(self) -> int:
        """Frames written so far."""
        return self._trace.frames

    def stop(self) -> None:
        self._trace.stop(self.drain_timeout_s)


class _SocketcandTrace:
    """A socketcand client of its own: python-can's reads 1 kB at a time and takes some 4 us
    a frame, too slow for a lockstep bus; this one reads 256 kB and writes a line in 1 us.

    The drain: ``< echo >`` is answered after every frame queued for this connection
    (firmware_sim's hub, socketcand), so the frames up to the echo are all there were."""

    def __init__(self, kwargs: dict, path: Path):
        self.channel = str(kwargs["channel"]).encode("ascii")
        self.sock = socket.create_connection((kwargs["host"], int(kwargs["port"])), timeout=10)
        self._rest = b""
        self._direction: dict[bytes, bytes] = {}  # id as written -> b" T\n" | b" R\n"
        try:
            self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._expect(b"< hi >")
            self.sock.sendall(b"< open %s >" % self.channel)
            self._expect(b"< ok >")
            self.sock.sendall(b"< rawmode >")
            self._expect(b"< ok >")
            self.sock.settimeout(None)
            self.file = open(path, "wb")  # noqa: SIM115 - the reader thread writes it
        except BaseException:
            self.sock.close()
            raise
        self.frames = 0
        self.end = ""  # why the reader ended: "echo", "eof" or the error
        self.done = threading.Event()
        self.t_last_rx = time.monotonic()
        self.thread = threading.Thread(target=self._read, name="pumhil-trace", daemon=True)
        start_without_stop_signals(self.thread)

    def _expect(self, want: bytes) -> None:
        """The server's next message must be ``want`` (its error line otherwise)."""
        while b">" not in self._rest:
            data = self.sock.recv(4096)
            if not data:
                raise ConnectionError(f"socketcand closed the connection (expected "
                                      f"{want.decode()})")
            self._rest += data
        end = self._rest.index(b">") + 1
        got, self._rest = self._rest[:end].strip(), self._rest[end:]
        if got != want:
            raise ConnectionError(f"socketcand: expected {want.decode()}, got "
                                  f"{got.decode('ascii', 'replace')}")

    def _read(self) -> None:
        try:
            rest = self._write_lines(self._rest)
            while not self.done.is_set():
                data = self.sock.recv(1 << 18)
                self.t_last_rx = time.monotonic()
                if not data:
                    self.end = "eof"
                    break
                rest = self._write_lines(rest + data)
        except (OSError, ValueError) as exc:  # the connection, or the file after a timeout
            self.end = self.end or f"receive failed: {exc}"
        finally:
            try:
                self.file.flush()
            except (OSError, ValueError):
                pass
            self.done.set()

    def _write_lines(self, buf: bytes) -> bytes:
        """Write the complete messages in ``buf`` as candump lines; returns the rest."""
        msgs = buf.split(b">")
        rest = msgs.pop()
        ch = self.channel
        lines = []
        direction = self._direction
        for m in msgs:
            f = m.split()  # [b"<", b"frame", id, time, data]
            kind = f[1] if len(f) > 1 else b""
            if kind == b"frame" and len(f) >= 4:
                data = f[4].upper() if len(f) > 4 else b""
                cid = f[2].upper()
                lines.append(b"(%s) %s %s#%s%s" % (f[3], ch, cid, data, _direction(cid, direction)))
            elif kind == b"error" and len(f) >= 4:  # as python-can writes an error frame
                lines.append(b"(%s) %s 20000080#\n" % (f[3], ch))
            elif kind == b"echo":
                self.end = "echo"
                self.done.set()
                break
        self.file.write(b"".join(lines))
        self.frames += len(lines)
        return rest

    def stop(self, timeout_s: float) -> None:
        try:
            self.sock.sendall(b"< echo >")
        except OSError:
            pass  # the bus is gone: the reader has seen its EOF, or will
        complete = _wait_draining(self.done, lambda: self.t_last_rx, timeout_s, TRACE_STALL_S)
        if not complete:
            try:
                self.sock.shutdown(socket.SHUT_RDWR)  # wakes the reader
            except OSError:
                pass
        self.thread.join(5.0)
        self.sock.close()
        self.file.close()
        if not complete:
            raise TraceIncomplete(f"the bus did not hand over every frame within "
                                  f"{timeout_s:g} s; {self.frames} frames written")


class _NotifierTrace:
    """Any other python-can bus (SocketCAN): ``can.Notifier(bus, [can.Logger(path)])``."""

    def __init__(self, kwargs: dict, path: Path):
        import can

        from pumhil.rt.drives import open_bus

        self.frames = 0
        self.t_last_rx = time.monotonic()
        self._stop_stamp = math.inf
        self.done = threading.Event()
        self.bus = open_bus(kwargs)
        self.logger = can.Logger(str(path))
        self.notifier = can.Notifier(self.bus, [self._seen, self.logger], timeout=0.05)

    def _seen(self, msg) -> None:
        # the host's direction, as the socketcand trace writes it (python-can's own is_rx
        # says whether this socket sent the frame: it never does)
        msg.is_rx = not from_master(msg.arbitration_id, msg.is_extended_id)
        self.frames += 1
        self.t_last_rx = time.monotonic()
        if (msg.timestamp or 0.0) >= self._stop_stamp:
            self.done.set()

    def stop(self, timeout_s: float) -> None:
        self._stop_stamp = time.time()  # SocketCAN stamps frames with the wall clock
        # A quiet bus has nothing left to hand over.
        complete = _wait_draining(self.done, lambda: self.t_last_rx, timeout_s,
                                  TRACE_QUIET_S, stall_is_end=True)
        try:
            self.notifier.stop(timeout=1.0)
        finally:
            try:
                self.logger.stop()
            finally:
                try:
                    self.bus.shutdown()
                except Exception:  # noqa: BLE001, S110 - a dead connection may fail to close
                    pass
        if not complete:
            raise TraceIncomplete(f"frames kept coming for {timeout_s:g} s after the stop; "
                                  f"{self.frames} frames written")


def _wait_draining(done: threading.Event, last_rx, timeout_s: float, stall_s: float, *,
                   stall_is_end: bool = False) -> bool:
    """Wait for ``done`` while frames keep arriving (``last_rx()``: monotonic time of the last
    read), at most ``timeout_s``; nothing for ``stall_s`` ends the wait, complete only if
    ``stall_is_end``. Returns whether the trace is complete."""
    t_end = time.monotonic() + timeout_s
    t_quiet_from = time.monotonic()
    while not done.wait(0.02):
        now = time.monotonic()
        if now - max(last_rx(), t_quiet_from) >= stall_s:
            return stall_is_end
        if now >= t_end:
            return False
    return True
