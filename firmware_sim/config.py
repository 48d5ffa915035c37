"""The simulator's own configuration (``firmware_sim/sim.yaml``): bus, drives, clock, seed.

The plant's truth is configured elsewhere (``truth.yaml``, read by :func:`firmware_sim.truth.
load_truth`). This module is the only place ``sim.yaml`` is read; everything downstream gets
typed, frozen dataclasses. Every problem is a :class:`SimConfigError` naming the file, the
key and the value.
"""

from __future__ import annotations

import dataclasses
import difflib
import ipaddress
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .inputs import InputError, load_yaml_file

__all__ = [
    "DEFAULT_SIM_PATH",
    "BusConfig",
    "ClockConfig",
    "DrivesConfig",
    "SimConfig",
    "SimConfigError",
    "load_sim_config",
    "with_overrides",
]

DEFAULT_SIM_PATH = Path(__file__).with_name("sim.yaml")

INTERFACES = ("auto", "hub", "socketcan")
CLOCKS = ("realtime", "lockstep")
SPIN = ("auto", "on", "off")


class SimConfigError(ValueError):
    """A bad simulator configuration: the message names file, key and value."""


@dataclass(frozen=True)
class BusConfig:
    #: ``hub``: the userspace socketcand server; ``socketcan``: a kernel CAN interface;
    #: ``auto``: socketcan where the kernel has ``channel``, else the hub.
    interface: str = "auto"
    host: str = "127.0.0.1"
    port: int = 29536
    channel: str = "vcan0"
    bitrate: int = 1_000_000
    fd: bool = False
    data_bitrate: int | None = None
    #: The hub's TCP clients at once; one more is refused with a socketcand error line.
    max_clients: int = 64


@dataclass(frozen=True)
class NodeIds:
    x: int = 1
    y: int = 2


PROFILES = ("pumhil-bridge", "cia402", "cia401+cia406")
#: The EDS a profile's node is built from when ``drives.eds`` names none (configs/devices).
PROFILE_EDS = {"cia402": "cia402-drive.eds", "cia401+cia406": "cia401-406-io.eds"}


@dataclass(frozen=True)
class EdsFiles:
    x: str | None = None
    y: str | None = None


@dataclass(frozen=True)
class EncoderNodeIds:
    x: int | None = None
    y: int | None = None


@dataclass(frozen=True)
class DrivesConfig:
    node_ids: NodeIds = field(default_factory=NodeIds)
    heartbeat_ms: int = 100
    watchdog_periods: int = 5
    limit_switch_mm: float = 9.9
    #: ``pumhil-bridge``: docs/protocol.md's firmware (no SDO); ``cia402``, ``cia401+cia406``:
    #: standard CANopen nodes with an object dictionary from their EDS and an SDO server
    profile: str = "pumhil-bridge"
    #: each axis's EDS (null: the profile's file in configs/devices)
    eds: EdsFiles = field(default_factory=EdsFiles)
    #: cia401+cia406 with two nodes per axis: the encoder module's node id (null: one node,
    #: node_ids has both) and its EDS (null: cia406-encoder.eds)
    encoder_node_ids: EncoderNodeIds = field(default_factory=EncoderNodeIds)
    encoder_eds: EdsFiles = field(default_factory=EdsFiles)
    #: values set in a node's dictionary at power-on: ``"NODE:INDEX:SUB=VALUE"`` (e.g. another
    #: vendor id in 0x1018:01, for a wrong-device test)
    od_values: tuple = ()
    #: SDO writes a node refuses: ``"NODE:INDEX:SUB=ABORT_CODE"``
    sdo_aborts: tuple = ()


@dataclass(frozen=True)
class ClockConfig:
    #: ``realtime``: the plant follows the wall clock; ``lockstep``: each SYNC is one period.
    mode: str = "realtime"
    period_s: float = 0.001
    #: Host time of the latency model on the lockstep clock (real time measures it).
    host_time_s: float = 0.0002
    #: Busy-poll around the expected SYNC (real time) or for the RPDOs (lockstep); see
    #: stage.py. ``auto``: on where the machine has more than one CPU.
    spin: str = "auto"


@dataclass(frozen=True)
class SimConfig:
    bus: BusConfig = field(default_factory=BusConfig)
    drives: DrivesConfig = field(default_factory=DrivesConfig)
    clock: ClockConfig = field(default_factory=ClockConfig)
    seed: int = 0
    #: Fault injection (firmware_sim/faults.py): ``FaultSpec``s, from the ``faults:`` list.
    faults: tuple = ()
    #: Where this came from (for messages); not a key of the file.
    source: str = field(default="<defaults>", compare=False)


# ---------------------------------------------------------------------- building / validation

def _fields(cls: type) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}


def _type_name(v: Any) -> str:
    return type(v).__name__


def _err(source: str, key: str, value: Any, why: str) -> SimConfigError:
    return SimConfigError(f"{source}: {key} = {value!r}: {why}")


def _check_int(source: str, key: str, v: Any, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(source, key, v, f"expected an integer, got {_type_name(v)}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f"{lo}..{hi}" if hi is not None else f">= {lo}"
        raise _err(source, key, v, f"must be {rng}")
    return v


def _check_float(source: str, key: str, v: Any, *, gt: float | None = None,
                 ge: float | None = None, le: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(source, key, v, f"expected a number, got {_type_name(v)}")
    f = float(v)
    if not math.isfinite(f):
        raise _err(source, key, v, "must be a finite number (not NaN or inf)")
    if gt is not None and not f > gt:
        raise _err(source, key, v, f"must be > {gt}")
    if ge is not None and not f >= ge:
        raise _err(source, key, v, f"must be >= {ge}")
    if le is not None and not f <= le:
        raise _err(source, key, v, f"must be <= {le}")
    return f


def _check_choice(source: str, key: str, v: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(v, str):
        raise _err(source, key, v, f"expected one of {', '.join(choices)}, got {_type_name(v)}")
    if v not in choices:
        hint = difflib.get_close_matches(v, choices, n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise _err(source, key, v, f"must be one of {', '.join(choices)}{extra}")
    return v


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def validate(cfg: SimConfig) -> SimConfig:
    """Check every value; raise :class:`SimConfigError` on the first problem. Returns ``cfg``."""
    s = cfg.source
    b = cfg.bus
    _check_choice(s, "bus.interface", b.interface, INTERFACES)
    if not isinstance(b.host, str) or not b.host:
        raise _err(s, "bus.host", b.host, "expected a host address string")
    if not _is_loopback(b.host):
        raise _err(s, "bus.host", b.host, "the hub serves loopback only (127.0.0.1, ::1 or "
                                          "localhost): it has no authentication")
    _check_int(s, "bus.port", b.port, 0, 65535)
    if not isinstance(b.channel, str) or not b.channel or any(c.isspace() for c in b.channel):
        raise _err(s, "bus.channel", b.channel, "expected a channel name without spaces")
    _check_int(s, "bus.bitrate", b.bitrate, 1)
    if not isinstance(b.fd, bool):
        raise _err(s, "bus.fd", b.fd, f"expected true or false, got {_type_name(b.fd)}")
    if not b.fd and b.bitrate > 1_000_000:
        raise _err(s, "bus.bitrate", b.bitrate, "classic CAN runs at most 1000000 bit/s")
    if b.data_bitrate is not None:
        _check_int(s, "bus.data_bitrate", b.data_bitrate, 1)
        if not b.fd:
            raise _err(s, "bus.data_bitrate", b.data_bitrate, "needs bus.fd = true")
        if b.data_bitrate < b.bitrate:
            raise _err(s, "bus.data_bitrate", b.data_bitrate,
                       f"must be >= bus.bitrate ({b.bitrate})")
    _check_int(s, "bus.max_clients", b.max_clients, 1, 10_000)
    d = cfg.drives
    nx = _check_int(s, "drives.node_ids.x", d.node_ids.x)
    ny = _check_int(s, "drives.node_ids.y", d.node_ids.y)
    for key, v in (("drives.node_ids.x", nx), ("drives.node_ids.y", ny)):
        if not 1 <= v <= 127:
            raise _err(s, key, v, "a CANopen node id must be 1..127")
    if nx == ny:
        raise _err(s, "drives.node_ids.y", ny, f"same node id as drives.node_ids.x ({nx}): "
                                               "each axis needs its own node")
    _check_int(s, "drives.heartbeat_ms", d.heartbeat_ms, 0, 65535)
    _check_int(s, "drives.watchdog_periods", d.watchdog_periods, 1, 1000)
    _check_float(s, "drives.limit_switch_mm", d.limit_switch_mm, gt=0.0)
    _check_choice(s, "drives.profile", d.profile, PROFILES)
    for axis in ("x", "y"):
        for key, files in (("eds", d.eds), ("encoder_eds", d.encoder_eds)):
            e = getattr(files, axis)
            if e is not None and (not isinstance(e, str) or not Path(e).is_file()):
                raise _err(s, f"drives.{key}.{axis}", e, "no such EDS file")
        enc = getattr(d.encoder_node_ids, axis)
        if enc is not None:
            _check_int(s, f"drives.encoder_node_ids.{axis}", enc, 1, 127)
            if d.profile != "cia401+cia406":
                raise _err(s, f"drives.encoder_node_ids.{axis}", enc, "only with profile cia401+cia406")
    ids = [nx, ny] + [n for n in (d.encoder_node_ids.x, d.encoder_node_ids.y) if n is not None]
    if len(set(ids)) != len(ids):
        raise _err(s, "drives.encoder_node_ids", ids, "every node needs its own id")
    for key in ("od_values", "sdo_aborts"):
        for item in getattr(d, key):
            try:
                parse_od_item(item)
            except ValueError as exc:
                raise _err(s, f"drives.{key}", item, str(exc)) from None
    c = cfg.clock
    _check_choice(s, "clock.mode", c.mode, CLOCKS)
    _check_float(s, "clock.period_s", c.period_s, gt=0.0, le=1.0)
    if round(c.period_s * 1e6) < 1 or abs(c.period_s * 1e6 - round(c.period_s * 1e6)) > 1e-6:
        raise _err(s, "clock.period_s", c.period_s, "must be a whole number of microseconds")
    _check_float(s, "clock.host_time_s", c.host_time_s, ge=0.0, le=1.0)
    if isinstance(c.spin, bool):  # YAML 1.1 reads a bare on/off as a boolean
        c = dataclasses.replace(c, spin="on" if c.spin else "off")
        cfg = dataclasses.replace(cfg, clock=c)
    _check_choice(s, "clock.spin", c.spin, SPIN)
    _check_int(s, "seed", cfg.seed, 0)
    if cfg.faults:
        from .bustime import BusTiming
        from .faults import FaultSpecError, check_for_bus

        try:  # a flood's rate and id, against this bus and these nodes
            check_for_bus(cfg.faults, BusTiming(b.bitrate, b.fd, b.data_bitrate), (nx, ny))
        except FaultSpecError as exc:
            raise SimConfigError(str(exc)) from None
    return cfg


def parse_od_item(text: Any) -> tuple[int, int, int, int]:
    """``"NODE:INDEX:SUB=VALUE"`` (numbers in any base Python reads: 0x1018) as ints."""
    if not isinstance(text, str) or text.count("=") != 1 or text.split("=")[0].count(":") != 2:
        raise ValueError("expected NODE:INDEX:SUB=VALUE, e.g. 1:0x1018:1=0x1234")
    left, value = text.split("=")
    node, index, sub = (int(p, 0) for p in left.split(":"))
    if not 1 <= node <= 127 or not 0 <= index <= 0xFFFF or not 0 <= sub <= 0xFF:
        raise ValueError("node 1..127, index 0..0xFFFF, sub-index 0..0xFF")
    return node, index, sub, int(value, 0)


def _build(cls: type, data: Any, prefix: str, source: str) -> Any:
    where = prefix.rstrip(".") or "<top level>"
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise _err(source, where, data, f"expected a mapping, got {_type_name(data)}")
    fields = _fields(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if not isinstance(key, str) or key not in fields:
            hint = difflib.get_close_matches(str(key), list(fields), n=1)
            extra = f"; did you mean '{prefix}{hint[0]}'?" if hint else ""
            raise SimConfigError(f"{source}: unknown key {prefix}{key!s} (value {value!r}){extra}"
                                 f" (known: {', '.join(fields)})")
        if cls is SimConfig and key == "faults":
            from .faults import FaultSpecError, parse_specs

            try:
                kwargs[key] = parse_specs(value, source)
            except FaultSpecError as exc:
                raise SimConfigError(str(exc)) from None
            continue
        sub = _NESTED.get((cls, key))
        if sub is not None:
            kwargs[key] = _build(sub, value, f"{prefix}{key}.", source)
        else:
            if isinstance(value, float) and math.isnan(value):
                raise _err(source, prefix + key, value, "must be a number, not NaN")
            kwargs[key] = value
    return cls(**kwargs)


_NESTED: dict[tuple[type, str], type] = {
    (SimConfig, "bus"): BusConfig,
    (SimConfig, "drives"): DrivesConfig,
    (SimConfig, "clock"): ClockConfig,
    (DrivesConfig, "node_ids"): NodeIds,
    (DrivesConfig, "eds"): EdsFiles,
    (DrivesConfig, "encoder_node_ids"): EncoderNodeIds,
    (DrivesConfig, "encoder_eds"): EdsFiles,
}


def from_dict(data: Any, source: str = "<dict>") -> SimConfig:
    cfg = _build(SimConfig, data, "", source)
    return validate(dataclasses.replace(cfg, source=source))


def load_sim_config(path: str | Path | None = None) -> SimConfig:
    """Read and validate ``sim.yaml`` (default: the one next to this module)."""
    p = DEFAULT_SIM_PATH if path is None else Path(path)
    source = str(p) if path is not None else "sim.yaml"
    try:
        data = load_yaml_file(p)
    except InputError as exc:
        raise SimConfigError(exc.where(source)) from None
    return from_dict(data, source)


def with_overrides(cfg: SimConfig, overrides: dict[str, Any], source: str = "command line"
                   ) -> SimConfig:
    """Apply dotted-key overrides (``{"bus.port": 0, "drives.node_ids.x": 3}``), re-validated,
    errors naming ``source``."""
    def setin(obj: Any, path: list[str], value: Any) -> Any:
        head = path[0]
        if len(path) == 1:
            return dataclasses.replace(obj, **{head: value})
        return dataclasses.replace(obj, **{head: setin(getattr(obj, head), path[1:], value)})

    out = cfg
    for key, value in overrides.items():
        out = setin(out, key.split("."), value)
    return validate(dataclasses.replace(out, source=source))
