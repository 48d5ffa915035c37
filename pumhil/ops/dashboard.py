"""The live dashboard of ``pumhil run`` on a terminal (rich), in a process of its own.

Why a process: one rich render of the tables takes a few milliseconds and rich's refresh
machinery would hold the GIL; the 1 kHz loop has its own process, and the dashboard must not
share the parent's either (the parent writes the CSV). The dashboard never talks to the loop
except to stop it:

* **in**: the loop's snapshot ring (~15 Hz, :class:`pumhil.rt.snapshot.SnapshotReader`; the
  loop never waits for it: a full ring drops the snapshot), and the tail of the run folder's
  ``records.csv`` that the parent flushes every 100 ms (every cycle: exact running RMS / max,
  lateness percentiles, the controller's adaptive estimates ``tel_theta_*`` - or, for a
  controller without any (PID, SMC-ESO, a plugin), its other telemetry ``tel_*``);
* **out**: the terminal (alternate screen while it runs, the final frame and a final state
  line printed on the normal screen at the end);
* **stop**: ``q`` (or Ctrl-C) sends SIGINT to the loop process: the loop's own stop path
  (zero command and disable controlword in the same cycle, then NMT stop). It never kills.

Not a terminal (a pipe, CI, ``--no-dashboard``): no dashboard; ``pumhil run`` prints its one
plain progress line per second instead (``pumhil/ops/run.py``): exactly one of the two runs.

Pure parts for tests: :class:`DashState` (aggregates snapshots and record rows) and
:func:`render` (a rich renderable of the state); :func:`sparkline`.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["DashSpec", "DashState", "RecordsTail", "render", "sparkline", "Dashboard",
           "maybe_start", "final_line", "SPARK"]

SPARK = "▁▂▃▄▅▆▇█"
#: A controller's telemetry rows the panel shows at most (the rest: records.csv)
TELEMETRY_ROWS = 12
PHASE_LABEL = ("enabling drives", "lead-in to the start", "experiment", "ramp-down",
               "disabling", "stopping")
_EXPERIMENT, _RAMP_DOWN = 2, 3
_HEARTBEATS_PER_S = 20.0          # two drives, one every 100 ms


def sparkline(values, width: int, top: float | None = None) -> str:
    """The last ``width`` non-negative values as block characters, scaled to ``top`` (default:
    their maximum). NaN is a blank."""
    vals = list(values)[-width:]
    if not vals:
        return " " * width
    finite = [v for v in vals if v == v]
    hi = top if top else (max(finite) if finite else 0.0)
    out = []
    for v in vals:
        if v != v:
            out.append(" ")
        elif hi <= 0:
            out.append(SPARK[0])
        else:
            k = int(round((len(SPARK) - 1) * min(max(v / hi, 0.0), 1.0)))
            out.append(SPARK[k])
    return " " * (width - len(out)) + "".join(out)


# ---------------------------------------------------------------------------- inputs


@dataclass
class DashSpec:
    """What the dashboard process needs (pickled to it)."""

    snapshot_ring: str
    loop_pid: int
    run_dir: str
    experiment: str
    controller: str
    mode: str
    duration_s: float
    evaluation_start_s: float
    evaluation_end_s: float | None
    node_ids: tuple[int, int]
    bitrate: float
    period_s: float = 0.001
    lockstep: bool = False
    following_error_um: float = 200.0
    late_threshold_us: float = 500.0
    initial_estimates: dict[str, float] = field(default_factory=dict)
    telemetry_names: tuple[str, ...] = ()   # the controller's (records.csv: tel_<name>)
    refresh_hz: float = 10.0
    loop_cpu: int | None = None


class RecordsTail:
    """New complete lines of a growing ``records.csv``, the wanted columns as float rows."""

    WANT = ("phase", "t_s", "ref_x_mm", "ref_y_mm", "pos_x_mm", "pos_y_mm", "lateness_us",
            "host_us", "overrun", "missing")

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._f = None
        self._buf = b""
        self.columns: tuple[str, ...] = ()
        self.index: dict[str, int] = {}
        self.usecols: list[int] = []
        self.names: list[str] = []

    def _open(self) -> bool:
        if self._f is not None:
            return True
        try:
            f = open(self.path, "rb")
        except OSError:
            return False
        header = f.readline()
        if not header.endswith(b"\n"):
            f.close()
            return False
        self._f = f
        self.columns = tuple(header.decode("ascii").strip().split(","))
        names = [c for c in self.WANT if c in self.columns]
        tel = [c for c in self.columns if c.startswith("tel_")]
        theta = [c for c in tel if c.startswith("tel_theta_")]
        # the adaptive estimates if there are any, else the controller's telemetry (the first
        # TELEMETRY_ROWS + 1: a panel shows no more)
        names += theta or tel[:TELEMETRY_ROWS + 1]
        self.names = names
        self.usecols = [self.columns.index(c) for c in names]
        self.index = {c: i for i, c in enumerate(names)}
        return True

    def read(self, max_bytes: int = 4 << 20) -> np.ndarray:
        if not self._open():
            return np.empty((0, 0))
        chunk = self._f.read(max_bytes)
        if not chunk:
            return np.empty((0, len(self.names)))
        data = self._buf + chunk
        cut = data.rfind(b"\n")
        if cut < 0:
            self._buf = data
            return np.empty((0, len(self.names)))
        self._buf = data[cut + 1:]
        lines = data[:cut].split(b"\n")
        rows = []
        use = self.usecols
        width = len(self.columns)
        for line in lines:
            parts = line.split(b",")
            if len(parts) != width:
                continue
            try:
                rows.append([float(parts[i]) for i in use])
            except ValueError:
                continue
        return np.array(rows, dtype=float).reshape(-1, len(use))

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


# ---------------------------------------------------------------------------- state


class DashState:
    """Everything the dashboard shows, from snapshots and record rows. Pure: no clock reads
    (``now`` is passed in), no I/O."""

    LAT_BINS = np.arange(0.0, 5000.5, 0.5)     # µs; lateness and host time histograms

    def __init__(self, spec: DashSpec):
        self.spec = spec
        self.snap: dict[str, float] | None = None
        self.snaps = 0
        self.t0: float | None = None
        self.now = 0.0
        self.rate_hist: deque[tuple[float, float]] = deque(maxlen=64)
        self.frames_hist: deque[tuple[float, float]] = deque(maxlen=64)
        # tracking, from the records: experiment so far and the evaluation window
        self.n_all = 0
        self.sq_all = [0.0, 0.0]
        self.max_all = [0.0, 0.0]
        self.n_win = 0
        self.sq_win = [0.0, 0.0]
        self.max_win = [0.0, 0.0]
        self.ae_sum = 0.0
        self.ae_sum_all = 0.0
        self.records = 0
        self.exp_t = float("nan")
        self.trace: list[deque] = [deque(maxlen=240), deque(maxlen=240)]
        self._bin: list[float] = [0.0, 0.0]
        self._bin_t = None
        self.trace_bin_s = 0.025
        self.lat_hist = np.zeros(len(self.LAT_BINS) - 1)
        self.host_hist = np.zeros(len(self.LAT_BINS) - 1)
        self.lat_max = 0.0
        self.host_max = 0.0
        self.overruns_rec = 0
        self.missing_rec = 0
        self.tpdos = 0
        self.cycles_rec = 0
        self.estimates: dict[str, float] = {}
        # a controller without adaptive estimates: its telemetry, latest value and range
        self.telemetry: dict[str, float] = {}
        self.tel_range: dict[str, tuple[float, float]] = {}
        self.snap_trace_used = False
        self.stop_requested: str | None = None
        self.final: dict | None = None
        self.snapshots_dropped = 0

    # ------------------------------------------------------------------ inputs
    def on_snapshot(self, s: dict[str, float], now: float) -> None:
        if self.t0 is None:
            self.t0 = now
        self.snap = s
        self.snaps += 1
        self.now = now
        self.rate_hist.append((now, s.get("cycle", 0.0)))
        if "frames_sent" in s and "frames_received" in s:
            self.frames_hist.append((now, s["frames_sent"] + s["frames_received"]))
        for k, v in s.items():
            if k.startswith("tel_theta_"):
                self.estimates[k[4:]] = v
        if self.records == 0 and int(s.get("phase", -1)) == _EXPERIMENT:
            # no records (yet): the snapshots' error is the trace
            ex, ey = s.get("err_x_um", math.nan), s.get("err_y_um", math.nan)
            self.snap_trace_used = True
            self.trace[0].append(abs(ex))
            self.trace[1].append(abs(ey))

    def tick(self, now: float) -> None:
        if self.t0 is None:
            self.t0 = now
        self.now = now

    def on_records(self, rows: np.ndarray, idx: dict[str, int]) -> None:
        if rows.size == 0:
            return
        if self.snap_trace_used:
            self.trace = [deque(maxlen=240), deque(maxlen=240)]
            self.snap_trace_used = False
        n = len(rows)
        self.records += n
        self.cycles_rec += n
        lat = rows[:, idx["lateness_us"]] if "lateness_us" in idx else np.empty(0)
        host = rows[:, idx["host_us"]] if "host_us" in idx else np.empty(0)
        for arr, hist, attr in ((lat, self.lat_hist, "lat_max"), (host, self.host_hist, "host_max")):
            a = arr[np.isfinite(arr)]
            if a.size:
                hist += np.histogram(np.clip(a, 0.0, self.LAT_BINS[-1] - 1e-9), self.LAT_BINS)[0]
                setattr(self, attr, max(getattr(self, attr), float(a.max())))
        if "overrun" in idx:
            self.overruns_rec += int(np.nansum(rows[:, idx["overrun"]]))
        if "missing" in idx:
            m = rows[:, idx["missing"]].astype(int)
            self.missing_rec += int(np.count_nonzero(m))
            self.tpdos += int(2 * n - np.count_nonzero(m & 1) - np.count_nonzero(m & 2))
        for name, i in idx.items():
            if name.startswith("tel_theta_"):
                v = rows[-1, i]
                if v == v:
                    self.estimates[name[4:]] = float(v)
            elif name.startswith("tel_"):
                col = rows[:, i]
                col = col[np.isfinite(col)]
                if col.size:
                    key = name[4:]
                    self.telemetry[key] = float(col[-1])
                    lo, hi = float(col.min()), float(col.max())
                    if key in self.tel_range:
                        lo0, hi0 = self.tel_range[key]
                        lo, hi = min(lo, lo0), max(hi, hi0)
                    self.tel_range[key] = (lo, hi)
        ph = rows[:, idx["phase"]]
        exp = rows[ph == _EXPERIMENT]
        if not len(exp):
            return
        t = exp[:, idx["t_s"]]
        ex = (exp[:, idx["pos_x_mm"]] - exp[:, idx["ref_x_mm"]]) * 1000.0
        ey = (exp[:, idx["pos_y_mm"]] - exp[:, idx["ref_y_mm"]]) * 1000.0
        ok = np.isfinite(ex) & np.isfinite(ey)
        t, ex, ey = t[ok], ex[ok], ey[ok]
        if not len(t):
            return
        self.exp_t = float(t[-1])
        self.n_all += len(t)
        for i, e in enumerate((ex, ey)):
            self.sq_all[i] += float(np.dot(e, e))
            self.max_all[i] = max(self.max_all[i], float(np.max(np.abs(e))))
        self.ae_sum_all += float(np.sum(np.hypot(ex, ey)))
        w = t >= self.spec.evaluation_start_s
        if self.spec.evaluation_end_s is not None:
            w &= t < self.spec.evaluation_end_s
        if w.any():
            wx, wy = ex[w], ey[w]
            self.n_win += int(w.sum())
            for i, e in enumerate((wx, wy)):
                self.sq_win[i] += float(np.dot(e, e))
                self.max_win[i] = max(self.max_win[i], float(np.max(np.abs(e))))
            self.ae_sum += float(np.sum(np.hypot(wx, wy)))
        # the trace: max |e| per 50 ms of experiment time
        b = self.trace_bin_s
        for tk, a, bb in zip(t, np.abs(ex), np.abs(ey)):
            k = int(tk // b)
            if self._bin_t is None:
                self._bin_t = k
            if k != self._bin_t:
                self.trace[0].append(self._bin[0])
                self.trace[1].append(self._bin[1])
                self._bin = [0.0, 0.0]
                self._bin_t = k
            if a > self._bin[0]:
                self._bin[0] = float(a)
            if bb > self._bin[1]:
                self._bin[1] = float(bb)

    # ------------------------------------------------------------------ derived
    def rms(self, axis: int) -> tuple[float | None, float | None, bool]:
        """(RMS, max, in the evaluation window) of one axis so far."""
        if self.n_win:
            return math.sqrt(self.sq_win[axis] / self.n_win), self.max_win[axis], True
        if self.n_all:
            return math.sqrt(self.sq_all[axis] / self.n_all), self.max_all[axis], False
        return None, None, False

    def ae(self) -> tuple[float | None, bool]:
        if self.n_win:
            return self.ae_sum / self.n_win, True
        if self.n_all:
            return self.ae_sum_all / self.n_all, False
        return None, False

    @staticmethod
    def _per_s(hist) -> float | None:
        if len(hist) < 2:
            return None
        t_end, c_end = hist[-1]
        for t, c in hist:
            if t_end - t <= 1.5:
                break
        dt = t_end - t
        return (c_end - c) / dt if dt > 0.2 else None

    def rate_hz(self) -> float | None:
        """Cycles per second of wall time, over the last ~1.5 s of snapshots."""
        return self._per_s(self.rate_hist)

    def frames_per_s(self) -> float | None:
        """Frames per second counted by the loop, when its snapshots carry the counters."""
        return self._per_s(self.frames_hist)

    def percentile(self, which: str, q: float) -> float | None:
        h = self.lat_hist if which == "lateness" else self.host_hist
        total = h.sum()
        if total <= 0:
            return None
        k = min(int(np.searchsorted(np.cumsum(h), q / 100.0 * total)), len(h) - 1)
        return float(0.5 * (self.LAT_BINS[k] + self.LAT_BINS[k + 1]))  # the bin's middle: ±0.25 µs

    def phase(self) -> int:
        return int(self.snap["phase"]) if self.snap else -1

    def t_exp(self) -> float:
        if self.snap and self.snap.get("t_s", math.nan) == self.snap.get("t_s", math.nan):
            return float(self.snap["t_s"])
        return self.exp_t

    def elapsed_s(self) -> float:
        return 0.0 if self.t0 is None else self.now - self.t0


# ---------------------------------------------------------------------------- rendering


def _n(v, fmt: str, dash: str = "—") -> str:
    if v is None or (isinstance(v, float) and v != v):
        return dash
    return format(v, fmt)


def _err_style(v_um: float | None, limit_um: float) -> str:
    if v_um is None or v_um != v_um:
        return "dim"
    a = abs(v_um)
    if a >= 0.8 * limit_um:
        return "bold red"
    if a >= 0.4 * limit_um:
        return "yellow"
    return "green"


def _fmt_s(s: float) -> str:
    if s != s:
        return "—"
    s = max(0.0, s)
    m, sec = divmod(s, 60.0)
    return f"{int(m)}:{sec:04.1f}" if m else f"{sec:.1f} s"


def _tracking(st: DashState, spark_w: int = 48):
    from rich.table import Table
    from rich.text import Text

    sp = st.spec
    s = st.snap or {}
    t = Table(expand=True, box=None, pad_edge=False, header_style="bold")
    t.add_column("axis")
    t.add_column("reference mm", justify="right")
    t.add_column("position mm", justify="right")
    t.add_column("error µm", justify="right")
    t.add_column("RMS µm", justify="right")
    t.add_column("max µm", justify="right")
    t.add_column(f"|error| trace, max per {int(st.trace_bin_s * 1000)} ms" if spark_w >= 30 else "|e| trace",
                 no_wrap=True, ratio=1)
    lim = sp.following_error_um
    live = int(s.get("phase", -1)) == _EXPERIMENT and st.final is None
    for i, ax in enumerate("xy"):
        e = s.get(f"err_{ax}_um")
        rms, mx, in_win = st.rms(i)
        top = max((v for v in list(st.trace[i])[-spark_w:] if v == v), default=0.0)
        spark = Text(sparkline(st.trace[i], spark_w, top or None), style=_err_style(top, lim))
        spark.append((f" {top:.0f}" if top >= 10 else f" {top:.1f}") if top else "", style="dim")
        t.add_row(ax.upper(), _n(s.get(f"ref_{ax}_mm"), "+.4f"), _n(s.get(f"pos_{ax}_mm"), "+.4f"),
                  Text(_n(e, "+.2f"), style=_err_style(e, lim) if live else "dim"),
                  Text(_n(rms, ".2f"), style=_err_style(rms, lim)),
                  Text(_n(mx, ".2f"), style=_err_style(mx, lim)), spark)
    ae, in_win = st.ae()
    _, _, win = st.rms(0)
    where = (f"evaluation window t ≥ {sp.evaluation_start_s:g} s" if win else
             (f"since the experiment started; the window opens at t = {sp.evaluation_start_s:g} s"
              if st.n_all else "no experiment samples yet"))
    foot = Text.assemble(("Ae (average composite) ", "bold"), (f"{_n(ae, '.2f')} µm", _err_style(ae, lim)),
                         (f"   RMS, max and Ae: eq (33), {where}", "dim"))
    from rich.console import Group

    return Group(t, foot)


def _has_estimates(st: DashState) -> bool:
    return bool(st.spec.initial_estimates or st.estimates)


def _telemetry_rows(st: DashState) -> list[str]:
    """The telemetry a controller without adaptive estimates shows (its declared names, in
    its order; those seen in the records if the spec has none)."""
    names = [n for n in st.spec.telemetry_names if not n.startswith("theta_")] or list(st.telemetry)
    return names


def _estimates_title(st: DashState) -> str:
    return "Adaptive estimates" if _has_estimates(st) or not _telemetry_rows(st) else "Controller telemetry"


def _estimates_height(st: DashState) -> int:
    if _has_estimates(st):
        return max(1, len(st.spec.initial_estimates) or len(st.estimates)) + 3
    n = len(_telemetry_rows(st))
    return min(n, TELEMETRY_ROWS) + (1 if n > TELEMETRY_ROWS else 0) + 3 if n else 3


def _telemetry(st: DashState):
    """Any controller's telemetry, generically: name (unit from its suffix), latest value and
    the range seen so far."""
    from rich.table import Table

    from pumhil.controllers.telemetry import estimate_label

    names = _telemetry_rows(st)
    t = Table(expand=True, box=None, pad_edge=False, header_style="bold")
    t.add_column("signal")
    t.add_column("now", justify="right")
    t.add_column("min", justify="right")
    t.add_column("max", justify="right")
    for n in names[:TELEMETRY_ROWS]:
        lo, hi = st.tel_range.get(n, (None, None))
        t.add_row(estimate_label(n), _n(st.telemetry.get(n), ".4g"), _n(lo, ".4g"), _n(hi, ".4g"))
    if len(names) > TELEMETRY_ROWS:
        t.add_row(f"… {len(names) - TELEMETRY_ROWS} more in records.csv (tel_*)", "", "", "", style="dim")
    return t


def _estimates(st: DashState):
    from rich.table import Table
    from rich.text import Text

    init = st.spec.initial_estimates
    names = list(init) or sorted(st.estimates)
    if not names:
        if _telemetry_rows(st):
            return _telemetry(st)
        return Text(f"{st.spec.controller} has no adaptive estimates and reports no telemetry",
                    style="dim")
    from pumhil.controllers.telemetry import estimate_label

    t = Table(expand=True, box=None, pad_edge=False, header_style="bold")
    t.add_column("estimate")
    t.add_column("now", justify="right")
    t.add_column("initial", justify="right")
    t.add_column("change", justify="right")
    for n in names:
        now = st.estimates.get(n)
        i0 = init.get(n)
        if now is None or i0 is None:
            ch = "—"
        elif i0 != 0:
            ch = f"{(now - i0) / abs(i0) * 100:+.0f} %"
        else:
            ch = f"{now - i0:+.4g}"
        t.add_row(estimate_label(n), _n(now, ".4g"), _n(i0, ".4g"), ch)
    return t


def _loop(st: DashState, wide: bool = True):
    from rich.table import Table
    from rich.text import Text

    sp = st.spec
    s = st.snap or {}
    t = Table.grid(padding=(0, 2), expand=True)
    for _ in range(2 if wide else 1):
        t.add_column(style="bold", no_wrap=True)
        t.add_column(ratio=1)
    rate = st.rate_hz()
    target = 1.0 / sp.period_s
    rate_txt = (f"{_n(rate, '.0f')} Hz" + (" (lockstep: as fast as the bus goes)" if sp.lockstep
                                           else f" (target {target:.0f})"))
    rate_ok = sp.lockstep or (rate is not None and abs(rate - target) < 0.05 * target)
    p50, p99 = st.percentile("lateness", 50), st.percentile("lateness", 99)
    late_style = "green" if (p99 or 0) < 0.5 * sp.late_threshold_us else "yellow"
    h50, h99 = st.percentile("host", 50), st.percentile("host", 99)
    ov = int(s.get("overruns", st.overruns_rec) or 0)
    miss = int(s.get("missing_samples", st.missing_rec) or 0)
    dropped = int(s.get("records_dropped", 0) or 0)
    lat_max = st.lat_max if st.records else s.get("lateness_max_us")
    host_max = st.host_max if st.records else s.get("host_max_us")
    cells = [
        ("rate", Text(rate_txt, style="green" if rate_ok else "yellow")),
        ("lateness", Text(f"p50 {_n(p50, '.0f')} µs  p99 {_n(p99, '.0f')} µs  max "
                          f"{_n(lat_max, '.0f')} µs", style=late_style)),
        ("host time", Text(f"p50 {_n(h50, '.0f')} µs  p99 {_n(h99, '.0f')} µs  max {_n(host_max, '.0f')} µs")),
        ("overruns", Text(f"{ov} late cycles (> {sp.late_threshold_us:.0f} µs)",
                          style="green" if ov == 0 else "yellow")),
        ("missing", Text(f"{miss} cycles without both samples", style="green" if miss == 0 else "yellow")),
        ("dropped", Text(f"{dropped} records, {st.snapshots_dropped} snapshots",
                         style="green" if dropped == 0 else "yellow")),
    ]
    if wide:
        for a, b in zip(cells[:3], cells[3:]):
            t.add_row(*a, *b)
    else:
        for c in cells:
            t.add_row(*c)
    return t


def _bus(st: DashState):
    from rich.table import Table
    from rich.text import Text

    from pumhil.protocol.timing import cycle_budget

    sp = st.spec
    s = st.snap or {}
    t = Table.grid(padding=(0, 1))
    t.add_column(style="bold")
    t.add_column()
    rate = st.rate_hz()
    if rate and sp.lockstep:
        rate = 1.0 / sp.period_s  # per simulated second: the wall-clock rate is not the bus's
    b = cycle_budget(sp.bitrate, 2, 0.0, period_s=sp.period_s)
    measured = st.frames_per_s()
    counted = "frames_sent" in s and "frames_received" in s  # when the loop publishes them
    if counted:
        t.add_row("frames", f"{int(s['frames_sent'])} sent, {int(s['frames_received'])} received"
                  + (f", {measured:.0f}/s" if measured is not None else ""))
    if rate:
        fps = rate * (3.0 + (st.tpdos / st.cycles_rec if st.cycles_rec else 2.0)) + _HEARTBEATS_PER_S
        load = (rate * b.cycle_bits + b.heartbeat_load * sp.bitrate) / sp.bitrate
        if not counted:
            t.add_row("frames/s", f"≈ {fps:.0f}" + (" per simulated second" if sp.lockstep else ""))
        t.add_row("load", Text(f"≈ {load * 100:.0f} % of {sp.bitrate / 1e6:g} Mbit/s (worst-case bits)",
                               style="green" if load < 0.7 else "yellow"))
    else:
        if not counted:
            t.add_row("frames/s", "—")
        t.add_row("load", f"— of {sp.bitrate / 1e6:g} Mbit/s")
    errs = int(s.get("bus_errors", 0) or 0)
    miss = int(s.get("missing_samples", 0) or 0)
    t.add_row("errors", Text(f"{errs} frame errors, {miss} missing samples",
                             style="green" if errs == 0 and miss == 0 else "yellow"))
    return t


def _drives(st: DashState):
    from rich.table import Table
    from rich.text import Text

    from pumhil.protocol.cia402 import decode_statusword
    from pumhil.protocol.definitions import NmtState, State

    sp = st.spec
    s = st.snap or {}
    inferred = not any(s.get(f"nmt_{a}", -1) >= 0 for a in "xy")  # no heartbeat read yet
    caption, cstyle = None, "dim"
    if st.final is not None:
        ok = st.final.get("drives_disabled_confirmed")
        caption = ("after the run: both drives report disabled" if ok else
                   "after the run: drives NOT confirmed disabled (check them)")
        cstyle = "green" if ok else "bold red"
    elif inferred and s:
        caption = "*from the TPDOs (they flow only in NMT operational)"
    t = Table(expand=True, box=None, pad_edge=False, header_style="bold", caption=caption,
              caption_style=cstyle, caption_justify="left")
    t.add_column("node", no_wrap=True)
    t.add_column("NMT", no_wrap=True)
    t.add_column("CiA 402 state", no_wrap=True)
    t.add_column("statusword", no_wrap=True)
    t.add_column("faults / flags", ratio=1)
    nmt_names = {v.value: v.name.lower().replace("_", "-") for v in NmtState}
    for i, ax in enumerate("xy"):
        sw = s.get(f"status_{ax}")
        if s.get(f"nmt_{ax}", -1) >= 0:
            nmt = nmt_names.get(int(s[f"nmt_{ax}"]), f"0x{int(s[f'nmt_{ax}']):02X}")
        elif sw:
            nmt = "operational*"   # TPDO1 flows only in NMT operational
        else:
            nmt = "—"
        if sw is None or sw != sw:
            t.add_row(f"{sp.node_ids[i]} ({ax.upper()})", nmt, "—", "", "")
            continue
        d = decode_statusword(int(sw))
        style = ("green" if d.state is State.OPERATION_ENABLED else
                 "bold red" if d.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) else "yellow")
        flags = [name.replace("_", " ") for name in ("fault", "watchdog_tripped", "internal_limit",
                                                     "pos_limit_switch", "neg_limit_switch", "warning")
                 if getattr(d, name)]
        t.add_row(f"{sp.node_ids[i]} ({ax.upper()})", nmt,
                  Text(d.state.name.lower().replace("_", " "), style=style), f"0x{int(sw):04X}",
                  Text(", ".join(flags) or "none", style="bold red" if flags else "green"))
    return t


def _safety(st: DashState):
    from rich.text import Text

    from pumhil.rt.safety import Reason

    s = st.snap or {}
    code = int(s.get("safety", 0) or 0)
    if st.final is not None:
        return Text(final_line(st.final, st.spec), style=_final_style(st.final))
    if code:
        try:
            label = Reason(code).label.replace("_", " ")
        except ValueError:
            label = f"code {code}"
        return Text(f"TRIPPED: {label} — the drives are being stopped", style="bold red")
    if st.stop_requested:
        return Text(f"stop requested ({st.stop_requested}): stopping the drives safely…", style="bold yellow")
    ph = st.phase()
    if ph < 0:
        return Text("waiting for the loop's first snapshot…", style="dim")
    return Text("armed, no trip: limits, following error, samples, drives, heartbeats watched",
                style="green")


def _final_style(doc: dict) -> str:
    return {"ok": "bold green", "stopped": "bold yellow"}.get(doc.get("status"), "bold red")


def final_line(doc: dict, spec: DashSpec | None = None) -> str:
    """The one line that says how the run ended."""
    from pumhil.controllers.registry import label

    st = doc.get("status", "?")
    head = {"ok": "FINISHED", "stopped": "STOPPED"}.get(st, "FAULT")
    what = ""
    if spec is not None:
        what = f" {spec.experiment} with {label(spec.controller)}"
    reason = doc.get("stop_reason")
    x, y = doc.get("x") or {}, doc.get("y") or {}
    nums = ""
    if x.get("rms_um") is not None:
        nums = (f": X µe {x['rms_um']:.2f} Me {x['max_um']:.2f}, Y µe {y['rms_um']:.2f} "
                f"Me {y['max_um']:.2f}, Ae {doc.get('ae_um', 0.0):.2f} µm")
    return (f"{head}{what} (exit {doc.get('exit_code', '?')})" + nums
            + (f" — stop: {reason}" if reason else ""))


def _header(st: DashState, wide: bool = True):
    from rich.progress_bar import ProgressBar
    from rich.table import Table
    from rich.text import Text

    from pumhil.controllers.registry import label

    sp = st.spec
    ph = st.phase()
    t_exp = st.t_exp()
    dur = sp.duration_s
    if ph >= _RAMP_DOWN or (st.final is not None):
        done = dur
    elif ph == _EXPERIMENT and t_exp == t_exp:
        done = min(max(t_exp, 0.0), dur)
    else:
        done = 0.0
    title = Text.assemble(("pumhil run ", "bold"), (sp.experiment, "bold cyan"), " with ",
                          (label(sp.controller), "bold cyan"), f"  {sp.mode}")
    phase = PHASE_LABEL[ph] if 0 <= ph < len(PHASE_LABEL) else "starting"
    if st.final is not None:
        phase = "done"
    remaining = dur - done
    status = Text(f"{phase} · t {_fmt_s(done)} / {_fmt_s(dur)} · remaining {_fmt_s(remaining)} · "
                  f"wall {_fmt_s(st.elapsed_s())}")
    bar = ProgressBar(total=dur, completed=done, width=None)
    g = Table.grid(expand=True, padding=(0, 1))
    if wide:
        g.add_column(no_wrap=True)
        g.add_column(ratio=1)
        g.add_column(no_wrap=True, justify="right")
        g.add_row(title, bar, status)
    else:
        g.add_column(ratio=1)
        g.add_row(title)
        g.add_row(bar)
        g.add_row(status)
    return g


def render(st: DashState):
    """The whole dashboard as one rich renderable, laid out for the console's width."""
    return _Dashboard(st)


WIDE = 140
KEYS = "[bold]q[/] or [bold]Ctrl-C[/]: stop safely"


class _Dashboard:
    """A Layout of fixed-height rows (each panel renders into its own region, no measuring
    across panels), printed at its own height: side by side from ``WIDE`` columns on, stacked
    below."""

    def __init__(self, st: DashState):
        self.st = st

    def layout(self, width: int):
        from rich.layout import Layout
        from rich.panel import Panel
        from rich.text import Text

        st = self.st
        wide = width >= WIDE
        est_h = _estimates_height(st)
        drives_h, bus_h = 6, 5
        f = st.final
        safety_style = ("red" if (st.snap or {}).get("safety") or (f and f.get("status") == "fault")
                        else "yellow" if st.stop_requested or (f and f.get("status") == "stopped")
                        else "green")
        spark_w = max(10, min(48, width - 70))
        head = Layout(Panel(_header(st, wide), title="[bold]pumhil[/] · live", border_style="cyan",
                            subtitle=KEYS, subtitle_align="right"),
                      size=3 if wide else 5)
        track = Layout(Panel(_tracking(st, spark_w), title="Tracking (µm)", border_style="blue"), size=6)
        est = Panel(_estimates(st), title=_estimates_title(st), border_style="blue")
        drv = Panel(_drives(st), title="Drives", border_style="blue")
        bus = Panel(_bus(st), title="Bus", border_style="blue")
        loop = Layout(Panel(_loop(st, wide), title="Loop", border_style="blue"), size=5 if wide else 8)
        safety = Layout(Panel(_safety(st), title="Safety", border_style=safety_style), size=3)
        if wide:
            mid = Layout(size=max(est_h, drives_h + bus_h))
            right = Layout()
            right.split_column(Layout(drv, size=drives_h), Layout(bus, size=bus_h))
            mid.split_row(Layout(est), right)
            # a short terminal crops the bottom: what matters most comes first
            rows = [head, track, safety, mid, loop]
        else:
            rows = [head, safety, track, Layout(drv, size=drives_h), loop,
                    Layout(bus, size=bus_h), Layout(est, size=est_h)]
        root = Layout()
        root.split_column(*rows)
        return root, sum(r.size for r in rows)

    def __rich_console__(self, console, options):
        root, height = self.layout(options.max_width)
        yield from root.__rich_console__(console, options.update(height=height))


# ---------------------------------------------------------------------------- the process


def _child_main(spec: DashSpec, conn) -> None:
    """Entry of the dashboard process."""
    import select
    import termios
    import tty

    from rich.console import Console
    from rich.live import Live

    from pumhil.rt.snapshot import SnapshotReader

    try:
        os.nice(10)
    except OSError:
        pass
    try:
        cpus = sorted(os.sched_getaffinity(0))
        loop_cpu = spec.loop_cpu if spec.loop_cpu is not None else cpus[-1]
        others = {c for c in cpus if c != loop_cpu}
        if others:
            os.sched_setaffinity(0, others)
    except (OSError, AttributeError):
        pass
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG: never outlive pumhil run
    except (OSError, AttributeError):
        pass

    state = DashState(spec)
    stop = {"quit": False}

    def request_stop(why: str) -> None:
        if state.stop_requested is None:
            state.stop_requested = why
        try:
            os.kill(spec.loop_pid, signal.SIGINT)
        except ProcessLookupError:
            pass

    def on_sigint(signum, frame):
        # Ctrl-C reached the whole foreground group (the loop too); make sure the loop got it
        request_stop("Ctrl-C")

    def on_sigterm(signum, frame):
        stop["quit"] = True

    signal.signal(signal.SIGINT, on_sigint)
    signal.signal(signal.SIGTERM, on_sigterm)

    tty_fd = None
    saved = None
    try:
        tty_fd = os.open("/dev/tty", os.O_RDONLY | os.O_NONBLOCK)
        saved = termios.tcgetattr(tty_fd)
        tty.setcbreak(tty_fd)  # keys one by one, no echo; Ctrl-C still raises SIGINT
    except (OSError, termios.error):
        if tty_fd is not None:
            os.close(tty_fd)
        tty_fd = None

    reader = None
    tail = RecordsTail(Path(spec.run_dir) / "records.csv")
    # COLUMNS/LINES are a snapshot from whoever exported them (a shell, at its start): rich
    # prefers them to the terminal's real size, which would also freeze the size on a resize
    environ = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    console = Console(file=sys.__stdout__, force_terminal=True, _environ=environ)
    period = 1.0 / spec.refresh_hz
    try:
        with Live(render(state), console=console, screen=True, auto_refresh=False,
                  redirect_stdout=False, redirect_stderr=False, transient=False) as live:
            next_t = time.monotonic()
            while not stop["quit"]:
                now = time.monotonic()
                if reader is None:
                    try:
                        reader = SnapshotReader(spec.snapshot_ring)
                    except (FileNotFoundError, ValueError, OSError):
                        reader = None
                if reader is not None:
                    try:
                        snap = reader.latest()
                        state.snapshots_dropped = reader.dropped
                    except (TypeError, ValueError, OSError):
                        snap = None
                    if snap is not None:
                        state.on_snapshot(snap, now)
                state.tick(now)
                rows = tail.read()
                if rows.size:
                    state.on_records(rows, tail.index)
                if tty_fd is not None:
                    try:
                        r, _, _ = select.select([tty_fd], [], [], 0)
                        if r:
                            keys = os.read(tty_fd, 64)
                            if b"q" in keys or b"Q" in keys:
                                request_stop("q")
                            if b"\x03" in keys:
                                request_stop("Ctrl-C")
                    except OSError:
                        pass
                if conn.poll(0):
                    try:
                        msg = conn.recv()
                    except (EOFError, OSError):
                        msg = {"status": "fault", "stop_reason": "pumhil run went away"}
                    state.final = msg
                    rows = tail.read()
                    if rows.size:
                        state.on_records(rows, tail.index)
                    live.update(render(state), refresh=True)
                    break
                live.update(render(state), refresh=True)
                next_t += period
                delay = next_t - time.monotonic()
                if delay < 0:
                    next_t = time.monotonic()
                    delay = 0.0
                time.sleep(delay)
        # back on the normal screen: leave the last frame and the final state line there
        if state.final is not None:
            console.print(render(state))
            console.print(final_line(state.final, spec), style=_final_style(state.final),
                          highlight=False)
    finally:
        if tty_fd is not None:
            try:
                if saved is not None:
                    termios.tcsetattr(tty_fd, termios.TCSADRAIN, saved)
            finally:
                os.close(tty_fd)
        tail.close()
        if reader is not None:
            reader.close()


class Dashboard:
    """The parent's handle of the dashboard process (``pumhil run`` on a terminal)."""

    def __init__(self, spec: DashSpec):
        import multiprocessing as mp

        self.spec = spec
        ctx = mp.get_context("spawn")
        recv_end, self._tx = ctx.Pipe(duplex=False)
        self._tty_saved = _save_tty()
        self.proc = ctx.Process(target=_child_main, args=(spec, recv_end), name="pumhil-dashboard",
                                daemon=True)
        self._recv_end = recv_end

    def start(self) -> "Dashboard":
        self.proc.start()
        self._recv_end.close()
        return self

    def finish(self, doc: dict, timeout_s: float = 5.0) -> None:
        """Tell the dashboard how the run ended; it draws the final frame and exits."""
        try:
            self._tx.send({k: doc.get(k) for k in ("status", "stop_reason", "exit_code", "x", "y",
                                                   "ae_um", "timing", "bus",
                                                   "drives_disabled_confirmed")})
        except (OSError, BrokenPipeError):
            pass
        self.close(timeout_s)

    def close(self, timeout_s: float = 2.0) -> None:
        clean = True
        if self.proc.pid is not None:
            self.proc.join(timeout_s)
            if self.proc.exitcode is None:
                self.proc.terminate()
                self.proc.join(2.0)
            clean = self.proc.exitcode == 0
        _restore_tty(self._tty_saved, left_screen=clean)
        try:
            self._tx.close()
        except OSError:
            pass


def _save_tty():
    try:
        import termios

        fd = sys.stdin.fileno()
        if os.isatty(fd):
            return fd, termios.tcgetattr(fd)
    except (OSError, ValueError, ImportError, AttributeError):
        pass
    return None


def _restore_tty(saved, left_screen: bool = True) -> None:
    """The terminal as it was before the dashboard (keys mode; and, if the dashboard died in
    the alternate screen, back to the normal screen with the cursor shown)."""
    if not saved:
        return
    try:
        import termios

        termios.tcsetattr(saved[0], termios.TCSADRAIN, saved[1])
    except (OSError, ValueError, ImportError):
        pass
    if left_screen:
        return
    try:
        if os.isatty(sys.__stdout__.fileno()):
            sys.__stdout__.write("\x1b[?1049l\x1b[?25h\n")
            sys.__stdout__.flush()
    except (OSError, ValueError, AttributeError):
        pass


def wanted(plan) -> bool:
    """A dashboard for this run? On a terminal, unless ``--no-dashboard``/``--quiet``."""
    if not getattr(plan, "dashboard", True) or getattr(plan, "quiet", False):
        return False
    if os.environ.get("TERM") == "dumb":
        return False
    try:
        fd = sys.stdout.fileno()
        # in a background process group (``cmd &``, under ``timeout``) every touch of the
        # terminal would stop the whole group with SIGTTOU: plain lines instead
        return os.isatty(fd) and os.tcgetpgrp(fd) == os.getpgrp()
    except (OSError, ValueError, AttributeError):
        return False


def spec_for(plan, snapshot_ring: str, loop_pid: int) -> DashSpec:
    from pumhil.controllers.telemetry import initial_estimates

    stage, exp = plan.stage, plan.experiment
    duration = exp.duration_s if plan.duration_s is None else min(plan.duration_s, exp.duration_s)
    mode = ("simulator, lockstep" if plan.lockstep else "simulator, real time") if plan.sim else "bus"
    return DashSpec(
        snapshot_ring=snapshot_ring, loop_pid=loop_pid, run_dir=str(plan.out_dir),
        experiment=exp.name, controller=plan.controller, mode=mode, duration_s=duration,
        evaluation_start_s=exp.evaluation.start_s, evaluation_end_s=exp.evaluation.end_s,
        node_ids=(stage.axes.x.node_id, stage.axes.y.node_id), bitrate=plan.bitrate,
        period_s=stage.loop.period_s, lockstep=plan.lockstep,
        following_error_um=stage.limits.following_error_mm * 1000.0,
        late_threshold_us=stage.safety.late_threshold_s * 1e6,
        initial_estimates=initial_estimates(plan.controller, stage),
        telemetry_names=tuple(plan.telemetry_names),
        loop_cpu=stage.loop.cpu)


def maybe_start(plan, snapshot_ring: str, loop_pid: int) -> Dashboard | None:
    """Start the dashboard process when :func:`wanted`; None otherwise (then ``pumhil run``
    prints its plain progress lines instead)."""
    if not wanted(plan):
        return None
    return Dashboard(spec_for(plan, snapshot_ring, loop_pid)).start()
