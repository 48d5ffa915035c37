"""Faults from outside pumhil on the kernel's vcan0, each handled as docs/reliability.md says:
frames injected with can-utils' cansend (a foreign RPDO, an NMT reset, an EMCY) and the
kernel's own ENOBUFS (a vcan with txqueuelen 1 whose queue holds every frame, under a flood).

Lockstep runs of the 10 Hz circle with the simulated drives on vcan0 (``--sim-bus
socketcan``), candump -L recording the wire from before the run to after it; the fault comes
once the experiment has begun. Inside the guest of tools/vcan-uml: behaviour only."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from socketcan_support import (
    GUEST,
    ON_VCAN0,
    Candump,
    assert_stop_sequence,
    cansend,
    experiment_started,
    metrics,
    pumhil,
)

pytestmark = [pytest.mark.socketcan, pytest.mark.timeout(300),
              pytest.mark.usefixtures("no_leftover_processes")]


class Run:
    """``pumhil run circle-10hz`` on vcan0 with candump on the wire, up to the experiment."""

    def __init__(self, tmp_path, *extra: str):
        self.out = tmp_path / "run"
        self.dump = Candump(tmp_path / "candump.log")
        self.proc = pumhil("run", "circle-10hz", *ON_VCAN0, *GUEST, *extra,
                           "--out", str(self.out))
        self.loop_pid = self._loop_pid()
        experiment_started(self.out)

    def _loop_pid(self) -> int:
        for line in self.proc.stdout:
            m = re.search(r"loop pid (\d+)", line)
            if m:
                return int(m.group(1))
        raise AssertionError(f"pumhil run ended early: {self.proc.stderr.read()}")

    def wait(self, timeout_s: float = 200.0):
        """(exit code, stderr, metrics.json, the frames candump saw)."""
        _, err = self.proc.communicate(timeout=timeout_s)
        return self.proc.returncode, err, metrics(self.out), self.dump.stop()


def drives_at_rest(m: dict) -> None:
    """The simulator's own last word on each drive: not enabled, 0 V."""
    stats = json.loads(m["simulator"].split(":", 1)[1])
    for axis, node in stats["stage"]["nodes"].items():
        assert node["state"] != "operation enabled" and node["output_v"] == 0.0, (axis, node)


def stopped_in_records(folder, *, trip_recorded: bool = True) -> None:
    """Every cycle recorded, and from the tripping cycle on 0 V with the disable controlword
    (``trip_recorded=False``: a lost bus ends the records before a cycle with the stop's
    code was written, if it does)."""
    import csv

    with open(folder / "records.csv", newline="") as f:
        rows = list(csv.reader(f))
    c = {n: i for i, n in enumerate(rows[0])}
    d = np.array([[float(r[c[k]]) for k in ("cycle", "safety", "u_x_v", "u_y_v", "cw_x", "cw_y")]
                  for r in rows[1:]])
    assert (np.diff(d[:, 0]) == 1).all() and d[0, 0] == 0
    trip = np.nonzero(d[:, 1] != 0)[0]
    assert len(trip) or not trip_recorded, "no cycle carries the stop's code"
    if len(trip):
        assert (d[trip[0]:, 2:] == 0).all()


# ---------------------------------------------------------------------------- cansend


def test_a_foreign_rpdo_is_a_second_master(tmp_path):
    """docs/reliability.md, "Around the loop": a frame on the loop's own RPDO ids that it did
    not send is a safety stop, "second master on the bus" (exit 3)."""
    run = Run(tmp_path)
    cansend("201#0000000000000000")  # RPDO1 of X, 8 bytes: not pumhil's 4
    code, err, m, wire = run.wait()
    assert code == 3, err
    assert m["stop"]["reason"] == "second_master", m["stop_reason"]
    assert "second master on the bus" in m["stop_reason"] and "0x201" in m["stop_reason"]
    assert m["bus"]["foreign_own_id_frames"] >= 1
    assert m["drives_disabled_confirmed"] is True
    stopped_in_records(run.out)
    assert_stop_sequence(wire)
    drives_at_rest(m)


def test_an_nmt_reset_stops_the_run_on_the_boot_up(tmp_path):
    """docs/reliability.md, node-reset: the reset node's boot-up heartbeat reports a state
    other than operational; the run stops (exit 4) and the other drive is disabled."""
    run = Run(tmp_path)
    cansend("000#8102")  # NMT reset node 2 (Y)
    code, err, m, wire = run.wait()
    assert code == 4, err
    assert m["stop"]["reason"] == "node_state", m["stop_reason"]
    reset = next(i for i, f in enumerate(wire) if f.can_id == 0x000 and f.data == b"\x81\x02")
    assert any(f.can_id == 0x702 and f.data == b"\x00" for f in wire[reset:])  # the boot-up
    stopped_in_records(run.out)
    assert_stop_sequence(wire)
    drives_at_rest(m)


def test_an_emcy_is_a_safety_stop(tmp_path):
    """docs/reliability.md: an EMCY with a non-zero code while the drives are enabled is a
    safety stop (exit 3), whoever sent it."""
    run = Run(tmp_path)
    cansend("082#0050010000000000")  # EMCY of node 2: code 0x5000 (device hardware)
    code, err, m, wire = run.wait()
    assert code == 3, err
    assert m["stop"]["reason"] == "emcy", m["stop_reason"]
    assert "0x5000" in m["stop_reason"].lower() or "5000" in m["stop_reason"], m["stop_reason"]
    assert m["drives_disabled_confirmed"] is True
    stopped_in_records(run.out)
    assert_stop_sequence(wire)
    drives_at_rest(m)


# ---------------------------------------------------------------------------- ENOBUFS


def _sh(*cmd: str) -> str:
    return subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=30).stdout


def _drops() -> int:
    """Frames vcan0's root qdisc refused so far (each one an ENOBUFS to its sender)."""
    return int(re.search(r"dropped (\d+)", _sh("tc", "-s", "qdisc", "show", "dev", "vcan0"))[1])


def _stopped(pid: int) -> bool:
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "T"


class FullQueue:
    """vcan0 with txqueuelen 1 and a plug qdisc: its queue (one MTU, 72 bytes: 4 frames)
    holds every frame and passes none, as a controller's queue that the bus no longer
    empties; a flood of id 0x001 fills it, and from then on every send on vcan0 fails with
    ENOBUFS, the kernel's "No buffer space available".

    So that the flood, not the loop, fills it (the guest has one CPU: they would take turns),
    the loop process is held with SIGSTOP meanwhile; in lockstep it waits for nobody's
    clock, and the simulator has answered its last SYNC by then."""

    def __init__(self, loop_pid: int):
        self.loop_pid = loop_pid

    def __enter__(self) -> FullQueue:
        os.kill(self.loop_pid, signal.SIGSTOP)
        try:
            while not _stopped(self.loop_pid):
                time.sleep(0.01)
            time.sleep(0.3)  # the simulator's answer to the loop's last frames
            _sh("ip", "link", "set", "vcan0", "txqueuelen", "1")
            _sh("tc", "qdisc", "add", "dev", "vcan0", "root", "plug")
            self.t_plugged = time.time()  # the clock of the kernel's frame time stamps
            flood = subprocess.run(["cangen", "vcan0", "-g", "0", "-n", "16", "-I", "001",
                                    "-L", "8", "-i"], capture_output=True, text=True,
                                   timeout=30, check=True)
            self.flood_drops = _drops()
            # 4 frames fit, the flood's other 12 are refused; a slow guest may have let the
            # simulator's wall-clock heartbeats in too (more refused, the queue as full)
            assert self.flood_drops >= 12, f"4 frames fit, 12 refused: {flood.stdout}"
        except BaseException:
            self.__exit__()  # never leave vcan0 plugged for the tests after this one
            raise
        finally:
            os.kill(self.loop_pid, signal.SIGCONT)
        return self

    def wait_for_pumhil(self, timeout_s: float = 30.0) -> int:
        """Until a send other than the flood's has been refused; returns the drops so far."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            n = _drops()
            if n > self.flood_drops:
                return n
            time.sleep(0.01)
        raise AssertionError("no send was refused")

    def __exit__(self, *exc: object) -> None:
        _sh("tc", "qdisc", "del", "dev", "vcan0", "root")  # purges the queue
        _sh("ip", "link", "set", "vcan0", "txqueuelen", "1000")


def test_enobufs_once_drops_the_frame_and_the_run_goes_on(tmp_path):
    """docs/reliability.md: a transient send error (ENOBUFS) drops that one frame and counts
    it; the cycle's sample is missing; the run goes on. The queue is cleared within the
    lockstep sample window of the first refused frame (2 s in the guest)."""
    run = Run(tmp_path)
    with FullQueue(run.loop_pid) as q:
        q.wait_for_pumhil()
    code, err, m, _ = run.wait()
    assert code == 0, err
    dropped = m["bus"]["frames_dropped"]
    assert dropped >= 1, m["bus"]  # the refused frame, counted
    assert dropped <= 3, m["bus"]  # and not a lost bus (that is the 4th in a row)
    assert "No buffer space available" in m["bus"]["last_error"], m["bus"]
    assert m["timing"]["missing_sample_cycles"] >= 1
    assert m["records"]["dropped"] == 0


def test_enobufs_for_good_is_a_lost_bus(tmp_path):
    """docs/reliability.md, host-enobufs-persistent: every send refused; the 4th in a row is
    a lost bus, or 3 cycles without samples if that comes first, exit 4; the disable cannot
    go out. (In lockstep no SYNC reaches the drives either: the plant stands still.)"""
    run = Run(tmp_path)
    with FullQueue(run.loop_pid) as q:
        code, err, m, wire = run.wait()
    assert code == 4, err
    assert m["stop"]["reason"] in ("bus_lost", "missing_samples"), m["stop_reason"]
    # safety.missing_samples_limit (3) refused frames are dropped and counted; the next is a
    # lost bus, unless 3 cycles without SYNC came first (tests/pumhil/ops/run/test_reliability.py)
    assert m["bus"]["frames_dropped"] == 3, m["bus"]
    assert "No buffer space available" in m["bus"]["last_error"], m["bus"]
    stopped_in_records(run.out, trip_recorded=m["stop"]["reason"] != "bus_lost")
    # vcan (without echo) hands a frame to the local sockets as it is queued: the 4 that fit
    # are on the wire, nothing else; none of pumhil's, the disable neither. They are the
    # flood's, or the simulator's heartbeats where the loop was held past SYNC_QUIET_PERIODS
    # (2 s: a slow guest's ip and tc) and the heartbeats went back to the wall clock first.
    late = [f for f in wire if f.t > q.t_plugged]
    assert len(late) == 4 and {f.can_id for f in late} <= {0x001, 0x701, 0x702}, late
