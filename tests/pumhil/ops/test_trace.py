"""trace.log holds every frame of a run: ``pumhil run --sim`` (real processes), lockstep and
real time, its trace counted by id against records.csv and against the simulator's own
counters (the ``firmware_sim stats`` line in sim.log), and the lockstep heartbeats counted in
SYNCs."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from procs import ROOT, FakeSocketcand, env

pytestmark = pytest.mark.usefixtures("no_leftover_processes")

X, Y = 1, 2                  # the drives' node ids (configs/stage.yaml)
HEARTBEAT_SYNCS = 100        # 100 ms heartbeats at 1 kHz


def circle_10hz(folder: Path, duration_s: float) -> Path:
    """configs/experiments/circle-10hz.yaml (4 s), lasting ``duration_s`` instead."""
    text = (ROOT / "configs" / "experiments" / "circle-10hz.yaml").read_text()
    assert "duration_s: 4.0" in text
    path = folder / f"circle-10hz-{duration_s:g}s.yaml"
    path.write_text(text.replace("duration_s: 4.0", f"duration_s: {duration_s}"))
    return path


def pumhil_run(out: Path, duration_s: float, timeout_s: float, *flags: str) -> tuple[int, str]:
    """``pumhil run --sim`` of the 10 Hz circle for ``duration_s``: its exit code and output."""
    experiment = circle_10hz(out.parent, duration_s) if duration_s > 4 else "circle-10hz"
    p = subprocess.run([sys.executable, "-m", "pumhil", "run", str(experiment), "--sim",
                        *flags, "--duration", str(duration_s), "--no-dashboard", "--no-report",
                        "--out", str(out)], cwd=ROOT, env=env(), capture_output=True, text=True,
                       timeout=timeout_s, check=False)
    assert "trace.log" not in p.stderr, p.stderr  # no warning that it is incomplete
    return p.returncode, p.stdout + p.stderr


def trace_frames(path: Path) -> list[tuple[int, str]]:
    """``(id, data hex)`` of every line of a candump log."""
    out = []
    for line in path.read_text().splitlines():
        cid, data = line.split()[2].split("#")
        out.append((int(cid, 16), data))
    return out


def sim_stats(out: Path) -> dict:
    line = [x for x in (out / "sim.log").read_text().splitlines()
            if x.startswith("firmware_sim stats: ")][-1]
    return json.loads(line.split(": ", 1)[1])


def records(out: Path) -> dict[str, np.ndarray]:
    with open(out / "records.csv") as f:
        names = f.readline().strip().split(",")
    data = np.loadtxt(out / "records.csv", delimiter=",", skiprows=1, ndmin=2)
    return {n: data[:, i] for i, n in enumerate(names)}


def check_every_frame(out: Path, lockstep: bool) -> None:
    frames = trace_frames(out / "trace.log")
    ids = Counter(cid for cid, _ in frames)
    rec = records(out)
    stats = sim_stats(out)
    bus, stage, nodes = stats["bus"], stats["stage"], stats["stage"]["nodes"]
    cycles = len(rec["cycle"])
    missing = rec["missing"].astype(int)
    # one SYNC per cycle, a TPDO per axis where the cycle has it, both RPDOs of each cycle
    assert ids[0x080] == cycles == stage["syncs"]
    for node, axis, bit in ((X, "x", 1), (Y, "y", 2)):
        assert ids[0x180 + node] == nodes[axis]["tpdo"]
        if lockstep:  # in real time a TPDO may come after its cycle's window (late)
            assert ids[0x180 + node] == np.sum(missing & bit == 0)
        assert ids[0x200 + node] == nodes[axis]["rpdo"] == np.sum(rec["t_rpdo_ns"] != 0)
    # The hub handed the trace every frame it queued for it, but the heartbeats that
    # followed the trace's stop (real time: the drives' wall clock runs on)...
    [trace_client] = [c for c in bus["client_log"] if c["frames_in"] == 0]
    after = trace_client["frames_out"] - len(frames)
    assert after == 0 if lockstep else 0 <= after <= 4
    # ... and it missed nothing but the drives' boot-up and heartbeats before it connected.
    hb_sent = sum(nodes[a]["heartbeat"] + nodes[a]["boot"] for a in "xy")
    hb_traced = ids[0x700 + X] + ids[0x700 + Y]
    early = bus["frames"] - trace_client["frames_out"]
    assert early == hb_sent - hb_traced - after
    assert early >= 2  # the boot-ups at least; how many heartbeats depends on this machine


def check_heartbeats_count_syncs(out: Path) -> None:
    """After the first SYNC each drive's heartbeat comes every HEARTBEAT_SYNCS SYNCs exactly,
    right after the cycle's TPDOs."""
    frames = trace_frames(out / "trace.log")
    syncs = 0
    beats: dict[int, list[int]] = {X: [], Y: []}
    for i, (cid, _) in enumerate(frames):
        if cid == 0x000 and syncs:
            break  # the host's NMT stop: its run is over, the heartbeat is the wall clock's again
        if cid == 0x080:
            syncs += 1
        elif cid in (0x700 + X, 0x700 + Y) and syncs:
            beats[cid - 0x700].append(syncs)
            assert frames[i - 1][0] in (0x180 + Y, 0x700 + X), frames[i - 3:i + 1]
    due = list(range(1 + HEARTBEAT_SYNCS, syncs + 1, HEARTBEAT_SYNCS))
    assert beats[X] == beats[Y] == due


@pytest.mark.timeout(240)
def test_a_30_s_lockstep_trace_holds_every_frame(tmp_path):
    code, output = pumhil_run(tmp_path / "run", 30, 220, "--lockstep")
    assert code == 0, output
    check_every_frame(tmp_path / "run", lockstep=True)
    check_heartbeats_count_syncs(tmp_path / "run")


@pytest.mark.timeout(120)
def test_a_real_time_trace_holds_every_frame(tmp_path):
    # However the run ends (a stall of this shared machine may stop it: missing samples,
    # the drives' command watchdog), the trace is whole.
    code, output = pumhil_run(tmp_path / "run", 3, 100)
    assert code in (0, 3, 4), output
    check_every_frame(tmp_path / "run", lockstep=False)


# ---------------------------------------------------------------------------- the logger alone

FRAMES = (b"< frame 181 1702490000.123456 0100000037020000 >< frame 080 1702490000.123500  >"
          b"< frame 12345678 1702490000.200000 ff >")


def test_the_lines_are_what_python_can_s_logger_writes(tmp_path):
    import can

    server = FakeSocketcand(FRAMES, echo=True)
    from pumhil.ops.recorder import TraceLogger

    trace = TraceLogger(server.kwargs(), tmp_path / "trace.log")
    trace.stop()
    ours = (tmp_path / "trace.log").read_text()
    with can.Logger(str(tmp_path / "python-can.log")) as writer:
        for m in can.LogReader(tmp_path / "trace.log"):
            writer.on_message_received(m)
    assert ours == (tmp_path / "python-can.log").read_text()
    assert [m.arbitration_id for m in can.LogReader(tmp_path / "trace.log")] == \
        [0x181, 0x080, 0x12345678]
    assert trace.frames == 3


def test_a_bus_that_never_answers_the_echo_is_a_warning_not_a_hang(tmp_path, monkeypatch):
    import time

    from pumhil.ops import recorder

    monkeypatch.setattr(recorder, "TRACE_STALL_S", 0.3)
    server = FakeSocketcand(FRAMES, echo=False)
    trace = recorder.TraceLogger(server.kwargs(), tmp_path / "trace.log")
    t0 = time.monotonic()
    with pytest.raises(recorder.TraceIncomplete, match="3 frames written"):
        trace.stop()
    assert time.monotonic() - t0 < 2
    assert len((tmp_path / "trace.log").read_text().splitlines()) == 3


def test_on_other_buses_python_can_writes_the_trace_and_stop_drains(tmp_path):
    import can

    from pumhil.ops.recorder import TraceLogger

    trace = TraceLogger({"interface": "virtual", "channel": "trace-test"}, tmp_path / "t.log")
    with can.Bus(interface="virtual", channel="trace-test") as node:
        for i in range(500):
            node.send(can.Message(arbitration_id=0x181, data=[i % 256] * 8,
                                  is_extended_id=False))
        trace.stop()                         # quiet after the burst: complete
    assert [m.data[0] for m in can.LogReader(tmp_path / "t.log")] == [i % 256 for i in range(500)]
