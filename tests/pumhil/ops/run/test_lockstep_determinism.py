"""Lockstep is a pure simulation (issue 10, item 6): every protocol time counts periods of the
simulated clock, so the same seed gives the same records and metrics on an idle machine and on
one loaded with two CPU hogs. Real processes; the wall-clock columns (time stamps, lateness,
host time) are the only ones allowed to differ."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from procs import ROOT, env

pytestmark = [pytest.mark.timeout(240), pytest.mark.process,
              pytest.mark.usefixtures("no_leftover_processes")]

WALL_COLUMNS = {"t_deadline_ns", "t_sync_ns", "t_tpdo_x_ns", "t_tpdo_y_ns", "t_ctrl_ns",
                "t_rpdo_ns", "lateness_us", "host_us", "overrun"}


class Hogs:
    """Two busy processes, one per CPU of this machine's two."""

    def __enter__(self) -> Hogs:
        self.procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                      for _ in range(2)]
        return self

    def __exit__(self, *exc: object) -> None:
        for p in self.procs:
            p.kill()
            p.wait()


def lockstep_run(out: Path, *extra: str) -> tuple[dict, list[str], np.ndarray]:
    r = subprocess.run([sys.executable, "-m", "pumhil", "run", "circle-10hz", "--sim",
                        "--lockstep", "--duration", "2", "--no-dashboard", "--no-report",
                        "--out", str(out), *extra], cwd=ROOT, env=env(), capture_output=True,
                       text=True, timeout=200)
    m = json.loads((out / "metrics.json").read_text())
    from pumhil.ops.recorder import load_records

    cols, d = load_records(out / "records.csv")
    return {"code": r.returncode, **m}, list(cols), d


def comparable(m: dict) -> dict:
    stop = dict(m["stop"] or {})
    stop.pop("t_ns", None)  # the simulated clock starts at the wall time of the first cycle
    t = m["timing"]
    return {"code": m["code"], "x": m["x"], "y": m["y"], "ae_um": m["ae_um"],
            "status": m["status"], "stop": stop, "records": m["records"],
            "cycles": t["cycles"], "experiment_cycles": t["experiment_cycles"],
            "missing": t["missing_sample_cycles"], "frames_sent": m["bus"]["frames_sent"]}


def assert_same(a, b) -> None:
    (ma, ca, da), (mb, cb, db) = a, b
    assert comparable(ma) == comparable(mb)
    assert ca == cb and da.shape == db.shape
    keep = [i for i, c in enumerate(ca) if c not in WALL_COLUMNS]
    np.testing.assert_array_equal(da[:, keep], db[:, keep])


@pytest.mark.parametrize("fault", [
    (),  # the whole experiment
    # the heartbeat loss of X: 300 ms of simulated time after its last heartbeat, in the
    # same cycle however slowly the machine steps
    ("--sim-fault", "heartbeat_stop:axis=x,at=0.5"),
], ids=["experiment", "heartbeat-loss"])
def test_same_seed_same_records_idle_and_loaded(tmp_path, fault):
    idle = lockstep_run(tmp_path / "idle", *fault)
    with Hogs():
        loaded = lockstep_run(tmp_path / "loaded", *fault)
    assert idle[0]["code"] == (4 if fault else 0), idle[0]["stop_reason"]
    if fault:
        assert idle[0]["stop"]["reason"] == "heartbeat_loss"
    assert_same(idle, loaded)
