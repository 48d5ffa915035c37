"""pumhil.ops.run.stopkind: the kind of lateness that ended a real-time run, from hand-made
records and traces whose numbers are worked out below."""

from __future__ import annotations

import numpy as np
import pytest

from pumhil.ops.run.stopkind import Timing, _counter_of, classify, classify_run, read_tail_records, read_tail_trace
from pumhil.rt.records import BASE_COLUMNS

P_NS = 1_000_000
TIMING = Timing(period_s=0.001, sample_timeout_s=0.0006, late_threshold_s=0.0005)
T0_NS = 5_000_000_000
HUB0_S = 1_797_900_000.0   # the hub's wall clock: another clock than the loop's


def records(n: int = 200) -> dict[str, np.ndarray]:
    """n cycles on time: SYNC 5 µs after each deadline, both TPDOs 300 µs after it."""
    k = np.arange(n, dtype=float)
    dl = T0_NS + k * P_NS
    return {"cycle": k, "t_deadline_ns": dl, "t_sync_ns": dl + 5_000,
            "t_tpdo_x_ns": dl + 305_000, "t_tpdo_y_ns": dl + 320_000,
            "lateness_us": np.full(n, 5.0), "missing": np.zeros(n), "safety": np.zeros(n)}


def trace_of(rows: dict[str, np.ndarray], tpdo_x_ms: dict[int, float] | None = None,
             sync_late_ms: dict[int, float] | None = None) -> list[tuple[float, int, bytes]]:
    """The bus's view of ``rows``: each SYNC (its counter) then TPDO X, Y 0.25/0.27 ms later;
    ``tpdo_x_ms``: cycle -> X's TPDO that many ms after its SYNC (inf: never); ``sync_late_ms``:
    cycle -> the bus takes that SYNC (and the rest of the cycle) that much later."""
    frames = []
    for k in rows["cycle"].astype(int):
        t = HUB0_S + k * 1e-3 + (sync_late_ms or {}).get(k, 0.0) * 1e-3
        frames.append((t, 0x080, bytes([_counter_of(k)])))
        dx = (tpdo_x_ms or {}).get(k, 0.25)
        if dx != float("inf"):
            frames.append((t + dx * 1e-3, 0x181, b"\0" * 8))
        frames.append((t + 0.27e-3, 0x182, b"\0" * 8))
    frames.sort(key=lambda f: f[0])
    return frames


def miss_x(rows: dict[str, np.ndarray], cycles: range, trip_at: int) -> None:
    for k in cycles:
        rows["missing"][k] = 1
        rows["t_tpdo_x_ns"][k] = 0
    rows["safety"][trip_at:] = 11   # a reason code: the first non-zero row is the trip


def test_the_sync_counter_of_a_cycle_is_cia301s_1_to_240():
    assert [_counter_of(k) for k in (0, 1, 239, 240, 241)] == [1, 2, 240, 1, 2]


def test_a_late_sync_is_the_loop_late_with_its_lateness_and_gap():
    r = records()
    r["t_sync_ns"][100:] += 8_000_000          # the loop stalled 8 ms before cycle 100's SYNC
    r["t_deadline_ns"][100:] += 0
    r["lateness_us"][100] = 8_005.0
    miss_x(r, range(100, 103), 103)            # the samples it then missed come after it
    k = classify(r, TIMING, trace_of(r))
    assert k is not None and k.kind == "loop late"
    assert k.numbers["cycle"] == 100 and k.numbers["lateness_us"] == 8005.0
    assert k.numbers["sync_gap_ms"] == pytest.approx(1.0)
    assert k.numbers["stall_ms"] == pytest.approx(8.005)
    assert "cycle 100's SYNC 8005 µs after its deadline" in k.text


def test_a_stall_after_a_sync_is_the_loop_late_in_that_cycle():
    """The loop stamped the SYNC on time and then did not run for 15 ms: that cycle's
    samples missed their window, and the bus took the next SYNC as late as the loop sent it."""
    r = records()
    r["t_sync_ns"][101:] += 15_000_000
    r["t_deadline_ns"][101:] += 15_000_000
    miss_x(r, range(100, 101), 104)
    k = classify(r, TIMING, trace_of(r, sync_late_ms={k: 15.0 for k in range(101, 200)}))
    assert k is not None and k.kind == "loop late"
    assert k.numbers["cycle"] == 100 and k.numbers["sync_gap_ms"] == pytest.approx(16.0)


def test_a_gap_between_syncs_alone_is_the_loop_late():
    r = records()
    r["t_sync_ns"][150:] += 3_000_000   # not late against its deadline (a new one), but a gap
    r["t_deadline_ns"][150:] += 3_000_000
    r["safety"][151:] = 17
    k = classify(r, TIMING)
    assert k is not None and k.kind == "loop late" and k.numbers["cycle"] == 149
    assert k.numbers["sync_gap_ms"] == pytest.approx(4.0)
    assert k.numbers["stall_ms"] == pytest.approx(2.995)  # less the next SYNC's own 5 µs


def test_a_tpdo_on_the_bus_after_the_window_is_the_simulator_late():
    r = records()
    miss_x(r, range(100, 103), 102)
    tr = trace_of(r, tpdo_x_ms={100: 0.9, 101: float("inf"), 102: float("inf")})
    k = classify(r, TIMING, tr)
    assert k is not None and k.kind == "simulator late"
    assert (k.numbers["cycle"], k.numbers["missing_x"], k.numbers["missing_y"]) == (100, 3, 0)
    assert k.numbers["bus_tpdo_x_ms"] == pytest.approx(0.9)
    assert "X 0.90 ms, Y 0.27 ms" in k.text and "0.6 ms window" in k.text
    k = classify(r, TIMING, trace_of(r, tpdo_x_ms={100: 4.0}))  # after the next SYNC
    assert k is not None and k.kind == "simulator late" and k.numbers["bus_tpdo_x_ms"] is None
    assert "X none before the next SYNC" in k.text


def test_on_a_real_stage_the_same_is_the_drives_late():
    r = records()
    miss_x(r, range(100, 103), 102)
    tr = trace_of(r, tpdo_x_ms={100: 4.0})
    k = classify(r, TIMING, tr, simulated=False)
    assert k is not None and k.kind == "drives late" and k.text.startswith("the drives late")


def test_a_sync_the_bus_took_late_is_the_simulator_late():
    r = records()
    miss_x(r, range(100, 103), 102)
    # the simulator's process read cycle 100's SYNC 6 ms late, its TPDOs right after it
    tr = trace_of(r, sync_late_ms={k: 6.0 for k in range(100, 200)})
    k = classify(r, TIMING, tr)
    assert k is not None and k.kind == "simulator late" and k.numbers["cycle"] == 100
    assert k.numbers["bus_sync_gap_ms"] == pytest.approx(7.0)
    assert k.numbers["loop_sync_gap_ms"] == pytest.approx(1.0)
    assert "the bus took cycle 100's SYNC 7.00 ms after the one before" in k.text


def test_the_longest_stall_before_the_stop_takes_the_blame():
    """A 2 ms hiccup of the loop 40 cycles before a 6 ms stall of the simulator that the
    drives' watchdog then stopped: the simulator late."""
    r = records()
    r["t_sync_ns"][61:] += 1_000_000
    r["t_deadline_ns"][61:] += 1_000_000
    r["safety"][108:] = 9
    tr = trace_of(r, sync_late_ms={k: 1.0 for k in range(61, 100)}
                  | {k: 7.0 for k in range(100, 200)})
    k = classify(r, TIMING, tr)
    assert k is not None and k.kind == "simulator late" and k.numbers["cycle"] == 100
    assert k.numbers["stall_ms"] == pytest.approx(6.0)
    k = classify(r, TIMING, None)  # without the bus's view: the loop's hiccup is all there is
    assert k is not None and k.kind == "loop late" and k.numbers["cycle"] == 60


def test_a_tpdo_on_the_bus_in_time_but_missing_is_a_sample_late():
    r = records()
    miss_x(r, range(100, 103), 102)
    k = classify(r, TIMING, trace_of(r))
    assert k is not None and k.kind == "sample late" and "the host received them late" in k.text
    assert k.numbers["bus_tpdo_x_ms"] == pytest.approx(0.25)


def test_without_a_trace_or_with_one_that_does_not_line_up_it_is_a_sample_late():
    r = records()
    miss_x(r, range(100, 103), 102)
    k = classify(r, TIMING, None)
    assert k is not None and k.kind == "sample late" and "no trace" in k.text
    shifted = trace_of(r, tpdo_x_ms={100: 4.0})[2:]   # one cycle's frames less at its start...
    shifted.append((shifted[-1][0] + 1e-3, 0x080, bytes([7])))  # ...and a SYNC of no cycle
    k = classify(r, TIMING, shifted)
    assert k is not None and k.kind == "sample late" and "no trace" in k.text


def test_a_stop_with_nothing_late_before_it_has_no_kind():
    r = records()
    r["safety"][120:] = 3   # e.g. the soft limit
    assert classify(r, TIMING, trace_of(r)) is None
    r = records()
    miss_x(r, range(10, 12), 150)  # long before the stop: outside the look-back
    assert classify(r, TIMING, trace_of(r)) is None


def test_from_the_run_folder_files(tmp_path):
    r = records(3000)
    miss_x(r, range(2900, 2903), 2902)
    header = list(BASE_COLUMNS)
    with open(tmp_path / "records.csv", "w") as f:
        f.write(",".join(header) + "\n")
        for k in range(3000):
            f.write(",".join(str(int(r[c][k])) if c in r else "0.5" for c in header) + "\n")
    tr = trace_of(r, tpdo_x_ms={2900: 0.9})
    with open(tmp_path / "trace.log", "w") as f:
        for t, cid, data in tr:
            f.write(f"({t:.6f}) vcan0 {cid:03X}#{data.hex().upper()} {'T' if cid == 0x80 else 'R'}\n")
    tail = read_tail_records(tmp_path / "records.csv", max_bytes=50_000)
    assert tail is not None and tail["cycle"][-1] == 2999 and 0 < len(tail["cycle"]) < 3000
    assert read_tail_trace(tmp_path / "trace.log", max_bytes=20_000)[-1][1] == 0x182
    k = classify_run(tmp_path, TIMING, (1, 2), simulated=True)
    assert k is not None and k.kind == "simulator late" and k.numbers["bus_tpdo_x_ms"] == 0.9
    (tmp_path / "trace.log").unlink()
    k = classify_run(tmp_path, TIMING, (1, 2), simulated=True)
    assert k is not None and k.kind == "sample late"


def test_a_stall_in_the_stop_cycles_sync_send_is_the_loop_late():
    """The loop stamped cycle 100's SYNC and then its send blocked 15 ms: the bus took that
    SYNC 16 ms after the one before, and the loop's next SYNC (after the stop) as late."""
    r = records()
    r["t_sync_ns"][101:] += 15_000_000
    r["t_deadline_ns"][101:] += 15_000_000
    miss_x(r, range(100, 101), 100)
    tr = trace_of(r, sync_late_ms={k: 15.0 for k in range(100, 200)})
    k = classify(r, TIMING, tr)
    assert k is not None and k.kind == "loop late" and k.numbers["cycle"] == 100
    assert k.numbers["sync_gap_ms"] == pytest.approx(16.0)
