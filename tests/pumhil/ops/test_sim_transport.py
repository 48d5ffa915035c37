"""``pumhil run --sim``'s two ways onto the simulator's bus (``loop.sim_transport``): the loop on
the unixcan socket (the default) or on socketcand. A lockstep run is a pure simulation, so
both give the same records and metrics to the last bit; the trace (on socketcand either way)
holds every frame of both; host-side and simulator faults act the same through either."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from procs import ROOT, env

from pumhil.ops.recorder import load_records

pytestmark = [pytest.mark.timeout(300), pytest.mark.process,
              pytest.mark.usefixtures("no_leftover_processes")]

WALL_COLUMNS = {"t_deadline_ns", "t_sync_ns", "t_tpdo_x_ns", "t_tpdo_y_ns", "t_ctrl_ns",
                "t_rpdo_ns", "lateness_us", "host_us", "overrun"}


def run(out: Path, transport: str, *extra: str) -> dict:
    p = subprocess.run([sys.executable, "-m", "pumhil", "run", "circle-10hz", "--sim",
                        "--lockstep", "--duration", "2.5", "--no-dashboard", "--no-report",
                        "--set", f"loop.sim_transport={transport}", "--out", str(out), *extra],
                       cwd=ROOT, env=env(), capture_output=True, text=True, timeout=240)
    assert "trace.log" not in p.stderr, p.stderr  # no warning that it is incomplete
    m = json.loads((out / "metrics.json").read_text())
    cols, data = load_records(out / "records.csv")
    sim = [x for x in (out / "sim.log").read_text().splitlines()
           if x.startswith("firmware_sim stats: ")][-1]
    frames = [line.split()[2] for line in (out / "trace.log").read_text().splitlines()]
    trace = Counter(int(f.split("#")[0], 16) for f in frames)
    first_sync = next(i for i, f in enumerate(frames) if f.startswith("080#"))
    nmt_stop = next((i for i, f in enumerate(frames) if i > first_sync and f.startswith("000#")),
                    len(frames))
    return {"code": p.returncode, "out": p.stdout, "metrics": m, "cols": list(cols),
            "data": data, "sim": json.loads(sim.split(": ", 1)[1]), "trace": trace,
            # from the first SYNC to the host's NMT stop, lockstep's frames are the simulated
            # clock's alone: the heartbeats before and after run on the wall clock (while the
            # loop connects, and until the simulator is stopped)
            "trace_from_sync": frames[first_sync:nmt_stop],
            "trace_end": [f for f in frames[nmt_stop:] if not f.startswith("70")]}


def assert_same_run(a: dict, b: dict) -> None:
    assert a["code"] == b["code"]
    assert a["cols"] == b["cols"] and a["data"].shape == b["data"].shape
    keep = [i for i, c in enumerate(a["cols"]) if c not in WALL_COLUMNS]
    np.testing.assert_array_equal(a["data"][:, keep], b["data"][:, keep])
    ma, mb = a["metrics"], b["metrics"]
    for key in ("status", "stop_reason", "records", "drives_disabled_confirmed", "exit_code"):
        assert ma.get(key) == mb.get(key), key
    for axis in ("x", "y"):  # running sums over the recorder's chunks: equal to rounding
        for k in ("rms_um", "max_um"):
            assert ma[axis][k] == pytest.approx(mb[axis][k], rel=1e-12, abs=0)
    assert ma["ae_um"] == pytest.approx(mb["ae_um"], rel=1e-12, abs=0)
    ta, tb = ma["timing"], mb["timing"]
    for k in ("cycles", "experiment_cycles", "missing_sample_cycles"):
        assert ta[k] == tb[k], k
    assert ma["bus"]["frames_sent"] == mb["bus"]["frames_sent"]
    # the simulator saw the same run: samples, commands, their latencies
    sa, sb = a["sim"]["stage"], b["sim"]["stage"]
    for k in ("syncs", "cycles_with_rpdo", "late_actions", "t_us", "position_mm",
              "latency_us", "host_time_us"):
        assert sa[k] == sb[k], k
    # and the trace on socketcand holds every frame of both, the same frames in the same order
    assert a["trace_from_sync"] == b["trace_from_sync"]
    assert a["trace_end"] == b["trace_end"] == ["000#0201", "000#0202"]  # both NMT stops


def check_transport(r: dict, transport: str) -> None:
    uc = r["sim"]["bus"].get("unixcan")
    assert uc is not None if transport == "unixcan" else uc is None
    if transport == "unixcan":
        [loop] = uc["client_log"]  # the loop was the unixcan client, and sent every frame
        assert loop["frames_in"] == r["metrics"]["bus"]["frames_sent"]
        assert "the loop: interface=unixcan" in r["out"]
    tcp = r["sim"]["bus"]["client_log"]
    senders = [c for c in tcp if c["frames_in"]]
    assert bool(senders) == (transport == "socketcand")
    cycles = r["metrics"]["timing"]["cycles"]
    assert r["trace"][0x080] == cycles == r["sim"]["stage"]["syncs"]


def test_lockstep_gives_the_same_run_on_either_transport(tmp_path):
    uc = run(tmp_path / "unixcan", "unixcan")
    tcp = run(tmp_path / "socketcand", "socketcand")
    assert uc["code"] == 0, uc["metrics"].get("stop_reason")
    check_transport(uc, "unixcan")
    check_transport(tcp, "socketcand")
    assert_same_run(uc, tcp)


def test_faults_act_the_same_through_either_transport(tmp_path):
    faults = ("--sim-fault", "drop:frame=tpdo,axis=x,at=1.0,count=2",
              "--host-fault", "send_error:after=1500,frame=rpdo,count=1,error=enobufs")
    uc = run(tmp_path / "unixcan", "unixcan", *faults)
    tcp = run(tmp_path / "socketcand", "socketcand", *faults)
    assert uc["code"] == 0, uc["metrics"].get("stop_reason")
    assert uc["metrics"]["timing"]["missing_sample_cycles"] == 2
    assert uc["metrics"]["bus"]["frames_dropped"] == 1
    check_transport(uc, "unixcan")
    assert_same_run(uc, tcp)


def test_a_disconnect_of_the_host_is_a_lost_bus_on_either_transport(tmp_path):
    uc = run(tmp_path / "unixcan", "unixcan", "--sim-fault", "disconnect:at=1.0")
    tcp = run(tmp_path / "socketcand", "socketcand", "--sim-fault", "disconnect:at=1.0")
    for r in (uc, tcp):
        assert r["code"] == 4
        assert r["metrics"]["stop"]["reason"] == "bus_lost", r["metrics"]["stop_reason"]
    assert uc["sim"]["bus"]["unixcan"]["clients_dropped"] == 1
    assert uc["metrics"]["timing"]["cycles"] == tcp["metrics"]["timing"]["cycles"]
