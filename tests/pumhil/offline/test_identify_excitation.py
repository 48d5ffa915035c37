"""The multisine and what the nominal model predicts of it (pumhil/offline/identify/excitation.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pumhil.offline.identify.excitation import (
    closed_loop_response,
    design_multisine,
    line_indices,
    predicted_peaks,
)


def test_lines_lie_on_the_grid_inside_the_band_and_the_peak_is_the_one_asked():
    ms = design_multisine(2.0, 20.0, 0.2, 20, 6.0)
    f = np.asarray(ms.frequencies_hz)
    assert f.min() >= 2.0 - 1e-9 and f.max() <= 20.0 + 1e-9
    assert np.allclose(np.round(f / 0.2) * 0.2, f)
    assert len(set(np.round(f / 0.2).astype(int))) == len(f)
    assert ms.period_s == pytest.approx(5.0)
    assert ms.peak_v() == pytest.approx(6.0, rel=1e-9)
    # periodic in 1/df
    t = np.linspace(0, 1, 101)
    assert np.allclose(ms.at(t), ms.at(t + ms.period_s), atol=1e-9)
    # the clipping iteration beats the plain sum of in-phase lines by far
    assert ms.peak_v() / ms.rms_v() < 0.5 * math.sqrt(2 * len(f))


def test_rms_is_that_of_the_lines():
    ms = design_multisine(1.0, 10.0, 0.5, 8, 3.0)
    t = np.arange(0, ms.period_s, 1e-4)
    assert np.sqrt(np.mean(ms.at(t) ** 2)) == pytest.approx(ms.rms_v(), rel=1e-3)


def test_a_band_without_a_line_of_the_grid_is_refused():
    with pytest.raises(ValueError, match="no line"):
        line_indices(1.01, 1.09, 0.1, 5)


def test_closed_loop_response_by_hand():
    # b0 = 1, a1 = a0 = 0, wc = 1: s / (s^3 + 2 s^2 + 2 s + 1); at s = j: j / (-j - 2 + 2j + 1)
    h = closed_loop_response(np.array([1 / (2 * math.pi)]), 1.0, 0.0, 0.0, 1.0)[0]
    assert h == pytest.approx(1j / (-1 + 1j))


def test_predicted_peaks_of_one_line_are_its_gain_times_its_amplitude():
    ms = design_multisine(5.0, 5.0, 1.0, 1, 2.0)
    h = abs(closed_loop_response(np.array([5.0]), 4940.0, 202.0, 248.4, 2 * math.pi * 10))
    q, v = predicted_peaks(ms, 4940.0, 202.0, 248.4, 2 * math.pi * 10)
    assert q == pytest.approx(2.0 * h, rel=1e-4)
    assert v == pytest.approx(2.0 * h * 2 * math.pi * 5.0, rel=1e-4)
