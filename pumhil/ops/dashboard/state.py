"""What the dashboard knows: its spec (pickled to the process) and the state that snapshots and
record rows build up. Pure: no clock reads (``now`` is passed in), no I/O."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pumhil.rt.phases import Phase

__all__ = ["DashSpec", "DashState", "ErrorSums", "TELEMETRY_ROWS", "STALE_AFTER_S"]

#: A controller's telemetry rows the panel shows at most (the rest: records.csv)
TELEMETRY_ROWS = 12
#: No new snapshot for longer than this (wall clock; they come ~15 Hz): the header says so.
STALE_AFTER_S = 0.5
_TRACE_LEN = 240                  # |error| trace: bins kept per axis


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
    pdo_dlcs: tuple[int, int]
    """Data bytes of each axis' (TPDO1, RPDO1): the profile's mapping, for the load estimate."""
    heartbeats: int
    """The nodes producing a heartbeat (two, or four with separate encoder modules)."""
    period_s: float = 0.001
    lockstep: bool = False
    following_error_um: float = 200.0
    late_threshold_us: float = 500.0
    initial_estimates: dict[str, float] = field(default_factory=dict)
    telemetry_names: tuple[str, ...] = ()   # the controller's (records.csv: tel_<name>)
    refresh_hz: float = 10.0
    loop_cpu: int | None = None


class ErrorSums:
    """Running eq (33) sums of the tracking error (µm) over the samples added so far."""

    def __init__(self) -> None:
        self.n = 0
        self.sq = [0.0, 0.0]
        self.max = [0.0, 0.0]
        self.ae_sum = 0.0

    def add(self, ex: np.ndarray, ey: np.ndarray) -> None:
        self.n += len(ex)
        for i, e in enumerate((ex, ey)):
            self.sq[i] += float(np.dot(e, e))
            self.max[i] = max(self.max[i], float(np.max(np.abs(e))))
        self.ae_sum += float(np.sum(np.hypot(ex, ey)))

    def rms(self, axis: int) -> float:
        return math.sqrt(self.sq[axis] / self.n)

    def ae(self) -> float:
        return self.ae_sum / self.n


def _new_trace() -> list[deque[float]]:
    return [deque(maxlen=_TRACE_LEN), deque(maxlen=_TRACE_LEN)]


class DashState:
    """Everything the dashboard shows, from snapshots and record rows. Pure: no clock reads
    (``now`` is passed in), no I/O."""

    LAT_BINS = np.arange(0.0, 5000.5, 0.5)     # µs; lateness and host time histograms

    def __init__(self, spec: DashSpec):
        self.spec = spec
        self.snap: dict[str, float] | None = None
        self.snaps = 0
        self.snap_at: float | None = None     # when the latest snapshot arrived
        self.snap_exp_t = math.nan            # the latest experiment time in a snapshot
        self.now = 0.0
        self.rate_hist: deque[tuple[float, float]] = deque(maxlen=64)
        self.frames_hist: deque[tuple[float, float]] = deque(maxlen=64)
        # tracking, from the records: the experiment so far and the evaluation window
        self.so_far = ErrorSums()
        self.in_window = ErrorSums()
        self.records = 0
        self.exp_t = float("nan")
        self.trace = _new_trace()
        self._bin: list[float] = [0.0, 0.0]
        self._bin_t: int | None = None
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
        self.final: dict[str, Any] | None = None
        self.snapshots_dropped = 0

    # ------------------------------------------------------------------ inputs
    def on_snapshot(self, s: dict[str, float], now: float) -> None:
        self.snap = s
        self.snaps += 1
        self.now = self.snap_at = now
        if int(s.get("phase", -1)) == Phase.EXPERIMENT and s.get("t_s", math.nan) == s.get("t_s"):
            self.snap_exp_t = float(s["t_s"])
        self.rate_hist.append((now, s.get("cycle", 0.0)))
        if "frames_sent" in s and "frames_received" in s:
            self.frames_hist.append((now, s["frames_sent"] + s["frames_received"]))
        for k, v in s.items():
            if k.startswith("tel_theta_"):
                self.estimates[k[4:]] = v
        if self.records == 0 and int(s.get("phase", -1)) == Phase.EXPERIMENT:
            # no records (yet): the snapshots' error is the trace
            ex, ey = s.get("err_x_um", math.nan), s.get("err_y_um", math.nan)
            self.snap_trace_used = True
            self.trace[0].append(abs(ex))
            self.trace[1].append(abs(ey))

    def tick(self, now: float) -> None:
        self.now = now

    def on_records(self, rows: np.ndarray, idx: dict[str, int]) -> None:
        """New rows of records.csv, their columns by ``idx`` (:class:`RecordsTail`'s index)."""
        if rows.size == 0:
            return
        if self.snap_trace_used:
            # the records are exact: the snapshots' stand-in trace goes
            self.trace = _new_trace()
            self.snap_trace_used = False
        self.records += len(rows)
        self.cycles_rec += len(rows)
        self._take_timing(rows, idx)
        self._take_telemetry(rows, idx)
        self._take_tracking(rows, idx)

    def _take_timing(self, rows: np.ndarray, idx: dict[str, int]) -> None:
        """Lateness and host-time histograms, overruns, missing samples, TPDOs received."""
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
            m = rows[:, idx["missing"]].astype(int)   # bit 0: X's sample missing, bit 1: Y's
            self.missing_rec += int(np.count_nonzero(m))
            self.tpdos += int(2 * len(rows) - np.count_nonzero(m & 1) - np.count_nonzero(m & 2))

    def _take_telemetry(self, rows: np.ndarray, idx: dict[str, int]) -> None:
        """The adaptive estimates' latest values; any other telemetry's latest value and range."""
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

    def _take_tracking(self, rows: np.ndarray, idx: dict[str, int]) -> None:
        """Eq (33)'s sums over the experiment so far and over the evaluation window; the trace."""
        exp = rows[rows[:, idx["phase"]] == Phase.EXPERIMENT]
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
        self.so_far.add(ex, ey)
        w = t >= self.spec.evaluation_start_s
        if self.spec.evaluation_end_s is not None:
            w &= t < self.spec.evaluation_end_s
        if w.any():
            self.in_window.add(ex[w], ey[w])
        self._bin_trace(t, np.abs(ex), np.abs(ey))

    def _bin_trace(self, t: np.ndarray, ax: np.ndarray, ay: np.ndarray) -> None:
        """The trace: max |e| per ``trace_bin_s`` of experiment time (a bin is appended when
        the next one begins)."""
        b = self.trace_bin_s
        for tk, a, bb in zip(t, ax, ay):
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
        if self.in_window.n:
            return self.in_window.rms(axis), self.in_window.max[axis], True
        if self.so_far.n:
            return self.so_far.rms(axis), self.so_far.max[axis], False
        return None, None, False

    def ae(self) -> tuple[float | None, bool]:
        """(Ae, in the evaluation window) so far."""
        if self.in_window.n:
            return self.in_window.ae(), True
        if self.so_far.n:
            return self.so_far.ae(), False
        return None, False

    @staticmethod
    def _per_s(hist: deque[tuple[float, float]]) -> float | None:
        if len(hist) < 2:
            return None
        t_end, c_end = hist[-1]
        # from the oldest entry of the last 1.5 s (the newest is always one)
        t, c = next((t, c) for t, c in hist if t_end - t <= 1.5)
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

    def t_reached(self) -> float:
        """The latest experiment time seen (records or snapshots); NaN before the experiment."""
        return max((t for t in (self.exp_t, self.snap_exp_t) if t == t), default=math.nan)

    def stale_s(self) -> float | None:
        """Seconds since the latest snapshot, while the run goes on and once that is longer
        than :data:`STALE_AFTER_S`; else None."""
        if self.final is not None or self.snap_at is None:
            return None
        if self.phase() >= Phase.DISABLE:
            return None   # the loop's stop sequence: its last snapshots came, pumhil run finishes
        age = self.now - self.snap_at
        return age if age > STALE_AFTER_S else None

    def elapsed_s(self) -> float:
        """The run's wall time, as metrics.json's timing.wall_s counts it: since the loop
        started (its snapshots say when, on the monotonic clock all processes share), to its
        end once the run is over; NaN before the first snapshot."""
        wall = ((self.final or {}).get("timing") or {}).get("wall_s")
        if wall:
            return float(wall)
        start_ns = (self.snap or {}).get("t_start_ns", 0.0)
        return max(0.0, self.now - start_ns * 1e-9) if start_ns and start_ns == start_ns else math.nan
