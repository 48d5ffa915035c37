"""The offline comparison: real plant, real controllers, real files."""

import json
import subprocess
import sys

import numpy as np
import pytest

from pumhil.config import load_experiment, load_stage
from pumhil.offline.compare import simulate
from pumhil.offline.paper import paper_cell


@pytest.fixture(scope="module")
def stage():
    return load_stage()


def test_simulation_is_deterministic_for_a_seed(stage):
    exp = load_experiment("circle-5hz", stage.limits)
    a = simulate(exp, "asmc", stage, duration_s=1.0)
    b = simulate(exp, "asmc", stage, duration_s=1.0)
    np.testing.assert_array_equal(a.pos_mm, b.pos_mm)
    c = simulate(exp, "asmc", stage, duration_s=1.0, seed=7)
    assert not np.array_equal(a.pos_mm, c.pos_mm)


def test_telemetry_is_recorded(stage):
    exp = load_experiment("circle-1hz", stage.limits)
    r = simulate(exp, "asmc", stage, duration_s=0.5)
    assert "sigma_x_mm_s" in r.telemetry and len(r.telemetry["sigma_x_mm_s"]) == len(r.t_s) == 500


def test_full_period_latency_is_accepted_and_longer_is_refused(stage):
    exp = load_experiment("circle-1hz", stage.limits)
    simulate(exp, "pid", stage, latency_s=1e-3, duration_s=0.2)
    with pytest.raises(ValueError, match="latency_s"):
        simulate(exp, "pid", stage, latency_s=2e-3, duration_s=0.2)


def test_paper_cells_are_vendored_not_read_from_shared():
    assert paper_cell("table1_circle", "10")["asmc"]["x"]["rms_um"] == 6.76
    assert paper_cell("table3_robustness", "5")["pid"]["x"]["max_um"] == 50.82
    assert paper_cell("section51_coupling", None)["asmc_no_coupling"]["x"]["rms_um"] == 7.4


def test_compare_cli_prints_tables_and_writes_json(tmp_path):
    out = tmp_path / "cmp.json"
    proc = subprocess.run([sys.executable, "-m", "pumhil", "compare", "-e", "circle-1hz", "-e", "coupling",
                           "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Table 1" in proc.stdout and "Section 5.1" in proc.stdout
    doc = json.loads(out.read_text())
    assert set(doc) == {"circle-1hz", "coupling"}
    assert set(doc["circle-1hz"]) == {"pid", "smc_eso", "asmc"}
    assert set(doc["coupling"]) == {"pid", "smc_eso", "asmc", "asmc_no_coupling"}
    m = doc["circle-1hz"]["asmc"]
    assert set(m["x"]) == {"rms_um", "max_um"} and "ae_um" in m
    assert m["paper"]["x"]["rms_um"] == 2.59


def test_compare_cli_bad_experiment_exits_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("duration_s: 1\ntrajectory: {kind: circle, amplitude_mm: 1, frequency_hz: 30}\n"
                   "evaluation: {start_s: 0.5}\n")
    proc = subprocess.run([sys.executable, "-m", "pumhil", "compare", "-e", str(bad)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert str(bad) in proc.stderr and "velocity" in proc.stderr


def test_compare_runs_a_csv_trajectory_outside_the_experiments_folder(tmp_path):
    out = tmp_path / "csv.json"
    proc = subprocess.run([sys.executable, "-m", "pumhil", "compare", "-e", "configs/examples/csv-path.yaml",
                           "--json", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(out.read_text())
    assert set(doc["csv-path"]) == {"pid", "smc_eso", "asmc"}
    assert doc["csv-path"]["asmc"]["paper"] is None
    assert 0 < doc["csv-path"]["asmc"]["x"]["rms_um"] < doc["csv-path"]["pid"]["x"]["rms_um"]
