"""``pumhil run`` end to end: real processes over the userspace socketcand bus."""

from __future__ import annotations

import json
import os
import signal
import struct
import subprocess
import sys
import time

import pytest
from procs import (
    REALTIME_TOLERANT,
    STALL_SIGNS,
    Listener,
    RunEndedEarly,
    SimServer,
    pumhil,
    retry_if_the_machine_stalls,
    wait_for_line,
)

pytestmark = [pytest.mark.timeout(90), pytest.mark.process, pytest.mark.usefixtures("no_leftover_processes")]

RUN_FILES = {"records.csv", "metrics.json", "trace.log", "config.yaml", "summary.txt"}
HOST_IDS = {0x000, 0x080, 0x201, 0x202}  # NMT, SYNC, RPDO1 x/y: what the host sends
TOLERANT = REALTIME_TOLERANT  # real-time runs in tests that are not about timing


def run(*args, timeout=60):
    p = pumhil("run", *args)
    out, err = p.communicate(timeout=timeout)
    return p.returncode, out, err


def metrics(folder):
    return json.loads((folder / "metrics.json").read_text())


def test_full_short_lockstep_run_leaves_a_complete_folder(tmp_path):
    out = tmp_path / "run"
    code, stdout, err = run("configs/experiments/circle-10hz.yaml", "--controller", "asmc", "--sim",
                            "--lockstep", "--duration", "1.0", "--no-dashboard", "--out", str(out))
    assert code == 0, err
    assert RUN_FILES <= {p.name for p in out.iterdir()}
    m = metrics(out)
    for key in ("x", "y", "ae_um", "timing", "bus", "records", "status", "stop_reason", "exit_code"):
        assert key in m
    assert set(m["x"]) == {"rms_um", "max_um"}
    assert set(m["timing"]["lateness_us"]) == {"p50", "p99", "p99_9", "max"}
    assert {"p50", "p99"} <= set(m["timing"]["host_us"])
    assert {"frames_sent", "frames_received", "errors", "load_estimate"} <= set(m["bus"])
    assert m["status"] == "ok" and m["exit_code"] == 0 and m["stop_reason"] is None
    lines = (out / "records.csv").read_text().splitlines()
    assert len(lines) - 1 == m["timing"]["cycles"] == m["records"]["written"]
    assert m["records"]["dropped"] == 0
    assert m["timing"]["experiment_cycles"] == 1000  # --duration 1.0 at 1 kHz
    header = lines[0].split(",")
    assert "tel_sigma_x_mm_s" in header and "t_tpdo_y_ns" in header
    trace = (out / "trace.log").read_text().splitlines()
    assert len(trace) > 3 * m["timing"]["cycles"]  # SYNC + 2 TPDO + 2 RPDO per cycle
    assert any(" 080#" in t for t in trace) and any(" 181#" in t for t in trace)
    assert "status: ok" in (out / "summary.txt").read_text()
    assert "status: ok" in stdout


def test_bad_inputs_exit_2_and_no_frame_reaches_the_bus(tmp_path):
    sim = SimServer()
    lis = Listener(sim.port)
    try:
        bad = tmp_path / "fast.yaml"
        bad.write_text("duration_s: 1\ntrajectory: {kind: circle, amplitude_mm: 1, frequency_hz: 30}\n"
                       "evaluation: {start_s: 0.5}\n")
        cases = [
            ("circle-10hz", "--set", "limits.soft_stroke_mm=wide"),       # not a number
            ("circle-10hz", "--set", "limits.soft_strok_mm=9"),           # a typo
            ("circle-10hz", "--set", "loop.spin_s=0.002"),                # longer than the period
            (str(bad),),                                                  # trajectory beyond limits
            ("no-such-experiment",),
        ]
        for case in cases:
            code, _, err = run(*case, "--out", str(tmp_path / "x"), *sim.bus_args())
            assert code == 2, (case, err)
            assert "error" in err
        code, _, err = run("circle-10hz", "--lockstep", *sim.bus_args())
        assert code == 2 and "--sim" in err
        time.sleep(0.3)
        assert not (lis.ids() & HOST_IDS), lis.ids()
        assert lis.ids() & {0x701, 0x702}  # the listener did hear the drives' heartbeats
        assert not (tmp_path / "x").exists() or not any((tmp_path / "x").iterdir())
    finally:
        lis.close()
        sim.close()


@pytest.mark.parametrize("sets, reasons", [
    # the trajectory peaks at x = 2.0 mm: within the soft stroke, the stage is not
    (["limits.soft_stroke_mm=2.00045", "limits.braking_mm_s2=1000000000.0"], {"soft_limit"}),
    (["limits.soft_stroke_mm=2.0005"], {"stopping_distance"}),
    (["limits.following_error_mm=0.004"], {"following_error"}),
])
def test_safety_trips_across_processes_exit_3(tmp_path, sets, reasons):
    out = tmp_path / "run"
    args = ["circle-10hz", "--sim", "--lockstep", "--no-dashboard", "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    code, _, err = run(*args)
    assert code == 3, err
    m = metrics(out)
    assert m["status"] == "fault" and m["exit_code"] == 3
    assert m["stop"]["reason"] in reasons, m["stop_reason"]
    assert m["stop_reason"] in err
    assert RUN_FILES <= {p.name for p in out.iterdir()}
    # commands zero from the tripping cycle on, the drives told to disable
    from pumhil.ops.recorder import load_records

    cols, d = load_records(out / "records.csv")
    c = {n: i for i, n in enumerate(cols)}
    tripped = d[d[:, c["safety"]] != 0]
    assert len(tripped) and (tripped[:, c["u_x_v"]] == 0).all() and (tripped[:, c["cw_x"]] == 0).all()


def _rpdos(frames, node):
    return [(t, *struct.unpack("<Hh", data)) for t, cid, data in frames if cid == 0x200 + node]


def _statuswords(frames, node):
    return [(t, struct.unpack("<iHH", data)[1]) for t, cid, data in frames if cid == 0x180 + node]


@pytest.mark.parametrize("how", ["ctrl-c", "sigterm"])
@retry_if_the_machine_stalls()
def test_operator_stop_disables_the_drives_and_exits_130(tmp_path, how):
    """ctrl-c: SIGINT to the process group, as a terminal does, on a bus the test owns.
    sigterm: to pumhil only (it forwards to the loop), with --sim: the simulator must go too."""
    out = tmp_path / "run"
    sim = None
    if how == "ctrl-c":
        sim = SimServer()
        port = sim.port
        p = pumhil("run", "circle-10hz", "--no-dashboard", "--out", str(out), *TOLERANT,
                   *sim.bus_args(), start_new_session=True)
    else:
        p = pumhil("run", "circle-10hz", "--sim", "--no-dashboard", "--out", str(out), *TOLERANT)
        port = int(wait_for_line(p, "python-can:").split("port=")[1].split()[0])
    lis = Listener(port)
    try:
        wait_for_line(p, "experiment t=")
        snap = _read_snapshot(out, min_cycle=400, proc=p)  # well into the experiment
        t_sig = time.monotonic_ns()
        if how == "ctrl-c":
            os.killpg(p.pid, signal.SIGINT)
        else:
            p.send_signal(signal.SIGTERM)
        stdout, err = p.communicate(timeout=30)
        assert p.returncode == 130, err
        time.sleep(0.1)
        frames = list(lis.frames)
    finally:
        lis.close()
        if sim is not None:
            sim.close()
    # the snapshot hook: another process read the loop's state while it ran
    assert snap["phase"] == 2 and snap["safety"] == 0 and abs(snap["err_x_um"]) < 200
    assert snap["nmt_x"] == snap["nmt_y"] == 0x05            # operational, by heartbeat
    assert snap["frames_sent"] > 3 * 300 and snap["frames_received"] > 2 * 300  # >= 0.3 s of cycles
    # when the disable went out, by the loop's own clock (the machine's monotonic clock, as
    # t_sig): a listener's frames arrive in batches, its stamps are late by up to one
    from pumhil.ops.recorder import load_records

    cols, d = load_records(out / "records.csv")
    c = {n: i for i, n in enumerate(cols)}
    off = d[(d[:, c["cw_x"]] == 0) & (d[:, c["t_rpdo_ns"]] > t_sig)]
    assert len(off), "no disable after the signal"
    assert off[0, c["t_rpdo_ns"]] - t_sig < 20e6  # (signal delivery + one or two periods)
    for node in (1, 2):
        rp = _rpdos(frames, node)
        assert rp[-1][1:] == (0x0000, 0), rp[-3:]  # last RPDO: disable voltage, 0 mV
        i_off = max(i for i, (_, cw, mv) in enumerate(rp) if cw != 0) + 1
        first_disable = rp[i_off][0]
        sw_after = [sw for t, sw in _statuswords(frames, node) if t >= first_disable]
        assert any(sw & 0x4F == 0x40 for sw in sw_after), [hex(s) for s in sw_after]  # disabled
    m = metrics(out)
    assert m["status"] == "stopped" and m["exit_code"] == 130 and m["stop"]["reason"] == "operator"
    assert m["drives_disabled_confirmed"] is True
    assert RUN_FILES <= {p.name for p in out.iterdir()}
    lines = (out / "records.csv").read_text().splitlines()
    assert len(lines) - 1 == m["records"]["written"] == m["timing"]["cycles"]


def _read_snapshot(folder, min_cycle: int = 0, proc: subprocess.Popen | None = None):
    """The latest snapshot, once the loop has run ``min_cycle`` cycles. A run that ``proc``
    ended before that on a stall of the machine is :class:`RunEndedEarly`."""
    from pumhil.rt.snapshot import SnapshotReader

    name = json.loads((folder / "snapshot.json").read_text())["shm"]
    reader = SnapshotReader(name)
    try:
        end = time.monotonic() + 10
        while time.monotonic() < end:
            s = reader.latest()
            if s is not None and s["cycle"] >= min_cycle:
                return s
            if proc is not None and proc.poll() is not None:
                _, err = proc.communicate(timeout=30)
                if proc.returncode in (3, 4) and any(x in err for x in STALL_SIGNS):
                    raise RunEndedEarly(f"the run ended at cycle {s and s['cycle']}: {err}")
                raise AssertionError(f"the run ended (exit {proc.returncode}) before cycle "
                                     f"{min_cycle}: {err}")
            time.sleep(0.02)
    finally:
        reader.close()
    raise AssertionError("no snapshot")


@retry_if_the_machine_stalls()
def test_a_stalled_loop_counts_one_overrun_and_does_not_catch_up_in_a_burst(tmp_path):
    sim = SimServer()
    out = tmp_path / "run"
    try:
        p = pumhil("run", "circle-10hz", "--duration", "2.5", "--no-dashboard", "--out", str(out),
                   *TOLERANT, "--set", "safety.late_threshold_s=0.0002", *sim.bus_args())
        loop_pid = int(wait_for_line(p, "loop pid").split("loop pid ")[1].split(",")[0])
        wait_for_line(p, "experiment t=")
        os.kill(loop_pid, signal.SIGSTOP)  # a ~1.5 ms stall: well under the drives' 5 ms
        t_stop = time.monotonic_ns()      # watchdog (a longer one trips it: EMCY 0x8250)
        time.sleep(0.0015)
        os.kill(loop_pid, signal.SIGCONT)
        _, err = p.communicate(timeout=30)
    finally:
        sim.close()
    m = metrics(out)
    if p.returncode == 4 and m["stop"]["reason"] in ("missing_samples", "heartbeat_loss"):
        raise RunEndedEarly(f"the simulator went silent during the run: {m['stop_reason']}")
    if p.returncode != 0:
        # the stall (with this machine's jitter on top) reached the drives' 5 ms command
        # watchdog: stopping on it is the right outcome; the accounting below must hold anyway
        assert p.returncode == 3 and "0x8250" in m["stop_reason"], err
    from pumhil.ops.recorder import load_records

    cols, d = load_records(out / "records.csv")
    c = {n: i for i, n in enumerate(cols)}
    sync = d[:, c["t_sync_ns"]]
    late = d[:, c["overrun"]] == 1
    after = (sync > t_stop - 2e6) & (sync < t_stop + 50e6)  # (the stop may hit after a SYNC)
    assert late[after].sum() >= 1                        # the stalled cycle is counted ...
    gaps = (sync[1:] - sync[:-1])[after[1:]]
    # ... and never followed by a burst: the next deadline is the next point of the 1 ms grid,
    # so at most one gap is short (a catch-up would send the missed cycles back to back)
    short = gaps < 0.8e6
    assert short.sum() <= 1, gaps[:5]
    assert gaps.max() < 5e6
    assert m["timing"]["overruns"] >= 1


@retry_if_the_machine_stalls()
def test_a_frozen_simulator_is_missing_samples_exit_4(tmp_path):
    sim = SimServer()
    out = tmp_path / "run"
    try:
        p = pumhil("run", "circle-10hz", "--no-dashboard", "--out", str(out), *TOLERANT,
                   *sim.bus_args())
        wait_for_line(p, "experiment t=")
        os.kill(sim.proc.pid, signal.SIGSTOP)  # alive, connection open, but silent
        _, err = p.communicate(timeout=30)
        os.kill(sim.proc.pid, signal.SIGCONT)
    finally:
        sim.close()
    assert p.returncode == 4, err
    m = metrics(out)
    # TOLERANT's safety.missing_samples_limit
    assert m["stop"]["reason"] == "missing_samples" and "4 consecutive" in m["stop"]["text"]


@retry_if_the_machine_stalls()
def test_killing_the_simulator_is_detected_within_50_ms_exit_4(tmp_path):
    sim = SimServer()
    out = tmp_path / "run"
    try:
        p = pumhil("run", "circle-10hz", "--no-dashboard", "--out", str(out), *TOLERANT,
                   *sim.bus_args())
        wait_for_line(p, "experiment t=")
        t_kill = sim.kill()
        _, err = p.communicate(timeout=30)
    finally:
        sim.close()
    assert p.returncode == 4, err
    m = metrics(out)
    assert m["status"] == "fault" and m["stop"]["reason"] == "bus_lost"
    detected_ms = (m["stop"]["t_ns"] - t_kill) / 1e6
    assert 0 <= detected_ms < 50, detected_ms
    assert RUN_FILES <= {p.name for p in out.iterdir()}


def test_silence_then_a_closed_connection_is_a_lost_bus(tmp_path):
    # lockstep: the TPDOs stop at SYNC 1001, the connection closes at SYNC 1011, inside the
    # stop's disable wait (20 ms): what a killed peer does where its kernel closes late
    out = tmp_path / "run"
    code, _, err = run("circle-10hz", "--sim", "--lockstep", "--no-dashboard", "--out", str(out),
                       "--sim-fault", "drop:frame=tpdo,at=1.0,for=0.1",
                       "--sim-fault", "disconnect:at=1.01")
    assert code == 4, err
    stop = metrics(out)["stop"]
    assert stop["reason"] == "bus_lost" and stop["first_seen_as"] == "missing_samples", stop
    assert "closed" in stop["text"] and "(seen first as x: no TPDO for 3 consecutive" in stop["text"]
    assert "bus_lost" in err


def test_a_missing_node_is_named_and_exits_4(tmp_path):
    sim = SimServer()
    lis = Listener(sim.port)
    try:
        code, _, err = run("circle-10hz", "--set", "axes.y.node_id=5", "--set",
                           "safety.heartbeat_timeout_s=0.3", "--out", str(tmp_path / "run"),
                           *sim.bus_args())
        time.sleep(0.1)
    finally:
        lis.close()
        sim.close()
    assert code == 4, err
    assert "node 5 (axis y)" in err
    assert not (lis.ids() & {0x080, 0x201, 0x202})  # nothing was started or moved


@retry_if_the_machine_stalls()
def test_sigkill_of_pumhil_takes_the_simulator_and_the_loop_down(tmp_path):
    from procs import watched_pids

    before = watched_pids()
    p = pumhil("run", "circle-10hz", "--sim", "--no-dashboard", "--out", str(tmp_path / "run"),
               *TOLERANT)
    wait_for_line(p, "experiment t=")
    children = watched_pids() - before
    assert len(children) >= 2  # the simulator and the loop process
    p.kill()
    p.wait(10)
    p.stdout.close()
    p.stderr.close()
    end = time.monotonic() + 5
    while time.monotonic() < end and watched_pids() & children:
        time.sleep(0.05)
    assert not watched_pids() & children


def test_pumhil_sim_execs_the_simulator():
    proc = subprocess.run([sys.executable, "-m", "pumhil", "sim", "--help"], capture_output=True,
                          text=True, timeout=30)
    assert proc.returncode == 0 and "python -m firmware_sim" in proc.stdout


# ------------------------------------------------------------------------------------------
# where the bus comes from without --sim (no processes)
# ------------------------------------------------------------------------------------------


def _args(**kw):
    import argparse

    return argparse.Namespace(**kw)


def test_bus_from_python_can_env_then_config_then_command_line(monkeypatch):
    from pumhil.config import load_stage
    from pumhil.config.schema import ConfigError
    from pumhil.ops.run import resolve_bus_kwargs

    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    stage = load_stage()  # bus.interface/channel null, bitrate 1000000
    kw = resolve_bus_kwargs(stage, _args())
    assert kw["interface"] == "virtual" and kw["channel"] == "from-env" and kw["bitrate"] == 1000000
    stage = load_stage(overrides=["bus.channel=from-config", "bus.kwargs.receive_own_messages=false"])
    kw = resolve_bus_kwargs(stage, _args())
    assert kw["channel"] == "from-config" and kw["receive_own_messages"] is False
    kw = resolve_bus_kwargs(stage, _args(channel="from-cli", bitrate=500000,
                                         bus_kwargs={"receive_own_messages": True}))
    assert kw["channel"] == "from-cli" and kw["bitrate"] == 500000 and kw["receive_own_messages"]
    monkeypatch.delenv("CAN_INTERFACE")
    monkeypatch.setattr("can.util.load_file_config", lambda *a, **k: {})
    with pytest.raises(ConfigError, match="no CAN interface configured"):
        resolve_bus_kwargs(load_stage(), _args())
    with pytest.raises(ConfigError, match="needs host, port"):
        resolve_bus_kwargs(load_stage(), _args(interface="socketcand", channel="vcan0"))
