"""``--sim``: the simulated drives as a child process, ``python -m firmware_sim``.

pumhil talks to the simulator only as a process and over the bus: it starts it, reads its
ready line (``python-can: interface=socketcand host=... port=... channel=...``, with
``unixcan=@name`` when asked for the binary transport too) and never imports it. It must never
leave it running:

* :meth:`Simulator.stop` (SIGTERM, then SIGKILL after a grace period) runs from ``finally``
  in pumhil/ops/run.py and from an ``atexit`` hook;
* the simulator gets ``PR_SET_PDEATHSIG`` = SIGTERM, so even a SIGKILLed pumhil takes it down;
* it runs in a session of its own: a Ctrl-C on the terminal reaches pumhil (which then stops
  the drives over the bus), not the simulator - otherwise the bus would vanish before the
  disable controlword could be sent.

The lockstep latency model's host time is the simulator's ``clock.host_time_s``; the
simulator has no flag for it, so a copy of its ``sim.yaml`` with that value (read as a YAML
file, not imported) is passed with ``--config``.
"""

from __future__ import annotations

import atexit
import ctypes
import ctypes.util
import importlib.util
import os
import selectors
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, TextIO

import yaml

from pumhil.config.schema import ConfigError
from pumhil.rt.osrt import start_without_stop_signals

__all__ = ["Simulator", "SimulatorError", "check_sim_inputs", "input_error", "sim_yaml_path",
           "SIM_BUSES", "sim_socketcan_channel"]

#: ``--sim-bus``: the userspace socketcand hub on loopback, or a kernel SocketCAN channel.
SIM_BUSES = ("hub", "socketcan")


class SimulatorError(RuntimeError):
    pass


def check_sim_inputs(flags: list[str]) -> str:
    """``python -m firmware_sim --check FLAGS``: the simulator validates its own inputs (truth
    file, fault specs) and exits. Returns its ok line; :class:`SimulatorError` holds its error
    (one line of it: the last, should it ever print a traceback)."""
    try:
        r = subprocess.run([sys.executable, "-m", "firmware_sim", "--check", *flags],
                           stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=60,
                           check=False)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise SimulatorError(f"python -m firmware_sim --check failed: {exc}") from None
    if r.returncode != 0:
        msg = r.stderr.strip() or r.stdout.strip() or f"exit {r.returncode}"
        if "Traceback (most recent call last)" in msg:
            msg = msg.splitlines()[-1]
        raise SimulatorError(msg.removeprefix("firmware_sim: "))
    return r.stdout.strip().removeprefix("firmware_sim: ")


_TRUTH_PREFIX = "truth config: "  # how firmware_sim/__main__.py starts a truth file's error


def input_error(exc: SimulatorError, key: str) -> ConfigError:
    """A refusal of :func:`check_sim_inputs` as a bad input (exit 2): blamed on
    ``simulation.truth`` when it is the truth file's, else on ``key``."""
    msg = str(exc)
    if msg.startswith(_TRUTH_PREFIX):
        return ConfigError("simulation.truth", "", msg.removeprefix(_TRUTH_PREFIX))
    return ConfigError(key, "", msg)


def sim_socketcan_channel(args) -> str | None:
    """``--sim-bus socketcan``: the kernel CAN channel the simulated drives join (python-can's
    ``-c``, default vcan0), opened once here so that a missing one is a bad input (exit 2);
    None for the userspace hub. The loop then uses python-can's socketcan interface on it."""
    kind = getattr(args, "sim_bus", None) or "hub"
    if kind == "hub":
        return None
    if not getattr(args, "sim", False):
        raise ConfigError("--sim-bus", kind, "is where the simulated drives go: add --sim")
    interface = vars(args).get("interface")
    if interface not in (None, "socketcan"):
        raise ConfigError("--sim-bus", kind, f"the simulated drives on SocketCAN are reached "
                          f"with python-can's socketcan interface, not -i {interface}")
    channel = vars(args).get("channel") or "vcan0"
    import socket

    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind((channel,))
    except (OSError, AttributeError) as exc:
        # the bus is not there, as for `pumhil run -i socketcan`: exit 4 with the fix
        from pumhil.ops import kernelcan

        why = getattr(exc, "strerror", None) or exc
        problem = kernelcan.kernel_can_problem()
        fix = (kernelcan.KERNEL_CAN_FIX if problem else
               f"sudo modprobe vcan && sudo ip link add dev {channel} type vcan && "
               f"sudo ip link set up {channel}")
        raise kernelcan.BusUnavailable("--sim-bus", f"{kind} -c {channel}",
                                       f"cannot open kernel CAN channel {channel}: "
                                       f"{problem or why}", fix) from None
    return channel


def sim_yaml_path() -> Path | None:
    """firmware_sim's own sim.yaml, located as a package data file (not imported)."""
    spec = importlib.util.find_spec("firmware_sim")
    if spec is None or not spec.submodule_search_locations:
        return None
    p = Path(list(spec.submodule_search_locations)[0]) / "sim.yaml"
    return p if p.exists() else None


def _preexec(realtime_priority: int | None, cpus: set[int] | None):
    def fn() -> None:  # runs in the child between fork and exec: no exceptions may escape
        try:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
            libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
            libc.prctl(29, ctypes.c_ulong(1), 0, 0, 0)  # PR_SET_TIMERSLACK 1 ns: prompt wake-ups
        except Exception:  # noqa: BLE001
            pass
        if cpus:
            try:
                os.sched_setaffinity(0, cpus)
            except Exception:  # noqa: BLE001
                pass
        if realtime_priority:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime_priority))
            except Exception:  # noqa: BLE001
                pass
    return fn


class Simulator:
    """One ``python -m firmware_sim`` on a free loopback port, or on a kernel CAN channel."""

    _live: list[Simulator] = []

    def __init__(self, *, lockstep: bool, node_ids: tuple[int, int], host_time_s: float,
                 log_path: Path, config_dir: Path, realtime_priority: int | None = None,
                 cpus: set[int] | None = None, seed: int | None = None,
                 extra_args: list[str] | None = None, socketcan_channel: str | None = None,
                 unixcan: bool = False):
        self.lockstep = lockstep
        self.node_ids = node_ids
        self.host_time_s = host_time_s
        self.log_path = Path(log_path)
        self.config_dir = Path(config_dir)
        self.realtime_priority = realtime_priority
        self.cpus = cpus
        self.seed = seed
        self.extra_args = extra_args or []
        #: None: the userspace hub on a free loopback port; else the kernel channel it joins
        self.socketcan_channel = socketcan_channel
        #: also serve the hub on an abstract Unix socket (python-can interface unixcan,
        #: pumhil/ops/unixcan.py): :attr:`unixcan_kwargs` once started
        self.unixcan = unixcan and socketcan_channel is None
        self.proc: subprocess.Popen | None = None
        self.bus_kwargs: dict | None = None
        self.unixcan_kwargs: dict | None = None
        self._log: TextIO | None = None
        self._reader: threading.Thread | None = None
        self.stats_line = ""

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def _config_file(self) -> Path:
        src = sim_yaml_path()
        data: dict[str, Any] = {}
        if src is not None:
            data = yaml.safe_load(src.read_text()) or {}
        clock = dict(data.get("clock") or {})
        clock["host_time_s"] = float(self.host_time_s)
        data["clock"] = clock
        out = self.config_dir / "sim.yaml"
        out.write_text("# firmware_sim/sim.yaml as pumhil run --sim passed it (clock.host_time_s "
                       "from loop.host_time_s)\n" + yaml.safe_dump(data, sort_keys=False))
        return out

    def start(self, timeout_s: float = 20.0) -> dict:
        """Start it and wait for its ready line; returns the python-can kwargs of its bus."""
        bus = (["--interface", "hub", "--host", "127.0.0.1", "--port", "0"]
               if self.socketcan_channel is None
               else ["--interface", "socketcan", "--channel", self.socketcan_channel])
        if self.unixcan:
            # abstract: no file to remove, whatever ends the simulator
            bus += ["--unixcan", f"@pumhil-sim-{os.getpid()}-{os.urandom(4).hex()}"]
        cmd = [sys.executable, "-m", "firmware_sim", *bus, "--config", str(self._config_file()),
               "--node-x", str(self.node_ids[0]), "--node-y", str(self.node_ids[1])]
        if self.lockstep:
            cmd.append("--lockstep")
        if self.seed is not None:
            cmd += ["--seed", str(self.seed)]
        cmd += self.extra_args
        self._log = log = open(self.log_path, "w", encoding="utf-8")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                     stderr=log, text=True, bufsize=1,
                                     start_new_session=True,
                                     preexec_fn=_preexec(self.realtime_priority, self.cpus))
        Simulator._live.append(self)
        assert self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        end = time.monotonic() + timeout_s
        line = ""
        try:
            while time.monotonic() < end:
                if not sel.select(max(0.0, end - time.monotonic())):
                    continue
                line = self.proc.stdout.readline()
                if not line:
                    break
                log.write(line)
                if line.startswith("python-can:"):
                    self.bus_kwargs = _parse_ready(line)
                    self.unixcan_kwargs = _parse_unixcan(line)
                    break
        finally:
            sel.close()
        if self.bus_kwargs is None:
            code = self.proc.poll()
            self.stop()
            err = self.log_path.read_text(errors="replace").strip()[-2000:]
            raise SimulatorError(f"the simulator did not start (exit {code}): {err or line}")
        self._reader = threading.Thread(target=self._drain, name="sim-stdout", daemon=True)
        start_without_stop_signals(self._reader)
        return dict(self.bus_kwargs)

    def _drain(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None and self._log is not None
        for line in self.proc.stdout:
            if line.startswith("firmware_sim stats:"):
                self.stats_line = line.strip()
            try:
                self._log.write(line)
                self._log.flush()
            except (ValueError, OSError):
                return

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, grace_s: float = 2.0) -> int | None:
        """SIGTERM, wait, SIGKILL. Idempotent; returns the exit code."""
        p = self.proc
        if p is None:
            return None
        if p.poll() is None:
            try:
                p.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                p.wait(grace_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        if self._reader is not None:
            self._reader.join(1.0)
        if p.stdout is not None:
            try:
                p.stdout.close()
            except OSError:
                pass
        if self._log is not None and not self._log.closed:
            self._log.close()
        if self in Simulator._live:
            Simulator._live.remove(self)
        return p.returncode


def _parse_ready(line: str) -> dict:
    kv = dict(part.split("=", 1) for part in line.split(":", 1)[1].split() if "=" in part)
    out: dict = {"interface": kv.get("interface", "socketcand")}
    if "host" in kv:
        out["host"] = kv["host"]
    if "port" in kv:
        out["port"] = int(kv["port"])
    if "channel" in kv:
        out["channel"] = kv["channel"]
    if out["interface"] == "socketcand":
        out["tcp_tune"] = True
    return out


def _parse_unixcan(line: str) -> dict | None:
    """The python-can kwargs of the ready line's ``unixcan=PATH`` (None: not served)."""
    kv = dict(part.split("=", 1) for part in line.split(":", 1)[1].split() if "=" in part)
    if "unixcan" not in kv:
        return None
    out: dict = {"interface": "unixcan", "path": kv["unixcan"]}
    if "channel" in kv:
        out["channel"] = kv["channel"]
    return out


@atexit.register
def _stop_all() -> None:
    for s in list(Simulator._live):
        try:
            s.stop(grace_s=1.0)
        except Exception:  # noqa: BLE001 - best effort at exit
            pass
