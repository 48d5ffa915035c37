"""pumhil report: figures and summary.md of a run folder; compare --figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from procs import ROOT, env

pytestmark = pytest.mark.timeout(90)


def _synthetic_run_folder(out: Path, controller: str = "asmc", duration_s: float = 2.5) -> dict:
    """A well-formed run folder written with the recorder's own writer (ring -> Recorder ->
    records.csv, compute_metrics -> metrics.json) from an offline simulation."""
    from pumhil.config import load_experiment, load_stage
    from pumhil.config.schema import to_plain
    from pumhil.offline import compare
    from pumhil.ops.recorder import Recorder, RunningMetrics, compute_metrics, write_json
    from pumhil.rt.records import BASE_COLUMNS, record_columns
    from pumhil.rt.ring import ShmRing

    stage = load_stage()
    exp = load_experiment("circle-10hz", stage.limits)
    sim = compare.simulate(exp, controller, stage, duration_s=duration_s)
    names = tuple(sim.telemetry)
    cols = record_columns(names)
    out.mkdir(parents=True)
    ring = ShmRing.create(len(cols), 8192)
    rec = Recorder(out / "records.csv", cols, ring,
                   running=RunningMetrics(cols, exp.evaluation.start_s, None))
    rng = np.random.default_rng(0)
    base = {c: 0.0 for c in BASE_COLUMNS}
    try:
        for k, t in enumerate(sim.t_s):
            row = dict(base)
            row.update(cycle=k, phase=2, t_s=t, t_run_s=t, dt_s=0.001,
                       ref_x_mm=sim.ref_mm[k, 0], ref_y_mm=sim.ref_mm[k, 1],
                       pos_x_mm=sim.pos_mm[k, 0], pos_y_mm=sim.pos_mm[k, 1],
                       u_x_v=sim.u_v[k, 0], u_y_v=sim.u_v[k, 1], status_x=0x0237, status_y=0x0237,
                       lateness_us=abs(rng.normal(8.0, 4.0)), host_us=abs(rng.normal(50.0, 10.0)))
            vals = [row[c] for c in BASE_COLUMNS] + [sim.telemetry[n][k] for n in names]
            assert ring.push(vals)
            if k % 1000 == 999:
                rec.poll()
        rec.close()
        doc = compute_metrics(None, None, running=rec.running, evaluation_start_s=exp.evaluation.start_s,
                              evaluation_end_s=None,
                              loop_result={"cycles": len(sim.t_s), "experiment_cycles": len(sim.t_s),
                                           "status": "ok", "exit_code": 0},
                              records_written=rec.written, records_dropped=0, lockstep=False,
                              bitrate=1e6, pdo_dlcs=(8, 4), heartbeats=2)
    finally:
        ring.close()
    doc.update(mode="simulator", experiment=exp.name, controller=controller)
    write_json(out / "metrics.json", doc)
    (out / "config.yaml").write_text(yaml.safe_dump(
        {"mode": "simulator", "controller": controller, "duration_s": duration_s,
         "experiment": {"name": exp.name, "source": exp.source, **to_plain(exp)},
         "stage": to_plain(stage)}, sort_keys=False))
    return doc


def _png_ok(path: Path) -> None:
    from matplotlib.image import imread

    assert path.exists(), path
    assert path.stat().st_size > 20_000, f"{path} is suspiciously small"
    img = imread(path)
    assert img.shape[0] > 300 and img.shape[1] > 500
    assert float(np.std(img[..., :3])) > 0.05, f"{path} is (nearly) blank"


def test_report_on_a_synthetic_folder(tmp_path, mpl_closed):
    from pumhil.ops.report import report_run

    out = tmp_path / "run"
    doc = _synthetic_run_folder(out)
    made = report_run(out)
    assert set(made) == {"position", "error", "xy", "timing", "estimates", "summary"}
    for kind in ("position", "error", "xy", "timing", "estimates"):
        _png_ok(made[kind])
    md = (out / "summary.md").read_text()
    # the numbers of metrics.json, in the paper's layout, with the paper's Table 1 beside them
    assert f"| μe (RMS) | {doc['x']['rms_um']:.2f} | {doc['y']['rms_um']:.2f} | 6.76 | 7.68 |" in md
    assert f"| Me (max) | {doc['x']['max_um']:.2f} | {doc['y']['max_um']:.2f} |" in md
    assert f"| Ae (average composite) | {doc['ae_um']:.2f} |" in md
    assert "Stop reason: none" in md and "**Status: ok**" in md
    assert "## Timing" in md and "## Bus" in md
    for png in ("position.png", "error.png", "xy.png", "timing.png", "estimates.png"):
        assert f"]({png})" in md


def test_report_of_a_pid_run_has_no_estimates_figure(tmp_path, mpl_closed):
    from pumhil.ops.report import report_run

    out = tmp_path / "run"
    _synthetic_run_folder(out, controller="pid", duration_s=1.0)
    made = report_run(out)
    assert "estimates" not in made and "position" in made


def test_report_after_a_real_lockstep_run_and_the_cli(tmp_path, no_leftover_processes):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "pumhil", "run", "circle-10hz", "--sim", "--lockstep",
                        "--duration", "1.0", "--no-dashboard", "--no-report", "--out", str(out)],
                       cwd=ROOT, env=env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert not (out / "summary.md").exists()  # --no-report
    r = subprocess.run([sys.executable, "-m", "pumhil", "report", str(out)], cwd=ROOT, env=env(),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    for png in ("position.png", "error.png", "xy.png", "timing.png", "estimates.png"):
        _png_ok(out / png)
        assert f"wrote {out / png}" in r.stdout
    m = json.loads((out / "metrics.json").read_text())
    md = (out / "summary.md").read_text()
    assert "circle-10hz — ASMC (simulator, lockstep)" in md
    assert f"{m['timing']['cycles']} cycles" in md
    assert f"| {m['bus']['frames_sent']} | {m['bus']['frames_received']} |" in md
    # the run ended before the evaluation window (1 s < 2 s): said, not hidden
    assert "no samples in the evaluation window" in md


def test_report_of_a_missing_folder_exits_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "pumhil", "report", str(tmp_path / "nope")], cwd=ROOT,
                       env=env(), capture_output=True, text=True, timeout=30)
    assert r.returncode == 2 and "no records.csv" in r.stderr


def test_compare_figures(tmp_path, mpl_closed):
    figs = tmp_path / "figs"
    r = subprocess.run([sys.executable, "-m", "pumhil", "compare", "-e", "circle-10hz",
                        "--figures", str(figs), "--json", str(tmp_path / "r.json")],
                       cwd=ROOT, env=env(), capture_output=True, text=True, timeout=90)
    assert r.returncode == 0, r.stderr
    for name in ("circle-10hz-position", "circle-10hz-error", "circle-10hz-xy", "circle-10hz-estimates"):
        _png_ok(figs / f"{name}.png")
    md = (figs / "summary.md").read_text()
    doc = json.loads((tmp_path / "r.json").read_text())
    asmc = doc["circle-10hz"]["asmc"]
    # side by side: ours / paper (ratio), the paper's Table 1 numbers for ASMC at 10 Hz
    assert f"{asmc['x']['rms_um']:.2f} / 6.76" in md
    assert f"| ASMC | {asmc['x']['rms_um']:.2f} (6.76) |" in md
    assert "![circle-10hz: XY path](circle-10hz-xy.png)" in md


def test_figures_re_simulate_the_same_numbers():
    """compare() returns metrics only; the figures re-simulate: same seed, same numbers."""
    from pumhil.offline import compare
    from pumhil.ops.report.comparison import _simulate_job

    doc = compare.compare(["triangle-1hz"], jobs=1)
    from pumhil.config import experiment_path

    name, c, run = _simulate_job((str(experiment_path("triangle-1hz")), "asmc", None, None, None))
    assert run.metrics["x"] == doc["triangle-1hz"]["asmc"]["x"]


def test_xy_path_only_when_both_axes_move():
    from pumhil.ops.report import Series, moves_both_axes

    t = np.linspace(0, 1, 100)
    line = np.column_stack((np.sin(t), np.zeros_like(t)))
    circle = np.column_stack((1 - np.cos(t), np.sin(t)))
    assert not moves_both_axes([Series("asmc", t, line, line)])
    assert moves_both_axes([Series("asmc", t, circle, circle)])


def test_labels_of_the_estimates():
    from pumhil.controllers.telemetry import estimate_label

    assert estimate_label("theta_x_a1_per_s") == "X a₁ (1/s)"
    assert estimate_label("theta_x_f2c2_mm_s2") == "X f₂+c₂ (mm/s²)"
    assert estimate_label("theta_y_a0_per_s2") == "Y a₀ (1/s²)"


def test_report_of_a_run_that_stopped_before_any_row_or_was_cut_mid_line(tmp_path, mpl_closed):
    from pumhil.ops.report import load_run, report_run

    out = tmp_path / "run"
    _synthetic_run_folder(out, duration_s=0.5)
    text = (out / "records.csv").read_text().splitlines()
    (out / "records.csv").write_text("\n".join(text[:200]) + "\n" + text[200][:17])  # a kill mid-line
    assert len(load_run(out).data) == 199
    assert "timing" in report_run(out)
    (out / "records.csv").write_text(text[0] + "\n")  # stopped before the first cycle
    made = report_run(out)
    assert set(made) == {"summary"} and "**Status: ok**" in made["summary"].read_text()
