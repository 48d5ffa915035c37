"""A tiny campaign end to end on the local executor: each row is the simulation ``compare``
runs with that row's configuration, the process pool gives the in-process table, the CSV
round-trips every number, and the summary is computed from the rows."""

from __future__ import annotations

import json
import math

import pytest

from pumhil.config import load_experiment, load_stage
from pumhil.offline.campaign import table as tbl
from pumhil.offline.campaign.executors import execute
from pumhil.offline.campaign.plan import plan
from pumhil.offline.campaign.spec import load_campaign
from pumhil.offline.compare import simulate, stage_truth

#: 2 controllers x 2 latencies x 2 draws = 8 runs of 2.1 s (0.1 s of evaluation): ~2 s of CPU
TINY = """\
description: tiny
experiments: [circle-10hz]
controllers: [pid, asmc]
seeds: [7]
latency_us: [stage, [300, 400]]
duration_s: 2.1
monte_carlo:
  n: 2
  seed: 5
  vary:
    truth.plant.x.b0_factor: {dist: uniform, min: 0.5, max: 0.9}
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    p = tmp_path_factory.mktemp("campaign") / "tiny.yaml"
    p.write_text(TINY)
    pl = plan(load_campaign(p))
    return p, pl, execute(pl.tasks, "local", jobs=1)


def test_each_row_is_compares_simulation_with_its_configuration(tiny):
    _, pl, outcomes = tiny
    stage = load_stage()
    exp = load_experiment("circle-10hz", stage.limits)
    for run, out in zip(pl.runs, outcomes):
        truth = stage_truth(stage, {"plant.x.b0_factor": run.params["truth.plant.x.b0_factor"]})
        lat = None if run.latency == "stage" else (300e-6, 400e-6)
        want = simulate(exp, run.controller, stage, latency_s=lat, truth=truth, seed=7, duration_s=2.1)
        assert out["x_rms_um"] == want.metrics["x"]["rms_um"]
        assert out["ae_um"] == want.metrics["ae_um"]
        assert out["unstable"] == want.diverged
    # the draws and latencies matter: no two runs of a controller alike
    for c in ("pid", "asmc"):
        values = [o["ae_um"] for r, o in zip(pl.runs, outcomes) if r.controller == c]
        assert len(set(values)) == len(values) == 4


def test_two_processes_give_the_table_of_one(tiny):
    _, pl, outcomes = tiny
    assert execute(pl.tasks, "local", jobs=2) == outcomes


def test_the_csv_round_trips_every_number_and_names_the_varied_key(tiny, tmp_path):
    _, pl, outcomes = tiny
    rows = tbl.rows(pl, outcomes)
    cols = tbl.columns(pl)
    tbl.write_csv(tmp_path / "r.csv", cols, rows)
    back = tbl.read_csv(tmp_path / "r.csv")
    assert list(back[0]) == cols and "truth.plant.x.b0_factor" in cols
    assert len(back) == len(rows) == 8
    for a, b in zip(rows, back):
        assert float(b["ae_um"]) == a["ae_um"] and float(b["truth.plant.x.b0_factor"]) == a["truth.plant.x.b0_factor"]
        assert b["unstable"] == ("true" if a["unstable"] else "false")
        assert b["latency"] in ("stage", "300,400")


def test_cells():
    assert tbl.cell(None) == "" and tbl.cell(True) == "true" and tbl.cell(0.1) == "0.1"
    assert float(tbl.cell(1 / 3)) == 1 / 3
    assert tbl.cell([1, 2]) == "[1, 2]" and tbl.cell({"x": 1}) == '{"x": 1}'


def test_summary_by_hand():
    rows = [{"experiment": "e", "controller": "pid", "unstable": False, "ae_um": a, "x_rms_um": a + 1,
             "y_rms_um": a + 2} for a in (1.0, 2.0, 3.0, 4.0)]
    rows.append({"experiment": "e", "controller": "pid", "unstable": True, "ae_um": 900.0, "x_rms_um": 900.0,
                 "y_rms_um": 900.0})
    rows.append({"experiment": "e", "controller": "asmc", "unstable": True, "ae_um": 9.0, "x_rms_um": 9.0,
                 "y_rms_um": 9.0})
    (pid, asmc) = tbl.summary(rows)
    # stable runs only: median of 1..4 is 2.5, the 90th percentile (linear) 3.7, max 4
    assert pid[:4] == ("e", "pid", 5, 1)
    assert pid[4:] == pytest.approx((2.5, 3.7, 4.0, 3.5, 4.5))
    assert asmc[:4] == ("e", "asmc", 1, 1) and all(math.isnan(v) for v in asmc[4:])
    md = tbl.summary_markdown(rows)
    assert "| e | pid | 5 | 1 | 2.50 | 3.70 | 4.00 | 3.50 | 4.50 |" in md
    assert "| e | asmc | 1 | 1 | - | - | - | - | - |" in md


def test_the_cli_writes_the_table_its_legend_and_the_summary(tiny, tmp_path, capsys):
    from pumhil.cli import main

    spec, pl, outcomes = tiny
    out = tmp_path / "out"
    assert main(["campaign", str(spec), "--out", str(out), "--jobs", "2", "--no-plots"]) == 0
    captured = capsys.readouterr()
    printed = captured.out
    assert "| circle-10hz | asmc | 4 |" in printed and "8 runs in" in printed
    # the progress, on stderr (not a terminal here: a line per finished run)
    progress = [ln for ln in captured.err.splitlines() if ln.startswith("campaign: ")]
    assert progress[0] == "campaign: 8 to do" and len(progress) == 9 and progress[-1].startswith("campaign: 8/8 #")
    want = tmp_path / "want.csv"
    tbl.write_csv(want, tbl.columns(pl), tbl.rows(pl, outcomes))
    assert (out / "results.csv").read_bytes() == want.read_bytes()
    meta = json.loads((out / "campaign.json").read_text())
    assert list(meta["columns"]) == tbl.columns(pl) and meta["runs"] == 8 and meta["jobs"] == 2
    assert "| circle-10hz | pid | 4 |" in (out / "summary.md").read_text()
    # never overwritten
    assert main(["campaign", str(spec), "--out", str(out), "--no-plots"]) == 2
    assert "results are never overwritten" in capsys.readouterr().err


def test_check_only_counts(tiny, capsys):
    from pumhil.cli import main

    spec, _, _ = tiny
    assert main(["campaign", str(spec), "--check"]) == 0
    assert "8 runs, every one valid" in capsys.readouterr().out


@pytest.mark.parametrize("argv,piece", [
    (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler: tcp://127.0.0.1:1: only with --executor dask"),
    (["--executor", "dask"], "needs --scheduler"),
    (["--jobs", "0"], "--jobs: 0: must be at least 1"),
])
def test_bad_executor_flags_are_exit_2_before_anything_runs(tiny, tmp_path, capsys, argv, piece):
    from pumhil.cli import main

    spec, _, _ = tiny
    assert main(["campaign", str(spec), "--out", str(tmp_path / "o"), *argv]) == 2
    assert piece in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_the_parser_offers_the_executors_there_are():
    from pumhil.offline.campaign import cli, executors

    assert cli.EXECUTORS == executors.EXECUTORS


def test_without_dask_the_dask_executor_says_what_to_install(tiny, tmp_path, capsys, monkeypatch):
    import sys

    from pumhil.cli import main

    spec, _, _ = tiny
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed: ImportError
    out = tmp_path / "o"
    assert main(["campaign", str(spec), "--executor", "dask", "--scheduler", "tcp://127.0.0.1:8786",
                 "--out", str(out)]) == 2
    assert "--executor: dask: needs dask.distributed, an optional extra: pip install 'pumhil[dask]'" in \
        capsys.readouterr().err
    assert not out.exists()
