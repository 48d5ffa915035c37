"""Helpers of the firmware_sim tests: a ``python -m firmware_sim`` subprocess, python-can
socketcand clients, a small CANopen "host" that speaks the protocol decisions, a listener's
view of the bus in its one order, and a virtual clock for the in-process simulator.

A wait here is for a frame (the answer, or a marker the host put on the bus after what it
asked), not for a time to pass; its timeout only ends a hang (:data:`HANG_S`). So a machine
that is slow, loaded or stalled makes a test slower, never fail.

(A module of its own, not conftest.py: other test folders have a conftest of their own.)
"""

from __future__ import annotations

import importlib
import json
import math
import os
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import can
import pytest

ROOT = Path(__file__).resolve().parents[2]
READY_PREFIX = "python-can:"
START_TIMEOUT_S = 20.0
STOP_TIMEOUT_S = 10.0
#: How long a wait for a frame may take before the test calls it a hang (not a time limit of
#: the simulator: it only ends a test that would otherwise wait for ever).
HANG_S = 10.0
#: The host's marker (:meth:`Host.mark`): an id in no CANopen function, which the drives
#: count as unknown and otherwise ignore.
MARK_ID = 0x123


def _children_of(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _pid_alive(pid: int) -> bool:
    try:
        st = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return st.rsplit(")", 1)[1].split()[0] != "Z"


def port_listening(host: str, port: int) -> bool:
    """True if something listens on host:port (bind with SO_REUSEADDR fails only then)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind((host, port))
        s.listen(1)
        return False
    except OSError:
        return True
    finally:
        s.close()


class SimProcess:
    """One ``python -m firmware_sim`` subprocess."""

    def __init__(self, args: list[str], *, hub: bool = True, wait_ready: bool = True):
        base = [sys.executable, "-m", "firmware_sim"]
        if hub:
            base += ["--interface", "hub", "--port", "0"]
        self.args = base + list(args)
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
        env.pop("PYTHONSTARTUP", None)
        self.proc = subprocess.Popen(self.args, cwd=ROOT, env=env, stdin=subprocess.DEVNULL,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.pid = self.proc.pid
        self.stdout_lines: list[str] = []
        self.stderr_lines: list[str] = []
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._threads = [threading.Thread(target=self._pump, args=(self.proc.stdout, True),
                                          daemon=True),
                         threading.Thread(target=self._pump, args=(self.proc.stderr, False),
                                          daemon=True)]
        for t in self._threads:
            t.start()
        self.ready_line: str | None = None
        self.host = "127.0.0.1"
        self.port: int | None = None
        self.channel = "vcan0"
        self.clients: list[can.BusABC] = []
        self.returncode: int | None = None
        self.stats: dict[str, Any] | None = None
        if wait_ready:
            self.wait_ready()

    def _pump(self, stream: Any, is_stdout: bool) -> None:
        for line in stream:
            line = line.rstrip("\n")
            (self.stdout_lines if is_stdout else self.stderr_lines).append(line)
            if is_stdout:
                self._lines.put(line)
        if is_stdout:
            self._lines.put(None)

    def wait_ready(self, timeout: float = START_TIMEOUT_S) -> str:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError(f"simulator not ready after {timeout} s; stderr: "
                                     f"{self.stderr_text()}")
            try:
                line = self._lines.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                self.proc.wait(5)
                raise AssertionError(f"simulator exited ({self.proc.returncode}) before ready;"
                                     f" stderr: {self.stderr_text()}")
            if line.startswith(READY_PREFIX):
                self.ready_line = line
                fields = dict(kv.split("=", 1) for kv in line[len(READY_PREFIX):].split())
                self.channel = fields.get("channel", "vcan0")
                if "port" in fields:
                    self.port = int(fields["port"])
                    self.host = fields["host"]
                return line

    def stderr_text(self) -> str:
        """What the process wrote to stderr: all of it once it has exited (its readers end at
        the pipe's end, they are waited for), else what has come so far."""
        if self.proc.poll() is not None:
            for t in self._threads:
                t.join(STOP_TIMEOUT_S)
        return "\n".join(self.stderr_lines)

    def client(self, **kw: Any) -> can.BusABC:
        assert self.port is not None, "not a hub simulator"
        bus = can.Bus(interface="socketcand", host=self.host, port=self.port,
                      channel=self.channel, tcp_tune=True, **kw)
        self.clients.append(bus)
        return bus

    def host_helper(self, nx: int = 1, ny: int = 2) -> Host:
        h = Host(self.client(), nx, ny)
        time.sleep(0.03)  # the hub holds frames for a new client for 20 ms (handshake)
        return h

    def children(self) -> list[int]:
        return _children_of(self.pid)

    def stop(self, sig: int = signal.SIGTERM, timeout: float = STOP_TIMEOUT_S) -> int:
        """Signal, wait, parse the stats line; returns the exit code."""
        for c in self.clients:
            try:
                c.shutdown()
            except Exception:  # noqa: BLE001
                pass
        self.clients = []
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            raise AssertionError(f"simulator did not exit within {timeout} s of signal {sig}") from None
        for t in self._threads:
            t.join(5)
        self.returncode = self.proc.returncode
        for line in self.stdout_lines:
            if line.startswith("firmware_sim stats: "):
                self.stats = json.loads(line[len("firmware_sim stats: "):])
        return self.returncode


# ---------------------------------------------------------------------------- the host side

TPDO = struct.Struct("<iHH")
EMCY = struct.Struct("<HBBi")


class Host:
    """A minimal CANopen master on a python-can bus, written from the protocol decisions."""

    def __init__(self, bus: can.BusABC, nx: int = 1, ny: int = 2):
        self.bus = bus
        self.nx = nx
        self.ny = ny
        self.counter = 0
        self.marks = 0
        self.log: list[can.Message] = []

    # sending
    def send(self, cid: int, data: bytes | list[int], extended: bool = False) -> None:
        self.bus.send(can.Message(arbitration_id=cid, data=bytes(data), is_extended_id=extended))

    def nmt(self, cmd: int, node: int = 0) -> None:
        self.send(0x000, [cmd, node])

    def sync(self) -> None:
        self.counter = self.counter % 240 + 1
        self.send(0x080, [self.counter])

    def rpdo(self, node: int, cw: int, mv: int = 0) -> None:
        self.send(0x200 + node, struct.pack("<Hh", cw, mv))

    def rpdos(self, cw: int, mv: tuple[int, int] = (0, 0)) -> None:
        self.rpdo(self.nx, cw, mv[0])
        self.rpdo(self.ny, cw, mv[1])

    def mark(self) -> bytes:
        """Put a marker on the bus (:data:`MARK_ID`) and return its payload. On a listener's
        view (:class:`BusView`) everything this host sent before it comes before it, and with
        it what the drives put on the bus at once in answer (a SYNC's TPDOs, a reset's
        boot-up: the bus delivers a frame's answers before it reads the next one)."""
        self.marks += 1
        data = self.marks.to_bytes(2, "little")
        self.send(MARK_ID, data)
        return data

    # receiving
    def recv(self, timeout: float) -> can.Message | None:
        m = self.bus.recv(timeout)
        if m is not None:
            self.log.append(m)
        return m

    def drain(self, duration: float = 0.05) -> list[can.Message]:
        """What comes in ``duration`` s (into :attr:`log` too): never evidence that a frame
        did not come - for that, read up to a marker (:meth:`mark`)."""
        out = []
        end = time.monotonic() + duration
        while (left := end - time.monotonic()) > 0:
            m = self.recv(left)
            if m is not None:
                out.append(m)
        return out

    def wait_for(self, pred, timeout: float = HANG_S, what: str = "frame") -> can.Message:
        end = time.monotonic() + timeout
        while (left := end - time.monotonic()) > 0:
            m = self.recv(left)
            if m is not None and pred(m):
                return m
        raise AssertionError(f"no {what} within {timeout} s; last frames: "
                             f"{[(hex(m.arbitration_id), m.data.hex()) for m in self.log[-8:]]}")

    def cycle(self, mv: tuple[int, int] | None = None, cw: int = 0x000F,
              timeout: float = HANG_S) -> dict[int, tuple[int, int, int]]:
        """SYNC, wait for both TPDOs, then (unless ``mv`` is None) both RPDOs.
        Returns ``{node: (position_counts, statusword, sample_time_us)}``."""
        self.sync()
        want = {0x180 + self.nx: self.nx, 0x180 + self.ny: self.ny}
        got: dict[int, tuple[int, int, int]] = {}
        end = time.monotonic() + timeout
        while len(got) < 2:
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"TPDOs missing after SYNC {self.counter}: got {got}")
            m = self.recv(left)
            if m is not None and m.arbitration_id in want:
                got[want[m.arbitration_id]] = TPDO.unpack(bytes(m.data))
        if mv is not None:
            self.rpdos(cw, mv)
        return got

    def enable(self) -> None:
        """NMT start all, then shutdown / switch on / enable operation on both axes."""
        self.nmt(0x01)
        for cw in (0x0006, 0x0007, 0x000F):
            self.rpdos(cw)

    def emcys(self, node: int | None = None) -> list[tuple[int, int, int, int]]:
        ids = {0x080 + n for n in ((node,) if node else (self.nx, self.ny))}
        return [EMCY.unpack(bytes(m.data)) for m in self.log if m.arbitration_id in ids]


class BusView:
    """A client that only listens, as a trace does: every frame on the bus since it joined,
    the host's own too, in the bus's one order (:attr:`log`), each with the simulator's bus
    timestamp. :meth:`find` reads for as long as a frame takes to come."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.log: list[can.Message] = []

    def find(self, pred, start: int = 0, what: str = "frame") -> int:
        """The index in :attr:`log` of the first frame from ``start`` on that ``pred``
        accepts."""
        i = start
        end = time.monotonic() + HANG_S
        while True:
            while i < len(self.log):
                if pred(self.log[i]):
                    return i
                i += 1
            left = end - time.monotonic()
            if left <= 0:
                raise AssertionError(f"no {what} after {HANG_S} s; last frames: "
                                     f"{[(hex(m.arbitration_id), m.data.hex()) for m in self.log[-8:]]}")
            m = self.bus.recv(min(left, 0.5))
            if m is not None:
                self.log.append(m)

    def frames(self, start: int, n: int) -> list[tuple[int, bytes]]:
        """``(id, data)`` of the ``n`` frames from index ``start`` on, once they have come."""
        self.find(lambda m: True, start + n - 1, f"{n} frames from {start}")
        return [(m.arbitration_id, bytes(m.data)) for m in self.log[start:start + n]]

    def find_mark(self, data: bytes, start: int = 0) -> int:
        """The index of the host's marker with payload ``data`` (:meth:`Host.mark`)."""
        return self.find(lambda m: m.arbitration_id == MARK_ID and bytes(m.data) == data, start,
                         f"marker {data.hex()}")


# ---------------------------------------------------------------------------- virtual time

#: Every clock the simulator reads: its modules' own names for ``time.perf_counter`` (the
#: reactor's timers and waits, frame times, plant time in real time, the drives' wall clock,
#: the faults' clock, the ports' batching).
SIM_CLOCKS = (("firmware_sim.reactor", "_now"), ("firmware_sim.hub", "_now"),
              ("firmware_sim.stage", "_perf"), ("firmware_sim.faults", "_perf"),
              ("firmware_sim.socketcand", "_now"), ("firmware_sim.unixcan", "_now"),
              ("firmware_sim.streamserver", "_now"), ("firmware_sim.kernel", "_now"))
#: A loop pass that waits for nothing (a busy-poll, a timer already due) takes this much
#: virtual time, so a spinning loop moves on.
PASS_S = 1e-6


class VirtualClock:
    """The simulator's ``perf_counter`` in an in-process test (:func:`use_virtual_clock`): it
    moves only when the test moves it or when the reactor waits, by exactly that much."""

    def __init__(self, t0: float = 1000.0):
        self.t = t0

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        if not dt_s >= 0:
            raise ValueError(f"a clock does not go back: {dt_s}")
        self.t += dt_s

    def advance_to(self, t: float) -> None:
        self.advance(t - self.t)


def use_virtual_clock(monkeypatch: pytest.MonkeyPatch) -> VirtualClock:
    """Put the in-process simulator (made after this call) on a :class:`VirtualClock`.

    The reactor's wait takes no real time: a wait of dt s moves the clock dt (a pass that
    waits for nothing, :data:`PASS_S`), then polls the selector without blocking, so sockets
    still work; a wait without end (no timer, no ``until``) is an error. So everything the
    simulator does on its wall clock - heartbeats, watchdogs, timers, batching - happens at
    exactly its time, however loaded the machine is."""
    from firmware_sim.reactor import Reactor

    clock = VirtualClock()
    for module, name in SIM_CLOCKS:
        monkeypatch.setattr(importlib.import_module(module), name, clock)

    def select(reactor: Reactor, timeout: float | None) -> list:
        if timeout is None:
            raise AssertionError("virtual time: the loop would wait for ever (no timer, no until)")
        clock.advance(timeout if timeout > 0 else PASS_S)
        return reactor.sel.select(0)

    monkeypatch.setattr(Reactor, "_select", select)
    return clock


# ---------------------------------------------------------------------------- faults

def flood_expected(hz, at_s: float, for_s: float | None, n_syncs: int,
                   period_s: float) -> list[int]:
    """A flood's frames in the cycle of each SYNC 1..n_syncs, worked out from the spec in
    exact fractions: SYNC n is at (n - 1) x period on the fault clock; the flood starts at
    the first SYNC at or after ``at`` and by the end of a cycle has put on
    floor(hz x its time so far, at most ``for``)."""
    hz, p = Fraction(str(hz)), Fraction(str(period_s))
    dur = None if for_s is None else Fraction(str(for_s))
    start = next(n for n in range(1, n_syncs + 1) if (n - 1) * p >= Fraction(str(at_s)))

    def total(t: Fraction) -> int:
        return math.floor(hz * (t if dur is None else min(t, dur)))

    return [0 if n < start else total((n - start + 1) * p) - total((n - start) * p)
            for n in range(1, n_syncs + 1)]
