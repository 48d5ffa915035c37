"""pumhil identify --sim end to end over the bus (lockstep, the supervisor on): the truth's
effective b0, a1, a0 per axis within 5 %, its Coulomb levels within 20 %."""

from __future__ import annotations

import json

import pytest
import yaml
from procs import pumhil

from firmware_sim.truth import load_truth

pytestmark = pytest.mark.process


def _effective(ax) -> dict[str, float]:
    """What the fit must find: eq (1)'s gain with the mismatch factor, the damping with the
    viscous friction the plant adds, the stiffness."""
    return {"b0": ax.b0_mm_s2_per_v * ax.b0_factor,
            "a1": ax.a1_per_s * ax.a1_factor + ax.viscous_mm_s2_per_mm_s,
            "a0": ax.a0_per_s2 * ax.a0_factor,
            "coulomb_pos_mm_s2": ax.coulomb_pos_mm_s2, "coulomb_neg_mm_s2": ax.coulomb_neg_mm_s2}


@pytest.mark.timeout(400)
def test_identify_sim_recovers_the_truth(tmp_path, no_leftover_processes):
    out = tmp_path / "id"
    written = tmp_path / "stage-identified.yaml"
    p = pumhil("identify", "--sim", "--lockstep", "--out", str(out), "--write", str(written))
    stdout, stderr = p.communicate(timeout=380)
    assert p.returncode == 0, stdout + stderr
    got = json.loads((out / "identification.json").read_text())
    truth = load_truth(None).plant
    for axis in ("x", "y"):
        want = _effective(getattr(truth, axis))
        g = got[axis]
        for key in ("b0", "a1", "a0"):
            assert g[key] == pytest.approx(want[key], rel=0.05), (axis, key, g[key], want[key])
            lo, hi = g["ci95"][key]
            assert lo <= g[key] <= hi
        for key in ("coulomb_pos_mm_s2", "coulomb_neg_mm_s2"):
            assert g[key] == pytest.approx(want[key], rel=0.20), (axis, key, g[key], want[key])
        assert g["vaf_holdout"] > 0.95
        for fig in ("bode", "time", "residuals"):
            assert (out / f"{fig}-{axis}.png").stat().st_size > 10_000
        # each axis went through pumhil run's own folder, supervisor and all
        metrics = json.loads((out / f"run-{axis}" / "metrics.json").read_text())
        assert metrics["exit_code"] == 0
    model = yaml.safe_load((out / "model.yaml").read_text())
    assert model["axes"]["x"]["b0"] == pytest.approx(got["x"]["b0"], rel=1e-4)
    st = yaml.safe_load(written.read_text())
    assert st["axes"]["y"]["a1"] == pytest.approx(got["y"]["a1"], rel=1e-4)
    assert "axes:" in stdout


@pytest.mark.timeout(200)
def test_a_lost_sample_is_left_out_and_the_fit_stands(tmp_path, no_leftover_processes):
    # both TPDOs of one cycle lost: a slot of the grid without a sample; before the lockstep
    # loop told a late answer from its cycle's own, such a cycle left the rest of the run a
    # sample behind, and the fit a period off (Y's b0 -25 % on a loaded CI machine)
    out = tmp_path / "id"
    p = pumhil("identify", "--sim", "--lockstep", "--axes", "y", "--out", str(out),
               "--sim-fault", "drop:frame=tpdo,at=8.0,count=2")
    stdout, stderr = p.communicate(timeout=180)
    assert p.returncode == 0, stdout + stderr
    g = json.loads((out / "identification.json").read_text())["y"]
    assert g["lost_samples"] == 1
    want = _effective(load_truth(None).plant.y)
    for key in ("b0", "a1", "a0"):
        assert g[key] == pytest.approx(want[key], rel=0.005), (key, g[key], want[key])
    assert g["vaf_holdout"] > 0.995
    metrics = json.loads((out / "run-y" / "metrics.json").read_text())
    assert metrics["timing"]["missing_sample_cycles"] == 1
