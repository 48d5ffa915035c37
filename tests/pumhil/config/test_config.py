"""Every kind of bad config is refused with the file, the key and the value."""

from pathlib import Path

import pytest
import yaml

from pumhil.config import DEFAULT_STAGE, list_experiments, load_experiment, load_stage
from pumhil.config.schema import ConfigError

STAGE = yaml.safe_load(DEFAULT_STAGE.read_text())


def write_stage(tmp_path: Path, mutate) -> Path:
    data = yaml.safe_load(DEFAULT_STAGE.read_text())
    mutate(data)
    p = tmp_path / "stage.yaml"
    p.write_text(yaml.safe_dump(data))
    return p


def test_shipped_configs_load():
    stage = load_stage()
    assert stage.axes.x.b0 == 4940.0 and stage.axes.y.a0 == 460.8
    names = list_experiments()
    for required in ("coupling", "circle-1hz", "circle-5hz", "circle-10hz", "triangle-1hz", "triangle-2hz",
                     "robustness-1hz", "robustness-5hz", "robustness-10hz", "specified-motion"):
        assert required in names
        exp = load_experiment(required, stage.limits)
        assert exp.name == required


@pytest.mark.parametrize("mutate, key, fragment", [
    (lambda d: d["limits"].update(soft_strok_mm=9.0), "limits.soft_strok_mm", "did you mean 'soft_stroke_mm'"),
    (lambda d: d["limits"].update(soft_stroke_mm="wide"), "limits.soft_stroke_mm",
     "expected a finite number, got 'wide'"),
    # no units in values
    (lambda d: d["limits"].update(soft_stroke_mm="9.5 mm"), "limits.soft_stroke_mm", "got '9.5 mm'"),
    (lambda d: d["limits"].update(soft_stroke_mm=float("nan")), "limits.soft_stroke_mm", "got nan"),
    (lambda d: d["limits"].update(velocity_mm_s=float("inf")), "limits.velocity_mm_s", "got inf"),
    (lambda d: d["limits"].update(soft_stroke_mm=10.5), "limits.soft_stroke_mm", "inside the hard stroke"),
    (lambda d: d["axes"]["x"].pop("b0"), "axes.x.b0", "missing"),
    (lambda d: d["axes"]["y"].update(node_id=1), "axes.y.node_id", "used twice"),
    (lambda d: d["axes"]["y"].update(node_id=200), "axes.y.node_id", "<= 127"),
    (lambda d: d["axes"]["x"].update(direction=2), "axes.x.direction", "1 or -1"),
    (lambda d: d["axes"]["x"].update(node_id=True), "axes.x.node_id", "expected an integer"),
    (lambda d: d["controllers"]["feedback"].update(k2={"x": -5.0, "y": 10.0}), "controllers.feedback.k2.x", "Hurwitz"),
    (lambda d: d["controllers"]["feedback"].update(k1={"x": 0.0, "y": 10.0}), "controllers.feedback.k1.x", "Hurwitz"),
    (lambda d: d["controllers"]["asmc"].update(gamma_x=[10, 10, -1000, 10, 1]), "controllers.asmc.gamma_x[2]", ">= 0"),
    (lambda d: d["controllers"]["asmc"].update(gamma_y=[10, 10]), "controllers.asmc.gamma_y", "list of 4"),
    (lambda d: d["controllers"]["feedback"].update(beta={"x": -0.1, "y": 0.0}), "controllers.feedback.beta.x", ">= 0"),
])
def test_bad_stage_values_name_file_key_and_value(tmp_path, mutate, key, fragment):
    p = write_stage(tmp_path, mutate)
    with pytest.raises(ConfigError) as exc:
        load_stage(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: {key}: "), msg
    assert fragment in msg


def test_malformed_yaml_names_line(tmp_path):
    p = tmp_path / "stage.yaml"
    p.write_text("axes:\n  x: {node_id: 1\n  y: 2\n")
    with pytest.raises(ConfigError, match=r"stage.yaml:\d+: malformed YAML"):
        load_stage(p)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_stage(tmp_path / "nope.yaml")


def test_overrides_are_validated_like_the_file():
    s = load_stage(overrides=["limits.soft_stroke_mm=9.0", "controllers.asmc.coupling_adaptation=false"])
    assert s.limits.soft_stroke_mm == 9.0 and s.controllers.asmc.coupling_adaptation is False
    with pytest.raises(ConfigError, match="did you mean 'soft_stroke_mm'"):
        load_stage(overrides=["limits.soft_strok_mm=9.0"])
    with pytest.raises(ConfigError, match="limits.soft_stroke_mm: expected a finite number, got 'abc'"):
        load_stage(overrides=["limits.soft_stroke_mm=abc"])
    with pytest.raises(ConfigError, match="expected key=value"):
        load_stage(overrides=["limits.soft_stroke_mm"])


def test_feedback_gains_left_out_take_their_documented_defaults(tmp_path):
    # PerAxis is keyword-only: the defaults were built positionally and raised TypeError
    p = write_stage(tmp_path, lambda d: [d["controllers"]["feedback"].pop(k) for k in ("bandwidth_hz", "beta")])
    fb = load_stage(p).controllers.feedback
    assert (fb.bandwidth_hz.x, fb.bandwidth_hz.y) == (100.0, 80.0)
    assert (fb.beta.x, fb.beta.y) == (0.001, 0.001)


def write_exp(tmp_path, text, name="exp.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize("text, key, fragment", [
    ("duration_s: 2\ntrajectory: {kind: circel, amplitude_mm: 1, frequency_hz: 1}\nevaluation: {start_s: 1}\n",
     "trajectory.kind", "did you mean 'circle'"),
    ("duration_s: 2\ntrajectory: {kind: circle, amplitude_mm: 1, frequency_hz: 1, fade_in: 1}\n"
     "evaluation: {start_s: 1}\n",
     "trajectory.fade_in", "did you mean 'fade_in_s'"),
    ("duration_s: 2\ntrajectory: {kind: circle, amplitude_mm: 1}\nevaluation: {start_s: 1}\n",
     "trajectory.frequency_hz", "missing"),
    ("duration_s: 2\ntrajectory: {kind: circle, amplitude_mm: 1, frequency_hz: 1}\nevaluation: {start_s: 3}\n",
     "evaluation.start_s", "before the end"),
    ("duration_s: .nan\ntrajectory: {kind: circle, amplitude_mm: 1, frequency_hz: 1}\nevaluation: {start_s: 1}\n",
     "duration_s", "got nan"),
    ("duration_s: 2\ntrajectory: {kind: triangle, frequency_hz: 1, corner_blend_s: 0.9}\nevaluation: {start_s: 1}\n",
     "trajectory", "corner_blend_s"),
    ("duration_s: 2\ntrajectory: {kind: csv, path: missing.csv}\nevaluation: {start_s: 1}\n",
     "trajectory.path", "file not found"),
])
def test_bad_experiment_names_file_key_and_value(tmp_path, text, key, fragment):
    p = write_exp(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_experiment(p, load_stage().limits)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: {key}: "), msg
    assert fragment in msg


@pytest.mark.parametrize("traj, fragment", [
    ("{kind: circle, amplitude_mm: 6, frequency_hz: 0.2}", "position"),
    ("{kind: circle, amplitude_mm: 1, frequency_hz: 20}", "velocity"),
    ("{kind: triangle, frequency_hz: 2, corner_blend_s: 0.001}", "acceleration"),
])
def test_trajectory_beyond_limits_is_refused_naming_axis_time_value(tmp_path, traj, fragment):
    p = write_exp(tmp_path, f"duration_s: 6\ntrajectory: {traj}\nevaluation: {{start_s: 1}}\n")
    with pytest.raises(ConfigError) as exc:
        load_experiment(p, load_stage().limits)
    msg = str(exc.value)
    assert str(p) in msg and f": {fragment} " in msg and "axis " in msg and "at t = " in msg


# ---------------------------------------------------------------------------- strict YAML
# (the whole command line, with real files of every kind: test_bad_inputs.py)

def test_yaml_1_2_numbers_in_the_stage_file_and_in_set(tmp_path):
    p = tmp_path / "stage.yaml"
    p.write_text(DEFAULT_STAGE.read_text().replace("  slew_v_per_s: 20000.0\n", "  slew_v_per_s: 3E4\n", 1))
    assert load_stage(p).limits.slew_v_per_s == 30000.0
    s = load_stage(None, ["controllers.asmc.boundary_layer=1e-3", "limits.braking_mm_s2=+2.5e+3"])
    assert s.controllers.asmc.boundary_layer == 1e-3 and s.limits.braking_mm_s2 == 2500.0


def test_a_duplicate_key_names_both_lines(tmp_path):
    text = DEFAULT_STAGE.read_text() + "\nlimits:\n  velocity_mm_s: 50.0\n"
    lines = [i + 1 for i, ln in enumerate(text.splitlines()) if ln == "limits:"]
    p = tmp_path / "stage.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        load_stage(p)
    assert str(exc.value) == f"{p}:{lines[1]}: duplicate key 'limits' (first at line {lines[0]})"


@pytest.mark.parametrize("item, message", [
    ("limits.velocity_mm_s=fast",
     "--set limits.velocity_mm_s=fast: limits.velocity_mm_s: expected a finite number, got 'fast'"),
    ("limits.nope=1", "--set limits.nope=1: limits.nope: unknown key 'nope'"),
    ("limits.velocity_mm_s", "--set limits.velocity_mm_s: expected key=value"),
    ("limits.velocity_mm_s=[1,", "--set limits.velocity_mm_s=[1,: malformed YAML"),
    ("bus.kwargs=" + "x" * 100, "--set bus.kwargs=" + "x" * 66 + "...: bus.kwargs: expected a mapping"),
])
def test_a_bad_set_value_blames_the_set(item, message):
    with pytest.raises(ConfigError) as exc:
        load_stage(None, [item])
    assert str(exc.value).startswith(message) and "stage.yaml" not in str(exc.value)


def test_a_clash_with_an_overridden_value_names_the_file_and_the_set():
    with pytest.raises(ConfigError) as exc:
        load_stage(None, ["limits.hard_stroke_mm=5"])
    msg = str(exc.value)
    assert msg.startswith(f"{DEFAULT_STAGE}: limits.soft_stroke_mm: must be inside the hard stroke")
    assert msg.endswith("(with --set limits.hard_stroke_mm=5)")


def test_the_acceptance_loader_is_strict_and_keeps_lines():
    from pumhil.config.inputs import InputError, load_yaml
    from pumhil.ops.accept.lines import ScriptLoader

    d = load_yaml("a: &a {x: 1, y: 2e-3}\nb:\n  <<: *a\n  x: 3\n", ScriptLoader)
    assert d["b"] == {"x": 3, "y": 0.002} and d["b"].line_of("x") == 4 and d.line_of("b") == 2
    with pytest.raises(InputError, match=r"duplicate key 'a' \(first at line 1\)"):
        load_yaml("a: 1\na: 2\n", ScriptLoader)
