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


def _sweep_rows():
    """pid and asmc, with and without compensation, 100..1000 µs; pid unstable from 800 µs
    (700 µs compensated); errors 20..90 µm, within one decade (a log axis' "6×10¹" labels)."""
    rows = []
    for comp in (False, True):
        for k in range(1, 11):
            L = k * 1e-4
            for c, base, limit in (("pid", 40.0, 8 - comp), ("asmc", 20.0, 11)):
                unstable = k >= limit
                x = base + 5 * k + 10 * comp
                rows.append((c, comp, L, float("nan") if unstable else x,
                             float("nan") if unstable else x / 2, unstable))
    return rows


def test_sweep_plot_shows_both_axes_plain_ticks_the_bus_latencies_and_each_limit(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pumhil.config import load_stage
    from pumhil.protocol import definitions as d
    from pumhil.protocol.timing import cycle_budget

    before = set(plt.get_fignums())
    stage = load_stage()
    rows = _sweep_rows()
    fig = sweep.plot(rows, "circle-10hz", tmp_path / "sweep.png", stage)
    assert (tmp_path / "sweep.png").stat().st_size > 20_000
    assert set(plt.get_fignums()) == before  # no pyplot figure left behind
    ax_x, ax_y = fig.axes[:2]
    assert ax_x.get_ylabel() == "X RMS tracking error (µm)" and ax_y.get_ylabel() == "Y RMS tracking error (µm)"

    def lines(ax):
        return {ln.get_label(): ln for ln in ax.get_lines()}

    for i, ax in enumerate((ax_x, ax_y)):
        ln = lines(ax)
        # the curves: Y's own numbers on the Y panel; compensated dashed with open squares
        pid, comp = ln["PID"], ln["PID + delay comp."]
        want = [r[3 + i] for r in sorted(rows) if r[0] == "pid" and not r[1] and not r[5]]
        assert list(pid.get_ydata()[: len(want)]) == pytest.approx(want)
        assert pid.get_linestyle() == "-" and comp.get_linestyle() == "--"
        assert pid.get_marker() == "o" and comp.get_marker() == "s" and comp.get_markerfacecolor() == "none"
        # each limit in the style of its variant, both in the legend
        lim, lim_c = ln["PID: unstable from 800 µs"], ln["PID + delay comp.: unstable from 700 µs"]
        assert lim.get_xdata()[0] == 800 and lim_c.get_xdata()[0] == 700
        assert lim.get_linestyle() != lim_c.get_linestyle()
        # the protocol's latencies on this stage, classic CAN and CAN FD, at this axis' value
        host, br = stage.loop.host_time_s, float(stage.bus.bitrate or d.BITRATE_BPS)
        classic = cycle_budget(br, 2, host, period_s=stage.loop.period_s).latency_s
        fd = cycle_budget(br, 2, host, fd=True, data_bitrate_bps=d.FD_DATA_BITRATE_BPS,
                          period_s=stage.loop.period_s).latency_s
        (c_line,) = [v for k, v in ln.items() if k.startswith("classic CAN 1 Mbit/s: latency X")]
        (f_line,) = [v for k, v in ln.items() if k.startswith("CAN FD 1/5 Mbit/s: latency X")]
        assert c_line.get_xdata()[0] == pytest.approx(classic[i] * 1e6)
        assert f_line.get_xdata()[0] == pytest.approx(fd[i] * 1e6)
        assert c_line.get_linestyle() != f_line.get_linestyle()
        # plain numbers on both axes, no "6×10¹"
        fig.canvas.draw()
        labels = [t.get_text() for t in ax.get_yticklabels() + ax.get_xticklabels() if t.get_text()]
        assert labels and all(float(t.replace("−", "-")) >= 0 for t in labels), labels
    legend = [t.get_text() for t in fig.legends[0].get_texts()]
    assert "PID: unstable from 800 µs" in legend and "PID + delay comp.: unstable from 700 µs" in legend
