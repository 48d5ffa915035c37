"""What kind of lateness ended a real-time run, with its numbers (issue 13).

Read from the run folder after the run, off the loop: the last records before the stop (the
loop's own time stamps: deadline, SYNC sent, each TPDO received) and, where there is one, the
trace (the bus's time stamps: when the SYNC and each TPDO were on the bus). Three kinds:

``loop late``
    the loop itself: a SYNC went out more than ``safety.late_threshold_s`` after its deadline,
    or the next one more than a period and that threshold after it (the loop was not running);
``simulator late``
    the bus took two SYNCs further apart than the loop sent them (the simulator's process did
    not read them: it stalled), or a drive's TPDO missed its sample window and was on the bus
    later than the window after its SYNC (the drives answered late);
``sample late``
    a TPDO missed its window while the loop and the bus were on time: on the bus in time (the
    host's receive was late), or no trace to tell.

The longest stall in the cycles before the stop decides between the loop and the bus: a
stall ends a run some cycles later (the sample limit, the drives' watchdog, a following error
after the catch-up), and an earlier hiccup of the other must not take the blame. On a real
stage the simulator's kind is ``drives late``.
A stop with none of these in the cycles before it is ``None`` (not a timing stop).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pumhil.protocol.codec import next_sync_counter

__all__ = ["StopKind", "Timing", "classify", "classify_run", "read_tail_records",
           "read_tail_trace", "LOOKBACK_CYCLES"]

#: How many cycles before the stop are looked at: a stall trips the sample, overrun or watchdog
#: limits within a few cycles; its consequences (a following error after the catch-up) within
#: some tens.
LOOKBACK_CYCLES = 50
_SYNC_ID = 0x080
_TPDO1 = 0x180

_COLUMNS = ("cycle", "t_deadline_ns", "t_sync_ns", "t_tpdo_x_ns", "t_tpdo_y_ns", "lateness_us",
            "missing", "safety")


@dataclass(frozen=True)
class Timing:
    """The settings the verdict is measured against (from the run's stage config)."""

    period_s: float
    sample_timeout_s: float
    late_threshold_s: float


@dataclass(frozen=True)
class StopKind:
    kind: str                      # loop late | simulator late (drives late) | sample late
    text: str                      # the kind with its numbers, one line
    numbers: dict[str, float | int | str | None] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "text": self.text, **self.numbers}


def classify(rows: dict[str, np.ndarray], timing: Timing,
             trace: Sequence[tuple[float, int, bytes]] | None = None,
             node_ids: tuple[int, int] = (1, 2), simulated: bool = True) -> StopKind | None:
    """The kind of the stop in ``rows`` (the records' columns of :data:`_COLUMNS`, in cycle
    order, up to the run's end); ``trace``: the bus's frames ``(t_s, id, data)`` of the same
    cycles and after, in order. On a real stage (``simulated`` False) the simulator's kind
    is ``drives late``.

    The longest stall in the cycles before the stop explains it: the loop's (a SYNC late
    against its deadline, or two SYNCs far apart) or the bus's (two SYNCs far apart on the
    bus that the loop sent a period apart: the simulator's process did not read them); with
    neither, a TPDO that missed its window (on the bus late: the simulator; in time: the
    host's receive)."""
    n = len(rows["cycle"])
    if n == 0:
        return None
    tripped = np.flatnonzero(rows["safety"] != 0)
    end = int(tripped[0]) if len(tripped) else n - 1
    lo = max(0, end - LOOKBACK_CYCLES)
    w = {k: v[lo:end + 1] for k, v in rows.items()}
    # the cycle after the stop's: when its SYNC left tells whether the loop ran in the stop's
    after = rows["t_sync_ns"][end + 1] if end + 1 < n else None
    drives = "simulator" if simulated else "drives"
    syncs = _bus_syncs(w, rows["cycle"][-1], trace)
    loop, bus = _loop_stall(w, after, timing), _bus_stall(w, syncs, trace, timing)
    if loop is not None and (bus is None or loop[1] >= bus[1] - timing.late_threshold_s * 1e3):
        return _loop_kind(w, loop, timing)
    if bus is not None:
        return _bus_kind(w, bus, timing, drives)
    missing = np.flatnonzero(w["missing"] != 0)
    if not len(missing):
        return None
    view = _tpdo_view(int(missing[0]), syncs, trace, node_ids)
    return _sample_kind(w, missing, view, timing, drives)


def _loop_stall(w: dict[str, np.ndarray], t_sync_after_ns: float | None,
                timing: Timing) -> tuple[int, float, float, float] | None:
    """The loop's longest stall: (index, ms beyond its period, gap to the next SYNC in ms,
    lateness µs), if one is beyond the late threshold. A SYNC late against its deadline is its
    cycle's; a gap to the next SYNC that the next one's lateness does not explain is this
    cycle's (the loop did not run during it: its samples' window passed meanwhile)."""
    lateness = w["lateness_us"]
    last_ms = ((t_sync_after_ns - w["t_sync_ns"][-1]) * 1e-6 if t_sync_after_ns is not None
               else timing.period_s * 1e3)
    gaps_ms = np.append(np.diff(w["t_sync_ns"]) * 1e-6, last_ms)
    P_ms, thr_ms = timing.period_s * 1e3, timing.late_threshold_s * 1e3
    best: tuple[int, float, float, float] | None = None
    for i in range(len(lateness)):
        late_ms = lateness[i] * 1e-3
        nxt_ms = lateness[i + 1] * 1e-3 if i + 1 < len(lateness) else 0.0
        excess = max(late_ms, gaps_ms[i] - P_ms - nxt_ms)
        if excess > thr_ms and (best is None or excess > best[1]):
            best = (i, float(excess), float(gaps_ms[i]), float(lateness[i]))
    return best


def _loop_kind(w: dict[str, np.ndarray], loop: tuple[int, float, float, float],
               timing: Timing) -> StopKind:
    i, excess_ms, gap_ms, late_us = loop
    cycle = int(w["cycle"][i])
    return StopKind("loop late",
                    f"the loop late: cycle {cycle}'s SYNC {late_us:.0f} µs after its deadline, "
                    f"the next {gap_ms:.2f} ms after it (period {timing.period_s * 1e3:g} ms): "
                    f"the loop {excess_ms:.2f} ms behind",
                    {"cycle": cycle, "lateness_us": round(late_us, 1),
                     "sync_gap_ms": round(gap_ms, 3), "stall_ms": round(excess_ms, 3)})


def _bus_syncs(w: dict[str, np.ndarray], last_cycle: float,
               trace: Sequence[tuple[float, int, bytes]] | None) -> list[int] | None:
    """The trace index of each window cycle's SYNC (counted back from the run's last SYNC,
    checked by the counters; -1: not in the trace), or None if the two do not line up."""
    if not trace:
        return None
    syncs = [k for k, (_, cid, _) in enumerate(trace) if cid == _SYNC_ID]
    out = []
    for c in w["cycle"].astype(int):
        back = int(last_cycle) - c
        if back < 0 or back >= len(syncs):
            out.append(-1)
            continue
        k = syncs[-1 - back]
        if len(trace[k][2]) != 1 or trace[k][2][0] != _counter_of(c):
            return None  # the trace and the records do not line up
        out.append(k)
    return out if any(k >= 0 for k in out) else None


def _bus_stall(w: dict[str, np.ndarray], syncs: list[int] | None,
               trace: Sequence[tuple[float, int, bytes]] | None,
               timing: Timing) -> tuple[int, float, float, float] | None:
    """The bus's longest stall the loop did not have: (index, ms beyond the loop's own gap,
    bus gap ms, loop gap ms) between two SYNCs, if one is beyond the late threshold."""
    if syncs is None or trace is None:
        return None
    best = None
    for i in range(1, len(syncs)):
        if syncs[i] < 0 or syncs[i - 1] < 0:
            continue
        bus_ms = (trace[syncs[i]][0] - trace[syncs[i - 1]][0]) * 1e3
        loop_ms = (w["t_sync_ns"][i] - w["t_sync_ns"][i - 1]) * 1e-6
        excess = bus_ms - loop_ms
        if excess > timing.late_threshold_s * 1e3 and (best is None or excess > best[1]):
            best = (i, float(excess), float(bus_ms), float(loop_ms))
    return best


def _bus_kind(w: dict[str, np.ndarray], bus: tuple[int, float, float, float], timing: Timing,
              drives: str) -> StopKind:
    i, excess_ms, bus_ms, loop_ms = bus
    cycle = int(w["cycle"][i])
    return StopKind(f"{drives} late",
                    f"the {drives} late: the bus took cycle {cycle}'s SYNC {bus_ms:.2f} ms after "
                    f"the one before, which the loop sent {loop_ms:.2f} ms apart: the "
                    f"{drives} {excess_ms:.2f} ms behind",
                    {"cycle": cycle, "bus_sync_gap_ms": round(bus_ms, 3),
                     "loop_sync_gap_ms": round(loop_ms, 3), "stall_ms": round(excess_ms, 3)})


@dataclass(frozen=True)
class _TpdoView:
    """When the first cycle with a sample missing had its TPDOs on the bus (the trace)."""

    tpdo_ms: tuple[float, float]   # each TPDO on the bus after its SYNC (inf: none in the cycle)


def _tpdo_view(first: int, syncs: list[int] | None,
               trace: Sequence[tuple[float, int, bytes]] | None,
               node_ids: tuple[int, int]) -> _TpdoView | None:
    if syncs is None or trace is None or syncs[first] < 0:
        return None
    k = syncs[first]
    t_sync = trace[k][0]
    tpdo = [math.inf, math.inf]
    for t, cid, _ in trace[k + 1:]:
        if cid == _SYNC_ID:
            break
        for axis, node in enumerate(node_ids):
            if cid == _TPDO1 + node and tpdo[axis] == math.inf:
                tpdo[axis] = (t - t_sync) * 1e3
    return _TpdoView((tpdo[0], tpdo[1]))


def _counter_of(cycle: int) -> int:
    """The SYNC counter the loop sent in ``cycle`` (1 in cycle 0, CiA 301's 1..240)."""
    c = 1
    for _ in range(cycle % 240):
        c = next_sync_counter(c)
    return c


def _ms(t: float) -> float | None:
    return None if math.isinf(t) or math.isnan(t) else round(t, 3)


def _sample_kind(w: dict[str, np.ndarray], missing: np.ndarray, view: _TpdoView | None,
                 timing: Timing, drives: str) -> StopKind:
    first = int(missing[0])
    cycle = int(w["cycle"][first])
    bits = w["missing"][missing].astype(int)
    n_x, n_y = int(np.sum(bits & 1 != 0)), int(np.sum(bits & 2 != 0))
    axes = "".join(a for a, n in (("x", n_x), ("y", n_y)) if n)
    late_us = float(np.max(w["lateness_us"][missing]))
    window_ms = timing.sample_timeout_s * 1e3
    head = (f"cycle {cycle}: no TPDO of {' and '.join(axes)} within the {window_ms:g} ms "
            f"window ({n_x} cycles of X, {n_y} of Y without one before the stop; the loop's "
            f"SYNCs at most {late_us:.0f} µs late)")
    numbers: dict[str, float | int | str | None] = {
        "cycle": cycle, "missing_x": n_x, "missing_y": n_y, "loop_lateness_us": round(late_us, 1)}
    if view is None:
        return StopKind("sample late", f"a sample late: {head}; no trace to tell the bus's "
                                       f"times", numbers)
    numbers.update(bus_tpdo_x_ms=_ms(view.tpdo_ms[0]), bus_tpdo_y_ms=_ms(view.tpdo_ms[1]))
    shown = ", ".join(f"{a.upper()} {'none before the next SYNC' if t == math.inf else f'{t:.2f} ms'}"
                      for a, t in zip("xy", view.tpdo_ms, strict=True))
    if max(view.tpdo_ms[i] for i, a in enumerate("xy") if a in axes) > window_ms:
        return StopKind(f"{drives} late", f"the {drives} late: {head}; its TPDOs on the bus "
                                          f"after the SYNC: {shown}", numbers)
    return StopKind("sample late", f"a sample late: {head}; on the bus in time ({shown}): the "
                                   f"host received them late", numbers)


# ---------------------------------------------------------------------------- the run folder


def _tail_lines(path: Path, max_bytes: int) -> list[str]:
    with open(path, "rb") as f:
        f.seek(0, 2)
        size = f.tell()
        f.seek(max(0, size - max_bytes))
        data = f.read()
    lines = data.decode("utf-8", errors="replace").splitlines()
    return lines[1:] if size > max_bytes else lines  # the first may be cut


def read_tail_records(path: Path, max_bytes: int = 2 << 20) -> dict[str, np.ndarray] | None:
    """:data:`_COLUMNS` of records.csv's last rows (None: no file or no such columns)."""
    try:
        with open(path, encoding="utf-8") as f:
            header = f.readline().strip().split(",")
        lines = _tail_lines(path, max_bytes)
    except OSError:
        return None
    idx = {name: i for i, name in enumerate(header)}
    if any(c not in idx for c in _COLUMNS):
        return None
    rows = [ln.split(",") for ln in lines if ln and ln[0].isdigit()]
    rows = [r for r in rows if len(r) == len(header)]
    return {c: np.array([float(r[idx[c]]) for r in rows]) for c in _COLUMNS}


def read_tail_trace(path: Path, max_bytes: int = 4 << 20) -> list[tuple[float, int, bytes]]:
    """trace.log's last frames, candump log format ``(t) channel ID#DATA [T|R]``."""
    out = []
    try:
        lines = _tail_lines(path, max_bytes)
    except OSError:
        return []
    for ln in lines:
        parts = ln.split()
        if len(parts) < 3 or not parts[0].startswith("(") or "#" not in parts[2]:
            continue
        cid, _, data = parts[2].partition("#")
        try:
            out.append((float(parts[0][1:-1]), int(cid, 16), bytes.fromhex(data)))
        except ValueError:
            continue
    return out


def classify_run(run_dir: Path, timing: Timing, node_ids: tuple[int, int],
                 simulated: bool) -> StopKind | None:
    """:func:`classify` on a run folder's records.csv and trace.log."""
    rows = read_tail_records(run_dir / "records.csv")
    if rows is None:
        return None
    trace = read_tail_trace(run_dir / "trace.log") if (run_dir / "trace.log").exists() else None
    return classify(rows, timing, trace, node_ids, simulated)
