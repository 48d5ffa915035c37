"""The campaign's figures, checked through their data: the boxes are the stable runs' quartiles,
a map's cell is its runs' median, unstable runs are counted and marked, no figure left open."""

from __future__ import annotations

import numpy as np
import pytest

from pumhil.offline.campaign.plots import draw_all, errors_figure, robustness_figure
from pumhil.offline.campaign.spec import load_campaign

KX, KY = "controllers.feedback.bandwidth_hz.x", "controllers.feedback.bandwidth_hz.y"


@pytest.fixture
def mpl_closed():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    before = set(plt.get_fignums())
    yield
    assert set(plt.get_fignums()) == before  # the object API: no pyplot figure


def _rows():
    """pid and asmc on a 2 x 2 grid, two seeds per cell; pid's (100, 80) cell unstable on both
    seeds, asmc's (60, 60) on one."""
    rows = []
    for c, base in (("pid", 50.0), ("asmc", 3.0)):
        for x in (60.0, 100.0):
            for y in (60.0, 80.0):
                for seed in (0, 1):
                    ae = base * (1 + 0.1 * seed) * (60.0 / x)
                    bad = (c == "pid" and (x, y) == (100.0, 80.0)) or (c == "asmc" and (x, y) == (60.0, 60.0)
                                                                       and seed == 1)
                    rows.append({"experiment": "circle-10hz", "controller": c, "latency": "stage", KX: x, KY: y,
                                 "seed": seed, "unstable": bad, "ae_um": 999.0 if bad else ae,
                                 "x_rms_um": ae + 1, "y_rms_um": ae + 2})
    return rows


def _spec(tmp_path, grid: str):
    p = tmp_path / "c.yaml"
    p.write_text(f"experiments: [circle-10hz]\ncontrollers: [pid, asmc]\ngrid: {grid}\n")
    return load_campaign(p)


def test_error_boxes_are_the_stable_runs_quartiles_and_count_the_unstable(mpl_closed):
    rows = _rows()
    fig = errors_figure(rows, "circle-10hz")
    ax_ae = fig.axes[2]
    assert ax_ae.get_ylabel() == "Ae (µm)"
    labels = [t.get_text() for t in ax_ae.get_xticklabels()]
    assert labels == ["PID\n6 stable\n2 unstable", "ASMC\n7 stable\n1 unstable"]
    # the medians: the lines across a whole box (0.55 wide; the whiskers' caps are half that)
    medians = {round(float(np.mean(ln.get_xdata()))): float(ln.get_ydata()[0]) for ln in ax_ae.get_lines()
               if len(ln.get_xdata()) == 2 and np.ptp(ln.get_xdata()) == pytest.approx(0.55)}
    for pos, c in ((1, "pid"), (2, "asmc")):
        stable = [r["ae_um"] for r in rows if r["controller"] == c and not r["unstable"]]
        assert medians[pos] == pytest.approx(np.median(stable))


def test_a_two_key_grid_is_a_map_of_medians_with_the_unstable_cells_marked(tmp_path, mpl_closed):
    rows = _rows()
    spec = _spec(tmp_path, f"{{{KX}: [60.0, 100.0], {KY}: [60.0, 80.0]}}")
    fig = robustness_figure(rows, spec, "t")
    ax_pid, ax_asmc = fig.axes[:2]
    img = ax_pid.get_images()[0].get_array()
    assert img.mask[1, 1]  # (100, 80): every pid run unstable
    want = np.median([r["ae_um"] for r in rows if r["controller"] == "pid" and r[KX] == 60.0 and r[KY] == 80.0])
    assert img[1, 0] == pytest.approx(want)
    assert "unstable" in [t.get_text() for t in ax_pid.texts]
    assert any(t.get_text().endswith("1/2 unstable") for t in ax_asmc.texts)
    a = ax_asmc.get_images()[0].get_array()
    assert a[0, 0] == pytest.approx(3.0)  # (60, 60): the stable seed's Ae alone


def test_monte_carlo_keys_are_a_scatter_with_crosses_for_the_unstable(tmp_path, mpl_closed):
    rows = _rows()
    p = tmp_path / "c.yaml"
    p.write_text(f"experiments: [circle-10hz]\nmonte_carlo: {{n: 2, vary: {{{KX}: {{dist: uniform, min: 50.0, "
                 f"max: 110.0}}, {KY}: {{dist: uniform, min: 50.0, max: 90.0}}}}}}\n")
    fig = robustness_figure(rows, load_campaign(p), "t")
    crosses = [ln for ln in fig.axes[0].get_lines() if ln.get_marker() == "x"]
    assert len(crosses) == 1 and len(crosses[0].get_xdata()) == 2


def test_one_varied_key_is_ae_against_it_with_the_unstable_values_marked(tmp_path, mpl_closed):
    rows = [r for r in _rows() if r[KY] == 80.0]
    fig = robustness_figure(rows, _spec(tmp_path, f"{{{KX}: [60.0, 100.0]}}"), "t")
    ax = fig.axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    pid = lines["PID"]
    assert list(pid.get_xdata()) == [60.0, 60.0] and list(pid.get_ydata()) == sorted(
        r["ae_um"] for r in rows if r["controller"] == "pid" and not r["unstable"])
    assert "PID: unstable (2)" in lines  # the (100, 80) runs, drawn as dotted lines at x = 100
    assert [ln.get_xdata()[0] for ln in ax.get_lines() if ln.get_linestyle() == ":" and len(ln.get_xdata())] == \
        [100.0, 100.0]


def test_nothing_varied_no_map_and_draw_all_writes_the_files(tmp_path, mpl_closed):
    rows = _rows()
    assert robustness_figure(rows, _spec(tmp_path, "{}"), "t") is None
    spec = _spec(tmp_path, f"{{{KX}: [60.0, 100.0], {KY}: [60.0, 80.0]}}")
    made = draw_all(rows, spec, tmp_path)
    assert [p.name for p in made] == ["errors-circle-10hz.png", "robustness-circle-10hz-stage.png"]
    assert all(p.stat().st_size > 10_000 for p in made)
