"""firmware_sim.truth: the typed truth config and its validation."""

from __future__ import annotations

import ast
import dataclasses
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from firmware_sim import TruthConfig, TruthConfigError, load_truth
from firmware_sim.truth import DEFAULT_TRUTH_PATH

PKG_DIR = Path(__file__).resolve().parents[2] / "firmware_sim"


def _default_data() -> dict:
    return yaml.safe_load(DEFAULT_TRUTH_PATH.read_text())


def _write(tmp_path: Path, data: dict, name: str = "truth.yaml") -> Path:
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def _default_text_with(key: str, value: str) -> str:
    """The default truth.yaml text with the value of its one line ``key: ...`` replaced by
    ``value`` (inline comment dropped), whatever the default value is."""
    text, n = re.subn(rf"^(\s*{re.escape(key)}:)[^\n]*$", rf"\g<1> {value}",
                      DEFAULT_TRUTH_PATH.read_text(), flags=re.M)
    assert n == 1, f"{key!r} occurs {n} times in truth.yaml"
    return text


def _error_for(path: Path) -> str:
    with pytest.raises(TruthConfigError) as ei:
        load_truth(path)
    return str(ei.value)


# ---------------------------------------------------------------------------- the defaults


def test_default_truth_loads_with_the_papers_identified_models():
    t = load_truth()
    assert isinstance(t, TruthConfig)
    # eq (29) and eq (28)
    assert (t.plant.x.b0_mm_s2_per_v, t.plant.x.a1_per_s, t.plant.x.a0_per_s2) == (4940.0, 202.0, 248.4)
    assert (t.plant.y.b0_mm_s2_per_v, t.plant.y.a1_per_s, t.plant.y.a0_per_s2) == (2299.0, 182.7, 460.8)
    assert t.plant.substeps_per_ms >= 10
    assert t.plant.u_max_v == 10.0
    assert t.plant.hard_stop_mm == 10.0
    assert t.encoder.resolution_um == 0.1
    # Stribeck and dead zone on by default.
    for ax in (t.plant.x, t.plant.y):
        assert ax.friction_enabled and ax.stribeck_enabled and ax.dead_zone_enabled
        assert ax.static_mm_s2 >= max(ax.coulomb_pos_mm_s2, ax.coulomb_neg_mm_s2)
        assert ax.disturbance.offset_v == 0.0 and ax.disturbance.sines == ()
    assert t.source.endswith("truth.yaml")


def test_truth_is_a_tree_of_frozen_dataclasses():
    t = load_truth()
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.plant.x.b0_factor = 2.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        t.encoder = None  # type: ignore[misc]
    assert load_truth() == t  # value equality, source ignored


def test_effective_coefficients_are_identified_times_mismatch():
    t = load_truth(overrides={"plant.x.b0_factor": 1.1, "plant.x.a1_factor": 1.0,
                              "plant.y.a1_factor": 0.9, "plant.y.a0_factor": 1.25})
    assert t.plant.x.b0 == pytest.approx(4940.0 * 1.1)
    assert t.plant.x.a1 == 202.0
    assert t.plant.y.a1 == pytest.approx(182.7 * 0.9)
    assert t.plant.y.a0 == pytest.approx(460.8 * 1.25)


def test_every_yaml_parameter_is_commented():
    """Each key line has an inline comment or sits in a run of keys right under a comment."""
    lines = DEFAULT_TRUTH_PATH.read_text().splitlines()
    prev_kind = None
    undocumented = []
    for ln in lines:
        s = ln.strip()
        if not s:
            prev_kind = "blank"
            continue
        if s.startswith("#"):
            prev_kind = "comment"
            continue
        if re.match(r"^[A-Za-z_0-9]+:", s):
            documented = "#" in s or prev_kind in ("comment", "key-doc")
            if not documented and not s.endswith(":"):  # section headers need no comment
                undocumented.append(s)
            prev_kind = "key-doc" if documented else "key"
            if s.endswith(":"):
                prev_kind = "comment" if documented else "section"
            continue
        prev_kind = "other"
    assert undocumented == []


def test_as_dict_round_trips_through_the_loader(tmp_path):
    t = load_truth(overrides={"plant.x.disturbance.sines": [
        {"amplitude_v": 0.01, "frequency_hz": 1.0, "phase_rad": -math.pi / 6}]})
    p = _write(tmp_path, t.as_dict())
    assert load_truth(p) == t


# ---------------------------------------------------------------------------- overrides


def test_overrides_nested_and_dotted():
    t = load_truth(overrides={"plant": {"x": {"dead_zone_enabled": False}},
                              "encoder.noise_um": 0.0,
                              "plant.y.initial_position_mm": -2.5})
    default = load_truth()
    assert t.plant.x.dead_zone_enabled is False
    assert t.encoder.noise_um == 0.0
    assert t.plant.y.initial_position_mm == -2.5
    # untouched siblings kept, whatever their default values
    assert t.plant.x == dataclasses.replace(default.plant.x, dead_zone_enabled=False)
    assert t.plant.y == dataclasses.replace(default.plant.y, initial_position_mm=-2.5)
    assert t.encoder == dataclasses.replace(default.encoder, noise_um=0.0)


def test_override_errors_say_they_came_from_overrides():
    with pytest.raises(TruthConfigError) as ei:
        load_truth(overrides={"plant.x.coulomb_neg_mm_s2": -1.0})
    msg = str(ei.value)
    assert "truth.yaml (overrides): plant.x.coulomb_neg_mm_s2" in msg
    assert "-1.0" in msg


# ---------------------------------------------------------------------------- errors


def test_unknown_key_has_did_you_mean(tmp_path):
    d = _default_data()
    del d["plant"]["x"]["coulomb_pos_mm_s2"]
    d["plant"]["x"]["coulomb_pos_mm_s"] = 300.0
    p = _write(tmp_path, d)
    msg = _error_for(p)
    assert str(p) in msg
    assert "plant.x.coulomb_pos_mm_s" in msg
    assert "did you mean 'coulomb_pos_mm_s2'?" in msg
    assert "300.0" in msg  # the value
    # ... and the renamed key is then missing, reported too
    assert "plant.x.coulomb_pos_mm_s2: missing key" in msg


def test_unknown_top_level_key(tmp_path):
    d = _default_data()
    d["encodr"] = {"noise_um": 1.0}
    msg = _error_for(_write(tmp_path, d))
    assert "encodr: unknown key (did you mean 'encoder'?)" in msg


def test_nan_is_rejected(tmp_path):
    text = _default_text_with("noise_um", ".nan")
    p = tmp_path / "truth.yaml"
    p.write_text(text)
    msg = _error_for(p)
    assert f"{p}: encoder.noise_um: expected a finite number, got nan" == msg


def test_inf_is_rejected():
    with pytest.raises(TruthConfigError, match=r"plant\.y\.a1_per_s: expected a finite number, got inf"):
        load_truth(overrides={"plant.y.a1_per_s": math.inf})


def test_wrong_type_message_format(tmp_path):
    d = _default_data()
    d["plant"]["x"]["coulomb_pos_mm_s2"] = "abc"
    p = _write(tmp_path, d)
    assert _error_for(p) == f"{p}: plant.x.coulomb_pos_mm_s2: expected a finite number, got 'abc'"


def test_default_file_is_named_truth_yaml_in_messages():
    with pytest.raises(TruthConfigError) as ei:
        load_truth(overrides={"plant.x.coulomb_pos_mm_s2": "abc"})
    assert str(ei.value).startswith("truth.yaml (overrides): plant.x.coulomb_pos_mm_s2: "
                                    "expected a finite number, got 'abc'")


@pytest.mark.parametrize("key,value,fragment", [
    ("plant.x.friction_enabled", 1, "expected true or false, got 1"),
    ("plant.x.b0_factor", True, "expected a finite number, got True"),
    ("plant.substeps_per_ms", 10.5, "expected an integer, got 10.5"),
    ("plant.x.disturbance.sines", {"amplitude_v": 1.0}, "expected a list"),
    ("plant.y", [1, 2], "expected a mapping, got [1, 2]"),
])
def test_wrong_types(key, value, fragment):
    with pytest.raises(TruthConfigError) as ei:
        load_truth(overrides={key: value})
    assert f"{key}: {fragment}" in str(ei.value)


@pytest.mark.parametrize("text, value", [("1e-3", 1e-3), ("1E-3", 1e-3), (".5e-2", 0.005),
                                         ("+2.0e-3", 2e-3)])
def test_numbers_are_yaml_1_2_an_exponent_without_dot_is_a_float(tmp_path, text, value):
    p = tmp_path / "truth.yaml"
    p.write_text(_default_text_with("zero_velocity_band_mm_s", text))
    assert load_truth(p).plant.zero_velocity_band_mm_s == value


def test_a_quoted_number_gets_a_hint(tmp_path):
    p = tmp_path / "truth.yaml"
    p.write_text(_default_text_with("zero_velocity_band_mm_s", "'1e-3'"))
    msg = _error_for(p)
    assert "plant.zero_velocity_band_mm_s: expected a finite number" in msg
    assert "in quotes" in msg and "got '1e-3'" in msg


def test_missing_key(tmp_path):
    d = _default_data()
    del d["plant"]["y"]["dead_zone_v"]
    p = _write(tmp_path, d)
    msg = _error_for(p)
    assert msg == f"{p}: plant.y.dead_zone_v: missing key (expected a finite number)"


def test_missing_section(tmp_path):
    d = _default_data()
    del d["encoder"]
    assert "encoder: missing key (expected a mapping)" in _error_for(_write(tmp_path, d))


def test_substeps_below_ten(tmp_path):
    d = _default_data()
    d["plant"]["substeps_per_ms"] = 5
    p = _write(tmp_path, d)
    assert _error_for(p) == f"{p}: plant.substeps_per_ms: must be >= 10, got 5"


@pytest.mark.parametrize("key,value,fragment", [
    ("plant.x.coulomb_pos_mm_s2", -1.0, "must be >= 0.0"),
    ("plant.y.static_mm_s2", -5.0, "must be >= 0.0"),
    ("plant.y.viscous_mm_s2_per_mm_s", -0.1, "must be >= 0.0"),
    ("plant.x.stribeck_velocity_mm_s", 0.0, "must be > 0.0"),
    ("plant.x.b0_mm_s2_per_v", 0.0, "must be > 0.0"),
    ("plant.x.a0_factor", -1.0, "must be > 0.0"),
    ("plant.u_max_v", 0.0, "must be > 0.0"),
    ("plant.zero_velocity_band_mm_s", 0.0, "must be > 0.0"),
    ("encoder.resolution_um", 0.0, "must be > 0.0"),
    ("encoder.noise_um", -0.01, "must be >= 0.0"),
    ("plant.x.dead_zone_v", -0.01, "must be >= 0.0"),
])
def test_out_of_range(key, value, fragment):
    with pytest.raises(TruthConfigError) as ei:
        load_truth(overrides={key: value})
    msg = str(ei.value)
    assert f"{key}: {fragment}, got {value!r}" in msg


def test_static_below_coulomb_is_rejected_only_with_stribeck_on():
    low = {"plant.x.coulomb_pos_mm_s2": 300.0, "plant.x.coulomb_neg_mm_s2": 340.0,
           "plant.x.static_mm_s2": 100.0}
    with pytest.raises(TruthConfigError, match=r"plant\.x\.static_mm_s2: must be >= max\(coulomb"
                                              r"_pos_mm_s2, coulomb_neg_mm_s2\) = 340\.0, got 100\.0"):
        load_truth(overrides={**low, "plant.x.stribeck_enabled": True})
    t = load_truth(overrides={**low, "plant.x.stribeck_enabled": False})
    assert t.plant.x.static_mm_s2 == 100.0


def test_cross_field_plant_rules():
    with pytest.raises(TruthConfigError, match=r"plant\.y\.initial_position_mm: must lie within"
                                              r" the hard stops ±10\.0 mm, got 12\.0"):
        load_truth(overrides={"plant.hard_stop_mm": 10.0, "plant.y.initial_position_mm": 12.0})
    with pytest.raises(TruthConfigError, match=r"plant\.x\.dead_zone_v: must be < u_max_v = 10\.0"):
        load_truth(overrides={"plant.u_max_v": 10.0, "plant.x.dead_zone_v": 10.0})
    with pytest.raises(TruthConfigError,  # 10 sub-steps per ms: Nyquist 5 kHz
                       match=r"plant\.x\.disturbance\.sines\[0\]\.frequency_hz: must be below"):
        load_truth(overrides={"plant.substeps_per_ms": 10, "plant.x.disturbance.sines": [
            {"amplitude_v": 0.1, "frequency_hz": 6000.0, "phase_rad": 0.0}]})


def test_bad_sine_entry_names_its_index():
    with pytest.raises(TruthConfigError) as ei:
        load_truth(overrides={"plant.y.disturbance.sines": [
            {"amplitude_v": 0.1, "frequency_hz": 1.0, "phase_rad": 0.0},
            {"amplitude_v": 0.1, "freq_hz": 1.0, "phase_rad": 0.0}]})
    msg = str(ei.value)
    assert "plant.y.disturbance.sines[1].freq_hz: unknown key (did you mean 'frequency_hz'?)" in msg
    assert "plant.y.disturbance.sines[1].frequency_hz: missing key" in msg


def test_all_errors_are_reported_together():
    with pytest.raises(TruthConfigError) as ei:
        load_truth(overrides={"plant.x.coulomb_pos_mm_s2": "abc", "plant.substeps_per_ms": 5,
                              "encoder.noise_um": math.nan})
    assert len(ei.value.errors) == 3
    assert isinstance(ei.value, ValueError)


def test_unreadable_and_invalid_yaml(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(TruthConfigError, match="nope.yaml: file not found"):
        load_truth(missing)
    bad = tmp_path / "bad.yaml"
    bad.write_text("plant: [unclosed\n")
    with pytest.raises(TruthConfigError, match=r"bad.yaml:\d+: malformed YAML"):
        load_truth(bad)
    empty = tmp_path / "empty.yaml"
    empty.write_text("")
    with pytest.raises(TruthConfigError, match="plant: missing key"):
        load_truth(empty)


# ---------------------------------------------------------------------------- isolation


def test_firmware_sim_never_imports_pumhil_in_source():
    offenders = []
    for py in PKG_DIR.rglob("*.py"):
        tree = ast.parse(py.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module]
            offenders += [f"{py.name}: {n}" for n in names if n.split(".")[0] == "pumhil"]
    assert offenders == []


def test_importing_firmware_sim_does_not_load_pumhil():
    code = ("import sys, firmware_sim; from firmware_sim import StagePlant, load_truth; "
            "StagePlant(load_truth()); "
            "bad = [m for m in sys.modules if m.split('.')[0] == 'pumhil']; "
            "assert not bad, bad")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       cwd=PKG_DIR.parent)
    assert r.returncode == 0, r.stderr
