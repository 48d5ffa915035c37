"""Helpers for the tests that run real processes over the userspace bus.

* :func:`no_leftovers` (behind the ``no_leftover_processes`` fixture of tests/pumhil/conftest.py
  and tests/socketcan/conftest.py): fails the test if a ``python -m firmware_sim`` or a
  multiprocessing-spawned child that descends from this test process and started during the
  test is still alive afterwards (and kills exactly those, by pid; other people's processes on
  the machine are never looked at);
* :class:`SimServer`: a simulator the test owns (``--interface hub --port 0``);
* :class:`Listener`: a separate socketcand client that records every frame it sees.
"""

from __future__ import annotations

import contextlib
import functools
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def _become_subreaper() -> None:
    """Orphans of our children (a simulator whose pumhil died) are reparented to this test
    process instead of init, so they still count as ours - and nobody else's processes do."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(36, 1)  # PR_SET_CHILD_SUBREAPER
    except (OSError, AttributeError):
        pass


_become_subreaper()


def _procs() -> dict[int, tuple[int, str]]:
    """pid -> (ppid, cmdline) of every live (non-zombie) process."""
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            raw = Path(f"/proc/{d}/cmdline").read_bytes()
            stat = Path(f"/proc/{d}/stat").read_text().split(") ", 1)[1].split()
        except OSError:
            continue
        if stat[0] == "Z":
            continue
        out[int(d)] = (int(stat[1]), raw.replace(b"\0", b" ").decode(errors="replace"))
    return out


def ours(cmd: str) -> bool:
    return "firmware_sim" in cmd or ("spawn_main" in cmd and "multiprocessing" in cmd)


def watched_pids() -> set[int]:
    """Simulators and spawned loop processes descending from this test process."""
    procs = _procs()
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in procs.items():
        children.setdefault(ppid, []).append(pid)
    found, todo = set(), [os.getpid()]
    while todo:
        for c in children.get(todo.pop(), []):
            if c not in found:
                found.add(c)
                todo.append(c)
    return {pid for pid in found if ours(procs[pid][1])}


@contextlib.contextmanager
def no_leftovers() -> Iterator[None]:
    before = watched_pids()
    yield
    deadline = time.monotonic() + 5.0
    left: set[int] = set()
    while time.monotonic() < deadline:
        left = watched_pids() - before
        if not left:
            break
        time.sleep(0.05)
    for pid in left:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert not left, f"processes left running: {left}"


def env() -> dict:
    e = dict(os.environ)
    e["PYTHONPATH"] = str(ROOT) + os.pathsep + e.get("PYTHONPATH", "")
    return e


def _realtime_other_cpu() -> None:
    """As ``pumhil run --sim`` starts its simulator: SCHED_FIFO below the loop, on a CPU other
    than the loop's (the last one). Silently normal where not permitted."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
        if len(cpus) > 1:
            os.sched_setaffinity(0, set(cpus[:-1]))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(79))
    except (OSError, AttributeError):
        pass


class SimServer:
    """``python -m firmware_sim`` owned by the test."""

    def __init__(self, *args: str, realtime: bool = True):
        # stderr to a file, never a pipe nobody reads: a full pipe would block the simulator
        self.log = tempfile.NamedTemporaryFile("w+", prefix="firmware_sim-", suffix=".log")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "firmware_sim", "--interface", "hub", "--port", "0", *args],
            cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=self.log, text=True,
            preexec_fn=_realtime_other_cpu if realtime else None)
        line = self.proc.stdout.readline()
        if "port=" not in line:
            self.proc.kill()
            raise RuntimeError(f"simulator did not start: {line} {self.stderr()}")
        self.port = int(line.split("port=")[1].split()[0])

    def stderr(self) -> str:
        self.log.flush()
        return Path(self.log.name).read_text(errors="replace")

    def bus_args(self) -> list[str]:
        return ["-i", "socketcand", "-c", "vcan0", "-b", "1000000", "--bus-kwargs",
                "host=127.0.0.1", f"port={self.port}", "tcp_tune=True"]

    def kill(self) -> int:
        t = time.monotonic_ns()
        self.proc.kill()
        return t

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        if self.proc.stdout:
            self.proc.stdout.close()
        self.log.close()


class Listener:
    """A socketcand client that records ``(monotonic_ns, can_id, data)`` of every frame."""

    def __init__(self, port: int):
        import can

        from pumhil.rt.drives import quiet_python_can

        quiet_python_can()
        self.bus = can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0",
                           tcp_tune=True)
        self.frames: list[tuple[int, int, bytes]] = []
        self._stop = self._draining = False
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        time.sleep(0.05)  # the server's rawmode grace

    def _run(self) -> None:
        while not self._stop:
            try:
                m = self.bus.recv(0.05)
            except Exception:  # noqa: BLE001 - the server went away
                return
            if m is not None:
                self.frames.append((time.monotonic_ns(), m.arbitration_id, bytes(m.data)))
            elif self._draining:
                return

    def close(self, drain_s: float = 20.0) -> None:
        """After reading what is still buffered: a lockstep run sends faster than this thread
        reads, and its last frames are the stop sequence."""
        self._draining = True
        self._t.join(drain_s)
        self._stop = True
        self._t.join(2)
        self.bus.shutdown()

    def ids(self) -> set[int]:
        return {cid for _, cid, _ in self.frames}


def pumhil(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "pumhil", *args], cwd=ROOT, env=env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


class RunEndedEarly(AssertionError):
    """The run stopped before the point the test needed, on a timing failure (a stall of
    this shared machine: missing samples, the drives' command watchdog, heartbeat loss)."""


STALL_SIGNS = ("missing_samples", "command_watchdog", "heartbeat_loss", "stale_samples", "overruns")

#: Real-time runs in tests whose subject is not timing. This shared 2-CPU VM stalls a process
#: for several ms now and then (steal time): a wider TPDO window and 4 missing samples (not
#: more: the drives' watchdog trips at 5 SYNCs without an RPDO), no stop on overruns, and
#: following-error and velocity limits that a stall's few ms at the circle's speed (and the
#: controller's catch-up after it) stay under (the stroke limits still hold) keep such a run
#: going; a stall that the drives' watchdog or the sample window still sees ends the run
#: early, and the test runs again (retry_if_the_machine_stalls).
REALTIME_TOLERANT_SETS = ("loop.sample_timeout_s=0.0009", "safety.missing_samples_limit=4",
                          "safety.max_consecutive_overruns=100000", "limits.following_error_mm=1.0",
                          "limits.velocity_mm_s=300", "safety.parent_timeout_s=2")
REALTIME_TOLERANT = [a for s in REALTIME_TOLERANT_SETS for a in ("--set", s)]


def wait_for_line(proc: subprocess.Popen, needle: str, timeout_s: float = 20.0) -> str:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if not line:
            break
        if needle in line:
            return line
    rest = ""
    try:
        proc.wait(5)
        rest = proc.stderr.read()
    except subprocess.TimeoutExpired:
        pass
    msg = f"no line with {needle!r} from pumhil (exit {proc.poll()}): {rest}"
    if proc.poll() in (3, 4) and any(s in rest for s in STALL_SIGNS):
        raise RunEndedEarly(msg)
    raise AssertionError(msg)


def retry_if_the_machine_stalls(attempts: int = 5):
    """Re-run a real-time test (in a fresh folder) whose run ended on a stall before the
    test's subject began. Only :class:`RunEndedEarly` is retried; every other failure, and a
    stall during the part under test, fails at once."""
    def deco(fn):
        @functools.wraps(fn)
        def wrapper(tmp_path, *args, **kw):
            for i in range(attempts):
                d = tmp_path / f"attempt-{i}"
                d.mkdir()
                try:
                    return fn(d, *args, **kw)
                except RunEndedEarly as exc:
                    if i == attempts - 1:
                        raise
                    print(f"retry {i + 1}: the machine stalled before the test began: {exc}")
        return wrapper
    return deco


@contextlib.contextmanager
def small_tmpfs(folder: Path, size: str) -> Iterator[Path]:
    """``folder``/small, a tmpfs of ``size`` (mount's spelling, "64k"): a disk that fills up.
    Skips the test where mounting is not permitted."""
    d = folder / "small"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    try:
        yield d
    finally:
        subprocess.run(["umount", "-l", str(d)], check=False)


class FakeSocketcand:
    """A socketcand server in a thread: the handshake, then ``frames``, then silence (or,
    with ``echo``, the echo when asked) until the client closes."""

    def __init__(self, frames: bytes, echo: bool = True):
        import socket

        self.srv = socket.create_server(("127.0.0.1", 0))
        self.port = self.srv.getsockname()[1]
        self.frames, self.echo = frames, echo
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        conn, _ = self.srv.accept()
        with conn:
            conn.sendall(b"< hi >")
            for _ in range(2):               # < open vcan0 >, < rawmode >
                conn.recv(256)
                conn.sendall(b"< ok >")
            conn.sendall(self.frames)
            if conn.recv(256) == b"< echo >" and self.echo:
                conn.sendall(b"< echo >")
            conn.recv(256)                   # until the client closes
        self.srv.close()

    def kwargs(self) -> dict:
        return {"interface": "socketcand", "host": "127.0.0.1", "port": self.port,
                "channel": "vcan0"}
