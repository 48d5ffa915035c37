"""pumhil tune (pumhil/offline/tune.py): the identified stage as a truth, the bandwidths the
exact check allows, the choice by simulation, the gains in the stage file's format."""

from __future__ import annotations

import math

import pytest
import yaml

from pumhil.config import DEFAULT_STAGE, load_stage
from pumhil.offline import budget, tune
from pumhil.offline.compare import stage_truth
from pumhil.offline.identify.model import set_values

FIT = {axis: {"coulomb_pos_mm_s2": c[0], "coulomb_neg_mm_s2": c[1], "dead_zone_identified": False,
              "dead_zone_v": 0.0} for axis, c in (("x", (2800.0, 3000.0)), ("y", (1500.0, 1400.0)))}
IDENTIFIED = ["axes.x.b0=2964", "axes.x.a1=204", "axes.y.b0=1839", "axes.y.a1=184.2"]


def test_the_identified_truth_is_the_fit():
    stage = load_stage(None, IDENTIFIED)
    t = stage_truth(stage, tune.identified_truth_overrides(FIT, stage)).plant
    assert t.x.b0_mm_s2_per_v * t.x.b0_factor == 2964
    assert t.x.a1_per_s * t.x.a1_factor + t.x.viscous_mm_s2_per_mm_s == 204
    assert (t.x.coulomb_pos_mm_s2, t.x.coulomb_neg_mm_s2) == (2800.0, 3000.0)
    assert not t.y.stribeck_enabled and not t.y.dead_zone_enabled
    assert t.coupling_y_to_x.c1_mm_s2 == 0.0
    lin = stage_truth(stage, tune.identified_truth_overrides(None, stage)).plant
    assert not lin.x.friction_enabled


def test_tune_picks_the_best_tried_within_the_stable_range(monkeypatch, tmp_path):
    monkeypatch.setattr(tune, "FRACTIONS", (0.6, 0.8))
    monkeypatch.setattr(tune, "FRICTION_RATES", (1000.0, 3000.0))
    monkeypatch.setattr(tune, "MODEL_RATES", (0.0, 10.0))
    stage_file = tmp_path / "stage.yaml"
    stage_file.write_text(set_values(DEFAULT_STAGE.read_text(), {
        ("axes", "x", "b0"): "2964", ("axes", "y", "b0"): "1839"}, "test"))
    res = tune.tune(str(stage_file), [], "asmc", fit=FIT, say=lambda s: None)
    stage = load_stage(stage_file)
    for i, axis in enumerate(("x", "y")):
        edge = budget._max_stable_bandwidth_hz(getattr(stage.axes, axis), res.latency_s[i], "smc", 1e-3, 400.0)
        assert res.max_stable_hz[i] == pytest.approx(edge)
        # chosen among the shares tried, each below the edge
        assert res.bandwidth_hz[i] in (math.floor(0.6 * edge), math.floor(0.8 * edge))
        tried = [t for t in res.tried if t[0].startswith("bandwidth")]
        best = min(tried, key=lambda t: t[1 + i])
        assert float(best[0].split()[1].split("/")[i]) == res.bandwidth_hz[i]
    rates = [t for t in res.tried if t[0].startswith("friction")]
    assert len(rates) == 2
    chosen = min(rates, key=lambda t: math.hypot(t[1], t[2]))
    model = [t for t in res.tried if t[0].startswith("a1/a0")]
    assert len(model) == 2 and all(f"(friction {chosen[0].split()[-1]})" in t[0] for t in model)
    best_model = float(min(model, key=lambda t: math.hypot(t[1], t[2]))[0].split()[2])
    # the gains as the stage file's keys, and written into it
    doc = yaml.safe_load(tune.gains_section(res, "test"))
    assert doc["controllers"]["feedback"]["bandwidth_hz"] == {"x": res.bandwidth_hz[0], "y": res.bandwidth_hz[1]}
    out = tmp_path / "tuned.yaml"
    out.write_text(set_values(stage_file.read_text(), tune.stage_values(res), "pumhil tune"))
    st = load_stage(out)
    assert (st.controllers.feedback.bandwidth_hz.x, st.controllers.feedback.bandwidth_hz.y) == res.bandwidth_hz
    assert st.controllers.asmc.gamma_x[2] == float(chosen[0].split()[-1])
    assert st.controllers.asmc.gamma_y[:2] == (best_model, best_model)


def test_a_controller_the_check_does_not_model_is_refused():
    from pumhil.config.schema import ConfigError

    with pytest.raises(ConfigError, match="--controller"):
        tune.tune(str(DEFAULT_STAGE), [], "asmc_plus", fit=None, say=lambda s: None)


def test_the_command_prints_and_writes_the_gains(monkeypatch, tmp_path, capsys):
    import json

    from pumhil.cli import main

    monkeypatch.setattr(tune, "FRACTIONS", (0.7,))
    model = tmp_path / "stage.yaml"
    model.write_text(set_values(DEFAULT_STAGE.read_text(), {("axes", "x", "b0"): "2964"}, "test"))
    fit = tmp_path / "fit.json"
    fit.write_text(json.dumps(FIT))
    out = tmp_path / "tuned.yaml"
    code = main(["tune", str(model), "--controller", "pid", "-e", "circle-1hz", "--identification", str(fit),
                 "--write", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "with the fit's friction" in text and "circle-1hz" in text and "bandwidth_hz: {x:" in text
    st = load_stage(out)
    from pumhil.protocol.timing import lockstep_latency_s

    edge = budget._max_stable_bandwidth_hz(st.axes.x, lockstep_latency_s(st)[0], "pid", 1e-3, 400.0)
    assert edge is not None and st.controllers.feedback.bandwidth_hz.x == math.floor(0.7 * edge)


def test_the_shipped_simulated_stage_is_the_fit_beside_it():
    import json

    from pumhil.config import REPO_CONFIGS

    st = load_stage(REPO_CONFIGS / "identification" / "simulated-stage.yaml")
    fit = json.loads((REPO_CONFIGS / "identification" / "simulated-stage.json").read_text())
    for axis in ("x", "y"):
        a = getattr(st.axes, axis)
        assert (a.b0, a.a1, a.a0) == pytest.approx(tuple(fit[axis][k] for k in ("b0", "a1", "a0")), rel=1e-4)


def test_the_identification_is_found_beside_the_model_under_its_name(tmp_path):
    import json

    model = tmp_path / "my-stage.yaml"
    model.write_text(DEFAULT_STAGE.read_text())
    assert tune.read_fit(str(model), None) is None
    (tmp_path / "my-stage.json").write_text(json.dumps(FIT))
    assert tune.read_fit(str(model), None) == FIT
    (tmp_path / "identification.json").write_text(json.dumps({"x": {}}))   # pumhil identify's name first
    assert tune.read_fit(str(model), None) == {"x": {}}


def test_gains_whose_prediction_diverges_are_refused_and_not_written(monkeypatch, tmp_path, capsys):
    from pumhil.cli import main

    def chosen(*a, **k):
        return tune.TuneResult("asmc", (565e-6, 660e-6), (86.0, 80.0), (51.0, 48.0),
                               overrides=["controllers.feedback.bandwidth_hz.x=51",
                                          "controllers.feedback.bandwidth_hz.y=48"])

    def predicted(stage_path, overrides, controller, fit, experiments, res):
        for name, bad in (("circle-10hz", False), ("triangle-1hz", True)):
            res.predictions[name] = {"x_rms_um": 1.0, "y_rms_um": 15.0 if bad else 1.0, "x_max_um": 2.0,
                                     "y_max_um": 20.7 if bad else 2.0, "diverged": bad}

    monkeypatch.setattr(tune, "tune", chosen)
    monkeypatch.setattr(tune, "predict", predicted)
    model = tmp_path / "stage.yaml"
    model.write_text(DEFAULT_STAGE.read_text())
    out = tmp_path / "tuned.yaml"
    code = main(["tune", str(model), "--controller", "asmc", "--write", str(out)])
    captured = capsys.readouterr()
    assert code == 3 and not out.exists()
    assert "triangle-1hz diverge on the identified stage (without the fit's friction: give " \
           "--identification); not written" in captured.err
    assert "circle-10hz" not in captured.err.split("gains")[1].split("diverge")[0]
