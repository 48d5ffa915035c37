"""records.csv's coded columns (``phase``, ``safety``) are named in ``records.json`` next to
it, which a reader finds (issue 14); the CSV itself stays plain for csv and numpy."""

from __future__ import annotations

import csv
import json

import numpy as np

from pumhil.ops.recorder import Recorder, code_labels, load_records, read_legend
from pumhil.rt.phases import Phase
from pumhil.rt.records import record_columns
from pumhil.rt.ring import ShmRing
from pumhil.rt.safety import Reason


def test_the_recorder_writes_the_legend_next_to_the_csv(tmp_path):
    cols = record_columns(("sigma_x",))
    ring = ShmRing.create(len(cols), 16)
    try:
        rec = Recorder(tmp_path / "records.csv", cols, ring)
        row = np.zeros(len(cols))
        row[cols.index("phase")] = Phase.EXPERIMENT
        row[cols.index("safety")] = Reason.FOLLOWING_ERROR
        ring.push(row)
        rec.close()
    finally:
        ring.close()
    doc = json.loads((tmp_path / "records.json").read_text())
    assert doc["csv"] == "records.csv" and doc["columns"] == list(cols)
    legend = read_legend(tmp_path)
    assert legend == read_legend(tmp_path / "records.csv") == doc
    phases, reasons = code_labels(legend, "phase"), code_labels(legend, "safety")
    assert phases == {int(p): p.label for p in Phase}
    assert reasons == {int(r): r.label for r in Reason}
    # a row read back with python's csv and with numpy, named through the legend
    with open(tmp_path / "records.csv", newline="") as f:
        [line] = list(csv.DictReader(f))
    assert phases[int(line["phase"])] == "experiment"
    assert reasons[int(line["safety"])] == "following_error"
    header, data = load_records(tmp_path / "records.csv")
    assert reasons[int(data[0, header.index("safety")])] == "following_error"


def test_a_folder_without_a_legend_gets_this_version_s(tmp_path):
    assert code_labels(read_legend(tmp_path), "phase")[2] == "experiment"
    assert code_labels(read_legend(tmp_path), "safety")[0] == "none"
