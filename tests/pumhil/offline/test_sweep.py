import pytest

from pumhil.offline import sweep

ROWS = [
    # controller, compensated, latency, x_rms, y_rms, unstable
    ("pid", False, 1e-4, 40.0, 30.0, False),
    ("pid", False, 2e-4, 41.0, 31.0, False),
    ("pid", False, 3e-4, 900.0, 31.0, True),
    ("pid", False, 4e-4, 45.0, 31.0, False),  # stable again after an unstable point: not counted
    ("asmc", False, 1e-4, 3.0, 2.0, True),
]


def test_max_stable_latency_is_below_the_first_unstable_point():
    assert sweep.max_stable_latency(ROWS, "pid") == pytest.approx(2e-4)
    assert sweep.max_stable_latency(ROWS, "asmc") is None
    assert sweep.max_stable_latency(ROWS, "smc_eso") is None


def test_markdown_marks_unstable_cells():
    text = sweep.markdown([r for r in ROWS if r[0] == "pid"], "circle-10hz")
    assert "| 300 | **unstable** |" in text
    assert "| 100 | 40.00 / 30.00 |" in text
    assert "- pid: 200 µs" in text


def test_a_real_sweep_point_runs_and_a_full_period_delay_is_worse():
    rows = sweep.sweep("circle-5hz", [5e-5, 1e-3], compensation=(False,), jobs=1)
    by = {(r[0], r[2]): r for r in rows}
    for c in ("pid", "smc_eso", "asmc"):
        assert by[(c, 1e-3)][3] > by[(c, 5e-5)][3], c
