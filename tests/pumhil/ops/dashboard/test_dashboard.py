"""The live dashboard: rendered from synthetic snapshots in rich's recording console, and
``pumhil run`` in a real terminal (tmux), stopped with q; and a pipe gets plain lines only."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from procs import ROOT, RunEndedEarly, env, retry_if_the_machine_stalls

from pumhil.ops.dashboard import DashSpec, DashState, RecordsTail, final_line, render, sparkline
from pumhil.ops.dashboard.ending import STALL_REASONS
from pumhil.ops.dashboard.panels import _fmt_s

pytestmark = pytest.mark.timeout(90)

TITLES = ("pumhil · live", "Tracking (µm)", "Adaptive estimates", "Drives", "Bus", "Loop", "Safety")


def spec(**kw) -> DashSpec:
    from pumhil.config import load_stage
    from pumhil.controllers.telemetry import initial_estimates

    base = dict(snapshot_ring="none", loop_pid=0, run_dir="/nonexistent", experiment="circle-10hz",
                controller="asmc", mode="simulator, real time", duration_s=4.0, evaluation_start_s=2.0,
                evaluation_end_s=None, node_ids=(1, 2), bitrate=1e6, pdo_dlcs=(8, 4), heartbeats=2,
                initial_estimates=initial_estimates("asmc", load_stage()))
    base.update(kw)
    return DashSpec(**base)


def snapshot(**kw) -> dict:
    s = {"cycle": 3000, "phase": 2, "t_s": 2.9, "pos_x_mm": 1.2345, "pos_y_mm": -0.5,
         "ref_x_mm": 1.2340, "ref_y_mm": -0.5001, "err_x_um": 0.5, "err_y_um": 0.1, "u_x_v": 1.0,
         "u_y_v": -2.0, "lateness_us": 6.0, "lateness_max_us": 31.0, "host_max_us": 88.0,
         "overruns": 0, "records_dropped": 0, "missing_samples": 0, "safety": 0,
         "status_x": 0x0237, "status_y": 0x0237}
    s.update(kw)
    return s


COLS = {n: i for i, n in enumerate(RecordsTail.WANT + ("tel_theta_x_a1_per_s",))}


def rows(t: np.ndarray, ex_um: np.ndarray, ey_um: np.ndarray, lateness: float = 5.0) -> np.ndarray:
    r = np.zeros((len(t), len(COLS)))
    r[:, COLS["phase"]] = 2
    r[:, COLS["t_s"]] = t
    r[:, COLS["pos_x_mm"]] = ex_um / 1000.0
    r[:, COLS["pos_y_mm"]] = ey_um / 1000.0
    r[:, COLS["lateness_us"]] = lateness
    r[:, COLS["host_us"]] = 50.0
    r[:, COLS["tel_theta_x_a1_per_s"]] = 250.0
    return r


def recorded(st: DashState, width: int = 160):
    import io

    from rich.console import Console

    c = Console(record=True, width=width, color_system="truecolor", force_terminal=True,
                file=io.StringIO())
    c.print(render(st))
    return c.export_text(clear=False), c.export_html(inline_styles=True)


def styled(html: str, text: str) -> str:
    """The inline style of the span that starts with ``text``."""
    m = re.search(r'<span style="([^"]*)">\s*' + re.escape(text), html)
    assert m, f"{text!r} not found in a styled span"
    return m.group(1)


RED, GREEN, YELLOW = "#800000", "#008000", "#808000"


def test_sparkline():
    assert sparkline([0, 1, 2, 4], 4) == "▁▃▅█"
    assert sparkline([1.0, float("nan"), 1.0], 5) == "  █ █"
    assert sparkline([], 3) == "   "
    assert sparkline([5, 10], 2, top=20) == "▃▅"


def test_render_a_running_snapshot():
    st = DashState(spec())
    t = np.arange(1000) * 0.001 + 2.0          # inside the evaluation window
    ex = np.full(1000, 3.0)
    ey = np.where(np.arange(1000) % 2, 4.0, -4.0)
    st.on_records(rows(t, ex, ey), COLS)
    st.on_snapshot(snapshot(cycle=1000), 10.0)
    st.on_snapshot(snapshot(cycle=2000), 11.0)
    text, html = recorded(st)
    for title in TITLES:
        assert title in text
    assert "pumhil run circle-10hz with ASMC" in text
    # eq (33) from the rows: RMS and max per axis, Ae the mean of the composite error
    assert re.search(r"X\s+\+1\.2340\s+\+1\.2345\s+\+0\.50\s+3\.00\s+3\.00", text)
    assert re.search(r"Y\s+-0\.5001\s+-0\.5000\s+\+0\.10\s+4\.00\s+4\.00", text)
    assert "Ae (average composite) 5.00 µm" in text and "evaluation window t ≥ 2 s" in text
    # the estimate next to its initial value (202 in the stage config), change in percent
    assert re.search(r"X a₁ \(1/s\)\s+250\s+202\s+\+24 %", text)
    assert re.search(r"1 \(X\)\s+operational\*\s+operation enabled\s+0x0237\s+none", text)
    assert "1000 Hz (target 1000)" in text
    assert "p50 5 µs" in text and "host time  p50 50 µs" in text
    assert "armed, no trip" in text and GREEN in styled(html, "armed, no trip")
    assert "━" in text  # the progress bar
    assert "remaining 1.1 s" in text
    assert any(ch in text for ch in "▁▂▃▄▅▆▇█")


def test_render_a_trip_and_a_faulted_drive_in_red():
    st = DashState(spec())
    st.on_snapshot(snapshot(safety=4, status_x=0x0208, err_x_um=210.0), 1.0)
    text, html = recorded(st)
    assert "TRIPPED: following error" in text
    assert RED in styled(html, "TRIPPED")
    assert re.search(r"1 \(X\)\s+operational\*\s+fault\s+0x0208\s+fault", text)
    assert RED in styled(html, "fault")
    assert RED in styled(html, "+210.00")  # beyond 80 % of the following-error limit


def test_render_the_final_state():
    st = DashState(spec())
    st.on_snapshot(snapshot(phase=4), 1.0)
    st.final = {"status": "stopped", "exit_code": 130, "stop_reason": "operator: operator stop (SIGINT)",
                "x": {"rms_um": 1.0, "max_um": 2.0}, "y": {"rms_um": 3.0, "max_um": 4.0}, "ae_um": 5.0,
                "drives_disabled_confirmed": True}
    text, html = recorded(st)
    line = "STOPPED circle-10hz with ASMC (exit 130): X µe 1.00 Me 2.00, Y µe 3.00 Me 4.00, Ae 5.00 µm"
    assert line in text and "stop: operator" in text
    assert YELLOW in styled(html, "STOPPED")
    assert "after the run: both drives report disabled" in text
    assert final_line({"status": "ok", "exit_code": 0}, st.spec) == "FINISHED circle-10hz with ASMC (exit 0)"


def _emcy_end(**kw) -> dict:
    """What pumhil run sends at the end of a run that X's EMCY 0x5000 stopped."""
    doc = {"status": "fault", "exit_code": 3, "mode": "simulator, lockstep",
           "stop_reason": "emcy: x: EMCY 0x5000 (hardware_fault), error register 0x01, detail 0",
           "stop": {"reason": "emcy", "code": 9, "axis": "x", "value": 20480.0,
                    "text": "x: EMCY 0x5000 (hardware_fault), error register 0x01, detail 0"},
           "events": ["node 1 (axis x): EMCY 0x5000 register 0x01 detail 0"],
           "drives_disabled_confirmed": True, "timing": {"wall_s": 0.6}, "bus": {"load_measured": 0.5282}}
    doc.update(kw)
    return doc


def _stopped_at(t_stop: float, duration_s: float = 4.0) -> DashState:
    """A run whose records end at experiment time ``t_stop``, its last snapshot in the stop."""
    st = DashState(spec(duration_s=duration_s))
    t = np.arange(0.0, t_stop + 1e-9, 0.001)
    st.on_records(rows(t, np.ones(len(t)), np.ones(len(t))), COLS)
    st.on_snapshot(snapshot(t_s=t_stop - 0.05), 1.0)
    st.on_snapshot(snapshot(phase=5, t_s=float("nan"), safety=9), 1.1)
    return st


def test_header_after_a_fault_shows_where_and_why_it_ended():
    st = _stopped_at(0.11)
    st.final = _emcy_end()
    text, html = recorded(st)
    assert "fault at t 0.11 s / 4.0 s: emcy: x: EMCY 0x5000 (hardware_fault) · wall 0.6 s" in text
    assert "done" not in text and "remaining" not in text
    assert RED in styled(html, "fault at t 0.11 s")
    # the bar stops where the run did: 0.11 of 4 s is a sliver of its width (the rest after ╸)
    bar = re.search(r"ASMC  simulator, real time ([━╸╺ ]+) fault", text).group(1).strip()
    assert re.fullmatch(r"━?[╸╺]━{15,}", bar), bar


def test_header_after_q_says_stopped_by_the_operator():
    st = _stopped_at(17.9, duration_s=120.0)
    st.final = {"status": "stopped", "exit_code": 130, "drives_disabled_confirmed": True,
                "stop_reason": "operator: operator stop from the dashboard (q)",
                "stop": {"reason": "operator", "code": 18, "text": "operator stop from the dashboard (q)"},
                "timing": {"wall_s": 7.3}}
    text, html = recorded(st)
    assert "stopped at t 17.90 s / 2:00.0: operator (q) · wall 7.3 s" in text
    assert YELLOW in styled(html, "stopped at t")
    assert "stop: operator: operator stop from the dashboard (q)" in text and "SIGINT" not in text


def test_header_after_a_stop_before_the_experiment():
    st = DashState(spec())
    st.on_snapshot(snapshot(phase=1, t_s=float("nan")), 1.0)   # the lead-in
    st.final = _emcy_end()
    assert "fault before the experiment: emcy: x: EMCY 0x5000 (hardware_fault) · wall 0.6 s" in recorded(st)[0]


def test_header_while_a_trip_stops_the_drives():
    st = _stopped_at(0.11)
    text, _ = recorded(st)
    assert "stopping · t 0.1 s / 4.0 s · remaining 3.9 s" in text  # not 4.0 s done


def test_drives_after_an_emcy_show_the_fault_not_the_last_snapshot():
    st = _stopped_at(0.11)   # its snapshots: both drives 0x0237, operation enabled
    st.final = _emcy_end()
    text, html = recorded(st)
    assert re.search(r"1 \(X\)\s+stop sent\s+fault\s+EMCY 0x5000 hardware fault", text)
    assert re.search(r"2 \(Y\)\s+stop sent\s+switch on disabled\s+none", text)
    assert "operation enabled" not in text
    assert RED in styled(html, "EMCY 0x5000 hardware fault")


def test_drives_after_a_watchdog_fault_and_an_unconfirmed_stop():
    st = _stopped_at(1.0)
    st.final = _emcy_end(events=[], drives_disabled_confirmed=False, stop={
        "reason": "drive_fault", "axis": "y", "value": float(0x0308),
        "text": "y: drive reports a fault (command watchdog), statusword 0x0308"})
    text, html = recorded(st)
    assert re.search(r"1 \(X\)\s+stop sent\s+last seen: operation enabled\s+0x0237\s+unknown", text)
    assert re.search(r"2 \(Y\)\s+stop sent\s+fault\s+0x0308\s+watchdog tripped", text)
    assert "drives NOT confirmed disabled" in text
    assert RED in styled(html, "last seen: operation enabled")


def test_drives_after_a_lost_bus_keep_the_last_heartbeats_nmt_state():
    st = _stopped_at(1.0)
    st.on_snapshot(snapshot(phase=5, t_s=float("nan"), nmt_x=0x05, nmt_y=0x05), 1.2)
    st.final = _emcy_end(events=[], drives_disabled_confirmed=False,
                         stop={"reason": "bus_lost", "text": "bus lost: connection reset"})
    text, _ = recorded(st)
    assert re.search(r"1 \(X\)\s+operational\s+last seen: operation enabled", text)


def test_wall_is_the_runs_own_time():
    st = DashState(spec())
    st.tick(101.0)
    assert "wall —" in recorded(st)[0]                  # the loop has not said when it started
    st.on_snapshot(snapshot(t_start_ns=100e9), 102.0)   # it started at 100 s; its first snapshot
    st.tick(103.5)
    assert "wall 3.5 s" in recorded(st)[0]
    st.final = {"status": "ok", "exit_code": 0, "timing": {"wall_s": 7.3}}
    st.tick(109.0)                                      # the end: the loop's own, metrics.json's
    assert "done · t 4.0 s / 4.0 s · wall 7.3 s" in recorded(st)[0]


def test_bus_load_is_the_loops_measurement():
    st = DashState(spec())
    st.on_snapshot(snapshot(cycle=1000, frames_sent=3000, frames_received=2000, bus_load=0.531), 10.0)
    st.on_snapshot(snapshot(cycle=2000, frames_sent=6000, frames_received=4000, bus_load=0.534), 11.0)
    assert "load   53 % of 1 Mbit/s (measured, last 50 cycles)" in recorded(st)[0]
    st.final = {"status": "ok", "exit_code": 0, "bus": {"load_measured": 0.5282}}
    assert "load   53 % of 1 Mbit/s (measured over the run)" in recorded(st)[0]
    # without the loop's figure (a snapshot before its first window): the estimate, said so
    st = DashState(spec())
    st.on_snapshot(snapshot(cycle=1000, bus_load=float("nan")), 10.0)
    st.on_snapshot(snapshot(cycle=2000, bus_load=float("nan")), 11.0)
    assert re.search(r"load\s+5\d % of 1 Mbit/s \(estimate, worst-case bits\)", recorded(st)[0])


@pytest.mark.parametrize("profile, shown", [
    # per 1 ms cycle SYNC (1 byte, 65 bits) + 2 TPDO1 + 2 RPDO1, 47 + 8n + floor((33 + 8n) / 4)
    # bits for n bytes, + two 65-bit heartbeats per 100 ms (0.13 %), at 1 Mbit/s
    ("pumhil-bridge", 53),   # 8/4 bytes: 65 + 270 + 190 = 525 bits, 52.63 %
    ("cia402", 49),          # 6/4 bytes: 65 + 230 + 190 = 485 bits, 48.63 %
    ("cia401+cia406", 41),   # 4/2 bytes: 65 + 190 + 150 = 405 bits, 40.63 %
])
def test_the_estimated_bus_load_counts_the_profiles_frames(profile, shown):
    """Before the loop's first measured window the dashboard estimates the load from the
    frames of the run's profile (spec_for takes them from the stage, as pumhil check does)."""
    from types import SimpleNamespace

    from pumhil.config import load_experiment, load_stage
    from pumhil.ops.dashboard.handle import spec_for

    stage = load_stage(None, [f"drives.profile={profile}"])
    plan = SimpleNamespace(stage=stage, experiment=load_experiment("circle-10hz", stage.limits),
                           duration_s=4.0, sim=True, lockstep=True, out_dir="/nonexistent",
                           bitrate=1e6, controller="asmc", telemetry_names=())
    st = DashState(spec_for(plan, "none", 0))  # type: ignore[arg-type]
    st.on_snapshot(snapshot(cycle=1000, bus_load=float("nan")), 10.0)
    st.on_snapshot(snapshot(cycle=2000, bus_load=float("nan")), 11.0)
    assert re.search(rf"load\s+{shown} % of 1 Mbit/s \(estimate, worst-case bits\)", recorded(st)[0])


def test_the_loop_publishes_its_bus_load_in_the_snapshots(tmp_path, no_leftover_processes):
    """The loop's meter's latest 50-cycle window in the snapshots, read from another process
    while a lockstep run goes: steady traffic, so it is the run's measured load, within 2 %."""
    from procs import pumhil

    from pumhil.rt.snapshot import SnapshotReader

    out = tmp_path / "run"
    p = pumhil("run", "circle-10hz", "--sim", "--lockstep", "--no-dashboard", "--no-report",
               "--out", str(out))
    try:
        loads = _snapshot_loads(out / "snapshot.json", SnapshotReader)
        p.communicate(timeout=60)
    finally:
        p.kill()
    assert p.returncode == 0
    m = json.loads((out / "metrics.json").read_text())
    assert loads and all(abs(v - m["bus"]["load_measured"]) < 0.02 for v in loads), (loads, m["bus"])


def _snapshot_loads(info, reader_cls, n: int = 5, timeout_s: float = 30.0) -> list[float]:
    """The bus load of ``n`` snapshots from the experiment's second 1 on."""
    end = time.monotonic() + timeout_s
    while not info.exists() and time.monotonic() < end:
        time.sleep(0.02)
    reader = reader_cls(json.loads(info.read_text())["shm"])
    loads: list[float] = []
    try:
        while len(loads) < n and time.monotonic() < end:
            s = reader.latest()
            if s is not None and s["phase"] == 2 and s["t_s"] >= 1.0:
                loads.append(s["bus_load"])
            time.sleep(0.01)
    finally:
        reader.close()
    return loads


def test_stale_snapshots_are_said_in_the_header():
    st = DashState(spec())
    st.on_snapshot(snapshot(t_s=0.5), 1.0)
    st.tick(1.4)                        # 0.4 s: the next one is merely due
    assert "stale" not in recorded(st)[0]
    st.tick(6.2)
    text, html = recorded(st)
    assert "stale 5.2 s: no snapshot from the loop · t 0.5 s / 4.0 s" in text
    assert "remaining" not in text
    assert YELLOW in styled(html, "stale 5.2 s")
    st.on_snapshot(snapshot(t_s=0.6), 6.3)
    assert "stale" not in recorded(st)[0]
    st.on_snapshot(snapshot(phase=4, t_s=float("nan")), 6.4)
    st.tick(8.0)
    assert "stale" not in recorded(st)[0]   # the loop is ending: no more snapshots to come
    st.final = {"status": "ok", "exit_code": 0}
    assert "stale" not in recorded(st)[0]


def test_q_names_itself_in_the_stop_text():
    """The dashboard stops the loop with SIGINT (its safe stop path), so the loop's text says
    SIGINT; pumhil run puts the key back, from the key the dashboard shares with it."""
    from pumhil.ops.dashboard import Dashboard

    d = Dashboard(spec())
    try:
        assert d.stop_text("operator stop (SIGINT)") == "operator stop (SIGINT)"   # no key: Ctrl-C, kill
        d._stop_key.value = 1                                                       # process.STOP_KEYS: q
        assert d.stop_text("operator stop (SIGINT)") == "operator stop from the dashboard (q)"
        assert d.stop_text("operator stop (SIGTERM)") == "operator stop (SIGTERM)"  # not the q's signal
        d._stop_key.value = 2                                                       # Ctrl-C
        assert d.stop_text("operator stop (SIGINT)") == "operator stop (SIGINT)"
    finally:
        d.close()


def _stall_end(reason: str, text: str, mode: str = "simulator", value: float | None = 3.0) -> dict:
    return {"status": "fault", "exit_code": 4, "mode": mode, "timing": {"lockstep": "lockstep" in mode},
            "stop_reason": f"{reason}: {text}", "stop": {"reason": reason, "text": text, "axis": "x",
                                                         "value": value}}


def test_a_stalled_real_time_run_ends_with_a_hint():
    from pumhil.ops.dashboard.ending import stall_hint

    st = _stopped_at(1.0)
    st.final = _stall_end("missing_samples", "x: no TPDO for 3 consecutive cycles")
    text, _ = recorded(st)
    assert "hint: the host or the simulator stalled" in text
    assert "--lockstep" in text and "pumhil check" in text
    narrow, _ = recorded(st, width=80)   # the Safety panel grows to hold the hint
    assert "pumhil check" in narrow and "ready" in narrow
    for reason, text, value in (("stale_samples", "y: sample_time_us did not advance for 3 consecutive cycles", 3.0),
                                ("overruns", "11 consecutive loop overruns (limit 10)", 11.0),
                                ("emcy", "x: EMCY 0x8250 (command_watchdog), error register 0x11, detail 0", 0x8250),
                                ("emcy", "x: EMCY 0x8130 (sync_lost), error register 0x11, detail 0", 0x8130),
                                ("drive_fault", "x: drive reports a fault (command watchdog), statusword 0x0308",
                                 0x0308)):
        assert "--lockstep" in stall_hint(_stall_end(reason, text, value=value))
        assert stall_hint(_stall_end(reason, text, "simulator, lockstep", value)) is None  # no deadlines
        assert "pumhil check" in stall_hint(_stall_end(reason, text, "bus", value))
        assert "--lockstep" not in stall_hint(_stall_end(reason, text, "bus", value))
    assert stall_hint(_emcy_end(mode="simulator")) is None          # a hardware fault is no stall
    assert stall_hint({"status": "ok", "exit_code": 0, "mode": "simulator"}) is None
    st.final = _stall_end("following_error", "x: following error 210 µm")
    assert "hint:" not in recorded(st)[0]


@pytest.mark.timeout(300)
@pytest.mark.usefixtures("no_leftover_processes")
@retry_if_the_machine_stalls()
def test_pumhil_runs_last_line_after_a_real_time_stall_is_the_hint(tmp_path):
    """Real time, the simulator dropping five of X's TPDOs: missing samples (or, on a loaded
    machine, another stall first), and the hint last on stderr."""
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "pumhil", "run", "circle-10hz", "--sim", "--duration", "0.6",
                        "--sim-fault", "drop:frame=tpdo,axis=x,at=0.3,count=5", "--no-dashboard",
                        "--no-report", "--out", str(out)], cwd=ROOT, env=env(), capture_output=True,
                       text=True, timeout=90)
    m = json.loads((out / "metrics.json").read_text())
    if m["stop"]["reason"] not in STALL_REASONS:   # the loaded machine stopped it another way first
        raise RunEndedEarly(f"{m['stop_reason']}\n{r.stderr[-800:]}")
    lines = r.stderr.strip().splitlines()
    # the fault, its kind of lateness where the loop could tell one (README), then the hint
    between = lines[-3:-1] if lines[-2].startswith("pumhil: timing: ") else lines[-2:-1]
    assert between[0].startswith(f"pumhil: fault: {m['stop']['reason']}: ")
    assert (len(between) == 2) == bool(m.get("stop_kind"))
    assert lines[-1] == ("pumhil: hint: the host or the simulator stalled (a loaded machine?): --lockstep "
                         "runs the simulator without deadlines; pumhil check tells whether this machine is ready")


def test_narrow_terminal_stacks_with_safety_first():
    st = DashState(spec())
    st.on_snapshot(snapshot(), 1.0)
    text, _ = recorded(st, width=80)
    lines = text.splitlines()
    assert max(len(x) for x in lines) <= 80
    order = [next(i for i, x in enumerate(lines) if t in x) for t in ("pumhil · live", "Safety", "Tracking")]
    assert order == sorted(order)


def test_controller_without_estimates():
    st = DashState(spec(controller="pid", initial_estimates={}))
    st.on_snapshot(snapshot(), 1.0)
    text, _ = recorded(st)
    assert "pid has no adaptive estimates" in text


def test_records_tail_reads_complete_lines_only(tmp_path):
    p = tmp_path / "records.csv"
    header = ("cycle,phase,t_s,ref_x_mm,ref_y_mm,pos_x_mm,pos_y_mm,lateness_us,host_us,overrun,missing,"
              "tel_theta_x_a1_per_s\n")
    p.write_text(header + "0,2,0.0,0,0,0.001,0,5,50,0,0,202.0\n1,2,0.001,0,0,0.0")
    tail = RecordsTail(p)
    r = tail.read()
    assert r.shape == (1, 11) and tail.index["pos_x_mm"] == 4
    with open(p, "a") as f:
        f.write("02,0,5,50,0,0,203.0\n")
    r = tail.read()
    assert r.shape == (1, 11) and r[0, tail.index["pos_x_mm"]] == 0.002
    assert r[0, tail.index["tel_theta_x_a1_per_s"]] == 203.0
    tail.close()


# ---------------------------------------------------------------------------- a real terminal

TMUX = shutil.which("tmux")
needs_tmux = pytest.mark.skipif(TMUX is None, reason="tmux is not installed (the terminal "
                                "tests run pumhil in a tmux pane); apt-get install tmux")


class Tmux:
    """A private tmux server (its own socket) with one fixed-size pane."""

    def __init__(self, command: str, width: int = 160, height: int = 50):
        self.sock = f"pumhil-test-{uuid.uuid4().hex[:8]}"
        self.tmux(["new-session", "-d", "-s", "t", "-x", str(width), "-y", str(height), command])

    def tmux(self, args: list[str]) -> str:
        r = subprocess.run([TMUX, "-L", self.sock, *args], capture_output=True, text=True, timeout=10)
        return r.stdout

    def capture(self) -> str:
        return self.tmux(["capture-pane", "-p", "-t", "t", "-S", "-200"])

    def wait_for(self, needle: str, timeout_s: float = 30.0) -> str:
        end = time.monotonic() + timeout_s
        screen = ""
        while time.monotonic() < end:
            screen = self.capture()
            if needle in screen:
                return screen
            time.sleep(0.1)
        raise AssertionError(f"{needle!r} never appeared; the pane:\n{screen}")

    def keys(self, *k: str) -> None:
        self.tmux(["send-keys", "-t", "t", *k])

    def close(self) -> None:
        self.tmux(["kill-server"])


def _shell(cmd: str, prefix: str = "") -> str:
    """The pane's command: ``pumhil ...`` with this Python, then its exit code and the
    terminal's modes (restored?), then wait to be captured."""
    import shlex

    q = shlex.quote
    script = (f"export PYTHONPATH={q(env()['PYTHONPATH'])}; cd {q(str(ROOT))}; "
              f"{prefix}{q(sys.executable)} -m {cmd}; echo EXIT=$?; stty -a; sleep 60")
    return f"bash -c {q(script)}"


@needs_tmux
def test_dashboard_in_a_terminal_and_q_stops_the_run(tmp_path, no_leftover_processes):
    exp = tmp_path / "long-move.yaml"
    exp.write_text((ROOT / "configs/experiments/first-move.yaml").read_text()
                   .replace("duration_s: 8.0", "duration_s: 120.0"))
    out = tmp_path / "run"
    t = Tmux(_shell(f"pumhil run {exp} --sim --lockstep --no-report --out {out}"))
    try:
        screen = t.wait_for("armed, no trip")
        for title in TITLES:
            assert title in screen
        assert "long-move with ASMC" in screen
        t.wait_for("experiment · t")
        t.wait_for("(measured, last 50 cycles, simulated time)")  # the loop's own bus load, live
        t.keys("q")
        t.wait_for("EXIT=", 30)
        screen = t.wait_for("echok", 10)  # stty -a's local modes: its output is all there
        assert "EXIT=130" in screen
        final = [x for x in screen.splitlines() if x.startswith("STOPPED long-move with ASMC (exit 130)")]
        # the key, not the SIGINT the dashboard sent the loop for it; the reason code is operator's
        assert final and "stop: operator: operator stop from the dashboard (q)" in final[-1]
        assert "SIGINT" not in screen
        m = json.loads((out / "metrics.json").read_text())
        assert m["stop"]["reason"] == "operator" and m["stop"]["text"] == "operator stop from the dashboard (q)"
        # the header: where the experiment stopped, how, and the run's wall time
        t_stop = _last_experiment_t(out)
        assert f"stopped at t {t_stop:.2f} s / 2:00.0: operator (q) · wall {_fmt_s(m['timing']['wall_s'])}" in screen
        assert "done · t" not in screen
        # the drives as the stop left them, not as the last snapshot saw them
        assert re.search(r"1 \(X\)\s+stop sent\s+switch on disabled", screen)
        assert re.search(r"2 \(Y\)\s+stop sent\s+switch on disabled", screen)
        assert "operation enabled" not in screen
        assert "status: stopped (exit 130)" in screen  # then the run's own summary
        # the terminal is back in its normal mode
        modes = screen.split("EXIT=130", 1)[1]
        assert re.search(r"(?<!-)icanon", modes) and re.search(r"(?<![-\w])echo\b", modes)
    finally:
        t.close()


@needs_tmux
def test_dashboard_final_frame_of_a_finished_run(tmp_path, no_leftover_processes):
    out = tmp_path / "run"
    t = Tmux(_shell(f"pumhil run circle-10hz --sim --lockstep --duration 2 --no-report --out {out}"))
    try:
        screen = t.wait_for("EXIT=", 40)
        assert "EXIT=0" in screen
        for title in TITLES:
            assert title in screen
        assert "FINISHED circle-10hz with ASMC (exit 0)" in screen
        assert "after the run: both drives report disabled" in screen
        m = json.loads((out / "metrics.json").read_text())
        assert f"done · t 2.0 s / 2.0 s · wall {_fmt_s(m['timing']['wall_s'])}" in screen
        load = m["bus"]["load_measured"]
        assert f"load   {load * 100:.0f} % of 1 Mbit/s (measured over the run, simulated time)" in screen
        assert "[   1.0 s]" not in screen  # no progress lines next to the dashboard
    finally:
        t.close()


@needs_tmux
def test_dashboard_final_frame_after_a_drive_fault(tmp_path, no_leftover_processes):
    """A drive fault 0.12 s into the run: the header says where and why it ended, the Drives
    panel the faulted drive and its EMCY, the other one disabled."""
    out = tmp_path / "run"
    t = Tmux(_shell(f"pumhil run circle-10hz --sim --lockstep --duration 2 --no-report --out {out} "
                    f"--sim-fault drive_fault:axis=x,at=0.12"))
    try:
        screen = t.wait_for("EXIT=", 40)
        assert "EXIT=3" in screen
        m = json.loads((out / "metrics.json").read_text())
        assert m["stop"]["reason"] == "emcy"
        head = (f"fault at t {_last_experiment_t(out):.2f} s / 2.0 s: emcy: x: EMCY 0x5000 (hardware_fault)"
                f" · wall {_fmt_s(m['timing']['wall_s'])}")
        assert head in screen and "done · t" not in screen
        assert re.search(r"1 \(X\)\s+stop sent\s+fault\s+EMCY 0x5000 hardware fault", screen)
        assert re.search(r"2 \(Y\)\s+stop sent\s+switch on disabled\s+none", screen)
        assert "operation enabled" not in screen
        assert "hint:" not in screen   # lockstep: nothing stalls
    finally:
        t.close()


def _last_experiment_t(run_dir) -> float:
    """The experiment time of the run's last experiment record."""
    from pumhil.ops.recorder import load_records

    cols, d = load_records(run_dir / "records.csv")
    c = {n: i for i, n in enumerate(cols)}
    return float(d[d[:, c["phase"]] == 2][-1, c["t_s"]])


@needs_tmux
def test_no_dashboard_in_a_background_process_group(tmp_path, no_leftover_processes):
    """Under ``timeout`` (which runs its command in a process group of its own) pumhil run is
    on a terminal but not in its foreground group: any touch of the terminal would stop the
    whole group with SIGTTOU. Plain lines instead, and the run ends normally."""
    out = tmp_path / "run"
    t = Tmux(_shell(f"pumhil run circle-10hz --sim --lockstep --duration 2 --no-report "
                    f"--out {out}", prefix="timeout 60 "))
    try:
        screen = t.wait_for("EXIT=", 60)
        assert "EXIT=0" in screen
        assert "status: ok (exit 0)" in screen
        assert "pumhil · live" not in screen and "FINISHED" not in screen
    finally:
        t.close()


def test_not_a_terminal_plain_lines_without_escape_codes(tmp_path, no_leftover_processes):
    out = tmp_path / "run"
    cmd = (f"{sys.executable} -m pumhil run circle-10hz --sim --lockstep --duration 4 --no-report "
           f"--out {out} | cat")
    r = subprocess.run(["bash", "-c", cmd], cwd=ROOT, env=env(), capture_output=True, text=True,
                       timeout=60)
    assert "\x1b" not in r.stdout and "\x1b" not in r.stderr
    assert "status: ok (exit 0)" in r.stdout
    assert "pumhil · live" not in r.stdout
    assert not (out / "summary.md").exists()


def test_nmt_state_and_frame_counters_of_the_snapshot_are_shown():
    """NMT state from the heartbeats and the loop's frame counters (the loop publishes them;
    without them, as in the other tests here, the NMT column is inferred from the TPDOs)."""
    st = DashState(spec())
    st.on_snapshot(snapshot(nmt_x=0x05, nmt_y=0x7F, frames_sent=3000, frames_received=2000,
                            bus_errors=2), 10.0)
    st.on_snapshot(snapshot(cycle=4000, nmt_x=0x05, nmt_y=0x7F, frames_sent=6000,
                            frames_received=4000, bus_errors=2), 11.0)
    text, _ = recorded(st)
    assert re.search(r"1 \(X\)\s+operational\s", text) and re.search(r"2 \(Y\)\s+pre-operational", text)
    assert "*from the TPDOs" not in text
    assert "6000 sent, 4000 received, 5000/s" in text and "2 frame errors" in text
