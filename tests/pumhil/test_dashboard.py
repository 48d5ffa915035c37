"""The live dashboard: rendered from synthetic snapshots in rich's recording console, and
``pumhil run`` in a real terminal (tmux), stopped with q; and a pipe gets plain lines only."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest
from procs import ROOT, env

from pumhil.ops.dashboard import DashSpec, DashState, RecordsTail, final_line, render, sparkline

pytestmark = pytest.mark.timeout(90)

TITLES = ("pumhil · live", "Tracking (µm)", "Adaptive estimates", "Drives", "Bus", "Loop", "Safety")


def spec(**kw) -> DashSpec:
    from pumhil.config import load_stage
    from pumhil.controllers.telemetry import initial_estimates

    base = dict(snapshot_ring="none", loop_pid=0, run_dir="/nonexistent", experiment="circle-10hz",
                controller="asmc", mode="simulator, real time", duration_s=4.0, evaluation_start_s=2.0,
                evaluation_end_s=None, node_ids=(1, 2), bitrate=1e6,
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
        t.keys("q")
        screen = t.wait_for("EXIT=", 30)
        assert "EXIT=130" in screen
        final = [x for x in screen.splitlines() if x.startswith("STOPPED long-move with ASMC (exit 130)")]
        assert final and "stop: operator: operator stop (SIGINT)" in final[-1]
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
        assert "done · t 2.0 s / 2.0 s" in screen
        assert "[   1.0 s]" not in screen  # no progress lines next to the dashboard
    finally:
        t.close()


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
