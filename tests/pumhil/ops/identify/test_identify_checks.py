"""pumhil identify refuses a bad excitation before anything moves (exit 2, the key and the
value named, no folder), and writes the model into a stage file in place."""

from __future__ import annotations

import numpy as np
import pytest

from pumhil.cli import main
from pumhil.config import DEFAULT_STAGE, load_stage
from pumhil.offline.identify.fit import AxisFit, FitSettings
from pumhil.offline.identify.model import model_section, with_model
from pumhil.offline.identify.validate import AxisIdentification


@pytest.mark.parametrize("spec_set, key, words", [
    ("x.peak_v=9", "x.peak_v", "saturate"),
    ("y.peak_v=0.3", "y.peak_v", "dead zone"),
    ("window_mm=2", "x.peak_v", "leave the window"),
    ("window_mm=9.9", "window_mm", "soft stroke"),
    ("x.band_hz=[2, 300]", "x.band_hz", "200 Hz"),
    ("x.setpoint_amplitude_mm=-1", "x.setpoint_amplitude_mm", ">"),
])
def test_bad_excitation_is_refused_before_anything_moves(tmp_path, capsys, spec_set, key, words):
    out = tmp_path / "id"
    code = main(["identify", "--sim", "--lockstep", "--out", str(out), "--spec-set", spec_set])
    err = capsys.readouterr().err
    assert code == 2, err
    assert key in err and words in err, err
    assert not out.exists()


def test_a_velocity_beyond_the_limit_is_refused(tmp_path, capsys):
    code = main(["identify", "--sim", "--axes", "x", "--out", str(tmp_path / "id"), "--set",
                 "limits.velocity_mm_s=30"])
    err = capsys.readouterr().err
    assert code == 2 and "x.peak_v" in err and "velocity limit" in err, err


def _result(axis: str, b0: float, a1: float, a0: float) -> AxisIdentification:
    ci = {k: (v * 0.99, v * 1.01) for k, v in (("b0", b0), ("a1", a1), ("a0", a0), ("f_pos", 1.0),
                                                 ("f_neg", 1.0), ("dead_zone_v", 0.0))}
    f = AxisFit(a1=a1, a0=a0, b0=b0, f_pos=2800.0, f_neg=3000.0, dead_zone_v=0.0, ci=ci, rows=10, rows_total=20,
                rms_residual_mm_s2=1.0, settings=FitSettings())
    e = np.zeros(1)
    return AxisIdentification(axis, f, False, (0.0, 0.0), 0.999, 10, e, e, e, e, e.astype(complex),
                              e.astype(complex))


def test_the_model_goes_into_the_stage_file_in_place(tmp_path):
    res = {"x": _result("x", 2963.7, 203.98, 248.39), "y": _result("y", 1838.8, 184.16, 460.81)}
    text = DEFAULT_STAGE.read_text()
    new = with_model(text, res)
    p = tmp_path / "stage.yaml"
    p.write_text(new)
    st = load_stage(p)
    assert (st.axes.x.b0, st.axes.x.a1, st.axes.x.a0) == (2963.7, 203.98, 248.39)
    assert (st.axes.y.b0, st.axes.y.a1, st.axes.y.a0) == (1838.8, 184.16, 460.81)
    # everything else as it was, comments too
    old_lines, new_lines = text.splitlines(), new.splitlines()
    assert len(old_lines) == len(new_lines)
    changed = [n for o, n in zip(old_lines, new_lines) if o != n]
    assert len(changed) == 6 and all("pumhil identify (was" in c for c in changed)
    assert load_stage().controllers == st.controllers


def test_the_model_section_reads_as_the_stage_files_axes():
    import yaml

    res = {"x": _result("x", 2963.7, 203.98, 248.39)}
    doc = yaml.safe_load(model_section(res, "test"))
    assert doc == {"axes": {"x": {"b0": 2963.7, "a1": 203.98, "a0": 248.39}}}


def test_a_spec_file_of_ones_own_is_validated_with_its_name(tmp_path, capsys):
    from pumhil.offline.identify.spec import DEFAULT_SPEC

    spec = tmp_path / "mine.yaml"
    spec.write_text(DEFAULT_SPEC.read_text().replace("window_mm: 5.0", "window_mm: -1"))
    code = main(["identify", "--spec", str(spec), "--sim", "--out", str(tmp_path / "id")])
    err = capsys.readouterr().err
    assert code == 2 and str(spec) in err and "window_mm" in err and "-1" in err, err
