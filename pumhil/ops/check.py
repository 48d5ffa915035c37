"""``pumhil check``: is this machine, this bus and this stage ready for a run?

Every finding is ``ok``, ``warning`` or ``error`` with the fix in one line. Exit code 0 when
nothing is an error; 4 when the bus, a node or the kernel's CAN is the problem; 2 when only
the configuration is.

What it looks at, in order:

* **python-can**: version, the configured interface known and its backend importable;
* **kernel**: ``socket.AF_CAN`` and a PF_CAN raw socket, vcan, the SocketCAN channel (up,
  bit rate, controller state, txqueuelen);
* **real time**: SCHED_FIFO at ``loop.priority`` on a throwaway thread, RLIMIT_MEMLOCK and
  ``mlockall`` in a throwaway process, the CPUs the loop can be pinned to;
* **configuration**: limits consistent with each other (soft < hard, ...), every experiment
  inside them, and the latency budget: the configured bus's sample-to-actuation latency
  against the exact sampled-loop check of the configured gains (``pumhil.offline.budget``);
* **bus**: opened at the configured bit rate; every configured node's heartbeat and NMT state
  within ``--listen`` seconds (nodes that answer but are not configured are named); one
  encoder reading per axis (one SYNC; a node that is not operational is started for it and
  put back into its NMT state afterwards). No RPDO is ever sent: the power stages are never
  enabled by ``pumhil check``.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can

from pumhil.exitcodes import EXIT_BAD_INPUT, EXIT_BUS_FAILURE, EXIT_OK
from pumhil.ops import probe
from pumhil.ops.kernelcan import (
    KERNEL_CAN_FIX,
    SOCKETCAND_FIX,
    bringup_fix,
    kernel_can_problem,
    open_fix,
)
from pumhil.protocol.cia402 import decode_statusword
from pumhil.protocol.definitions import NmtCommand, NmtState, State

__all__ = ["Finding", "Checker", "main", "OK", "WARNING", "ERROR", "bringup_fix"]

OK, WARNING, ERROR = "ok", "warning", "error"
MIN_PYTHON_CAN = (4, 4)
#: SYNCs sent for one encoder reading, until every node has answered one
ENCODER_ATTEMPTS = 4  # each SYNC waits 0.25 s: a loaded machine answers late, a missing node costs 1 s


@dataclass
class Finding:
    check: str
    level: str                 # ok | warning | error
    message: str
    fix: str = ""
    kind: str = "bus"          # bus | config | host: decides the exit code of an error

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def _version_tuple(v: str) -> tuple[int, ...]:
    out = []
    for part in v.split(".")[:3]:
        digits = "".join(ch for ch in part if ch.isdigit())
        out.append(int(digits or 0))
    return tuple(out)


def _ip_link(channel: str) -> dict | None:
    """``ip -details -json link show CHANNEL`` as a dict (None without iproute2 or the link)."""
    import json

    try:
        r = subprocess.run(["ip", "-details", "-json", "link", "show", channel],
                           capture_output=True, text=True, timeout=3)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if r.returncode != 0:
        return None
    try:
        data = json.loads(r.stdout)
    except ValueError:
        return None
    return data[0] if data else None


class Checker:
    """Runs the checks and collects :class:`Finding` s."""

    def __init__(self, stage, bus_kwargs: dict[str, Any] | None, *, controller: str | None = None,
                 listen_s: float = 1.0, passive: bool = False, fd: bool = False,
                 data_bitrate: float | None = None, sim_note: str = ""):
        self.stage = stage
        self.bus_kwargs = dict(bus_kwargs or {})
        self.controller = controller
        self.listen_s = listen_s
        self.passive = passive
        self.fd = fd
        self.data_bitrate = data_bitrate
        self.sim_note = sim_note
        self.bus_error = ""        # why the bus settings did not resolve (pumhil.ops.run)
        self.findings: list[Finding] = []
        #: standard CANopen devices (drives.profile): what commissioning will write; None for
        #: the bridge or when their EDS files are wrong (a finding)
        self.devices: Any = None
        self.heartbeats: dict[int, list[tuple[float, int]]] = {}
        self.other_frames: dict[str, int] = {}

    # ------------------------------------------------------------------ bookkeeping
    def add(self, check: str, level: str, message: str, fix: str = "", kind: str = "bus") -> Finding:
        f = Finding(check, level, message, fix, kind)
        self.findings.append(f)
        return f

    @property
    def interface(self) -> str | None:
        return self.bus_kwargs.get("interface")

    @property
    def channel(self) -> str | None:
        ch = self.bus_kwargs.get("channel")
        return None if ch is None else str(ch)

    @property
    def bitrate(self) -> int:
        b = self.bus_kwargs.get("bitrate") or self.stage.bus.bitrate or 1_000_000
        return int(b)

    def exit_code(self) -> int:
        errors = [f for f in self.findings if f.level == ERROR]
        if not errors:
            return EXIT_OK
        if any(f.kind in ("bus", "host") for f in errors):
            return EXIT_BUS_FAILURE
        return EXIT_BAD_INPUT

    def run(self, bus: bool = True) -> list[Finding]:
        self.check_python_can()
        self.check_kernel()
        self.check_realtime()
        self.check_limits()
        self.check_experiments()
        self.check_latency()
        self.check_devices()
        if bus:
            self.check_bus()
        return self.findings

    # ------------------------------------------------------------------ standard devices
    def check_devices(self) -> None:
        """drives.profile: the nodes' EDS files and the mappings pumhil run will write."""
        from pumhil.ops.commission import CommissionError, build_plan

        try:
            self.devices = build_plan(self.stage)
        except CommissionError as exc:
            self.add("devices", ERROR, str(exc), "fix drives.<axis>.eds (or the EDS file) in the stage config",
                     kind="config")
            return
        if self.devices is not None:
            nodes = ", ".join(f"{n.who} {n.eds.name}" for n in self.devices.nodes)
            self.add("devices", OK, f"{self.stage.drives.profile}: {nodes}; pumhil run commissions them by SDO",
                     kind="config")

    def _inspect_devices(self, bus: can.BusABC) -> None:
        """Identity and mappings now, by SDO reads only (pumhil.ops.commission.inspect)."""
        from pumhil.ops.commission.inspect import inspect

        for level, check, text, fix in inspect(self.devices, bus):
            self.add(check, level, text, fix)

    # ------------------------------------------------------------------ python-can
    def check_python_can(self) -> None:
        import can

        v = getattr(can, "__version__", "0")
        if _version_tuple(v) >= MIN_PYTHON_CAN:
            self.add("python-can", OK, f"python-can {v} (>= {'.'.join(map(str, MIN_PYTHON_CAN))})",
                     kind="host")
        else:
            self.add("python-can", ERROR, f"python-can {v} is older than "
                     f"{'.'.join(map(str, MIN_PYTHON_CAN))}", "python3 -m pip install -U 'python-can>=4.4'",
                     kind="host")
        name = self.interface
        if name is None:
            self.add("interface", ERROR, self.bus_error or "no CAN interface configured",
                     "pass -i socketcan -c can0 (or set bus.interface / CAN_INTERFACE), or use --sim",
                     kind="config")
            return
        if name not in can.VALID_INTERFACES:
            self.add("interface", ERROR, f"python-can has no interface {name!r}",
                     f"one of: {', '.join(sorted(can.VALID_INTERFACES))}", kind="config")
            return
        backend = can.interfaces.BACKENDS.get(name)
        if backend is None:  # a plugin interface (entry point): importable when opened
            self.add("interface", OK, f"interface {name} (plugin)", kind="host")
            return
        module, cls = backend
        import importlib

        try:
            mod = importlib.import_module(module)
            getattr(mod, cls)
        except Exception as exc:  # noqa: BLE001 - a vendor driver may fail any way
            self.add("interface", ERROR, f"interface {name}: backend {module}.{cls} does not "
                     f"import ({type(exc).__name__}: {exc})",
                     f"install the vendor driver / python package for {name} (python-can docs: "
                     f"Hardware Interfaces)", kind="host")
            return
        self.add("interface", OK, f"interface {name} ({module}.{cls})", kind="host")

    # ------------------------------------------------------------------ kernel
    def check_kernel(self) -> None:
        need = self.interface == "socketcan"
        lvl = ERROR if need else WARNING
        why = "" if need else " (only needed for SocketCAN hardware; the simulator's userspace bus works without)"
        problem = kernel_can_problem()  # the text and fix of pumhil run's, too
        if problem:
            self.add("kernel CAN", lvl, problem + why, KERNEL_CAN_FIX, kind="host")
        else:
            self.add("kernel CAN", OK, "PF_CAN raw socket opens (SocketCAN available)", kind="host")
        vcan = Path("/sys/class/net/vcan0").exists()
        if vcan:
            self.add("vcan", OK, "vcan0 exists (kernel virtual CAN for tests)", kind="host")
        else:
            self.add("vcan", WARNING, "no vcan0 (the SocketCAN tests skip without it)",
                     "sudo modprobe vcan && sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0",
                     kind="host")
        if need and self.channel:
            self._check_channel(self.channel)

    def _check_channel(self, ch: str) -> None:
        fix = bringup_fix(ch, self.bitrate)
        if not Path(f"/sys/class/net/{ch}").exists():
            self.add(f"channel {ch}", ERROR, f"no network interface {ch} (adapter unplugged or "
                     f"driver not loaded?)", f"check `ip link`; then {fix}")
            return
        info = _ip_link(ch) or {}
        flags = info.get("flags", [])
        up = "UP" in flags or Path(f"/sys/class/net/{ch}/operstate").read_text().strip() in ("up", "unknown")
        if not up:
            self.add(f"channel {ch}", ERROR, f"{ch} is down", fix)
            return
        linkinfo = (info.get("linkinfo") or {})
        kind = linkinfo.get("info_kind")
        data = linkinfo.get("info_data") or {}
        if kind == "vcan":
            self.add(f"channel {ch}", OK, f"{ch} is a vcan (no bit rate, no electrical bus)")
            return
        bt = (data.get("bittiming") or {}).get("bitrate")
        state = data.get("state")
        qlen = info.get("txqlen")
        if bt is not None and int(bt) != self.bitrate:
            self.add(f"channel {ch}", ERROR, f"{ch} runs at {bt} bit/s, the config says "
                     f"{self.bitrate}", fix)
        elif state in ("BUS-OFF", "STOPPED"):
            self.add(f"channel {ch}", ERROR, f"{ch} controller state {state}: check wiring, "
                     f"termination (120 Ω at both ends), bit rate",
                     f"sudo ip link set {ch} type can restart-ms 100; {fix}")
        elif state in ("ERROR-PASSIVE", "ERROR-WARNING"):
            self.add(f"channel {ch}", WARNING, f"{ch} controller state {state}: bus errors "
                     f"(termination, a node at another bit rate, no other node acking?)",
                     "check 120 Ω termination at both ends (60 Ω across CAN_H-CAN_L, power off)")
        else:
            self.add(f"channel {ch}", OK, f"{ch} up at {bt or '?'} bit/s, state {state or '?'}")
        if qlen is not None and int(qlen) < 100:
            self.add(f"channel {ch} queue", WARNING, f"txqueuelen {qlen}: a burst may be dropped "
                     f"(ENOBUFS)", f"sudo ip link set {ch} txqueuelen 1000")

    # ------------------------------------------------------------------ real time
    def check_realtime(self) -> None:
        lc = self.stage.loop
        grant = ("sudo setcap cap_sys_nice,cap_ipc_lock+ep $(readlink -f $(which python3)) "
                 "(or run as root / raise `ulimit -r 99` and `ulimit -l unlimited`)")
        if not lc.realtime:
            self.add("real time", WARNING, "loop.realtime is false: the loop runs at normal priority",
                     "--set loop.realtime=true", kind="config")
        else:
            ok, err = _try_fifo(lc.priority) if lc.scheduler == "fifo" else (False, "")
            if lc.scheduler != "fifo":
                self.add("SCHED_FIFO", WARNING, "loop.scheduler is other: the loop runs at normal "
                         "priority (pinned, memory locked) and cycles will be late under load",
                         "--set loop.scheduler=fifo", kind="config")
            elif ok:
                self.add("SCHED_FIFO", OK, f"SCHED_FIFO priority {lc.priority} permitted", kind="host")
            else:
                self.add("SCHED_FIFO", WARNING, f"SCHED_FIFO priority {lc.priority} not permitted "
                         f"({err}): the loop runs at normal priority and cycles will be late under load",
                         grant, kind="host")
            ok, msg = _try_mlockall()
            if ok:
                self.add("memory lock", OK, msg, kind="host")
            else:
                self.add("memory lock", WARNING, msg + ": page faults may delay cycles", grant, kind="host")
        try:
            cpus = sorted(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cpus = []
        if lc.cpu is not None and cpus and lc.cpu not in cpus:
            self.add("CPUs", ERROR, f"loop.cpu {lc.cpu} is not among the usable CPUs {cpus}",
                     f"--set loop.cpu={cpus[-1]}", kind="config")
        elif len(cpus) < 2:
            self.add("CPUs", WARNING, f"{len(cpus) or '?'} usable CPU: the loop shares it with "
                     f"everything else", "run on a machine with >= 2 cores (ideally isolcpus=N "
                     "for the loop's CPU)", kind="host")
        else:
            target = lc.cpu if lc.cpu is not None else cpus[-1]
            isolated = _isolated_cpus()
            note = f"; CPU {target} isolated" if target in isolated else (
                f" (tip: isolcpus={target} on the kernel command line keeps it for the loop)")
            self.add("CPUs", OK, f"{len(cpus)} CPUs, the loop goes on CPU {target}{note}", kind="host")
        rt = Path("/sys/kernel/realtime")
        try:
            preempt = "PREEMPT_RT" in os.uname().version or (rt.exists() and rt.read_text().strip() == "1")
        except OSError:
            preempt = False
        self.add("kernel", OK, "PREEMPT_RT kernel" if preempt else
                 f"stock kernel {os.uname().release} (expect occasional lateness of ~100 µs; "
                 f"a PREEMPT_RT kernel tightens it)", kind="host")

    # ------------------------------------------------------------------ configuration
    def check_limits(self) -> None:
        lim, ax = self.stage.limits, self.stage.axes
        problems = []
        if not lim.soft_stroke_mm < lim.hard_stroke_mm:
            problems.append((f"soft stroke ±{lim.soft_stroke_mm:g} mm is not inside the hard "
                             f"stroke ±{lim.hard_stroke_mm:g} mm",
                             f"--set limits.soft_stroke_mm={0.95 * lim.hard_stroke_mm:g}"))
        if lim.hard_stroke_mm > 10.0:
            problems.append((f"hard stroke ±{lim.hard_stroke_mm:g} mm exceeds the C-185's ±10 mm",
                             "--set limits.hard_stroke_mm=10"))
        if not lim.following_error_mm < lim.soft_stroke_mm:
            problems.append((f"following-error limit {lim.following_error_mm:g} mm is not below "
                             f"the soft stroke", "--set limits.following_error_mm=0.2"))
        step = lim.velocity_mm_s * self.stage.loop.period_s
        if not lim.encoder_jump_mm > step:
            problems.append((f"encoder-jump limit {lim.encoder_jump_mm:g} mm is not above one "
                             f"period at the velocity limit ({step:g} mm): a legal move would trip",
                             f"--set limits.encoder_jump_mm={2 * step:g}"))
        if self.stage.loop.lead_in_speed_mm_s > lim.velocity_mm_s:
            problems.append((f"lead-in speed {self.stage.loop.lead_in_speed_mm_s:g} mm/s is above the "
                             f"velocity limit", f"--set loop.lead_in_speed_mm_s={lim.velocity_mm_s / 10:g}"))
        for name, a in (("x", ax.x), ("y", ax.y)):
            if abs(a.offset_mm) >= lim.hard_stroke_mm:
                problems.append((f"axes.{name}.offset_mm {a.offset_mm:g} is outside the stroke",
                                 f"--set axes.{name}.offset_mm=0"))
        if ax.x.node_id == ax.y.node_id:
            problems.append((f"both axes have node id {ax.x.node_id}",
                             "--set axes.y.node_id=2 (X = 1, Y = 2 by default)"))
        for msg, fix in problems:
            self.add("limits", ERROR, msg, fix, kind="config")
        if not problems:
            self.add("limits", OK, f"soft ±{lim.soft_stroke_mm:g} < hard ±{lim.hard_stroke_mm:g} mm, "
                     f"following error {lim.following_error_mm * 1000:g} µm, velocity "
                     f"{lim.velocity_mm_s:g} mm/s, command ±{lim.command_v:g} V; node ids "
                     f"x={ax.x.node_id} y={ax.y.node_id}", kind="config")

    def check_experiments(self) -> None:
        from pumhil.config import list_experiments, load_experiment
        from pumhil.config.schema import ConfigError

        bad = []
        names = list_experiments()
        for n in names:
            try:
                load_experiment(n, self.stage.limits)
            except ConfigError as exc:
                bad.append(str(exc))
        for b in bad:
            self.add("experiments", ERROR, b, "fix the experiment file or the limits", kind="config")
        if not bad:
            self.add("experiments", OK, f"all {len(names)} experiments fit the limits", kind="config")

    def check_latency(self) -> None:
        from pumhil.controllers import registry
        from pumhil.offline import budget

        lc = self.stage.loop
        fd = self.fd
        data_br = (self.data_bitrate or 5_000_000) if fd else None
        label = (f"CAN FD {self.bitrate / 1e6:g}/{data_br / 1e6:g} Mbit/s" if data_br is not None
                 else f"classic CAN {self.bitrate / 1e6:g} Mbit/s")
        from pumhil.protocol.timing import stage_cycle_budget

        # the profile's PDO lengths: a cia402 TPDO is 6 bytes, not the bridge's 8
        b = stage_cycle_budget(self.stage, self.bitrate, lc.host_time_s, fd, data_br)
        if b.schedule_s > lc.period_s:
            self.add("bus budget", ERROR, f"one cycle needs {b.schedule_s * 1e6:.0f} µs of bus and "
                     f"host time on {label}, more than the {lc.period_s * 1e6:.0f} µs period",
                     "a faster bus (--fd) or a longer loop.period_s", kind="config")
        else:
            self.add("bus budget", OK, f"{label}: cycle {b.schedule_s * 1e6:.0f} µs of "
                     f"{lc.period_s * 1e6:.0f} µs (load {b.total_load * 100:.0f} %), latency X "
                     f"{b.latency_s[0] * 1e6:.0f} µs, Y {b.latency_s[1] * 1e6:.0f} µs "
                     f"(host time {lc.host_time_s * 1e6:.0f} µs)", kind="config")
        comp = self.stage.controllers.delay_compensation_s
        controllers = [self.controller] if self.controller else [registry.DEFAULT]
        for c in controllers:
            if budget.family(c) is None:
                self.add(f"latency {c}", WARNING,
                         f"not checked: the exact latency check knows the built-in controllers' "
                         f"linear parts only, and {c} is a plugin ({registry.info(c).origin})",
                         f"simulate it with the bus latency: pumhil compare --controller {c} "
                         f"--latency-us {max(b.latency_s) * 1e6:.0f}", kind="config")
                continue
            vs = budget.verdict(self.stage, c, bitrate_bps=self.bitrate, fd=fd,
                                data_bitrate_bps=data_br, host_time_s=lc.host_time_s,
                                period_s=lc.period_s)
            bad = [v for v in vs if not v.stable]
            parts = []
            for v in vs:
                m = ("unstable at any latency" if v.max_latency_s is None
                     else f"stable up to {v.max_latency_s * 1e6:.0f} µs")
                parts.append(f"{v.axis.upper()} {v.latency_s * 1e6:.0f} µs -> ρ {v.spectral_radius:.3f} ({m})")
            text = f"{c} gains on {label}, nominal model: " + "; ".join(parts)
            if not bad:
                self.add(f"latency {c}", OK, "the gains survive the bus: " + text, kind="config")
                continue
            worst = max(v.latency_s for v in bad)
            fix = "; or ".join(budget.fixes(self.stage, c, vs, bitrate_bps=self.bitrate, fd=fd,
                                            host_time_s=lc.host_time_s, period_s=lc.period_s))
            if comp > 0 and comp >= 0.8 * worst:
                self.add(f"latency {c}", OK,
                         f"{text}; compensated: controllers.delay_compensation_s = {comp * 1e6:.0f} µs "
                         f"(the exact check does not model the prediction; the simulated sweep, "
                         f"docs/latency-sweep.md, is stable to 850-900 µs with it)", kind="config")
            else:
                self.add(f"latency {c}", WARNING,
                         "the gains do not survive the bus on the nominal model: " + text
                         + (f"; delay compensation {comp * 1e6:.0f} µs is below the latency" if comp else ""),
                         fix, kind="config")

    # ------------------------------------------------------------------ the bus
    def check_bus(self) -> None:
        import can

        if self.interface is None:
            return
        kw = {k: v for k, v in self.bus_kwargs.items()}
        where = " ".join(f"{k}={v}" for k, v in kw.items() if k not in ("tcp_tune",))
        if self.interface == "socketcand":
            # python-can's client retries a refused connection for 10 s, logging each try
            host, port = kw.get("host"), kw.get("port")
            try:
                if port is None:
                    raise ValueError("no port given")
                socket.create_connection((host, int(port)), timeout=1.0).close()
            except (OSError, TypeError, ValueError) as exc:
                self.add("bus", ERROR, f"the bus is unreachable: no socketcand server at "
                         f"{host}:{port} ({exc})", SOCKETCAND_FIX)
                return
        try:
            bus = can.Bus(ignore_config=True, **kw)
        except Exception as exc:  # noqa: BLE001 - every backend fails its own way
            problem = kernel_can_problem() if self.interface == "socketcan" else None
            if problem:  # as pumhil run says it (pumhil.ops.kernelcan)
                self.add("bus", ERROR, f"the bus is unreachable: cannot open {where}: {problem}",
                         KERNEL_CAN_FIX)
                return
            fix = open_fix(self.interface, self.channel, self.bitrate)
            self.add("bus", ERROR, f"the bus is unreachable: cannot open {where}: "
                     f"{type(exc).__name__}: {exc}", fix)
            return
        try:
            self.add("bus", OK, f"opened {where}" + (f" ({self.sim_note})" if self.sim_note else ""))
            if self.interface == "socketcand":
                time.sleep(probe.SOCKETCAND_GRACE_S)
            self._listen(bus)
            self._report_nodes()
            if self.devices is not None and not self.passive:
                self._inspect_devices(bus)
                self.add("encoders", OK, "standard devices: the encoders are read once commissioned, by pumhil run")
            elif not self.passive:
                self._read_encoders(bus)
        finally:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001
                pass

    def _listen(self, bus: can.BusABC) -> None:
        """Heartbeats of every node for up to ``listen_s`` (early out once every configured
        node has sent probe.BEATS_FOR_PERIOD, which also measures their period)."""
        heard = probe.listen(bus, self.listen_s,
                             enough=(self.stage.axes.x.node_id, self.stage.axes.y.node_id))
        self.heartbeats, self.other_frames = heard.heartbeats, heard.other_frames
        errors = heard.error_frames
        if errors:
            self.add("bus errors", WARNING, f"{errors} error frames in {self.listen_s:g} s",
                     "check termination (120 Ω at both ends), wiring (CAN_H, CAN_L, GND) and "
                     "that every node runs at the same bit rate")
        busy = {k: v for k, v in self.other_frames.items() if k in ("SYNC", "TPDO1", "RPDO1")}
        if busy:
            self.add("bus traffic", WARNING, "another host is driving the bus (" +
                     ", ".join(f"{v} {k}" for k, v in busy.items()) + f" in {self.listen_s:g} s)",
                     "stop the other pumhil run (or host) first")

    def _report_nodes(self) -> None:
        configured = {self.stage.axes.x.node_id: "x", self.stage.axes.y.node_id: "y"}
        others = sorted(n for n in self.heartbeats if n not in configured)
        hb_cfg = self.stage.safety.heartbeat_period_s
        for node, axis in configured.items():
            seen = self.heartbeats.get(node)
            who = f"node {node} (axis {axis})"
            if not seen:
                hint = (f"; node{'s' if len(others) > 1 else ''} {', '.join(map(str, others))} "
                        f"answer{'' if len(others) > 1 else 's'} instead: wrong node id in the "
                        f"stage config?" if others else "")
                self.add(f"heartbeat {who}", ERROR,
                         f"{who}: no heartbeat within {self.listen_s:g} s{hint}",
                         (f"--set axes.{axis}.node_id={others[0]}" if others else
                          "check the drive's power, its node id, the bit rate, CAN_H/CAN_L/GND "
                          "wiring and 120 Ω termination at both ends"), kind="bus")
                continue
            state = seen[-1][1]
            period = ""
            p = probe.heartbeat_period_s(seen)
            if p is not None:
                period = f", heartbeat every {p * 1000:.0f} ms"
                if abs(p - hb_cfg) > 0.25 * hb_cfg:
                    self.add(f"heartbeat period {who}", WARNING,
                             f"{who} sends heartbeats every {p * 1000:.0f} ms, the config expects "
                             f"{hb_cfg * 1000:.0f} ms", f"--set safety.heartbeat_period_s={p:.3f}",
                             kind="config")
            level = OK
            text = f"{who}: NMT {probe.nmt_name(state)}{period}"
            if state == NmtState.STOPPED:
                level = WARNING
                text += " (stopped: pumhil run starts it)"
            self.add(f"heartbeat {who}", level, text)
        for n in others:
            self.add(f"node {n}", WARNING, f"node {n} answers but is not configured "
                     f"(state {probe.nmt_name(self.heartbeats[n][-1][1], '?')})",
                     "a third drive on the bus, or a node id mismatch in the stage config")

    def _read_encoders(self, bus: can.BusABC) -> None:
        """One SYNC (up to three, until each answers), the TPDO of every configured node that
        sent a heartbeat (pumhil/ops/probe.py). A node that is not operational is started (NMT
        START to that node only) and put back afterwards. No RPDO is sent: the drive stays in
        SWITCH_ON_DISABLED (or whatever 402 state it is in)."""
        ax = self.stage.axes
        nodes = [(n, a, cfg) for n, a, cfg in ((ax.x.node_id, "x", ax.x), (ax.y.node_id, "y", ax.y))
                 if self.heartbeats.get(n)]
        if not nodes:
            return
        failed: list[tuple[int, NmtCommand]] = []
        got: dict[int, probe.Tpdo] = {}
        try:
            with probe.operational(bus, {n: self.heartbeats[n][-1][1] for n, _, _ in nodes}, failed):
                for _ in range(ENCODER_ATTEMPTS):
                    got.update(probe.sync_round(bus, [n for n, _, _ in nodes if n not in got],
                                                counter=1, window_s=0.25))
                    if len(got) == len(nodes):
                        break
        finally:  # reported even when the bus failed: never leave a node running unsaid
            for n, cmd in failed:
                self.add(f"node {n}", WARNING, f"could not put node {n} back with NMT {cmd.name}",
                         f"power-cycle the drive or send NMT {cmd.name} (cansend can0 000#{int(cmd):02X}{n:02X})")
        for n, a, cfg in nodes:
            self._report_encoder(n, a, cfg, got.get(n))

    def _report_encoder(self, n: int, a: str, cfg: Any, tpdo: probe.Tpdo | None) -> None:
        """One axis's encoder reading as a finding: where it is, and whether a run may start."""
        lim = self.stage.limits
        who = f"node {n} (axis {a})"
        if tpdo is None:
            self.add(f"encoder {a}", ERROR, f"{who}: no TPDO after SYNC (heartbeat seen, "
                     f"process data not answering)", "check that the drive firmware speaks "
                     "docs/protocol.md (TPDO1 on SYNC in NMT operational)")
            return
        counts, sw, _ = tpdo
        q = cfg.position_mm(counts)
        s = decode_statusword(sw)
        state = s.state.name.lower()
        flags = [k for k in ("fault", "watchdog_tripped", "internal_limit", "pos_limit_switch",
                             "neg_limit_switch") if getattr(s, k)]
        text = (f"{who}: position {q:+.4f} mm ({counts} counts), drive {state}, statusword "
                f"0x{sw:04X}" + (f" [{', '.join(flags)}]" if flags else ""))
        if abs(q) > lim.hard_stroke_mm:
            self.add(f"encoder {a}", ERROR, text + f": outside the ±{lim.hard_stroke_mm:g} mm stroke",
                     f"check axes.{a}.offset_mm / direction / resolution_um in the stage config",
                     kind="config")
        elif abs(q) > lim.soft_stroke_mm:
            self.add(f"encoder {a}", ERROR, text + f": outside the soft stroke ±{lim.soft_stroke_mm:g} mm "
                     "(a run would trip at once)", "power off and move the stage by hand toward 0, "
                     f"or correct axes.{a}.offset_mm")
        elif s.pos_limit_switch or s.neg_limit_switch:
            self.add(f"encoder {a}", ERROR, text + ": on a limit switch",
                     "power off and move the stage off the switch by hand")
        elif s.state is State.OPERATION_ENABLED:
            self.add(f"encoder {a}", WARNING, text + ": the drive is enabled (another host in "
                     "control?)", "stop the other host; pumhil check never enables a drive")
        elif s.fault:
            if self.stage.safety.reset_faults_on_start:
                self.add(f"encoder {a}", WARNING, text + ": a latched fault (pumhil run resets "
                         "it once at start, safety.reset_faults_on_start)", "")
            else:
                self.add(f"encoder {a}", ERROR, text + ": a latched fault and "
                         "safety.reset_faults_on_start is false",
                         "--set safety.reset_faults_on_start=true, or reset the drive")
        else:
            self.add(f"encoder {a}", OK, text + f", inside ±{lim.soft_stroke_mm:g} mm")


def _try_fifo(priority: int) -> tuple[bool, str]:
    """SCHED_FIFO on a throwaway thread (Linux applies sched_setscheduler(0) to the caller)."""
    out: list = [False, ""]

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            out[0] = True
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (PermissionError, OSError, AttributeError) as exc:
            out[1] = str(exc)

    t = threading.Thread(target=probe, name="pumhil-check-fifo", daemon=True)
    t.start()
    t.join(2.0)
    return bool(out[0]), out[1]


def _try_mlockall() -> tuple[bool, str]:
    """RLIMIT_MEMLOCK, and mlockall(MCL_CURRENT | MCL_FUTURE) in a throwaway process."""
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    except (ImportError, OSError):
        return False, "RLIMIT_MEMLOCK unknown"
    lim = "unlimited" if soft == resource.RLIM_INFINITY else f"{soft} bytes"
    code = ("import ctypes, ctypes.util, sys\n"
            "libc = ctypes.CDLL(ctypes.util.find_library('c') or 'libc.so.6', use_errno=True)\n"
            "sys.exit(0 if libc.mlockall(3) == 0 else ctypes.get_errno())\n")
    try:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return False, f"mlockall probe failed ({exc}); RLIMIT_MEMLOCK {lim}"
    if r.returncode == 0:
        if os.geteuid() != 0 and soft != resource.RLIM_INFINITY and soft < (1 << 30):
            return False, (f"mlockall works but RLIMIT_MEMLOCK is {lim}: the loop's locked "
                           f"memory may hit it")
        return True, f"mlockall permitted (RLIMIT_MEMLOCK {lim})"
    return False, f"mlockall not permitted ({os.strerror(r.returncode)}; RLIMIT_MEMLOCK {lim})"


def _isolated_cpus() -> set[int]:
    try:
        text = Path("/sys/devices/system/cpu/isolated").read_text().strip()
    except OSError:
        return set()
    out: set[int] = set()
    for part in filter(None, text.split(",")):
        if "-" in part:
            a, b = part.split("-")
            out.update(range(int(a), int(b) + 1))
        else:
            out.add(int(part))
    return out


# ---------------------------------------------------------------------------- output


_STYLE = {OK: "green", WARNING: "yellow", ERROR: "bold red"}


def render(findings: list[Finding], console, header: str) -> None:
    from rich.markup import escape

    console.print(header, highlight=False)
    width = max((len(f.check) for f in findings), default=10)
    for f in findings:
        tag = f"[{_STYLE[f.level]}]{f.level:<7}[/]"
        console.print(f"{tag} {escape(f.check):<{width}}  {escape(f.message)}", highlight=False,
                      soft_wrap=True)
        if f.fix and f.level != OK:
            console.print(f"        {'':<{width}}  fix: {escape(f.fix)}", highlight=False,
                          soft_wrap=True)
    n = {lvl: sum(1 for f in findings if f.level == lvl) for lvl in (OK, WARNING, ERROR)}
    verdict = "ready" if not n[ERROR] else "NOT ready"
    colour = "green" if not n[ERROR] else "bold red"
    console.print(f"[{colour}]{verdict}[/]: {n[OK]} ok, {n[WARNING]} warning"
                  f"{'s' if n[WARNING] != 1 else ''}, {n[ERROR]} error{'s' if n[ERROR] != 1 else ''}",
                  highlight=False)


def main(args) -> int:
    """``pumhil check`` (see the module doc)."""
    import json
    import tempfile

    from rich.console import Console

    from pumhil.config import load_stage

    stage = load_stage(args.stage, args.overrides)
    sim = None
    sim_note = ""
    sim_inputs = ""
    bus_error = ""
    tmp = None
    try:
        if args.sim:
            from pumhil.ops.simproc import (
                Simulator,
                SimulatorError,
                check_sim_inputs,
                input_error,
            )

            truth = ["--truth", stage.simulation.truth] if stage.simulation.truth else []
            try:  # the simulator's own inputs, validated by it: a bad truth file is exit 2
                sim_inputs = check_sim_inputs(truth)
            except SimulatorError as exc:
                raise input_error(exc, "simulation") from None
            tmp = tempfile.TemporaryDirectory(prefix="pumhil-check-")
            from pumhil.ops.commission import CommissionError, build_plan
            from pumhil.ops.commission.plan import sim_args

            try:  # standard devices: the simulator builds its nodes from the same EDS files
                devices = sim_args(build_plan(stage))
            except CommissionError:
                devices = []  # the checker reports it
            sim = Simulator(lockstep=False, node_ids=(stage.axes.x.node_id, stage.axes.y.node_id),
                            host_time_s=stage.loop.host_time_s, log_path=Path(tmp.name) / "sim.log",
                            config_dir=Path(tmp.name), extra_args=truth + devices)
            try:
                bus_kwargs = sim.start()
            except SimulatorError as exc:
                print(f"pumhil check: error: {exc}", file=sys.stderr)
                return EXIT_BUS_FAILURE
            sim_note = f"the simulator, pid {sim.pid}"
        else:
            from pumhil.config.schema import ConfigError
            from pumhil.ops.run import resolve_bus_kwargs

            try:
                bus_kwargs = resolve_bus_kwargs(stage, args)
            except ConfigError as exc:
                bus_kwargs = {}
                bus_error = str(exc)
        checker = Checker(stage, bus_kwargs, controller=args.controller, listen_s=args.listen,
                          passive=args.passive, fd=bool(getattr(args, "fd", False)),
                          data_bitrate=getattr(args, "data_bitrate", None), sim_note=sim_note)
        checker.bus_error = bus_error
        if sim_inputs:
            checker.add("simulator", OK, sim_inputs.removesuffix("; faults: none"), kind="config")
        checker.run(bus=not args.no_bus)
    finally:
        if sim is not None:
            sim.stop()
        if tmp is not None:
            tmp.cleanup()
    if args.json:
        Path(args.json).write_text(json.dumps([f.as_dict() for f in checker.findings], indent=2) + "\n")
    console = Console(highlight=False)
    where = " ".join(f"{k}={v}" for k, v in bus_kwargs.items() if k != "tcp_tune") or "no bus"
    render(checker.findings, console,
           f"pumhil check: stage {args.stage or 'configs/stage.yaml'}, bus {where}")
    return checker.exit_code()
