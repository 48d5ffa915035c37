"""The dashboard's look: one function per panel, and :func:`render`, which lays the panels out
for the console's width. Pure: a :class:`DashState` in, a rich renderable out.

rich is imported inside the functions: ``pumhil run``'s own process imports this package (for
the dashboard's handle) but never renders; only the dashboard process pays for rich.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from pumhil.ops.dashboard.state import TELEMETRY_ROWS, DashSpec, DashState
from pumhil.protocol.definitions import HEARTBEAT_PERIOD_MS
from pumhil.rt.phases import Phase

__all__ = ["render", "sparkline", "final_line", "final_style", "SPARK", "WIDE"]

SPARK = "▁▂▃▄▅▆▇█"
#: From this many columns on, the panels sit side by side; below, they are stacked.
WIDE = 140
KEYS = "[bold]q[/] or [bold]Ctrl-C[/]: stop safely"
PHASE_TEXT: dict[int, str] = {
    Phase.ENABLE: "enabling drives", Phase.LEAD_IN: "lead-in to the start", Phase.EXPERIMENT: "experiment",
    Phase.RAMP_DOWN: "ramp-down", Phase.DISABLE: "disabling", Phase.STOPPING: "stopping"}
_HEARTBEAT_HZ = 1000.0 / HEARTBEAT_PERIOD_MS   # a node's heartbeats per second
_DRIVE_FLAGS = ("fault", "watchdog_tripped", "internal_limit", "pos_limit_switch",
                "neg_limit_switch", "warning")


def sparkline(values: Iterable[float], width: int, top: float | None = None) -> str:
    """The last ``width`` non-negative values as block characters, scaled to ``top`` (default:
    their maximum). NaN is a blank."""
    vals = list(values)[-width:]
    if not vals:
        return " " * width
    finite = [v for v in vals if v == v]
    hi = top if top else (max(finite) if finite else 0.0)
    out = []
    for v in vals:
        if v != v:
            out.append(" ")
        elif hi <= 0:
            out.append(SPARK[0])
        else:
            k = int(round((len(SPARK) - 1) * min(max(v / hi, 0.0), 1.0)))
            out.append(SPARK[k])
    return " " * (width - len(out)) + "".join(out)


# ---------------------------------------------------------------------------- formats


def _n(v: Any, fmt: str, dash: str = "—") -> str:
    if v is None or (isinstance(v, float) and v != v):
        return dash
    return format(v, fmt)


def _err_style(v_um: float | None, limit_um: float) -> str:
    if v_um is None or v_um != v_um:
        return "dim"
    a = abs(v_um)
    if a >= 0.8 * limit_um:
        return "bold red"
    if a >= 0.4 * limit_um:
        return "yellow"
    return "green"


def _fmt_s(s: float) -> str:
    if s != s:
        return "—"
    s = max(0.0, s)
    m, sec = divmod(s, 60.0)
    return f"{int(m)}:{sec:04.1f}" if m else f"{sec:.1f} s"


def final_style(doc: dict[str, Any]) -> str:
    """The colour of how a run ended (``doc``: its metrics)."""
    return {"ok": "bold green", "stopped": "bold yellow"}.get(str(doc.get("status")), "bold red")


def final_line(doc: dict[str, Any], spec: DashSpec | None = None) -> str:
    """The one line that says how the run ended."""
    from pumhil.controllers.registry import label

    st = doc.get("status", "?")
    head = {"ok": "FINISHED", "stopped": "STOPPED"}.get(st, "FAULT")
    what = ""
    if spec is not None:
        what = f" {spec.experiment} with {label(spec.controller)}"
    reason = doc.get("stop_reason")
    x, y = doc.get("x") or {}, doc.get("y") or {}
    nums = ""
    if x.get("rms_um") is not None:
        nums = (f": X µe {x['rms_um']:.2f} Me {x['max_um']:.2f}, Y µe {y['rms_um']:.2f} "
                f"Me {y['max_um']:.2f}, Ae {doc.get('ae_um', 0.0):.2f} µm")
    return (f"{head}{what} (exit {doc.get('exit_code', '?')})" + nums
            + (f" — stop: {reason}" if reason else ""))


# ---------------------------------------------------------------------------- the header


def _done_s(st: DashState) -> float:
    """Experiment seconds done, for the progress bar: all after a normal end, else up to the
    latest experiment time seen (where a trip or a stop ended it)."""
    dur, f, ph = st.spec.duration_s, st.final, st.phase()
    if (f is not None and f.get("status") == "ok") or (f is None and Phase.RAMP_DOWN <= ph <= Phase.DISABLE):
        return dur
    t = st.t_exp() if f is None and ph == Phase.EXPERIMENT else st.t_reached()
    return min(max(t, 0.0), dur) if t == t else 0.0


def _status(st: DashState, done: float) -> Any:
    """Phase, experiment time, wall time; at the end how it ended; a stale feed said first."""
    from rich.text import Text

    from pumhil.ops.dashboard.ending import stop_summary

    f, dur = st.final, st.spec.duration_s
    wall = f"wall {_fmt_s(st.elapsed_s())}"
    if f is None:
        stale = st.stale_s()
        if stale is not None:   # the figures below are that old: no phase or time left to claim
            return Text.assemble((f"stale {stale:.1f} s: no snapshot from the loop", "bold yellow"),
                                 f" · t {_fmt_s(done)} / {_fmt_s(dur)} · {wall}")
        phase = PHASE_TEXT.get(st.phase(), "starting")
        return Text(f"{phase} · t {_fmt_s(done)} / {_fmt_s(dur)} · remaining {_fmt_s(dur - done)} · {wall}")
    if f.get("status") == "ok":
        return Text(f"done · t {_fmt_s(done)} / {_fmt_s(dur)} · {wall}")
    how = "stopped" if f.get("status") == "stopped" else "fault"
    where = f"at t {done:.2f} s / {_fmt_s(dur)}" if st.t_reached() == st.t_reached() else "before the experiment"
    return Text.assemble((f"{how} {where}: {stop_summary(f)}", final_style(f)), f" · {wall}")


def _header(st: DashState, wide: bool = True) -> Any:
    from rich.progress_bar import ProgressBar
    from rich.table import Table
    from rich.text import Text

    from pumhil.controllers.registry import label

    sp = st.spec
    done = _done_s(st)
    title = Text.assemble(("pumhil run ", "bold"), (sp.experiment, "bold cyan"), " with ",
                          (label(sp.controller), "bold cyan"), f"  {sp.mode}")
    status = _status(st, done)
    bar = ProgressBar(total=sp.duration_s, completed=done, width=None)
    g = Table.grid(expand=True, padding=(0, 1))
    if wide:
        g.add_column(no_wrap=True)
        g.add_column(ratio=1, min_width=10)
        g.add_column(no_wrap=True, justify="right", overflow="ellipsis")
        g.add_row(title, bar, status)
    else:
        g.add_column(ratio=1, no_wrap=True, overflow="ellipsis")
        g.add_row(title)
        g.add_row(bar)
        g.add_row(status)
    return g


# ---------------------------------------------------------------------------- tracking


def _tracking(st: DashState, spark_w: int = 48) -> Any:
    from rich.console import Group
    from rich.table import Table

    t = Table(expand=True, box=None, pad_edge=False, header_style="bold")
    t.add_column("axis")
    t.add_column("reference mm", justify="right")
    t.add_column("position mm", justify="right")
    t.add_column("error µm", justify="right")
    t.add_column("RMS µm", justify="right")
    t.add_column("max µm", justify="right")
    t.add_column(f"|error| trace, max per {int(st.trace_bin_s * 1000)} ms" if spark_w >= 30 else "|e| trace",
                 no_wrap=True, ratio=1)
    for i, ax in enumerate("xy"):
        t.add_row(*_tracking_row(st, i, ax, spark_w))
    return Group(t, _tracking_foot(st))


def _tracking_row(st: DashState, i: int, ax: str, spark_w: int) -> list[Any]:
    """One axis: reference, position, error now, RMS and max so far, the |error| trace."""
    from rich.text import Text

    s = st.snap or {}
    lim = st.spec.following_error_um
    live = int(s.get("phase", -1)) == Phase.EXPERIMENT and st.final is None
    e = s.get(f"err_{ax}_um")
    rms, mx, _ = st.rms(i)
    # the trace is scaled to its own visible maximum, which it prints next to it
    top = max((v for v in list(st.trace[i])[-spark_w:] if v == v), default=0.0)
    spark = Text(sparkline(st.trace[i], spark_w, top or None), style=_err_style(top, lim))
    spark.append((f" {top:.0f}" if top >= 10 else f" {top:.1f}") if top else "", style="dim")
    return [ax.upper(), _n(s.get(f"ref_{ax}_mm"), "+.4f"), _n(s.get(f"pos_{ax}_mm"), "+.4f"),
            Text(_n(e, "+.2f"), style=_err_style(e, lim) if live else "dim"),
            Text(_n(rms, ".2f"), style=_err_style(rms, lim)),
            Text(_n(mx, ".2f"), style=_err_style(mx, lim)), spark]


def _tracking_foot(st: DashState) -> Any:
    """Ae, and over which samples the figures are."""
    from rich.text import Text

    sp = st.spec
    ae, _ = st.ae()
    _, _, win = st.rms(0)
    where = (f"evaluation window t ≥ {sp.evaluation_start_s:g} s" if win else
             (f"since the experiment started; the window opens at t = {sp.evaluation_start_s:g} s"
              if st.so_far.n else "no experiment samples yet"))
    return Text.assemble(("Ae (average composite) ", "bold"),
                         (f"{_n(ae, '.2f')} µm", _err_style(ae, sp.following_error_um)),
                         (f"   RMS, max and Ae: eq (33), {where}", "dim"))


# ---------------------------------------------------------------------------- estimates


def _has_estimates(st: DashState) -> bool:
    return bool(st.spec.initial_estimates or st.estimates)


def _telemetry_rows(st: DashState) -> list[str]:
    """The telemetry a controller without adaptive estimates shows (its declared names, in
    its order; those seen in the records if the spec has none)."""
    return [n for n in st.spec.telemetry_names if not n.startswith("theta_")] or list(st.telemetry)


def _estimates_title(st: DashState) -> str:
    return "Adaptive estimates" if _has_estimates(st) or not _telemetry_rows(st) else "Controller telemetry"


def _estimates_height(st: DashState) -> int:
    if _has_estimates(st):
        return max(1, len(st.spec.initial_estimates) or len(st.estimates)) + 3
    n = len(_telemetry_rows(st))
    return min(n, TELEMETRY_ROWS) + (1 if n > TELEMETRY_ROWS else 0) + 3 if n else 3


def _telemetry(st: DashState) -> Any:
    """Any controller's telemetry, generically: name (unit from its suffix), latest value and
    the range seen so far."""
    from rich.table import Table

    from pumhil.controllers.telemetry import estimate_label

    names = _telemetry_rows(st)
    t = Table(expand=True, box=None, pad_edge=False, header_style="bold")
    t.add_column("signal")
    t.add_column("now", justify="right")
    t.add_column("min", justify="right")
    t.add_column("max", justify="right")
    for n in names[:TELEMETRY_ROWS]:
        lo, hi = st.tel_range.get(n, (None, None))
        t.add_row(estimate_label(n), _n(st.telemetry.get(n), ".4g"), _n(lo, ".4g"), _n(hi, ".4g"))
    if len(names) > TELEMETRY_ROWS:
        t.add_row(f"… {len(names) - TELEMETRY_ROWS} more in records.csv (tel_*)", "", "", "", style="dim")
    return t


def _change(now: float | None, i0: float | None) -> str:
    """An estimate's change from its initial value: relative, or absolute from zero."""
    if now is None or i0 is None:
        return "—"
    if i0 != 0:
        return f"{(now - i0) / abs(i0) * 100:+.0f} %"
    return f"{now - i0:+.4g}"


def _estimates(st: DashState) -> Any:
    from rich.table import Table
    from rich.text import Text

    from pumhil.controllers.telemetry import estimate_label

    init = st.spec.initial_estimates
    names = list(init) or sorted(st.estimates)
    if not names:
        if _telemetry_rows(st):
            return _telemetry(st)
        return Text(f"{st.spec.controller} has no adaptive estimates and reports no telemetry",
                    style="dim")
    t = Table(expand=True, box=None, pad_edge=False, header_style="bold")
    t.add_column("estimate")
    t.add_column("now", justify="right")
    t.add_column("initial", justify="right")
    t.add_column("change", justify="right")
    for n in names:
        now, i0 = st.estimates.get(n), init.get(n)
        t.add_row(estimate_label(n), _n(now, ".4g"), _n(i0, ".4g"), _change(now, i0))
    return t


# ---------------------------------------------------------------------------- loop and bus


def _loop_cells(st: DashState) -> list[tuple[str, Any]]:
    """(name, coloured value) of the loop's figures: rate, lateness, host time, overruns,
    missing samples, dropped records and snapshots."""
    from rich.text import Text

    sp = st.spec
    s = st.snap or {}
    rate = st.rate_hz()
    target = 1.0 / sp.period_s
    rate_txt = (f"{_n(rate, '.0f')} Hz" + (" (lockstep: as fast as the bus goes)" if sp.lockstep
                                           else f" (target {target:.0f})"))
    rate_ok = sp.lockstep or (rate is not None and abs(rate - target) < 0.05 * target)
    p50, p99 = st.percentile("lateness", 50), st.percentile("lateness", 99)
    late_style = "green" if (p99 or 0) < 0.5 * sp.late_threshold_us else "yellow"
    h50, h99 = st.percentile("host", 50), st.percentile("host", 99)
    # the records' figures are exact; before the first record, the snapshot's
    ov = int(s.get("overruns", st.overruns_rec) or 0)
    miss = int(s.get("missing_samples", st.missing_rec) or 0)
    dropped = int(s.get("records_dropped", 0) or 0)
    lat_max = st.lat_max if st.records else s.get("lateness_max_us")
    host_max = st.host_max if st.records else s.get("host_max_us")
    return [
        ("rate", Text(rate_txt, style="green" if rate_ok else "yellow")),
        ("lateness", Text(f"p50 {_n(p50, '.0f')} µs  p99 {_n(p99, '.0f')} µs  max "
                          f"{_n(lat_max, '.0f')} µs", style=late_style)),
        ("host time", Text(f"p50 {_n(h50, '.0f')} µs  p99 {_n(h99, '.0f')} µs  max {_n(host_max, '.0f')} µs")),
        ("overruns", Text(f"{ov} late cycles (> {sp.late_threshold_us:.0f} µs)",
                          style="green" if ov == 0 else "yellow")),
        ("missing", Text(f"{miss} cycles without both samples", style="green" if miss == 0 else "yellow")),
        ("dropped", Text(f"{dropped} records, {st.snapshots_dropped} snapshots",
                         style="green" if dropped == 0 else "yellow")),
    ]


def _loop(st: DashState, wide: bool = True) -> Any:
    from rich.table import Table

    t = Table.grid(padding=(0, 2), expand=True)
    for _ in range(2 if wide else 1):
        t.add_column(style="bold", no_wrap=True)
        t.add_column(ratio=1)
    cells = _loop_cells(st)
    if wide:
        for a, b in zip(cells[:3], cells[3:]):
            t.add_row(*a, *b)
    else:
        for c in cells:
            t.add_row(*c)
    return t


def _measured_load(st: DashState) -> tuple[float | None, str]:
    """The loop's measured bus load and over what: the whole run at the end (metrics.json),
    else its latest 50-cycle window (the snapshot)."""
    if st.final is not None:
        v = (st.final.get("bus") or {}).get("load_measured")
        if v is not None:
            return float(v), "measured over the run"
    v = (st.snap or {}).get("bus_load")
    if v is not None and v == v:
        return float(v), "measured, last 50 cycles"
    return None, ""


def _bus_rate(st: DashState) -> float | None:
    """Cycles per second of bus time: per simulated second in lockstep (the wall-clock rate
    is not the bus's)."""
    rate = st.rate_hz()
    return 1.0 / st.spec.period_s if rate and st.spec.lockstep else rate


def _estimated(st: DashState) -> tuple[float | None, float | None]:
    """(frames/s, load) from the cycle rate and the frames of a cycle; None before a rate."""
    from pumhil.protocol.timing import cycle_budget

    sp, rate = st.spec, _bus_rate(st)
    if not rate:
        return None, None
    b = cycle_budget(sp.bitrate, 2, 0.0, period_s=sp.period_s,
                     tpdo_dlc=sp.pdo_dlcs[0], rpdo_dlc=sp.pdo_dlcs[1], heartbeats=sp.heartbeats)
    # a cycle: SYNC and two RPDOs out, the TPDOs that came back in (two until records tell)
    fps = rate * (3.0 + (st.tpdos / st.cycles_rec if st.cycles_rec else 2.0)) + _HEARTBEAT_HZ * sp.heartbeats
    return fps, (rate * b.cycle_bits + b.heartbeat_load * sp.bitrate) / sp.bitrate


def _bus_load_rows(st: DashState, counted: bool) -> list[tuple[str, Any]]:
    """Frames per second (estimated, unless the loop counts them) and the bus load: the
    loop's measurement, else an estimate from the cycle rate."""
    from rich.text import Text

    sp = st.spec
    fps, est = _estimated(st)
    load, how = _measured_load(st)
    if load is None and est is not None:
        load, how = est, "estimate, worst-case bits"
    rows: list[tuple[str, Any]] = []
    if not counted:
        rows.append(("frames/s", "—" if fps is None else
                     f"≈ {fps:.0f}" + (" per simulated second" if sp.lockstep else "")))
    if load is None:
        rows.append(("load", f"— of {sp.bitrate / 1e6:g} Mbit/s"))
        return rows
    per = ", simulated time" if sp.lockstep and how.startswith("measured") else ""
    rows.append(("load", Text(f"{load * 100:.0f} % of {sp.bitrate / 1e6:g} Mbit/s ({how}{per})",
                              style="green" if load < 0.7 else "yellow")))
    return rows


def _bus(st: DashState) -> Any:
    from rich.table import Table
    from rich.text import Text

    s = st.snap or {}
    t = Table.grid(padding=(0, 1))
    t.add_column(style="bold")
    t.add_column()
    measured = st.frames_per_s()
    counted = "frames_sent" in s and "frames_received" in s  # when the loop publishes them
    if counted:
        t.add_row("frames", f"{int(s['frames_sent'])} sent, {int(s['frames_received'])} received"
                  + (f", {measured:.0f}/s" if measured is not None else ""))
    for row in _bus_load_rows(st, counted):
        t.add_row(*row)
    errs = int(s.get("bus_errors", 0) or 0)
    miss = int(s.get("missing_samples", 0) or 0)
    t.add_row("errors", Text(f"{errs} frame errors, {miss} missing samples",
                             style="green" if errs == 0 and miss == 0 else "yellow"))
    return t


# ---------------------------------------------------------------------------- drives


def _drives_caption(st: DashState) -> tuple[str | None, str]:
    """(caption, style) under the drives: after the run, whether both reported disabled."""
    s = st.snap or {}
    if st.final is not None:
        ok = st.final.get("drives_disabled_confirmed")
        return (("after the run: both drives report disabled" if ok else
                 "after the run: drives NOT confirmed disabled (check them)"),
                "green" if ok else "bold red")
    inferred = not any(s.get(f"nmt_{a}", -1) >= 0 for a in "xy")  # no heartbeat read yet
    if inferred and s:
        return "*from the TPDOs (they flow only in NMT operational)", "dim"
    return None, "dim"


def _nmt_text(s: dict[str, float], ax: str) -> str:
    """A drive's NMT state: from its heartbeat, else inferred from its TPDOs."""
    from pumhil.protocol.definitions import NmtState

    sw = s.get(f"status_{ax}")
    if s.get(f"nmt_{ax}", -1) >= 0:
        names = {v.value: v.name.lower().replace("_", "-") for v in NmtState}
        return names.get(int(s[f"nmt_{ax}"]), f"0x{int(s[f'nmt_{ax}']):02X}")
    if sw:
        return "operational*"   # TPDO1 flows only in NMT operational
    return "—"


def _drive_row(st: DashState, i: int, ax: str) -> list[Any]:
    """node, NMT, CiA 402 state, statusword, faults and flags of one drive."""
    from rich.text import Text

    from pumhil.protocol.cia402 import decode_statusword
    from pumhil.protocol.definitions import State

    s = st.snap or {}
    node = f"{st.spec.node_ids[i]} ({ax.upper()})"
    if st.final is not None:
        return [node, *_final_drive_cells(st.final, s, ax)]
    nmt = _nmt_text(s, ax)
    sw = s.get(f"status_{ax}")
    if sw is None or sw != sw:
        return [node, nmt, "—", "", ""]
    d = decode_statusword(int(sw))
    style = ("green" if d.state is State.OPERATION_ENABLED else
             "bold red" if d.state in (State.FAULT, State.FAULT_REACTION_ACTIVE) else "yellow")
    flags = [name.replace("_", " ") for name in _DRIVE_FLAGS if getattr(d, name)]
    return [node, nmt, Text(d.state.name.lower().replace("_", " "), style=style), f"0x{int(sw):04X}",
            Text(", ".join(flags) or "none", style="bold red" if flags else "green")]


def _final_drive_cells(final: dict[str, Any], s: dict[str, float], ax: str) -> list[Any]:
    """NMT, CiA 402 state, statusword, faults of a drive after the run: from how the run
    ended (its EMCYs, the trip, the disable it saw), not the last snapshot's operation enabled."""
    from rich.text import Text

    from pumhil.ops.dashboard.ending import drive_end

    end = drive_end(final, ax, s.get(f"status_{ax}"))
    # the loop sends NMT stop at its end, unless the bus was lost
    nmt = _nmt_text(s, ax) if (final.get("stop") or {}).get("reason") == "bus_lost" else "stop sent"
    bad = end.state == "fault" or not end.sure
    return [nmt, Text(end.state if end.sure else f"last seen: {end.state}", style="bold red" if bad else "green"),
            "" if end.statusword is None else f"0x{end.statusword:04X}",
            Text(end.detail, style="bold red" if bad else "green")]


def _drives(st: DashState) -> Any:
    from rich.table import Table

    caption, cstyle = _drives_caption(st)
    t = Table(expand=True, box=None, pad_edge=False, header_style="bold", caption=caption,
              caption_style=cstyle, caption_justify="left")
    t.add_column("node", no_wrap=True)
    t.add_column("NMT", no_wrap=True)
    t.add_column("CiA 402 state", no_wrap=True)
    t.add_column("statusword", no_wrap=True)
    t.add_column("faults / flags", ratio=1)
    for i, ax in enumerate("xy"):
        t.add_row(*_drive_row(st, i, ax))
    return t


# ---------------------------------------------------------------------------- safety


def _safety(st: DashState) -> Any:
    from rich.text import Text

    from pumhil.rt.safety import Reason

    s = st.snap or {}
    code = int(s.get("safety", 0) or 0)
    if st.final is not None:
        return Text("\n".join(_final_lines(st)), style=final_style(st.final))
    if code:
        try:
            label = Reason(code).label.replace("_", " ")
        except ValueError:
            label = f"code {code}"
        return Text(f"TRIPPED: {label} — the drives are being stopped", style="bold red")
    if st.stop_requested:
        return Text(f"stop requested ({st.stop_requested}): stopping the drives safely…", style="bold yellow")
    if st.phase() < 0:
        return Text("waiting for the loop's first snapshot…", style="dim")
    return Text("armed, no trip: limits, following error, samples, drives, heartbeats watched",
                style="green")


def _final_lines(st: DashState) -> list[str]:
    """How the run ended, and the stall hint if it has one."""
    from pumhil.ops.dashboard.ending import stall_hint

    assert st.final is not None
    hint = stall_hint(st.final)
    return [final_line(st.final, st.spec)] + ([f"hint: {hint}"] if hint else [])


def _safety_height(st: DashState, width: int) -> int:
    """The Safety panel's height: its lines as wrapped in ``width`` columns, and the border."""
    if st.final is None:
        return 3
    inner = max(10, width - 4)
    return 2 + sum(-(-len(line) // inner) for line in _final_lines(st))


def _safety_border(st: DashState) -> str:
    f = st.final
    if (st.snap or {}).get("safety") or (f and f.get("status") == "fault"):
        return "red"
    if st.stop_requested or (f and f.get("status") == "stopped"):
        return "yellow"
    return "green"


# ---------------------------------------------------------------------------- layout


def render(st: DashState) -> Any:
    """The whole dashboard as one rich renderable, laid out for the console's width."""
    return _Dashboard(st)


class _Dashboard:
    """A Layout of fixed-height rows (each panel renders into its own region, no measuring
    across panels), printed at its own height: side by side from ``WIDE`` columns on, stacked
    below."""

    def __init__(self, st: DashState):
        self.st = st

    def layout(self, width: int) -> tuple[Any, int]:
        """The root Layout for ``width`` columns, and its height in lines."""
        from rich.layout import Layout
        from rich.panel import Panel

        st = self.st
        wide = width >= WIDE
        est_h = _estimates_height(st)
        drives_h, bus_h = 6, 5
        spark_w = max(10, min(48, width - 70))
        head = Layout(Panel(_header(st, wide), title="[bold]pumhil[/] · live", border_style="cyan",
                            subtitle=KEYS, subtitle_align="right"),
                      size=3 if wide else 5)
        track = Layout(Panel(_tracking(st, spark_w), title="Tracking (µm)", border_style="blue"), size=6)
        est = Panel(_estimates(st), title=_estimates_title(st), border_style="blue")
        drv = Panel(_drives(st), title="Drives", border_style="blue")
        bus = Panel(_bus(st), title="Bus", border_style="blue")
        loop = Layout(Panel(_loop(st, wide), title="Loop", border_style="blue"), size=5 if wide else 8)
        safety = Layout(Panel(_safety(st), title="Safety", border_style=_safety_border(st)),
                        size=_safety_height(st, width))
        if wide:
            mid = Layout(size=max(est_h, drives_h + bus_h))
            right = Layout()
            right.split_column(Layout(drv, size=drives_h), Layout(bus, size=bus_h))
            mid.split_row(Layout(est), right)
            # a short terminal crops the bottom: what matters most comes first
            rows = [head, track, safety, mid, loop]
        else:
            rows = [head, safety, track, Layout(drv, size=drives_h), loop,
                    Layout(bus, size=bus_h), Layout(est, size=est_h)]
        root = Layout()
        root.split_column(*rows)
        return root, sum(r.size or 0 for r in rows)

    def __rich_console__(self, console: Any, options: Any) -> Any:
        root, height = self.layout(options.max_width)
        yield from root.__rich_console__(console, options.update(height=height))
