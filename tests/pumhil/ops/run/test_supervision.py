"""Everything around the loop ends in a safe stop (issue 10): the parent's failures, stop
signals at any moment, job control, a closed stdout, a full disk, shared run folders.

Real processes: ``pumhil run`` with its loop process and the simulator, a separate socketcand
client (:class:`procs.Listener`) that sees every frame, and the run folder's files."""

from __future__ import annotations

import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from procs import REALTIME_TOLERANT, ROOT, Listener, SimServer, env

# as tests/pumhil/ops/run/test_run_cli.py: real-time runs that are not about timing
TOLERANT = REALTIME_TOLERANT

pytestmark = [pytest.mark.timeout(120), pytest.mark.process,
              pytest.mark.usefixtures("no_leftover_processes")]

_LONG: list[str] = []


@pytest.fixture(autouse=True)
def long_experiment(tmp_path_factory):
    """A lockstep run long enough that nothing ends it before the test does: the 10 Hz
    circle for 60 s (minutes of wall time even at 10x real time)."""
    if not _LONG:
        src = (ROOT / "configs/experiments/circle-10hz.yaml").read_text()
        f = tmp_path_factory.mktemp("exp") / "circle-10hz-60s.yaml"
        f.write_text(re.sub(r"(?m)^duration_s: .*$", "duration_s: 60.0", src))
        _LONG[:] = [str(f), "--sim", "--lockstep", "--no-dashboard", "--no-report"]


class _Long:
    def __iter__(self):
        return iter(_LONG)


LONG = _Long()


class Proc:
    """``pumhil run ...`` in a session of its own (as a terminal's foreground job is a process
    group of its own), with a listener attached to the simulator's bus once it is up."""

    def __init__(self, out: Path, *args: str, stdout=subprocess.PIPE):
        self.out = out
        self.p = subprocess.Popen([sys.executable, "-m", "pumhil", "run", *args, "--out", str(out)],
                                  cwd=ROOT, env=env(), stdout=stdout, stderr=subprocess.PIPE,
                                  text=True, start_new_session=True)
        self.listener: Listener | None = None
        self.lines: list[str] = []

    def read_until(self, needle: str, timeout_s: float = 30.0) -> str:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            line = self.p.stdout.readline()
            if not line:
                break
            self.lines.append(line)
            if self.listener is None and "python-can:" in line:
                m = re.search(r"port=(\d+)", line)
                if m:
                    self.listener = Listener(int(m.group(1)))
            if needle in line:
                return line
        raise AssertionError(f"no line with {needle!r}: {self.lines} {self.p.poll()}")

    def signal_group(self, sig: int) -> None:
        os.killpg(self.p.pid, sig)

    def wait(self, timeout_s: float = 60.0) -> tuple[int, str]:
        _, err = self.p.communicate(timeout=timeout_s)
        time.sleep(0.05)
        if self.listener is not None:
            self.listener.close()
        return self.p.returncode, err

    def metrics(self) -> dict:
        return json.loads((self.out / "metrics.json").read_text())

    def records(self) -> tuple[dict[str, int], np.ndarray]:
        from pumhil.ops.recorder import load_records

        cols, d = load_records(self.out / "records.csv")
        return {n: i for i, n in enumerate(cols)}, d


def experiment_started(folder: Path, timeout_s: float = 30.0) -> None:
    """Wait until records.csv has a row of the experiment phase (phase 2)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            for line in (folder / "records.csv").read_text().splitlines()[1:]:
                if line.split(",")[1] == "2":
                    return
        except (OSError, IndexError):
            pass
        time.sleep(0.02)
    raise AssertionError("the experiment did not start")


def last_rpdos_disable(listener: Listener) -> None:
    """Each drive's last RPDO on the bus is 0 V with the disable controlword."""
    for node in (1, 2):
        rp = [struct.unpack("<Hh", d) for _, cid, d in listener.frames
              if cid == 0x200 + node and len(d) == 4]  # a test's foreign frames have 8 bytes
        assert rp, f"node {node}: no RPDO seen"
        assert rp[-1] == (0, 0), f"node {node}: last RPDOs {rp[-3:]}"


def check_safe_stop(run: Proc, reason: str, *, records: bool = True) -> dict:
    """The loop's own stop sequence ran: 0 V and disable from the stop on, confirmed by the
    drives, the frames on the bus say the same, every cycle recorded."""
    m = run.metrics()
    assert m["stop"]["reason"] == reason, m["stop_reason"]
    assert m["drives_disabled_confirmed"] is True, m
    if records:
        c, d = run.records()
        assert (np.diff(d[:, c["cycle"]]) == 1).all() and d[0, c["cycle"]] == 0
        assert len(d) == m["records"]["written"] == m["timing"]["cycles"]
        trip = np.nonzero(d[:, c["safety"]] != 0)[0]
        assert len(trip), "no cycle carries the stop's code"
        after = d[trip[0]:]
        assert (after[:, c["u_x_v"]] == 0).all() and (after[:, c["u_y_v"]] == 0).all()
        assert (after[:, c["cw_x"]] == 0).all() and (after[:, c["cw_y"]] == 0).all()
    assert run.listener is not None
    last_rpdos_disable(run.listener)
    return m


# ---------------------------------------------------------------------------- stop signals


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT])
def test_a_stop_signal_during_the_experiment_is_a_safe_stop(tmp_path, sig):
    run = Proc(tmp_path / "run", *LONG)
    run.read_until("loop pid")
    experiment_started(run.out)
    run.signal_group(sig)
    code, err = run.wait()
    assert code == 130, err
    m = check_safe_stop(run, "operator")
    assert m["status"] == "stopped"
    assert signal.Signals(sig).name in m["stop_reason"]
    assert "Traceback" not in err
    assert (run.out / "summary.txt").exists()


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGHUP])
def test_a_stop_signal_as_the_loop_starts_is_never_lost(tmp_path, sig):
    """The window of the issue: a signal right after the simulator is up, while the loop
    process is being spawned. The run must stop, never run its whole experiment."""
    run = Proc(tmp_path / "run", *LONG)
    run.read_until("simulator pid")
    run.signal_group(sig)
    code, err = run.wait()
    assert code == 130, err
    m = run.metrics()
    assert m["status"] == "stopped" and m["exit_code"] == 130, m
    assert m["timing"].get("experiment_cycles", 0) < 1000, "the experiment ran on"
    assert "Traceback" not in err
    for node in (1, 2):  # nothing on the bus ever enabled a drive after the signal, or a disable followed
        rp = [struct.unpack("<Hh", d) for _, cid, d in (run.listener.frames if run.listener else [])
              if cid == 0x200 + node]
        assert not rp or rp[-1] == (0, 0), rp[-3:]


def test_a_signal_while_validating_exits_130_without_a_traceback(tmp_path):
    """SIGINT while the fault spec is validated (by a ``firmware_sim --check`` subprocess):
    nothing has started, exit 130, one line."""
    for attempt in range(3):  # a loaded machine can run the check before this test sees it
        out_dir = tmp_path / f"run-{attempt}"
        p = subprocess.Popen([sys.executable, "-m", "pumhil", "run", *LONG, "--sim-fault",
                              "drop:frame=tpdo,axis=x,at=1.0", "--out", str(out_dir)],
                             cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, start_new_session=True)
        seen = False
        while p.poll() is None and not (seen := _child_running(p.pid, "--check")):
            if (out_dir / "config.yaml").exists():
                break  # validated: the window has passed
            time.sleep(0.002)
        if seen:
            break
        os.killpg(p.pid, signal.SIGTERM)
        p.communicate(timeout=60)
    assert seen, "the validation's subprocess was never seen running"
    os.killpg(p.pid, signal.SIGINT)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 130, (out, err)
    assert "Traceback" not in err
    assert not (out_dir / "records.csv").exists()


def _child_running(pid: int, needle: str) -> bool:
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text().split(") ", 1)[1].split()
            cmd = (d / "cmdline").read_bytes().decode(errors="replace")
        except OSError:
            continue
        if int(stat[1]) == pid and needle in cmd:
            return True
    return False


# ---------------------------------------------------------------------------- the parent


def test_job_control_stops_the_parent_and_the_loop_stops_the_stage(tmp_path):
    """Ctrl-Z stops the foreground group: pumhil run, not its loop (a session of its own),
    which sees its parent silent and stops the stage itself. SIGSTOP stands for the terminal's
    SIGTSTP here: the kernel discards SIGTSTP for a group that no shell controls, as in a
    test."""
    run = Proc(tmp_path / "run", *LONG)
    line = run.read_until("loop pid")
    loop_pid = int(re.search(r"loop pid (\d+)", line).group(1))
    experiment_started(run.out)  # the loop process has set itself up by now
    assert os.getsid(loop_pid) == loop_pid != os.getsid(run.p.pid)
    run.signal_group(signal.SIGSTOP)
    end = time.monotonic() + 20
    while time.monotonic() < end and _alive(loop_pid):
        time.sleep(0.05)
    assert not _alive(loop_pid), "the loop ran on behind a stopped parent"
    run.signal_group(signal.SIGCONT)
    code, err = run.wait()
    assert code == 5, err
    m = check_safe_stop(run, "parent_lost")
    assert "silent" in m["stop_reason"]


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.split(") ", 1)[1][0] != "Z"


def test_a_killed_parent_leaves_the_stage_stopped(tmp_path):
    """kill -9 of pumhil run: its loop gets SIGTERM from the kernel (PR_SET_PDEATHSIG) and runs
    its stop sequence. The simulator is the test's own here, so that it outlives the parent,
    as drives do."""
    sim = SimServer()
    listener = Listener(sim.port)
    try:
        exp = _LONG[0]
        run = Proc(tmp_path / "run", exp, "--no-dashboard", "--no-report", *sim.bus_args(),
                   *TOLERANT)
        line = run.read_until("loop pid")
        loop_pid = int(re.search(r"loop pid (\d+)", line).group(1))
        experiment_started(run.out)
        os.kill(run.p.pid, signal.SIGKILL)
        run.wait()
        end = time.monotonic() + 10
        while time.monotonic() < end and _alive(loop_pid):
            time.sleep(0.05)
        assert not _alive(loop_pid)
        time.sleep(0.1)
        last_rpdos_disable(listener)
    finally:
        listener.close()
        sim.close()


def test_a_closed_stdout_is_a_safe_stop_with_exit_5(tmp_path):
    """``pumhil run ... | head -3``: the reader goes away, the run stops safely."""
    run = Proc(tmp_path / "run", *LONG)
    run.read_until("loop pid")
    experiment_started(run.out)
    run.p.stdout.close()  # the next progress line fails with EPIPE
    code, err = run.wait()
    assert code == 5, err
    m = check_safe_stop(run, "host_failure")
    assert "stdout" in m["stop_reason"] and "Broken pipe" in m["stop_reason"]
    assert "Traceback" not in err
    assert err.count("\n") <= 3, err


def test_dev_full_as_stdout_stops_before_anything_moves(tmp_path):
    """Its first line (the simulator's pid) fails: the loop is never started."""
    with open("/dev/full", "w") as full:
        run = Proc(tmp_path / "run", *LONG, "--duration", "3", stdout=full)
        code, err = run.wait()
    assert code == 5, err
    m = run.metrics()
    assert m["stop"]["reason"] == "host_failure" and m["exit_code"] == 5
    assert "No space left" in m["stop_reason"]
    assert not (run.out / "records.csv").exists()  # no loop, no cycle, no RPDO
    assert "Traceback" not in err and "No space left" in err


def test_a_full_disk_is_a_safe_stop_with_one_clear_line(small_disk):
    """In lockstep: what is tested is the writer's failure, not this machine's real time."""
    run = Proc(small_disk / "run", *LONG)
    run.read_until("loop pid")
    code, err = run.wait()
    assert code == 5, err
    assert "Traceback" not in err
    assert "No space left on device" in err
    assert "records.csv" in err
    last_rpdos_disable(run.listener)


def test_an_error_in_the_parent_stops_the_loop_first(tmp_path, monkeypatch):
    """Any exception in pumhil run's own supervision: the loop is asked to stop and its stop
    sequence runs (no SIGKILL of a loop that commands), the reason is recorded."""
    import argparse

    from pumhil.ops import run as run_mod
    from pumhil.ops import writer

    real_check = writer.RecordWriter.check

    def failing_check(self):
        if self.ring.written > 1500:  # 1.5 s of cycles: the experiment is running
            raise RuntimeError("a bug in the parent")
        return real_check(self)

    monkeypatch.setattr(writer.RecordWriter, "check", failing_check)
    args = argparse.Namespace(stage=None, overrides=[], experiment=_LONG[0],
                              controller="asmc", sim=True, lockstep=True, duration=None,
                              out=str(tmp_path / "run"), no_dashboard=True, quiet=True,
                              sim_fault=[], sim_faults=None, host_fault=[])
    plan = run_mod.prepare(args)
    code = run_mod.execute(plan)
    assert code == 5
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert m["stop"]["reason"] == "host_failure" and m["drives_disabled_confirmed"] is True
    assert "a bug in the parent" in m["stop_reason"]
    assert "Traceback" in (tmp_path / "run" / "run.log").read_text()  # the full text, there


# ---------------------------------------------------------------------------- run folders


def test_two_runs_never_share_a_folder(tmp_path):
    out = tmp_path / "same"
    procs = [subprocess.Popen([sys.executable, "-m", "pumhil", "run", *LONG, "--duration", "0.2",
                               "--out", str(out)], cwd=ROOT, env=env(), stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [p.communicate(timeout=60) + (p.returncode,) for p in procs]
    codes = sorted(r[2] for r in results)
    assert codes == [0, 2], results
    refused = next(r for r in results if r[2] == 2)
    assert "--out" in refused[1] and str(out) in refused[1]


def test_default_folder_names_are_unique(tmp_path):
    from pumhil.ops.run import claim_run_folder

    base = tmp_path / "runs" / "20261216T000000Z-circle-10hz-asmc"
    got: list[Path] = []

    def claim():
        got.append(claim_run_folder(base, default=True))

    threads = [threading.Thread(target=claim) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(set(got)) == 8
    assert all((p / "config.yaml").exists() for p in got)


def test_an_empty_folder_given_is_claimed_once(tmp_path):
    from pumhil.config.schema import ConfigError
    from pumhil.ops.run import claim_run_folder

    out = tmp_path / "mine"
    out.mkdir()
    assert claim_run_folder(out, default=False) == out
    with pytest.raises(ConfigError, match="never overwritten or shared"):
        claim_run_folder(out, default=False)


# ---------------------------------------------------------------------------- the bus


def _send_frames(port: int, can_id: int, rate_hz: float, duration_s: float) -> int:
    """Another client on the bus sending ``can_id`` at ``rate_hz`` (8 data bytes)."""
    import can

    bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0",
                  tcp_tune=True)
    msg = can.Message(arbitration_id=can_id, data=bytes(8), is_extended_id=False)
    n, t = 0, time.monotonic()
    end = t + duration_s
    try:
        while time.monotonic() < end:
            bus.send(msg)
            n += 1
            t += 1.0 / rate_hz
            while time.monotonic() < t:
                pass
    except (can.CanError, OSError):
        pass  # the run ended and its simulator closed the bus
    finally:
        bus.shutdown()
    return n


def _port(run: Proc) -> int:
    return int(re.search(r"port=(\d+)", "".join(run.lines)).group(1))


def test_a_second_master_is_a_safety_stop(tmp_path):
    run = Proc(tmp_path / "run", *LONG)
    run.read_until("loop pid")
    experiment_started(run.out)
    _send_frames(_port(run), 0x201, 100.0, 0.05)  # RPDO1 of X, not pumhil's
    code, err = run.wait()
    assert code == 3, err
    m = check_safe_stop(run, "second_master")
    assert "0x201" in m["stop_reason"]
    assert m["bus"]["foreign_own_id_frames"] >= 1


def test_a_flood_is_counted_and_an_overload_stops_the_run(tmp_path):
    """A babbling node (the simulator's flood fault: id 0x001 at 4 kHz of simulated time,
    135 worst-case bits each, 54 %) on top of the cycle's 52.6 %: the load measured from the
    traffic passes safety.bus_load_limit (90 %), a warning, then a stop after
    safety.bus_load_time_s. In lockstep the flood is exact, whatever this machine's speed."""
    run = Proc(tmp_path / "run", *LONG, "--sim-fault", "flood:at=3,id=0x001,hz=4000")
    run.read_until("loop pid")
    code, err = run.wait()
    assert code == 4, err
    m = check_safe_stop(run, "bus_overload")
    # 50-cycle windows over 0.2 s: the stop comes 0.2-0.3 s into the flood
    n = m["bus"]["other_ids"]["0x001"]
    assert 0.2 * 4000 <= n <= 0.35 * 4000, n
    assert any("bus load" in e and "warning" in e for e in m["events"])


def test_the_bus_figures_come_from_the_traffic(tmp_path):
    run = Proc(tmp_path / "run", "circle-10hz", "--sim", "--lockstep", "--duration", "1",
               "--no-dashboard", "--no-report")
    run.read_until("loop pid")
    code, err = run.wait()
    assert code == 0, err
    bus = run.metrics()["bus"]
    frames = run.listener.frames
    # the listener joined after the first frames: the host's count is at least what it saw
    assert bus["frames_sent"] + bus["frames_received"] >= 0.95 * len(frames)
    from pumhil.protocol.timing import frame_bits

    seen_bits = sum(int(frame_bits(len(d))) for _, _, d in frames)
    cycles = run.metrics()["timing"]["cycles"]
    assert bus["load_measured"] == pytest.approx(seen_bits / (1e6 * cycles * 1e-3), rel=0.05)
    assert bus["foreign_own_id_frames"] == 0
