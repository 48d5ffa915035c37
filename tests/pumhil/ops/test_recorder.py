"""The loop -> recorder path: the shared-memory ring, the CSV writer, metrics.json."""

import multiprocessing as mp
import os
import signal
import time

import numpy as np
import pytest

from pumhil.motion.metrics import windowed_metrics
from pumhil.ops.recorder import Recorder, RunningMetrics, compute_metrics, load_records
from pumhil.rt.records import BASE_COLUMNS, col, record_columns
from pumhil.rt.ring import ShmRing

pytestmark = pytest.mark.timeout(60)


def test_ring_keeps_order_wraps_and_counts_drops():
    r = ShmRing.create(width=3, capacity=4)
    try:
        for i in range(4):
            assert r.push((i, 2 * i, 3 * i))
        assert not r.push((9, 9, 9)) and r.dropped == 1  # full: dropped, never blocks
        out = r.pop_all()
        assert out[:, 0].tolist() == [0, 1, 2, 3]
        for i in range(4, 7):  # wraps around the end of the buffer
            r.push((i, 0, 0))
        assert r.pop_all()[:, 0].tolist() == [4, 5, 6]
        assert r.pending() == 0 and r.written == 7
    finally:
        r.close()


def _producer(name: str, n: int) -> None:
    ring = ShmRing.attach(name)
    for i in range(n):
        while not ring.push((float(i), float(i) * 0.5)):
            time.sleep(0)  # (the loop never does this: it drops; the test wants every row)
    ring.mark_closed()
    ring.close()


def test_ring_across_processes_single_producer_single_consumer():
    r = ShmRing.create(width=2, capacity=64)
    try:
        p = mp.get_context("spawn").Process(target=_producer, args=(r.name, 5000))
        p.start()
        got = []
        end = time.monotonic() + 30
        while time.monotonic() < end:
            got.append(r.pop_all())
            if r.closed and r.pending() == 0:
                break
        p.join(10)
        got.append(r.pop_all())
        rows = np.concatenate(got)
        assert rows[:, 0].tolist() == list(range(5000))
        assert np.array_equal(rows[:, 1], rows[:, 0] * 0.5)
        assert p.exitcode == 0
    finally:
        r.close()


def test_latest_returns_the_newest_and_frees_the_ring():
    r = ShmRing.create(width=1, capacity=2)
    try:
        r.push((1.0,))
        r.push((2.0,))
        assert not r.push((3.0,))  # full: a snapshot reader is slow, the new one is dropped
        assert r.latest().tolist() == [2.0]
        assert r.latest() is None
        assert r.push((4.0,))
    finally:
        r.close()


def _row(cycle, phase=2, t=0.0, pos=(0.0, 0.0), ref=(0.0, 0.0), n_tel=2):
    row = [0.0] * len(BASE_COLUMNS)
    row[col("cycle")] = cycle
    row[col("phase")] = phase
    row[col("t_s")] = t
    row[col("pos_x_mm")], row[col("pos_y_mm")] = pos
    row[col("ref_x_mm")], row[col("ref_y_mm")] = ref
    row[col("t_sync_ns")] = 1_700_000_000_123_456_789 // 1000  # a large int stays exact
    row[col("lateness_us")] = 10.0 + cycle % 7
    row[col("host_us")] = 50.0
    return row + [0.25] * n_tel


def test_csv_has_one_line_per_row_exact_ints_and_flushes_without_close(tmp_path):
    cols = record_columns(("sigma_x", "sigma_y"))
    ring = ShmRing.create(len(cols), 256)
    try:
        rec = Recorder(tmp_path / "records.csv", cols, ring)
        for k in range(100):
            ring.push(_row(k, t=k * 1e-3, pos=(k * 1e-4, 0.0)))
        assert rec.poll() == 100
        # readable before close: a crash after this loses nothing
        header, data = load_records(tmp_path / "records.csv")
        assert header == cols and len(data) == 100
        text = (tmp_path / "records.csv").read_text().splitlines()
        assert text[1].split(",")[col("t_sync_ns")] == str(1_700_000_000_123_456_789 // 1000)
        assert float(text[2].split(",")[col("pos_x_mm")]) == 1e-4  # repr round-trips
        rec.close()
        assert rec.written == 100 and rec.dropped == 0
    finally:
        ring.close()


def _writer_then_killed(path: str, name: str) -> None:
    from pumhil.rt.records import record_columns as rc

    ring = ShmRing.attach(name)
    rec = Recorder(path, rc(()), ring, flush_interval_s=0.01)
    while True:
        rec.poll()
        time.sleep(0.005)


def test_a_killed_writer_leaves_a_valid_csv_up_to_its_last_flush(tmp_path):
    cols = record_columns(())
    ring = ShmRing.create(len(cols), 4096)
    path = tmp_path / "records.csv"
    try:
        p = mp.get_context("spawn").Process(target=_writer_then_killed, args=(str(path), ring.name))
        p.start()
        for k in range(300):
            ring.push(_row(k, n_tel=0))
            time.sleep(0.0005)
        end = time.monotonic() + 60  # a loaded machine may take seconds to start the writer
        while ring.pending() and time.monotonic() < end:
            time.sleep(0.01)
        assert ring.pending() == 0, "the writer never took the rows"
        time.sleep(0.3)  # > the flush interval: what it took is on disk
        os.kill(p.pid, signal.SIGKILL)
        p.join(5)
        header, data = load_records(path)
        assert len(data) == 300 and data[:, 0].tolist() == list(range(300))
    finally:
        ring.close()


def test_metrics_use_the_evaluation_window_and_the_compare_function():
    cols = record_columns(())
    rng = np.random.default_rng(1)
    rows = [_row(k, phase=0, n_tel=0) for k in range(5)]  # enable cycles: not evaluated
    t = np.arange(3000) * 1e-3
    ex = rng.normal(0, 2e-3, t.size)
    ey = rng.normal(0, 1e-3, t.size)
    for k in range(t.size):
        rows.append(_row(k + 5, t=t[k], pos=(ex[k], 1.0 + ey[k]), ref=(0.0, 1.0), n_tel=0))
    data = np.array(rows)
    doc = compute_metrics(cols, data, evaluation_start_s=1.0, evaluation_end_s=None,
                          loop_result={"cycles": len(rows), "overruns": 3, "status": "ok",
                                       "exit_code": 0, "bus": {"frames_sent": 10}},
                          records_written=len(rows), records_dropped=2, lockstep=False,
                          bitrate=1e6, pdo_dlcs=(8, 4), heartbeats=2)
    ref = windowed_metrics(t, ex, ey, 1.0)
    assert doc["x"]["rms_um"] == pytest.approx(ref["x"]["rms_um"], rel=1e-9)
    assert doc["ae_um"] == pytest.approx(ref["ae_um"], rel=1e-9)
    assert doc["evaluation"]["n_samples"] == 2000
    assert set(doc["timing"]["lateness_us"]) == {"p50", "p99", "p99_9", "max"}
    assert doc["timing"]["overruns"] == 3 and doc["timing"]["overrun_share"] == pytest.approx(3 / 3005)
    assert doc["timing"]["host_us"]["p99"] == 50.0
    assert doc["records"] == {"written": 3005, "dropped": 2}
    assert 0.5 < doc["bus"]["load_estimate"] < 0.6  # 1 kHz cycle at 1 Mbit/s: ~53 %
    assert doc["status"] == "ok" and doc["exit_code"] == 0


#: Worst-case bits of a classic frame with n data bytes, 11-bit id (firmware_sim/bustime.py):
#: 47 + 8n + floor((34 + 8n - 1) / 4). SYNC (its 1-byte counter) and a heartbeat 65, 2 bytes 75,
#: 4 bytes 95, 6 bytes 115, 8 bytes 135. Two heartbeats per 100 ms: 130 bits / 0.1 s = 0.0013 of
#: 1 Mbit/s. A cycle: SYNC + two TPDO1 + two RPDO1 per 1 ms period.
HAND_WORKED_LOAD = {
    "pumhil-bridge": (65 + 2 * 135 + 2 * 95) / 1000 + 0.0013,     # 8/4 bytes: 525 bits, 0.5263
    "cia402": (65 + 2 * 115 + 2 * 95) / 1000 + 0.0013,            # 6/4 bytes: 485 bits, 0.4863
    "cia401+cia406": (65 + 2 * 95 + 2 * 75) / 1000 + 0.0013,      # 4/2 bytes: 405 bits, 0.4063
}


@pytest.mark.parametrize("profile", sorted(HAND_WORKED_LOAD))
def test_the_load_estimate_counts_the_profiles_frames_not_the_bridges(profile):
    """metrics.json's bus.load_estimate with the stage's PDO lengths, as pumhil check's
    (timing.stage_cycle_budget): a cia402 cycle is 40 bits shorter than the bridge's."""
    from pumhil.config import load_stage
    from pumhil.protocol.timing import stage_cycle_budget, stage_heartbeats, stage_pdo_dlcs

    stage = load_stage(None, [f"drives.profile={profile}"])
    doc = compute_metrics(record_columns(()), np.empty((0, len(record_columns(())))),
                          evaluation_start_s=1.0, evaluation_end_s=None,
                          loop_result={"cycles": 0, "status": "ok", "exit_code": 0},
                          records_written=0, records_dropped=0, lockstep=True, bitrate=1e6,
                          pdo_dlcs=stage_pdo_dlcs(stage), heartbeats=stage_heartbeats(stage))
    assert doc["bus"]["load_estimate"] == pytest.approx(HAND_WORKED_LOAD[profile], abs=1e-9)
    assert doc["bus"]["load_estimate"] == round(stage_cycle_budget(stage, 1e6).total_load, 4)


def test_the_load_estimate_counts_a_heartbeat_per_node():
    """CiA 401 outputs on nodes 1 and 2, CiA 406 encoders on 3 and 4: the cycle's 405 bits and
    four heartbeats of 65 bits per 100 ms (0.0026 of 1 Mbit/s), in metrics.json and pumhil
    check's budget alike."""
    from pumhil.config import load_stage
    from pumhil.protocol.timing import stage_cycle_budget, stage_heartbeats, stage_pdo_dlcs

    stage = load_stage(None, ["drives.profile=cia401+cia406", "drives.x.encoder_node_id=3",
                              "drives.y.encoder_node_id=4"])
    assert stage_heartbeats(stage) == 4
    doc = compute_metrics(record_columns(()), np.empty((0, len(record_columns(())))),
                          evaluation_start_s=1.0, evaluation_end_s=None,
                          loop_result={"cycles": 0, "status": "ok", "exit_code": 0},
                          records_written=0, records_dropped=0, lockstep=True, bitrate=1e6,
                          pdo_dlcs=stage_pdo_dlcs(stage), heartbeats=stage_heartbeats(stage))
    assert doc["bus"]["load_estimate"] == pytest.approx(405 / 1000 + 0.0026, abs=1e-9)
    assert stage_cycle_budget(stage, 1e6).total_load == pytest.approx(405 / 1000 + 0.0026)


def test_metrics_of_a_run_that_ended_before_the_window_are_null_not_missing():
    cols = record_columns(())
    data = np.array([_row(k, t=k * 1e-3, n_tel=0) for k in range(100)])
    doc = compute_metrics(cols, data, evaluation_start_s=2.0, evaluation_end_s=None,
                          loop_result={"cycles": 100, "status": "fault", "exit_code": 3,
                                       "stop": {"reason": "soft_limit", "text": "x out"}},
                          records_written=100, records_dropped=0, lockstep=True, bitrate=1e6,
                          pdo_dlcs=(8, 4), heartbeats=2)
    assert doc["x"] == {"rms_um": None, "max_um": None} and doc["ae_um"] is None
    assert doc["stop_reason"] == "soft_limit: x out" and doc["exit_code"] == 3


def test_running_metrics_equal_the_metrics_from_the_whole_csv(tmp_path):
    cols = record_columns(("sigma_x", "sigma_y"))
    ring = ShmRing.create(len(cols), 4096)
    try:
        rec = Recorder(tmp_path / "records.csv", cols, ring, running=RunningMetrics(cols, 1.0, None))
        rng = np.random.default_rng(1)
        for k in range(3000):
            row = _row(k, t=k * 1e-3, pos=(1e-3 * np.sin(k * 0.01), 2e-4 * (k % 13)), ref=(0.0, 1e-4))
            row[col("lateness_us")] = abs(rng.normal(20.0, 15.0))
            row[col("host_us")] = 40.0 + 30.0 * rng.random()
            ring.push(row)
            if k % 500 == 499:
                rec.poll()
        rec.close()
        header, full = load_records(tmp_path / "records.csv")
        kw = dict(evaluation_start_s=1.0, evaluation_end_s=None, loop_result={"cycles": 3000},
                  records_written=3000, records_dropped=0, lockstep=True, bitrate=1e6, pdo_dlcs=(8, 4), heartbeats=2)
        ours = compute_metrics(None, None, running=rec.running, **kw)
        ref = compute_metrics(header, full, **kw)
        for axis in ("x", "y"):
            for k in ("rms_um", "max_um"):
                assert ours[axis][k] == pytest.approx(ref[axis][k], rel=1e-9)
        assert ours["ae_um"] == pytest.approx(ref["ae_um"], rel=1e-9)
        assert ours["evaluation"]["n_samples"] == ref["evaluation"]["n_samples"] == 2000
        # Percentiles from 0.1 us bins: within a bin of numpy's; maxima exact.
        for name, qs in (("lateness_us", ("p50", "p99", "p99_9")), ("host_us", ("p50", "p99"))):
            for q in qs:
                assert ours["timing"][name][q] == pytest.approx(ref["timing"][name][q], abs=0.11), (name, q)
            assert ours["timing"][name]["max"] == ref["timing"][name]["max"]
        # Constant memory: two fixed histograms, nothing per row.
        assert sum(h.nbytes for h in rec.running.hist.values()) == 2 * (RunningMetrics.N_BINS + 1) * 8
        assert not any(isinstance(v, np.ndarray) and v.size == 3000 for v in vars(rec.running).values())
    finally:
        ring.close()


def test_the_running_sums_do_not_depend_on_the_batches():
    """The CSV writer drains the ring in batches the wall clock sets: the same rows in other
    batches must give the same metrics to the last bit (and the sum correctly rounded)."""
    import math

    from pumhil.ops.recorder import ExactSum

    rng = np.random.default_rng(7)
    v = (rng.normal(0, 1, 5000) * 10.0 ** rng.integers(-8, 8, 5000)).tolist()
    sums = []
    for cuts in ([5000], [1, 4999], [17] * 294 + [2], [333] * 15 + [5]):
        s, i = ExactSum(), 0
        for n in cuts:
            s.add(v[i:i + n])
            i += n
        sums.append(s.value)
    assert len(set(sums)) == 1 and sums[0] == math.fsum(v)
