import math

import numpy as np
import pytest

from pumhil.motion.metrics import tracking_metrics, windowed_metrics


def test_hand_computed_case():
    # e_x = [3, -4] µm, e_y = [4, 3] µm:
    # rms_x = sqrt((9 + 16) / 2) = 3.5355, max_x = 4, rms_y = sqrt((16 + 9) / 2) = 3.5355,
    # max_y = 4, A_e = mean(sqrt(9 + 16), sqrt(16 + 9)) = 5.
    m = tracking_metrics(np.array([3e-3, -4e-3]), np.array([4e-3, 3e-3]))
    assert m["x"]["rms_um"] == pytest.approx(math.sqrt(12.5))
    assert m["x"]["max_um"] == pytest.approx(4.0)
    assert m["y"]["rms_um"] == pytest.approx(math.sqrt(12.5))
    assert m["y"]["max_um"] == pytest.approx(4.0)
    assert m["ae_um"] == pytest.approx(5.0)
    assert m["n_samples"] == 2


def test_sine_error_rms_is_amplitude_over_root_two():
    t = np.arange(0, 1, 1e-3)
    e = 10e-3 * np.sin(2 * np.pi * 5 * t)
    m = tracking_metrics(e, np.zeros_like(e))
    assert m["x"]["rms_um"] == pytest.approx(10 / math.sqrt(2), rel=1e-3)
    assert m["x"]["max_um"] == pytest.approx(10, rel=1e-3)
    assert m["y"]["rms_um"] == 0.0
    # With e_y = 0 the composite error is the mean of |e_x|: 2/pi of the amplitude.
    assert m["ae_um"] == pytest.approx(10 * 2 / math.pi, rel=1e-3)


def test_window_excludes_transient():
    t = np.arange(0, 2, 1e-3)
    ex = np.where(t < 1.0, 1.0, 1e-3)
    m = windowed_metrics(t, ex, np.zeros_like(ex), start_s=1.0)
    assert m["x"]["max_um"] == pytest.approx(1.0)
    assert m["n_samples"] == 1000


def test_empty_window_is_an_error():
    with pytest.raises(ValueError, match="no samples"):
        windowed_metrics(np.arange(3) * 1e-3, np.zeros(3), np.zeros(3), start_s=5.0)
