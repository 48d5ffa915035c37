"""The loop: lockstep over the bus against the in-process simulation, and its building blocks."""

from __future__ import annotations

import dataclasses
import json
import struct
import time

import can
import pytest
from procs import pumhil

from pumhil.config import load_experiment, load_stage
from pumhil.offline.compare import BusLockstep, simulate
from pumhil.ops.run import lockstep_latency_s
from pumhil.rt.drives import Drives
from pumhil.rt.loop import min_jerk

# ------------------------------------------------------------------------------------------
# lockstep over the bus == compare.simulate with the bus's latency
# ------------------------------------------------------------------------------------------


def lockstep_run(tmp_path, experiment: str, controller: str, sets: tuple[str, ...] = ()) -> dict:
    out = tmp_path / f"{experiment}-{controller}"
    p = pumhil("run", experiment, "--controller", controller, "--sim", "--lockstep",
               "--no-dashboard", "--out", str(out), *(a for s in sets for a in ("--set", s)))
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    return json.loads((out / "metrics.json").read_text())


def bus_model(stage) -> BusLockstep:
    lat = lockstep_latency_s(stage)
    return BusLockstep(latency_us=(round(lat[0] * 1e6), round(lat[1] * 1e6)))


_TWO_NODES = ("drives.profile=cia401+cia406", "drives.x.encoder_node_id=3", "drives.y.encoder_node_id=4")


@pytest.mark.timeout(120)
@pytest.mark.usefixtures("no_leftover_processes")
@pytest.mark.parametrize("experiment, sets, lat_us", [
    ("circle-10hz", (), (565, 660)),        # the bridge: 2 x 135 + 200 + 95 (+ 95) us
    ("triangle-2hz", (), (565, 660)),       # triangle: a lead-in
    # cia402: 6-byte TPDOs (115 bits), 4-byte RPDOs: 2 x 115 + 200 + 95 (+ 95)
    ("circle-10hz", ("drives.profile=cia402",), (525, 620)),
    # CiA 406 encoders on nodes 3 and 4 (4-byte TPDOs, 95 bits), CiA 401 outputs on 1 and 2
    # (2-byte RPDOs, 75 bits, 0x7FFF = 10 V): 2 x 95 + 200 + 75 (+ 75)
    ("triangle-2hz", _TWO_NODES, (465, 540)),
])
def test_lockstep_bus_run_gives_the_metrics_of_compare(tmp_path, experiment, sets, lat_us):
    stage = load_stage(None, list(sets))
    exp = load_experiment(experiment, stage.limits)
    lat_x, lat_y = lockstep_latency_s(stage)
    assert (round(lat_x * 1e6), round(lat_y * 1e6)) == lat_us  # the profile's frames at 1 Mbit/s
    bus = lockstep_run(tmp_path, experiment, "asmc", sets)
    model = BusLockstep.for_stage(stage)
    assert model.latency_us == lat_us
    if not sets:
        assert model == bus_model(stage)  # the bridge: 1 mV steps, its own latency
    ref = simulate(exp, "asmc", stage, bus=model).metrics
    for ax in ("x", "y"):
        for k in ("rms_um", "max_um"):
            assert bus[ax][k] == pytest.approx(ref[ax][k], rel=0.05), (ax, k)
    assert bus["ae_um"] == pytest.approx(ref["ae_um"], rel=0.05)
    # Stronger than the 5 %: the two paths see the same samples and compute the same commands,
    # cycle for cycle (start-up samples and lead-in included). If this fails but the 5 % holds,
    # the simulator's stepping changed (compare.BusLockstep mirrors it).
    assert bus["x"]["rms_um"] == pytest.approx(ref["x"]["rms_um"], rel=1e-9)
    assert bus["y"]["max_um"] == pytest.approx(ref["y"]["max_um"], rel=1e-9)
    assert bus["ae_um"] == pytest.approx(ref["ae_um"], rel=1e-9)
    assert bus["evaluation"]["n_samples"] == ref["n_samples"]
    if sets:
        # not the bridge's bus: with the bridge's frame lengths the model gives another run
        other = simulate(exp, "asmc", stage, bus=dataclasses.replace(model, latency_us=(565, 660))).metrics
        assert other["x"]["rms_um"] != pytest.approx(bus["x"]["rms_um"], rel=1e-3)
    # the stepping's speed: the cycles' simulated time over their wall time, which excludes
    # connecting and the heartbeat wait and so is shorter than the loop process's life
    t = bus["timing"]
    assert 0 < t["cycles_wall_s"] < t["wall_s"]
    assert t["lockstep_speed_x"] == pytest.approx(
        t["cycles"] * stage.loop.period_s / t["cycles_wall_s"], rel=1e-3)


# ------------------------------------------------------------------------------------------
# drives.py on python-can's in-process virtual bus (no simulator)
# ------------------------------------------------------------------------------------------


@pytest.fixture
def buses():
    ch = f"pumhil-test-{time.monotonic_ns()}"
    host = can.Bus(interface="virtual", channel=ch)
    drive = can.Bus(interface="virtual", channel=ch)
    yield host, drive
    host.shutdown()
    drive.shutdown()


def tx(bus, cid, data):
    bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))


def test_drives_receive_both_samples_and_route_emcy_and_heartbeat(buses):
    host, drive = buses
    d = Drives(host, (3, 7))
    emcys, hbs = [], []
    d.on_emcy = lambda t, axis, code, reg, detail: emcys.append((axis, code, reg, detail))
    d.on_heartbeat = lambda t, axis, state: hbs.append((axis, state))
    tx(drive, 0x703, b"\x05")
    tx(drive, 0x087, struct.pack("<HBBi", 0x8250, 0x11, 7, 5000))
    tx(drive, 0x183, struct.pack("<iHH", -5, 0x0237, 64000))
    tx(drive, 0x187, struct.pack("<iHH", 2**31 - 1, 0x0237, 1000))
    assert d.receive_samples(time.monotonic_ns() + 200_000_000)
    assert d.fresh == [True, True]
    assert d.counts == [-5, 2**31 - 1] and d.sample_us == [64000, 1000]
    assert d.status == [0x0237, 0x0237]
    assert hbs == [(0, 5)] and emcys == [(1, 0x8250, 0x11, 5000)]


def test_drives_time_out_on_a_missing_tpdo_and_count_malformed_frames(buses):
    host, drive = buses
    d = Drives(host, (1, 2))
    tx(drive, 0x181, struct.pack("<iHH", 1, 0x0237, 10))
    tx(drive, 0x182, b"\x00" * 7)  # a TPDO of the wrong length
    t0 = time.monotonic_ns()
    assert not d.receive_samples(t0 + 20_000_000)
    assert d.fresh == [True, False] and d.malformed == 1
    assert 15e6 < time.monotonic_ns() - t0 < 500e6
    assert not d.closed()  # not a socketcand connection: never "closed"


def test_drives_send_sync_rpdos_x_first_and_nmt(buses):
    from pumhil.protocol.definitions import NmtCommand

    host, drive = buses
    d = Drives(host, (1, 2))
    d.send_sync(240)
    d.send_rpdos(0x000F, 1.2345, 0x000F, -10.5)
    d.send_nmt(NmtCommand.START, 2)
    got = [drive.recv(1.0) for _ in range(4)]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (0x080, bytes([240])),
        (0x201, struct.pack("<Hh", 0x000F, 1234)),   # 1 mV steps, round half to even
        (0x202, struct.pack("<Hh", 0x000F, -10000)),  # clamped to -10 V
        (0x000, bytes([0x01, 2])),
    ]
    assert d.frames_sent == 4


# ------------------------------------------------------------------------------------------
# the lead-in
# ------------------------------------------------------------------------------------------


def test_min_jerk_lead_in_starts_and_ends_at_rest():
    p0, p1, T = (0.3, -0.2), (0.0, 0.0), 0.5
    pos, vel, acc = min_jerk(p0, p1, 0.0, T)
    assert pos == p0 and vel == (0.0, 0.0) and acc == (0.0, 0.0)
    pos, vel, acc = min_jerk(p0, p1, T / 2, T)
    assert pos == pytest.approx((0.15, -0.1))
    assert vel[0] == pytest.approx(1.875 * (p1[0] - p0[0]) / T)  # the peak speed
    assert acc == pytest.approx((0.0, 0.0), abs=1e-12)
    assert min_jerk(p0, p1, T, T) == (p1, (0.0, 0.0), (0.0, 0.0))
    assert min_jerk(p0, p1, 2 * T, T)[0] == p1


# ------------------------------------------------------------------------------------------
# the loop against two fake drives (tests/pumhil/fakedrives.py: the protocol only)
# ------------------------------------------------------------------------------------------

import fakedrives  # noqa: E402

from pumhil.config import Experiment  # noqa: E402
from pumhil.config.schema import apply_overrides, build, read_yaml  # noqa: E402
from pumhil.rt.loop import LoopSpec, run_loop  # noqa: E402
from pumhil.rt.records import record_columns  # noqa: E402
from pumhil.rt.ring import ShmRing  # noqa: E402
from pumhil.rt.snapshot import FIELDS  # noqa: E402


def _fake_run(tmp_path, sets=(), duration_s=0.4, **knobs):
    """run_loop in this process against fakedrives; returns (result, fakes, rows)."""
    from pumhil.config import DEFAULT_STAGE, StageConfig, load_experiment

    stage = build(StageConfig, apply_overrides(StageConfig, read_yaml(DEFAULT_STAGE), [
        "loop.realtime=false", "loop.sample_timeout_s=0.0009", "loop.ramp_down_s=0.01",
        # overruns are not what these tests are about (a normal-priority test process is
        # late now and then)
        "safety.max_consecutive_overruns=100000", *sets],
        "test"), "test")
    exp_file = tmp_path / "tiny.yaml"
    exp_file.write_text(f"duration_s: {duration_s}\n" "trajectory: {kind: sine, axis: x, amplitude_mm: 0.01, "
                        "frequency_hz: 2, fade_in_s: 0.1}\nevaluation: {start_s: 0.0}\n")
    exp: Experiment = load_experiment(exp_file, stage.limits)
    ch = f"fake-{time.monotonic_ns()}"
    fakedrives.register()
    drives = fakedrives.configure(ch, **knobs)
    from pumhil.controllers.assembly import build_controller

    cols = record_columns(build_controller("pid", stage).telemetry_names())
    rec, snap = ShmRing.create(len(cols), 8192), ShmRing.create(len(FIELDS), 8)
    try:
        spec = LoopSpec(stage=stage, experiment=exp, controller="pid",
                        bus_kwargs={"interface": fakedrives.INTERFACE, "channel": ch},
                        record_ring=rec.name, snapshot_ring=snap.name)
        res = run_loop(spec, [None])
        rows = rec.pop_all()
    finally:
        rec.close()
        snap.close()
    return res, drives, rows


def _rpdos_by_sync(drives) -> dict[int, list]:
    out: dict[int, list] = {}
    for s, n, cw, mv in drives.rpdos:
        out.setdefault(s, []).append((n, cw, mv))
    return out


@pytest.mark.timeout(30)
def test_a_cycle_without_samples_sends_no_rpdo(tmp_path):
    res, drives, rows = _fake_run(tmp_path, drop_x=range(100, 102))  # 2 < missing_samples_limit
    assert res.exit_code == 0, res.stop
    by_sync = _rpdos_by_sync(drives)
    assert 100 not in by_sync and 101 not in by_sync     # blind: nothing sent, watchdog not fed
    assert [n for n, _, _ in by_sync[99]] == [1, 2] and [n for n, _, _ in by_sync[102]] == [1, 2]
    assert res.missing_cycles == 2


@pytest.mark.timeout(30)
def test_missing_samples_stop_the_run_and_disable_blind(tmp_path):
    res, drives, rows = _fake_run(tmp_path, drop_x=range(100, 10_000))
    assert res.exit_code == 4 and res.stop["reason"] == "missing_samples"
    by_sync = _rpdos_by_sync(drives)
    assert 100 not in by_sync and 101 not in by_sync     # the first two blind cycles: nothing
    assert by_sync[102] == [(1, 0x0000, 0), (2, 0x0000, 0)]  # the third trips: disable at once


@pytest.mark.timeout(30)
def test_heartbeat_loss_stops_the_run_exit_4(tmp_path):
    res, drives, rows = _fake_run(tmp_path, duration_s=1.5, heartbeats_until=50)
    assert res.exit_code == 4 and res.stop["reason"] == "heartbeat_loss"
    assert res.stop["t_ns"] - res.t_start_ns > 0.3e9


@pytest.mark.timeout(30)
def test_a_drive_fault_bit_stops_the_run_exit_3(tmp_path):
    res, drives, rows = _fake_run(tmp_path, fault_x_at=120)
    assert res.exit_code == 3 and res.stop["reason"] == "drive_fault" and res.stop["axis"] == "x"
    assert drives.rpdos[-1][2:] == (0x0000, 0)


@pytest.mark.timeout(30)
def test_an_emcy_stops_the_run_exit_3(tmp_path):
    res, drives, rows = _fake_run(tmp_path, emcy_y_at=120)
    assert res.exit_code == 3 and res.stop["reason"] == "emcy" and res.stop["axis"] == "y"
    assert "0x5000" in res.stop["text"]
    assert drives.rpdos[-1][2:] == (0x0000, 0)


# ------------------------------------------------------------------------------------------
# real-time set-up (in a child process: it changes the calling process)
# ------------------------------------------------------------------------------------------

_PROBE = """
import json, os, sys
from pumhil.rt.loop import setup_realtime
warnings = setup_realtime(80, None, True, fifo=sys.argv[1] == "fifo")
print(json.dumps({"policy": os.sched_getscheduler(0), "cpus": sorted(os.sched_getaffinity(0)),
                  "slack": int(open("/proc/self/timerslack_ns").read()), "warnings": warnings}))
"""


def _probe(mode: str) -> dict:
    import subprocess
    import sys

    p = subprocess.run([sys.executable, "-c", _PROBE, mode], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    return json.loads(p.stdout)


def test_scheduler_other_pins_and_drops_timer_slack_without_fifo():
    import os

    r = _probe("other")
    assert r["policy"] == os.SCHED_OTHER
    assert r["cpus"] == [max(os.sched_getaffinity(0))]
    assert r["slack"] == 1
    assert not any("SCHED_FIFO" in w for w in r["warnings"])


def test_scheduler_fifo_where_permitted():
    import os

    r = _probe("fifo")
    if r["policy"] != os.SCHED_FIFO:
        assert any("SCHED_FIFO priority 80 not permitted" in w for w in r["warnings"])
    assert r["slack"] == 1 or r["policy"] == os.SCHED_FIFO


_MAKE_WAY = """
import json, os, subprocess, threading
from pumhil.ops.run.execute import _make_way
from pumhil.rt.osrt import set_threads as _set_threads
ev = threading.Event()
t = threading.Thread(target=ev.wait, daemon=True)
t.start()
writer = subprocess.Popen(["sleep", "30"])  # stands for the CSV writer's process
made = _make_way(None, writer.pid)
during = {tid: (sorted(os.sched_getaffinity(int(tid))), os.getpriority(os.PRIO_PROCESS, int(tid)))
          for tid in os.listdir("/proc/self/task")}
w = (sorted(os.sched_getaffinity(writer.pid)), os.getpriority(os.PRIO_PROCESS, writer.pid))
writer.kill()
_set_threads(*made)
after = (sorted(os.sched_getaffinity(0)), os.getpriority(os.PRIO_PROCESS, 0))
ev.set()
print(json.dumps({"during": list(during.values()) + [w], "after": after}))
"""


def test_parent_makes_way_for_the_loop_and_restores():
    import os
    import subprocess
    import sys

    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("one CPU: there is no other CPU to make way to")
    p = subprocess.run([sys.executable, "-c", _MAKE_WAY], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    r = json.loads(p.stdout)
    assert len(r["during"]) >= 3                   # the main thread, the other one, the writer
    nice = os.getpriority(os.PRIO_PROCESS, 0)
    for tcpus, tnice in r["during"]:
        assert max(cpus) not in tcpus and tcpus    # off the loop's CPU (the last)
        assert tnice == max(nice, 10)
    if os.geteuid() == 0:                          # only root may lower a nice value again
        assert r["after"] == [cpus, nice]
    else:
        assert r["after"][0] == cpus
