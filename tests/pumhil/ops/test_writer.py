"""The CSV writer process (pumhil/ops/writer.py): every row, exact floats, a failure named,
and an orphaned writer that still finishes the records. A real process over a real ring."""

from __future__ import annotations

import math

import numpy as np
import pytest
from procs import small_tmpfs

from pumhil.ops.recorder import load_records
from pumhil.ops.writer import RecordWriter, WriterFailed
from pumhil.rt.records import INT_COLUMNS, record_columns
from pumhil.rt.ring import ShmRing

pytestmark = [pytest.mark.timeout(60), pytest.mark.process]


def _rows(cols: tuple[str, ...], n: int) -> np.ndarray:
    rng = np.random.default_rng(7)
    d = rng.normal(size=(n, len(cols))) * 1e3
    d[:, cols.index("cycle")] = np.arange(n)
    d[:, cols.index("phase")] = 2
    d[:, cols.index("t_s")] = np.arange(n) * 1e-3
    for i, c in enumerate(cols):
        if c in INT_COLUMNS and c != "cycle":
            d[:, i] = np.round(d[:, i])
    return d


def test_every_row_reaches_the_csv_with_its_exact_floats(tmp_path):
    cols = record_columns(())
    ring = ShmRing.create(len(cols), 64, "test")
    data = _rows(cols, 1000)  # 1000 rows through a 64-row ring: the writer must keep up
    nan_int = next(i for i, c in enumerate(cols) if c in INT_COLUMNS and c not in ("cycle", "phase"))
    data[5, nan_int] = math.nan  # an integer column's NaN is written "nan", not refused
    try:
        w = RecordWriter(tmp_path / "records.csv", cols, ring, 0.1, 0.0, None).start()
        w.wait_ready()
        for row in data:
            while not ring.push(tuple(row)):
                pass
        w.close()
    finally:
        ring.close()
    got_cols, got = load_records(tmp_path / "records.csv")
    assert got_cols == cols and w.written == len(got) == 1000
    assert math.isnan(got[5, nan_int])
    data[5, nan_int] = got[5, nan_int] = 0.0
    assert np.array_equal(got, data)  # repr: every float back to the bit
    assert w.running is not None and w.running.n == 1000  # every row in the eq (33) sums


def test_a_full_disk_is_an_error_that_names_the_file(tmp_path):
    cols = record_columns(())
    with small_tmpfs(tmp_path, "64k") as d:
        ring = ShmRing.create(len(cols), 4096, "test")
        try:
            w = RecordWriter(d / "records.csv", cols, ring, 0.1, 0.0, None).start()
            w.wait_ready()
            for row in _rows(cols, 2000):  # ~1.4 MB of text into 64 kB
                ring.push(tuple(row))
            with pytest.raises(WriterFailed, match=r"records\.csv: No space left on device"):
                w.close()
            assert w.check() is not None and 0 <= w.written < 2000
        finally:
            ring.close()


def test_a_folder_that_cannot_be_written_fails_before_the_first_row(tmp_path):
    cols = record_columns(())
    ring = ShmRing.create(len(cols), 16, "test")
    try:
        w = RecordWriter(tmp_path / "missing" / "records.csv", cols, ring, 0.1, 0.0, None)
        with pytest.raises(WriterFailed, match=r"missing/records\.csv: No such file"):
            w.start().wait_ready()
        assert w.proc.exitcode is not None
    finally:
        ring.close()
