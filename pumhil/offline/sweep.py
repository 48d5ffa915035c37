"""Latency sweep: how much sample-to-actuation delay the paper's gains survive.

For each latency L and controller, one simulated run of an experiment (default the 10 Hz
circle, the fastest reference) with ``simulation.latency_s = L``. A run is *unstable* when the
stage runs into its end stop or the command sits on the ±10 V saturation for more than 5 % of
the evaluation window. The result is a table of X and Y RMS errors against L, and the largest
stable latency per controller — the number the CAN protocol's timing budget is checked against.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pumhil.config import load_experiment, load_stage
from pumhil.offline.paper import CONTROLLER_NAMES


def _one(args):
    exp_name, controller, stage_path, overrides, latency_s, comp, truth_overrides = args
    from pumhil.offline.compare import simulate, stage_truth

    stage = load_stage(stage_path, overrides)
    exp = load_experiment(exp_name, stage.limits)
    truth = stage_truth(stage, truth_overrides)
    run = simulate(exp, controller, stage, latency_s=latency_s, truth=truth,
                   delay_compensation_s=latency_s if comp else None)
    return controller, comp, latency_s, run.metrics["x"]["rms_um"], run.metrics["y"]["rms_um"], run.diverged


def _label(w) -> str:
    _, controller, _, _, latency_s, comp, _ = w
    return f"{controller}{' + comp.' if comp else ''} {latency_s * 1e6:.0f} µs"


def sweep(exp_name: str, latencies_s: list[float], stage_path=None, overrides=None, compensation=(False,),
          jobs: int = 2, truth_overrides: dict | None = None, progress=None) -> list[tuple]:
    """Rows ``(controller, compensated, latency_s, x_rms_um, y_rms_um, unstable)``.

    ``truth_overrides`` changes the simulated stage (dotted keys of firmware_sim's truth), e.g.
    ``{"plant.x.b0_factor": 1.0}`` to sweep on a stage that is exactly the nominal model.
    ``progress``: called per finished run (``pumhil.offline.compare.Progress``).
    """
    from pumhil.offline.compare import run_jobs, stage_truth

    stage = load_stage(stage_path, overrides)
    stage_truth(stage, truth_overrides)  # bad inputs: exit 2 first
    load_experiment(exp_name, stage.limits)
    work = [(exp_name, c, stage_path, overrides, L, comp, truth_overrides)
            for comp in compensation for c in CONTROLLER_NAMES for L in latencies_s]
    return run_jobs(_one, work, jobs, progress, _label)


def max_stable_latency(rows, controller: str, compensated: bool = False) -> float | None:
    """The largest latency below the first unstable one (None if the first is unstable)."""
    pts = sorted((r[2], r[5]) for r in rows if r[0] == controller and r[1] == compensated)
    best = None
    for L, unstable in pts:
        if unstable:
            break
        best = L
    return best


def markdown(rows, exp_name: str) -> str:
    lat = sorted({r[2] for r in rows})
    variants = sorted({(r[0], r[1]) for r in rows}, key=lambda v: (v[1], CONTROLLER_NAMES.index(v[0])))
    head = "| latency (µs) | " + " | ".join(
        f"{c}{' + comp.' if comp else ''} X / Y RMS (µm)" for c, comp in variants) + " |"
    lines = [f"Experiment `{exp_name}`; each cell X / Y RMS error in µm, **unstable** where the loop diverged.", "",
             head, "|" + "---|" * (len(variants) + 1)]
    index = {(r[0], r[1], r[2]): r for r in rows}
    for L in lat:
        cells = []
        for c, comp in variants:
            r = index[(c, comp, L)]
            cells.append("**unstable**" if r[5] else f"{r[3]:.2f} / {r[4]:.2f}")
        lines.append(f"| {L * 1e6:.0f} | " + " | ".join(cells) + " |")
    lines += ["", "Largest stable latency in the sweep:", ""]
    for c, comp in variants:
        m = max_stable_latency(rows, c, comp)
        lines.append(f"- {c}{' with delay compensation' if comp else ''}: "
                     + ("unstable at the smallest latency" if m is None else f"{m * 1e6:.0f} µs"))
    return "\n".join(lines) + "\n"


def _bus_latencies_us(stage) -> list[tuple[str, str, str, tuple[float, ...]]]:
    """(short name, label, line style, latency per axis in µs) of classic CAN and CAN FD for this stage's
    bus bit rate and host time (pumhil.protocol.timing, the model of check and budget)."""
    from pumhil.protocol import definitions as d
    from pumhil.protocol.timing import stage_cycle_budget

    br = float(stage.bus.bitrate or d.BITRATE_BPS)
    fd_br = d.FD_DATA_BITRATE_BPS
    classic = stage_cycle_budget(stage)
    fd = stage_cycle_budget(stage, fd=True, data_bitrate_bps=fd_br)
    return [("classic", f"classic CAN {br / 1e6:g} Mbit/s", "-", tuple(L * 1e6 for L in classic.latency_s)),
            ("CAN FD", f"CAN FD {br / 1e6:g}/{fd_br / 1e6:g} Mbit/s", "--", tuple(L * 1e6 for L in fd.latency_s))]


def plot(rows, exp_name: str, path: str | Path | None, stage=None):
    """The X and Y RMS errors against the latency, a panel per axis, as a PNG at ``path``;
    returns the Figure. Uncompensated solid with filled circles, delay-compensated dashed with
    open squares; each variant's first unstable latency a vertical line in its style; the
    latencies of classic CAN and CAN FD on ``stage`` (default: the stage file) in grey."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FuncFormatter, LogLocator, NullFormatter

    from pumhil.controllers import registry

    if stage is None:
        stage = load_stage()
    buses = _bus_latencies_us(stage)
    fig = Figure(figsize=(11, 6.6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, 2, sharex=True)
    fig.suptitle(f"Latency sweep, {exp_name}: RMS tracking error against the sample-to-actuation latency")
    variants = sorted({(r[0], r[1]) for r in rows}, key=lambda v: (v[1], CONTROLLER_NAMES.index(v[0])))
    plain = FuncFormatter(lambda v, _pos: f"{v:g}")
    for i, (ax, axis) in enumerate(zip(axes, "XY")):
        for c, comp in variants:
            pts = sorted((r[2], r[3 + i], r[5]) for r in rows if r[0] == c and r[1] == comp)
            L = np.array([p[0] for p in pts]) * 1e6
            e = np.array([np.nan if p[2] else p[1] for p in pts])
            name = registry.label(c) + (" + delay comp." if comp else "")
            colour = registry.colour(c)
            ax.plot(L, e, "--" if comp else "-", color=colour, marker="s" if comp else "o", ms=4,
                    mfc="none" if comp else colour, label=name)
            unstable = [p[0] * 1e6 for p in pts if p[2]]
            if unstable:
                at = min(unstable)
                ax.axvline(at, color=colour, ls="-." if comp else ":", lw=1.2,
                           label=f"{name}: unstable from {at:g} µs")
        for short, bus, ls, lat in buses:
            ax.axvline(lat[i], color="0.35", ls=ls, lw=2.0, alpha=0.6, zorder=0,
                       label=f"{bus}: latency X {lat[0]:.0f} µs, Y {lat[1]:.0f} µs")
            ax.annotate(f"{short} {lat[i]:.0f} µs", (lat[i], 1.0),
                        xycoords=("data", "axes fraction"), xytext=(-2, -4), textcoords="offset points",
                        rotation=90, rotation_mode="anchor", ha="right", va="bottom", fontsize=7,
                        color="0.3")
        ax.set_yscale("log")
        # plain numbers: the log axis' default "6×10¹" labels say 60 µm less plainly
        ax.yaxis.set_major_locator(LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(plain)
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.xaxis.set_major_formatter(plain)
        ax.set_xlabel("sample-to-actuation latency L (µs)")
        ax.set_ylabel(f"{axis} RMS tracking error (µm)")
        ax.set_title(f"{axis} axis", fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
    pairs = list(zip(*axes[0].get_legend_handles_labels()))
    pairs.sort(key=lambda p: ("unstable from" in p[1]) + 2 * (" latency X " in p[1]))  # curves, limits, buses
    fig.legend([p[0] for p in pairs], [p[1] for p in pairs], loc="outside lower center", ncols=3,
               fontsize=8, frameon=False)
    if path is not None:
        fig.savefig(path, dpi=120)
    return fig


def main(args) -> int:
    from pumhil.config.inputs import InputError, load_yaml
    from pumhil.config.schema import ConfigError
    from pumhil.offline.compare import check_latency

    if not args.step_us > 0:
        raise ConfigError("--step-us", f"{args.step_us:g}", "must be > 0 µs")
    lat = list(np.arange(args.from_us, args.to_us + 1e-9, args.step_us) * 1e-6)
    lat = [round(L, 9) for L in lat]
    if not lat:
        raise ConfigError("--from-us", f"{args.from_us:g}", f"must not be above --to-us ({args.to_us:g})")
    check_latency(lat[0], "--from-us")
    check_latency(lat[-1], "--to-us")
    comp = (False, True) if args.delay_compensation else (False,)

    truth_ov = {}
    for item in args.truth_set:
        key, _, raw = item.partition("=")
        try:
            truth_ov[key.strip()] = load_yaml(raw)  # as --set: YAML 1.2 numbers, bounded
        except InputError as exc:
            raise ConfigError(f"--truth-set {item}", "", exc.message) from None
    from pumhil.offline.progress import Reporter

    with Reporter("sweep-latency") as progress:
        rows = sweep(args.experiment, lat, args.stage, args.overrides, comp, args.jobs, truth_ov,
                     progress=progress)
    text = markdown(rows, args.experiment)
    if truth_ov:
        text = "Simulated stage changed: " + ", ".join(f"`{k} = {v}`" for k, v in truth_ov.items()) + ".\n\n" + text
    print(text)
    if args.markdown:
        Path(args.markdown).write_text(text)
    if args.plot:  # the bus markers from the stage that was swept, --set included
        plot(rows, args.experiment, args.plot, load_stage(args.stage, args.overrides))
    return 0
