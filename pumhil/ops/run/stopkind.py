"""What kind of lateness ended a real-time run, with its numbers (issue 13).

Read from the run folder after the run, off the loop: the last records before the stop (the
loop's own time stamps: deadline, SYNC sent, each TPDO received) and, where there is one, the
trace (the bus's time stamps: when the SYNC and each TPDO were on the bus). Three kinds:

``loop late``
    the loop itself: a SYNC went out more than ``safety.late_threshold_s`` after its deadline,
    or two SYNCs further apart than a period and that threshold (the loop was not running);
``simulator late``
    the loop sent its SYNCs on time but a drive's TPDO missed its sample window, and the trace
    shows the TPDO on the bus later than the window after its SYNC (the drives answered late),
    or the bus itself took the SYNC late (the simulator's process stalled before it read it);
``sample late``
    a TPDO missed its window while the loop was on time, and nothing shows the drives late:
    on the bus in time (the host's receive was late), or no trace to tell.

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
    numbers: dict[str, float | int | str] = field(default_factory=dict)

    def as_dict(self) -> dict[str, object]:
        return {"kind": self.kind, "text": self.text, **self.numbers}


def classify(rows: dict[str, np.ndarray], timing: Timing,
             trace: Sequence[tuple[float, int, bytes]] | None = None,
             node_ids: tuple[int, int] = (1, 2), simulated: bool = True) -> StopKind | None:
    """The kind of the stop in ``rows`` (the records' columns of :data:`_COLUMNS`, in cycle
    order, up to the run's end); ``trace``: the bus's frames ``(t_s, id, data)`` of the same
    cycles and after, in order. On a real stage (``simulated`` False) the simulator's kind
    is ``drives late``."""
    n = len(rows["cycle"])
    if n == 0:
        return None
    tripped = np.flatnonzero(rows["safety"] != 0)
    end = int(tripped[0]) if len(tripped) else n - 1
    lo = max(0, end - LOOKBACK_CYCLES)
    w = {k: v[lo:end + 1] for k, v in rows.items()}
    loop = _loop_late(w, timing)
    missing = np.flatnonzero(w["missing"] != 0)
    if loop is not None and (not len(missing) or loop[0] <= int(missing[0])):
        return _loop_kind(w, loop, timing)
    if not len(missing):
        return None if loop is None else _loop_kind(w, loop, timing)
    bus = _bus_view(w, int(missing[0]), rows["cycle"][-1], trace, node_ids, timing)
    return _sample_kind(w, missing, bus, timing, "simulator" if simulated else "drives")


def _loop_late(w: dict[str, np.ndarray], timing: Timing) -> tuple[int, float, float] | None:
    """(index, lateness µs, gap ms) of the first cycle whose SYNC left late, or None."""
    late_us = timing.late_threshold_s * 1e6
    gaps_ms = np.diff(w["t_sync_ns"]) * 1e-6
    gap_limit_ms = (timing.period_s + timing.late_threshold_s) * 1e3
    for i in range(len(w["cycle"])):
        gap = gaps_ms[i - 1] if i else 0.0
        if w["lateness_us"][i] > late_us or gap > gap_limit_ms:
            return i, float(w["lateness_us"][i]), float(gap)
    return None


def _loop_kind(w: dict[str, np.ndarray], loop: tuple[int, float, float],
               timing: Timing) -> StopKind:
    i, late_us, gap_ms = loop
    cycle = int(w["cycle"][i])
    worst_ms = float(np.max(np.diff(w["t_sync_ns"]))) * 1e-6 if len(w["cycle"]) > 1 else 0.0
    return StopKind("loop late",
                    f"the loop late: cycle {cycle}'s SYNC {late_us:.0f} µs after its deadline, "
                    f"{gap_ms:.2f} ms after the one before (period {timing.period_s * 1e3:g} ms; "
                    f"longest gap before the stop {worst_ms:.2f} ms)",
                    {"cycle": cycle, "lateness_us": round(late_us, 1),
                     "sync_gap_ms": round(gap_ms, 3), "longest_sync_gap_ms": round(worst_ms, 3)})


@dataclass(frozen=True)
class _BusView:
    """The bus's times of the first cycle with a sample missing (from the trace)."""

    sync_gap_ms: float             # SYNC on the bus after the one before
    tpdo_ms: tuple[float, float]   # each TPDO on the bus after its SYNC (inf: none in the cycle)


def _bus_view(w: dict[str, np.ndarray], first: int, last_cycle: float,
              trace: Sequence[tuple[float, int, bytes]] | None, node_ids: tuple[int, int],
              timing: Timing) -> _BusView | None:
    """The trace's SYNC of the window's cycle ``first`` (counted back from the run's last
    SYNC, checked by its counter), and the TPDOs after it."""
    if not trace:
        return None
    syncs = [k for k, (_, cid, _) in enumerate(trace) if cid == _SYNC_ID]
    cycle = int(w["cycle"][first])
    back = int(last_cycle) - cycle
    if back < 0 or back >= len(syncs):
        return None
    k = syncs[-1 - back]
    if len(trace[k][2]) != 1 or trace[k][2][0] != _counter_of(cycle):
        return None  # the trace and the records do not line up
    t_sync = trace[k][0]
    prev = len(syncs) - 2 - back
    gap_ms = (t_sync - trace[syncs[prev]][0]) * 1e3 if prev >= 0 else math.nan
    # this cycle's TPDOs: before the next SYNC (inf: none)
    nxt = syncs[len(syncs) - back] if back else len(trace)
    tpdo = [math.inf, math.inf]
    for t, cid, _ in trace[k + 1:nxt]:
        for axis, node in enumerate(node_ids):
            if cid == _TPDO1 + node and tpdo[axis] == math.inf:
                tpdo[axis] = (t - t_sync) * 1e3
    return _BusView(gap_ms, (tpdo[0], tpdo[1]))


def _counter_of(cycle: int) -> int:
    """The SYNC counter the loop sent in ``cycle`` (1 in cycle 0, CiA 301's 1..240)."""
    c = 1
    for _ in range(cycle % 240):
        c = next_sync_counter(c)
    return c


def _ms(t: float) -> float | None:
    return None if math.isinf(t) or math.isnan(t) else round(t, 3)


def _sample_kind(w: dict[str, np.ndarray], missing: np.ndarray, bus: _BusView | None,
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
    numbers: dict[str, float | int | str] = {"cycle": cycle, "missing_x": n_x, "missing_y": n_y,
                                             "loop_lateness_us": round(late_us, 1)}
    if bus is None:
        return StopKind("sample late", f"a sample late: {head}; no trace to tell the bus's "
                                       f"times", numbers)
    on_bus = [bus.tpdo_ms[i] for i, a in enumerate("xy") if a in axes]
    numbers.update(bus_sync_gap_ms=_ms(bus.sync_gap_ms), bus_tpdo_x_ms=_ms(bus.tpdo_ms[0]),
                   bus_tpdo_y_ms=_ms(bus.tpdo_ms[1]))
    shown = ", ".join(f"{a.upper()} {'none before the next SYNC' if t == math.inf else f'{t:.2f} ms'}"
                      for a, t in zip("xy", bus.tpdo_ms, strict=True))
    stalled = bus.sync_gap_ms > (timing.period_s + timing.late_threshold_s) * 1e3
    if stalled or max(on_bus) > window_ms:
        why = (f"the bus took that SYNC {bus.sync_gap_ms:.2f} ms after the one before"
               if stalled else f"its TPDOs on the bus after the SYNC: {shown}")
        return StopKind(f"{drives} late", f"the {drives} late: {head}; {why}", numbers)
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
