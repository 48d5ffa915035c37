"""``pumhil run``'s inputs: everything is validated into a :class:`RunPlan` before any process
starts or any frame is sent (a bad input exits 2): the stage config with ``--set``, the
experiment and its trajectory against the limits, the controller, the bus settings (and that
the bus opens), the simulator's fault specs and truth, the run folder (claimed for this run).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pumhil.config import Experiment, StageConfig, load_experiment, load_stage
from pumhil.config.schema import ConfigError
from pumhil.ops import kernelcan
from pumhil.ops.kernelcan import KERNEL_CAN_FIX, SOCKETCAND_FIX, BusUnavailable, open_fix
from pumhil.ops.run.signals import os_error_text
from pumhil.protocol.timing import lockstep_latency_s  # re-exported: offline uses it too

__all__ = ["RunPlan", "prepare", "resolve_bus_kwargs", "lockstep_latency_s", "claim_run_folder",
           "bus_source", "sim_fault_args", "probe_bus"]


@dataclass
class RunPlan:
    stage: StageConfig
    experiment: Experiment
    controller: str
    telemetry_names: tuple[str, ...]
    sim: bool
    lockstep: bool
    duration_s: float | None
    out_dir: Path
    bus_kwargs: dict[str, Any] | None    # None with --sim: the simulator's, known once started
    bitrate: float
    dashboard: bool
    quiet: bool = False
    #: --sim: extra flags of ``python -m firmware_sim`` (fault injection: --fault, --faults)
    sim_args: tuple[str, ...] = ()
    #: host-side fault injection: the loop's bus wrapped in pumhil.ops.faultbus with these specs
    host_faults: tuple[str, ...] = ()
    #: --sim --sim-bus socketcan: the kernel CAN channel of the simulated drives (None: the
    #: userspace hub)
    sim_channel: str | None = None
    #: stop reasons (rt.safety.Reason labels) this run is meant to end with - an acceptance
    #: step that causes them on purpose (soft_limit, drive_fault, stop): such a stop is the
    #: step's result, reported by the step, not a ``pumhil: fault:`` line on stderr
    expected_stops: tuple[str, ...] = ()
    #: standard CANopen devices (stage drives.profile): what commissioning writes before the
    #: loop starts (pumhil.ops.commission); None: the bridge, nothing to write
    commission: Any = None


# ---------------------------------------------------------------------------- validation


def resolve_bus_kwargs(stage: StageConfig, args: Any) -> dict[str, Any]:
    """The python-can kwargs without --sim: command line > stage config ``bus:`` >
    python-can's own config (~/.canrc, CAN_INTERFACE, CAN_CHANNEL, CAN_BITRATE)."""
    import can
    import can.util

    b = stage.bus
    given: dict[str, Any] = {}
    for key in ("interface", "channel", "bitrate", "host", "port"):
        v = getattr(b, key)
        if v is not None:
            given[key] = v
    given.update(b.kwargs)
    for key in ("interface", "channel", "bitrate", "fd", "data_bitrate", "timing"):
        if key in vars(args):
            given[key] = getattr(args, key)
    given.update(getattr(args, "bus_kwargs", None) or {})
    try:
        cfg = dict(can.util.load_config(config=given))
    except (can.CanInterfaceNotImplementedError, ValueError, TypeError) as exc:
        if given.get("interface") is None:
            raise ConfigError("bus", "bus.interface",
                              "no CAN interface configured: use --sim for the simulator, or "
                              "-i/--interface, bus.interface in the stage config, or "
                              "CAN_INTERFACE") from None
        raise ConfigError("bus", "bus", str(exc)) from None
    if cfg.get("interface") == "socketcand":
        for key in ("host", "port", "channel"):
            if cfg.get(key) is None:
                raise ConfigError("bus", f"bus.{key}", "interface socketcand needs host, port "
                                  "and channel (bus.host/bus.port/bus.channel or --bus-kwargs)")
        cfg.setdefault("tcp_tune", True)
    return {k: v for k, v in cfg.items() if v is not None}


def _default_out(exp: str, controller: str) -> Path:
    stamp = _dt.datetime.now(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path("runs") / f"{stamp}-{exp}-{controller}"


#: The file whose exclusive creation claims a run folder (written in full at the start).
_CLAIM = "config.yaml"


def claim_run_folder(out: Path, default: bool) -> Path:
    """Create the run folder for this run alone: ``mkdir`` without ``exist_ok``, or - for an
    empty folder the user made - the exclusive creation of its config.yaml. Two runs given
    the same ``--out`` cannot both get it; a default name taken in the same second gets a
    ``-2``, ``-3``, ... suffix."""
    base = out
    for n in range(2, 1000):
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            try:
                out.mkdir()
            except FileExistsError:
                if not out.is_dir() or any(p.name != _CLAIM for p in out.iterdir()):
                    raise
            with open(out / _CLAIM, "x", encoding="utf-8"):
                pass
            return out
        except FileExistsError:
            if not default:
                raise ConfigError("--out", str(base), "exists and is not an empty folder (or "
                                  "another run has just claimed it): a run folder is never "
                                  "overwritten or shared") from None
            out = base.with_name(f"{base.name}-{n}")
        except OSError as exc:
            raise ConfigError("--out", str(base), f"cannot create the run folder: "
                              f"{os_error_text(exc)}") from None
    raise ConfigError("--out", str(base), "no free run folder name")


def prepare(args: Any) -> RunPlan:
    """Validate every input; :class:`ConfigError` (exit 2) before anything is started."""
    from pumhil.controllers.assembly import build_controller

    stage = load_stage(args.stage, args.overrides)
    exp = load_experiment(args.experiment, stage.limits)
    try:
        ctrl = build_controller(args.controller, stage)
    except ValueError as exc:
        raise ConfigError("--controller", args.controller, str(exc)) from None
    if args.duration is not None and not (args.duration > 0):
        raise ConfigError("--duration", str(args.duration), "must be > 0 s")
    if args.lockstep and not args.sim:
        raise ConfigError("--lockstep", "", "lockstep is for the simulator only: add --sim")
    bus_kwargs = None
    bitrate = float(stage.bus.bitrate or 1_000_000)
    if not args.sim:
        bus_kwargs = resolve_bus_kwargs(stage, args)
        if bus_kwargs.get("bitrate"):
            bitrate = float(bus_kwargs["bitrate"])
    sim_args = sim_fault_args(args, stage.simulation.truth)
    from pumhil.ops.simproc import sim_socketcan_channel

    sim_channel = sim_socketcan_channel(args)
    host_faults = tuple(getattr(args, "host_fault", None) or ())
    if host_faults:
        from pumhil.ops.faultbus import HostFaultError, parse_host_faults

        try:
            parse_host_faults(list(host_faults))
        except HostFaultError as exc:
            raise ConfigError("--host-fault", "", str(exc)) from None
    from pumhil.ops.commission import CommissionError, build_plan

    try:  # the EDS files and the mappings, before anything starts (exit 2)
        commission = build_plan(stage)
    except CommissionError as exc:
        raise ConfigError("drives", stage.drives.profile, str(exc)) from None
    if args.sim and commission is not None:
        from pumhil.ops.commission.plan import sim_args as device_sim_args

        sim_args = (*sim_args, *device_sim_args(commission))
    if not args.sim and bus_kwargs is not None:
        probe_bus(bus_kwargs, bus_source(stage, args))
    out = claim_run_folder(Path(args.out) if args.out else _default_out(exp.name, args.controller),
                           default=not args.out)
    return RunPlan(stage=stage, experiment=exp, controller=args.controller,
                   telemetry_names=tuple(ctrl.telemetry_names()), sim=args.sim,
                   lockstep=args.lockstep, duration_s=args.duration, out_dir=out,
                   bus_kwargs=bus_kwargs, bitrate=bitrate, dashboard=not args.no_dashboard,
                   quiet=getattr(args, "quiet", False), sim_args=sim_args,
                   host_faults=host_faults, sim_channel=sim_channel, commission=commission)


def bus_source(stage: StageConfig, args: Any) -> str:
    """Where the bus settings of a run came from, for messages."""
    from pumhil.config import DEFAULT_STAGE

    if any(k in vars(args) for k in ("interface", "channel", "bitrate")) \
            or getattr(args, "bus_kwargs", None):
        return "command line (-i/-c/-b/--bus-kwargs)"
    if stage.bus.interface is not None:
        return str(args.stage) if getattr(args, "stage", None) else str(DEFAULT_STAGE)
    return "python-can config (~/.canrc, CAN_INTERFACE, CAN_CHANNEL)"


def sim_fault_args(args: Any, truth: str | None = None) -> tuple[str, ...]:
    """``--sim-fault``/``--sim-faults`` as flags of ``python -m firmware_sim``, validated by the
    simulator itself with the ``truth`` file (``--check``: it parses them and exits) - pumhil
    never imports it. A bad truth file is blamed on ``simulation.truth``."""
    from pumhil.ops.simproc import SimulatorError, check_sim_inputs, input_error

    faults = list(getattr(args, "sim_fault", None) or ())
    ffile = getattr(args, "sim_faults", None)
    key = "--sim-fault" if faults else "--sim-faults"
    if (faults or ffile) and not args.sim:
        raise ConfigError(key, faults[0] if faults else str(ffile),
                          "fault injection is the simulator's: add --sim")
    out: list[str] = []
    if ffile:  # the simulator reads it (a missing file, a FIFO...: its message)
        out += ["--faults", str(Path(ffile).resolve())]
    for f in faults:
        out += ["--fault", f]
    if not args.sim or not (out or truth):
        return ()
    try:
        check_sim_inputs(out + (["--truth", truth] if truth else []))
    except SimulatorError as exc:
        raise input_error(exc, key) from None
    return tuple(out)


def probe_bus(bus_kwargs: dict[str, Any], source: str) -> None:
    """Open the configured bus once and close it, before anything starts: a bus that cannot
    be opened (no such interface or channel, nothing listening at a socketcand address, a
    kernel without CAN) is a bus failure, :class:`pumhil.ops.kernelcan.BusUnavailable` (exit
    4, with the fix ``pumhil check`` gives). Opening sends no frame."""
    import socket

    from pumhil.rt.drives import open_bus  # python-can: only when a bus is opened

    shown = " ".join(f"{k}={v}" for k, v in bus_kwargs.items()
                     if k in ("interface", "inner_interface", "channel", "host", "port"))
    what = f"cannot open the CAN bus ({shown})"
    inner = bus_kwargs.get("inner_interface") or bus_kwargs.get("interface")
    if inner == "socketcand" and bus_kwargs.get("host") and bus_kwargs.get("port"):
        # python-can's socketcand client retries a refused connection for 10 s: ask first
        try:
            socket.create_connection((bus_kwargs["host"], int(bus_kwargs["port"])), 2.0).close()
        except OSError as exc:
            raise BusUnavailable(source, "bus", f"{what}: no socketcand server there "
                                 f"({exc.strerror or exc})", SOCKETCAND_FIX) from None
    try:
        bus = open_bus(bus_kwargs)
    except Exception as exc:  # noqa: BLE001 - any backend's error: the bus is not there
        problem = kernelcan.kernel_can_problem() if inner == "socketcan" else None
        if problem:
            raise BusUnavailable(source, "bus", f"{what}: {problem}", KERNEL_CAN_FIX) from None
        raise BusUnavailable(source, "bus", f"{what}: {type(exc).__name__}: {exc}",
                             open_fix(inner, bus_kwargs.get("channel"),
                                      int(bus_kwargs.get("bitrate") or 1_000_000))) from None
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001
        pass
