"""Helpers of the ``socketcan`` tests: real pumhil runs with the simulated drives on the
kernel's vcan0, and can-utils (candump, cansend) on the same bus.

These tests run where the kernel has CAN; on a machine without it, in the guest kernel of
tools/vcan-uml (see README.md, "Development"). The guest is not real time, so every run is a
lockstep run (``GUEST``), and its timing figures mean nothing.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from procs import ROOT, env

#: The simulated drives on vcan0, the loop on python-can's socketcan interface.
ON_VCAN0 = ("--sim", "--sim-bus", "socketcan", "-c", "vcan0")
#: The guest has one CPU: a SCHED_FIFO loop and simulator exchanging frames as fast as they
#: can would starve pumhil run's heartbeat thread (SCHED_FIFO 1) behind them, and a cold
#: start there takes seconds. The lockstep sample window stays a wall-clock bound (how long
#: the loop waits for a simulator that does not answer at all): a guest on a loaded host can
#: take longer than 0.5 s to answer (2 s: a node that never answers, as a reset one, costs
#: that much a cycle). None of this is what these tests are about.
GUEST_SETS = ("--set", "loop.realtime=false", "--set", "safety.parent_timeout_s=10",
              "--set", "loop.lockstep_sample_timeout_s=2")
GUEST = ("--lockstep", "--no-dashboard", "--no-report", *GUEST_SETS)


@dataclass(frozen=True)
class Frame:
    t: float
    can_id: int
    data: bytes


_LINE = re.compile(r"^\((\d+\.\d+)\)\s+(\S+)\s+([0-9A-Fa-f]+)#([0-9A-Fa-f]*)")


def read_log(path: Path) -> list[Frame]:
    """Frames of a candump ``-L`` file or a trace.log (the same format; python-can adds a
    direction flag at the end of a line, which is not the frame)."""
    out = []
    for line in Path(path).read_text().splitlines():
        m = _LINE.match(line)
        if m:
            out.append(Frame(float(m.group(1)), int(m.group(3), 16), bytes.fromhex(m.group(4))))
    return out


class Candump:
    """``candump -L CHANNEL`` into a file, from before the run to after it."""

    def __init__(self, path: Path, channel: str = "vcan0"):
        self.path = Path(path)
        self._out = open(self.path, "w")
        self.proc = subprocess.Popen(["candump", "-L", channel], stdout=self._out,
                                     stderr=subprocess.PIPE, text=True)
        _wait_for_socket(self.proc.pid)

    def stop(self) -> list[Frame]:
        time.sleep(0.2)  # the last frames reach its socket
        self.proc.send_signal(signal.SIGINT)  # candump flushes its output and exits 0
        _, err = self.proc.communicate(timeout=10)
        self._out.close()
        assert self.proc.returncode == 0, f"candump failed: {err}"
        return read_log(self.path)


def _wait_for_socket(pid: int, timeout_s: float = 5.0) -> None:
    """Until the process has a socket open (candump has bound it to the channel)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        fds = Path(f"/proc/{pid}/fd")
        try:
            if any(p.readlink().name.startswith("socket:") for p in fds.iterdir()):
                time.sleep(0.1)  # from open to bind
                return
        except OSError:
            pass
        time.sleep(0.02)
    raise AssertionError(f"pid {pid} opened no socket within {timeout_s} s")


def cansend(frame: str, channel: str = "vcan0") -> None:
    """can-utils' ``cansend CHANNEL ID#DATA``: a frame from outside pumhil."""
    subprocess.run(["cansend", channel, frame], check=True, timeout=10)


def pumhil(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pumhil", *args], cwd=ROOT, env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def run(out: Path, experiment: str, *extra: str, timeout_s: float = 240.0) -> tuple[int, str]:
    """``pumhil run EXPERIMENT ... --out OUT`` to its end: (exit code, stderr)."""
    p = pumhil("run", experiment, *extra, "--out", str(out))
    _, err = p.communicate(timeout=timeout_s)
    return p.returncode, err


def metrics(out: Path) -> dict:
    return json.loads((Path(out) / "metrics.json").read_text())


def experiment_started(folder: Path, timeout_s: float = 60.0) -> None:
    """Until records.csv has a row of the experiment phase (phase 2)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            for line in (folder / "records.csv").read_text().splitlines()[1:]:
                if line.split(",")[1] == "2":
                    return
        except (OSError, IndexError):
            pass
        time.sleep(0.05)
    raise AssertionError("the experiment did not start")


def long_experiment(tmp: Path) -> str:
    """The 10 Hz circle for 60 s: a run nothing ends before the test does (minutes of wall
    time in the guest)."""
    src = (ROOT / "configs/experiments/circle-10hz.yaml").read_text()
    f = tmp / "circle-10hz-60s.yaml"
    f.write_text(re.sub(r"(?m)^duration_s: .*$", "duration_s: 60.0", src))
    return str(f)


def rpdo(frame: Frame) -> tuple[int, int]:
    """(controlword, command in mV) of one of pumhil's RPDOs (docs/protocol.md)."""
    import struct

    return struct.unpack("<Hh", frame.data)


def assert_stop_sequence(frames: list[Frame]) -> None:
    """What the wire shows at the end of any run that could still reach the drives: each
    drive's last RPDO is 0 V with the disable controlword, and after the RPDOs the NMT stop
    of each node (docs/protocol.md)."""
    ours = [i for i, f in enumerate(frames) if f.can_id in (0x201, 0x202) and len(f.data) == 4]
    for node in (1, 2):
        mine = [rpdo(frames[i]) for i in ours if frames[i].can_id == 0x200 + node]
        assert mine, f"node {node}: no RPDO on the bus"
        assert mine[-1] == (0, 0), f"node {node}: last RPDOs {mine[-3:]}"
    nmt = [f.data for f in frames[ours[-1]:] if f.can_id == 0x000]
    assert nmt == [b"\x02\x01", b"\x02\x02"], f"after the last RPDO, NMT frames {nmt}"
