"""The figures checked through their data (issue 14): axis ranges, the lines drawn and their
labels, markers and texts, on small synthetic series."""

from __future__ import annotations

import numpy as np
import pytest

from pumhil.ops.report import Series

pytestmark = pytest.mark.timeout(60)

T = np.arange(0.0, 4.0, 0.0025)  # the 10 Hz peaks on samples
WINDOW = (2.0, None)


def _circle() -> np.ndarray:
    w = 2 * np.pi * 10.0
    return np.column_stack((1 - np.cos(w * T), np.sin(w * T)))


def _series(key: str, ex_um: float, ey_um: float, phase: float = 0.0, ref: np.ndarray | None = None,
            **kw) -> Series:
    """A series on ``ref`` (default a 10 Hz circle) whose error peaks at (ex_um, ey_um)."""
    ref = _circle() if ref is None else ref
    e = np.column_stack((ex_um * np.sin(2 * np.pi * 10 * T + phase),
                         ey_um * np.cos(2 * np.pi * 10 * T + phase))) / 1000.0
    return Series(key, T, ref, ref + e, **kw)


def _lines(ax) -> dict[str, object]:
    """The labelled lines of ``ax`` by label (axhline/axvspan helpers have none)."""
    return {ln.get_label(): ln for ln in ax.get_lines() if not ln.get_label().startswith("_")}


def _one(lines: dict, start: str):
    (hit,) = [ln for lab, ln in lines.items() if lab.startswith(start)]
    return hit


# --------------------------------------------------------------------------- error (item 1)


def test_error_range_follows_the_best_controllers_and_says_who_runs_off_it(mpl_closed):
    from pumhil.ops.report import figure_error

    series = [_series("pid", 66.0, 63.0), _series("smc_eso", 18.0, 5.8, 0.3), _series("asmc", 16.0, 3.5)]
    fig = figure_error(series, "circle-10hz", WINDOW)
    ax_x, ax_y = fig.axes[:2]
    lo, hi = ax_x.get_ylim()
    assert hi == pytest.approx(1.6 * 18.0, rel=0.02) and lo == pytest.approx(-hi)
    assert ax_y.get_ylim()[1] == pytest.approx(1.6 * 5.8, rel=0.02)
    lines = _lines(ax_x)
    pid, smc, asmc = _one(lines, "PID:"), _one(lines, "SMC-ESO:"), _one(lines, "ASMC:")
    assert pid.get_label().endswith("off the y range") and "off" not in asmc.get_label()
    assert "off it: PID (max 66.0 µm)" in ax_x.get_title()
    assert "off it: PID (max 63.0 µm)" in ax_y.get_title()
    # SMC-ESO's larger line beneath and wider than ASMC's, both see-through: it shows at ASMC's edges
    assert smc.get_zorder() < asmc.get_zorder() and smc.get_linewidth() > asmc.get_linewidth()
    assert smc.get_alpha() < 1 and asmc.get_alpha() < 1
    # the legend keeps the series' order, whatever the drawing order
    assert [t.get_text().split(":")[0] for t in ax_x.get_legend().get_texts()] == ["PID", "SMC-ESO", "ASMC"]


def test_error_range_fits_all_when_none_is_far_larger(mpl_closed):
    from pumhil.ops.report import figure_error

    series = [_series("pid", 25.0, 25.0), _series("smc_eso", 18.0, 18.0), _series("asmc", 16.0, 16.0)]
    ax = figure_error(series, "circle-10hz", WINDOW).axes[0]
    assert ax.get_ylim()[1] == pytest.approx(1.6 * 25.0, rel=0.02)
    assert not any("off" in lab for lab in _lines(ax)) and "off it" not in ax.get_title()


# --------------------------------------------------------------------------- XY (item 2)


def test_xy_magnification_follows_the_best_and_the_worst_gets_its_own(mpl_closed):
    from pumhil.ops.report import figure_xy

    series = [_series("pid", 66.0, 63.0), _series("smc_eso", 18.0, 5.8), _series("asmc", 16.0, 3.5)]
    a2 = figure_xy(series, "circle-10hz", WINDOW).axes[1]
    labels = set(_lines(a2))
    # 0.1 × 2 mm path / 18 µm -> ×10 for the two; PID's 66 µm: ×2 of its own, dotted
    assert {"SMC-ESO, error ×10", "ASMC, error ×10", "PID, error ×2 (its own)"} <= labels
    assert _lines(a2)["PID, error ×2 (its own)"].get_linestyle() == ":"
    smc, asmc = _lines(a2)["SMC-ESO, error ×10"], _lines(a2)["ASMC, error ×10"]
    assert smc.get_zorder() < asmc.get_zorder() and smc.get_linewidth() > asmc.get_linewidth()
    title = a2.get_title()
    assert "×10: SMC-ESO, ASMC (largest error 18.0 µm)" in title
    assert "×2: PID (largest error 66.0 µm)" in title


# --------------------------------------------------------------------------- compare's figures (item 3)


def test_identical_lines_are_one_line_said_to_be_identical(mpl_closed):
    from pumhil.ops.report import figure_error, figure_position

    t = T
    ref = np.column_stack((1 + np.abs(((t * 1.0) % 1.0) * 2 - 1) * 2 - 1, np.zeros_like(t)))
    # Y errors equal in all three (Y holds still); X errors differ
    series = [_series(c, ex, 0.3, ref=ref) for c, ex in (("pid", 19.0), ("smc_eso", 14.0), ("asmc", 9.0))]
    series[1].pos_mm[:, 0] += 1e-5  # 0.01 µm apart on X: not identical
    fig = figure_error(series, "triangle-1hz", WINDOW)
    ax_x, ax_y = fig.axes[:2]
    assert len(_lines(ax_x)) == 3
    (only,) = _lines(ax_y)
    assert only.startswith("PID = SMC-ESO = ASMC (identical):")
    pos = figure_position(series, "triangle-1hz", WINDOW, {"frequency_hz": 1.0})
    y_rows = [ax for ax in pos.axes if ax.get_ylabel().startswith("Y position")]
    assert y_rows
    for ax in y_rows:
        assert [lab for lab in _lines(ax) if lab != "reference"] == ["PID = SMC-ESO = ASMC (identical) measured"]


def test_coupling_figures_show_asmc_with_and_without_coupling_and_their_difference(mpl_closed):
    from pumhil.config import load_experiment, load_stage
    from pumhil.ops.report.comparison import experiment_figures

    exp = load_experiment("coupling", load_stage().limits)
    series = [_series("pid", 66.0, 63.0), _series("smc_eso", 18.0, 5.8),
              _series("asmc", 3.6, 1.1), _series("asmc_no_coupling", 3.7, 1.1, phase=0.05)]
    series[3].pos_mm[:, 1] = series[2].pos_mm[:, 1]  # coupling adaptation acts on X only
    figs = experiment_figures(series, exp, "simulated")
    err = figs["error"]
    ax_x, ax_y, ax_d = err.axes
    assert {lab.split(":")[0] for lab in _lines(ax_x)} == {"ASMC", "ASMC w/o coupling"}
    assert ax_x.get_ylim()[1] == pytest.approx(1.6 * 3.7, rel=0.02)  # PID's 66 µm is not in it
    assert "not drawn: PID, SMC-ESO" in err.get_suptitle()
    diff = _lines(ax_d)
    x_diff, y_diff = _one(diff, "X:"), _one(diff, "Y:")
    assert "RMS" in x_diff.get_label() and y_diff.get_label() == "Y: identical"
    assert np.allclose(x_diff.get_ydata(), series[2].err_um[:, 0] - series[3].err_um[:, 0])
    assert "ASMC − ASMC w/o coupling" in ax_d.get_ylabel()
    for kind in ("position", "xy", "estimates"):
        if kind in figs:
            for ax in figs[kind].axes:
                assert not any(lab.startswith(("PID", "SMC-ESO")) for lab in _lines(ax)), kind


def test_robustness_error_figure_plots_the_disturbance_on_its_own_axis(mpl_closed):
    from pumhil.config import load_experiment, load_stage
    from pumhil.ops.report.comparison import experiment_figures

    exp = load_experiment("robustness-1hz", load_stage().limits)
    series = [_series("pid", 18.0, 13.0), _series("smc_eso", 9.0, 5.7), _series("asmc", 7.0, 3.7)]
    figs = experiment_figures(series, exp, "simulated")
    ax_d = figs["error"].axes[-1]
    assert len(figs["error"].axes) == 3 and ax_d.get_ylabel() == "input disturbance (V)"
    (line,) = _lines(ax_d).values()
    assert line.get_label().startswith("added to the X command")
    want = [exp.disturbance.x.at(t) for t in T]
    assert np.allclose(line.get_ydata(), want)
    assert line.get_ydata().min() == pytest.approx(0.08, abs=0.005)  # 0.1 V ± 2 × 0.01 V

    # an experiment without a disturbance has no such row
    plain = experiment_figures(series, load_experiment("circle-1hz", load_stage().limits), "simulated")
    assert len(plain["error"].axes) == 2


# --------------------------------------------------------------------------- estimates (item 4)


def _texts(fig) -> list[str]:
    return [t.get_text() for ax in fig.axes for t in ax.texts]


def test_estimates_say_which_drift_over_the_window_from_the_data(mpl_closed):
    from pumhil.ops.report import figure_estimates

    ref = _circle()
    wobble = 0.5 * np.sin(2 * np.pi * 10 * T)
    est = {"theta_x_a0_per_s2": 248.4 - 25.0 * T + wobble,                      # the paper's drift
           "theta_x_a1_per_s": 300.0 - 98.0 * np.exp(-T / 0.2) + wobble}        # converged by 2 s
    s = Series("asmc", T, ref, ref, est, {"theta_x_a0_per_s2": 248.4, "theta_x_a1_per_s": 202.0})
    fig = figure_estimates([s], "circle-10hz", window=WINDOW)
    texts = _texts(fig)
    (a0,) = [t for t in texts if "1/s²/s" in t]
    (a1,) = [t for t in texts if "1/s/s" in t]
    assert a0.startswith("ASMC: -25 1/s²/s, -50 across the window") and a0.endswith("drifting")
    assert a1.endswith("settled")
    title = fig.get_suptitle()
    assert "1 of 2 estimates still drift over t ≥ 2 s: not converged" in title
    assert "no projection" in title

    # all settled: said so, and no word about projection; the default window is the run's second half
    s.estimates["theta_x_a0_per_s2"] = 230.0 + wobble
    title = figure_estimates([s], "circle-10hz").get_suptitle()
    assert "all 2 estimates settled over t ≥ 2 s" in title and "projection" not in title
