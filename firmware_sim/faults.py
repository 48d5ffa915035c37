"""Fault injection: what goes wrong on real buses and drives, on purpose and on time.

Configured as a list of fault specs: ``faults:`` in the simulator config, a YAML file
given with ``--faults FILE`` (a list, or a mapping with a ``faults:`` list) and
``--fault KIND[:key=value,...]`` on the command line
(``pumhil run --sim --sim-fault ...`` passes them through). In YAML a spec is a mapping
with ``kind:`` and the same keys.

The clock of every fault is the **fault clock**: seconds since the first SYNC the bus
carried. With the lockstep clock it counts SYNCs (``(n - 1) x period``, exact and
repeatable: ``at=1.0`` is the 1001st SYNC); in real time it is the wall clock since that
SYNC. Events fire on the first SYNC at or after their time, before that SYNC reaches the
drives (so the TPDO of that cycle already shows the fault). ``p=`` instead of (or with)
``at=`` makes a fault random: per matching frame for the frame faults, per SYNC for the
others (seeded by the simulator's seed).

====================  ==================================================================
``drop``              matching frames never reach the bus: one (``count=1``, the
                      default), a burst (``count=N``), all in a window (``for=S``) or
                      each with probability ``p``
``delay``             matching frames reach the bus ``ms=`` later (same selection; in
                      lockstep just before the SYNC ``ms=`` later)
``reorder``           a matching frame is held back until the next other frame has
                      passed (e.g. TPDO X after TPDO Y)
``stuck_encoder``     the axis' encoder repeats its last count (``for=S``, default: to
                      the end); the stage keeps moving
``encoder_jump``      the axis' count jumps by ``mm=`` (default 1.0) and stays offset
``node_reset``        the axis' drive resets (as NMT RESET_NODE): boot-up message,
                      pre-operational, no TPDO until started again
``heartbeat_stop``    the axis' heartbeat frames no longer reach the bus (``for=S``)
``drive_fault``       the axis' drive faults with EMCY ``code=`` (default 0x5000
                      hardware fault), ``detail=``, ``persistent=true``: re-faults after
                      every fault reset
``disconnect``        the userspace bus closes the connection (socketcand or unixcan)
                      of the client that sent the SYNC (``who=host``, the default: the
                      host's bus is gone, other clients such as a trace logger stay) or
                      of every client (``who=all``)
``bus_off``           the bus refuses frames: from the clients (``who=host``, the
                      default: the host's frames are lost, the drives still talk) or
                      from everyone (``who=all``), for ``for=S`` (default: to the end)
``flood``             a babbling node: frames of ``id=`` (required, an id foreign to the
                      drives) at ``hz=`` frames per second (default 5000; at most what
                      the bus' bit rate carries of such frames) with ``dlc=`` data bytes
                      (default 8: the frame's number, little-endian, cut to ``dlc``),
                      from ``at=`` for ``for=S`` (default: to the end)
====================  ==================================================================

Frame selection (``drop``, ``delay``, ``reorder``): ``frame=`` one of sync, tpdo, rpdo,
emcy, heartbeat, nmt, any; ``axis=x|y`` narrows the per-node frames to that node; or
``id=0x181``.

A ``flood`` runs on the simulator's clock from the first SYNC at or after ``at``. With
the lockstep clock each SYNC's cycle gets its share, put on the bus as that SYNC is
simulated (after the drives' TPDOs and heartbeats): by the end of the cycle
``floor(hz x t)`` frames in all, ``t`` the flood's time so far (exact: ``hz=5000,for=0.2``
is 1000 frames, 5 a cycle at 1 ms, whatever the machine's speed). In real time a timer
puts on what is due on the wall clock, at most every millisecond. Its frames are bus
frames like the drives': every client receives them, the bus statistics count them, the
other faults act on them (``bus_off:who=all`` refuses them; a SYNC a fault takes still
counts on the fault clock, and its cycle's share goes out then). Its id must be foreign to
the drives: not NMT (0x000), SYNC (0x080) nor any of the two nodes' CANopen ids
(0x080..0x700 + node id); and its rate at most ``bitrate / frame bits`` (worst-case
stuffing): 7407 frames/s of 8 bytes at 1 Mbit/s.

Every activation is logged to stderr (``firmware_sim fault: {json}``, with the monotonic
clock in ``mono_ns`` so the host's detection time can be measured against it) and listed
under ``faults`` in the simulator's exit statistics.

The simulator's hooks are small: the hub calls :meth:`FaultInjector.on_put` for every
frame before it goes on the bus (``Hub.fault_filter``), the stage calls
:meth:`FaultInjector.on_samples` with each SYNC's encoder counts
(``SimulatedStage.sample_filter``); events use the drives' public API
(``DriveNode.inject_fault``, an NMT frame to ``DriveNode.on_frame``); a flood sends
through a bus attachment of its own (``fault-flood``, attached at the first SYNC, after
the drives, so that it hears each SYNC after them).
"""

from __future__ import annotations

import difflib
import json
import math
import random
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

from .bustime import BusTiming
from .hub import Frame
from .socketcand import Client
from .unixcan import UnixClient

__all__ = ["FaultSpec", "FaultSpecError", "FaultInjector", "KINDS", "STATIC_KINDS", "static_faults", "check_for_bus",
           "parse_cli", "parse_spec", "parse_specs", "load_faults_file"]

_perf = time.perf_counter

#: kind -> the keys it accepts (besides ``kind``)
_SELECT = ("frame", "axis", "id")
KINDS: dict[str, tuple[str, ...]] = {
    "drop": ("at", "for", "p", "count", *_SELECT),
    "delay": ("at", "for", "p", "count", "ms", *_SELECT),
    "reorder": ("at", "for", "p", "count", *_SELECT),
    "stuck_encoder": ("at", "for", "p", "axis"),
    "encoder_jump": ("at", "p", "axis", "mm", "count"),
    "node_reset": ("at", "p", "axis", "count"),
    "heartbeat_stop": ("at", "for", "p", "axis"),
    "drive_fault": ("at", "p", "axis", "code", "detail", "persistent", "count"),
    "disconnect": ("at", "p", "count", "who"),
    "bus_off": ("at", "for", "p", "who"),
    "flood": ("at", "for", "id", "hz", "dlc"),
    "sdo_abort": ("axis", "index", "sub", "abort"),
    "od_value": ("axis", "index", "sub", "value"),
}
#: Faults of a standard node's object dictionary, there from power-on (no at=): ``sdo_abort``
#: refuses SDO writes of ``index``:``sub`` with ``abort`` (a CiA 301 abort code), ``od_value``
#: makes the object read ``value`` (another device's identity, say). They change the node's
#: build (the stage), not the bus: :func:`static_faults`.
STATIC_KINDS = ("sdo_abort", "od_value")
FRAME_KINDS = ("sync", "tpdo", "rpdo", "emcy", "heartbeat", "nmt", "any")
_FRAME_FAULTS = ("drop", "delay", "reorder")
_WINDOWS = ("stuck_encoder", "heartbeat_stop", "bus_off")
#: A held (reordered) frame is released after this even if no other frame came.
_REORDER_MAX_HOLD_S = 0.002
#: The CANopen function codes of a node's ids (id = code + node id): a flood may use
#: none of the drives' (nor NMT 0x000, SYNC 0x080).
_NODE_FUNCTION_CODES = (0x080, 0x180, 0x200, 0x280, 0x300, 0x380, 0x400, 0x480, 0x500,
                        0x580, 0x600, 0x700)
_FLOOD_BROADCAST_IDS = {0x000: "NMT", 0x080: "SYNC"}
#: Real time: a flood's timer puts on what is due at most this often.
_FLOOD_TICK_S = 0.001


class FaultSpecError(ValueError):
    """A bad fault spec: names where it came from, the key and the value."""


@dataclass(frozen=True)
class FaultSpec:
    kind: str
    at: float | None = None
    for_s: float | None = None
    p: float | None = None
    count: int = 1
    frame: str = "any"
    axis: str | None = None
    id: int | None = None
    ms: float = 0.0
    mm: float = 1.0
    code: int = 0x5000
    detail: int = 0
    persistent: bool = False
    who: str = "host"
    hz: float = 5000.0
    dlc: int = 8
    index: int = 0
    sub: int = 0
    abort: int = 0
    value: int = 0
    source: str = field(default="", compare=False)

    def describe(self) -> str:
        parts = [self.kind]
        for k, v in self.as_dict().items():
            if k not in ("kind", "source"):
                parts.append(f"{k}={v}")
        return " ".join(parts)

    def as_dict(self) -> dict[str, Any]:
        """The keys that were set (defaults left out), as given."""
        d = {"kind": self.kind}
        default = FaultSpec(kind=self.kind)
        for k, v in asdict(self).items():
            if k in ("kind", "source"):
                continue
            if v != getattr(default, k):
                hexed = k in ("code", "id", "index", "abort")
                d["for" if k == "for_s" else k] = f"0x{v:04X}" if hexed else v
        return d


# ---------------------------------------------------------------------------- parsing

def _err(source: str, key: str, value: Any, why: str) -> FaultSpecError:
    where = f"{source}: " if source else ""
    return FaultSpecError(f"{where}fault {key} = {value!r}: {why}")


def _num(source: str, key: str, v: Any, *, lo: float | None = None,
         lo_open: bool = False, hi: float | None = None) -> float:
    if isinstance(v, str):
        try:
            v = float(v)
        except ValueError:
            raise _err(source, key, v, "expected a number") from None
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(source, key, v, "expected a number")
    f = float(v)
    if not math.isfinite(f):
        raise _err(source, key, v, "must be a finite number (not NaN or inf)")
    if lo is not None and (f <= lo if lo_open else f < lo):
        raise _err(source, key, v, f"must be {'>' if lo_open else '>='} {lo:g}")
    if hi is not None and f > hi:
        raise _err(source, key, v, f"must be <= {hi:g}")
    return f


def _int(source: str, key: str, v: Any, lo: int | None = None,
         hi: int | None = None) -> int:
    if isinstance(v, str):
        try:
            v = int(v, 0)
        except ValueError:
            raise _err(source, key, v,
                       "expected an integer (decimal or 0x hex)") from None
    if isinstance(v, bool) or not isinstance(v, int):
        raise _err(source, key, v, "expected an integer")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        raise _err(source, key, v,
                   f"must be {lo}..{hi}" if hi is not None else f"must be >= {lo}")
    return v


def _choice(source: str, key: str, v: Any, choices: tuple[str, ...]) -> str:
    if not isinstance(v, str) or v not in choices:
        hint = difflib.get_close_matches(str(v), choices, n=1)
        extra = f" (did you mean {hint[0]!r}?)" if hint else ""
        raise _err(source, key, v, f"must be one of {', '.join(choices)}{extra}")
    return v


def _bool(source: str, key: str, v: Any) -> bool:
    if isinstance(v, bool):
        return v
    yes, no = ("true", "yes", "1", "on"), ("false", "no", "0", "off")
    if isinstance(v, str) and v.lower() in yes + no:
        return v.lower() in yes
    raise _err(source, key, v, "expected true or false")


#: A spec's key -> (its FaultSpec field, the parser of its value).
_FIELDS: dict[str, tuple[str, Callable[[str, str, Any], Any]]] = {
    "at": ("at", lambda s, k, v: _num(s, k, v, lo=0.0)),
    "for": ("for_s", lambda s, k, v: _num(s, k, v, lo=0.0, lo_open=True)),
    "p": ("p", lambda s, k, v: _num(s, k, v, lo=0.0, lo_open=True, hi=1.0)),
    "count": ("count", lambda s, k, v: _int(s, k, v, 1, 1_000_000)),
    "frame": ("frame", lambda s, k, v: _choice(s, k, v, FRAME_KINDS)),
    "axis": ("axis", lambda s, k, v: _choice(s, k, v, ("x", "y"))),
    "id": ("id", lambda s, k, v: _int(s, k, v, 0, 0x7FF)),
    "ms": ("ms", lambda s, k, v: _num(s, k, v, lo=0.0, lo_open=True, hi=10_000.0)),
    "mm": ("mm", lambda s, k, v: _num(s, k, v, lo=-1000.0, hi=1000.0)),
    "code": ("code", lambda s, k, v: _int(s, k, v, 0, 0xFFFF)),
    "detail": ("detail", lambda s, k, v: _int(s, k, v, -(1 << 31), (1 << 31) - 1)),
    "persistent": ("persistent", _bool),
    "who": ("who", lambda s, k, v: _choice(s, k, v, ("host", "all"))),
    "hz": ("hz", lambda s, k, v: _num(s, k, v, lo=0.0, lo_open=True)),
    "dlc": ("dlc", lambda s, k, v: _int(s, k, v, 0, 8)),
    "index": ("index", lambda s, k, v: _int(s, k, v, 0, 0xFFFF)),
    "sub": ("sub", lambda s, k, v: _int(s, k, v, 0, 0xFF)),
    "abort": ("abort", lambda s, k, v: _int(s, k, v, 1, 0xFFFFFFFF)),
    "value": ("value", lambda s, k, v: _int(s, k, v, -(1 << 31), 0xFFFFFFFF)),
}


def parse_spec(data: Any, source: str = "") -> FaultSpec:
    """One spec from a mapping (YAML, or the key=value pairs of the command line)."""
    at = f"{source}: " if source else ""
    if not isinstance(data, dict):
        raise FaultSpecError(f"{at}a fault must be a mapping with 'kind:', "
                             f"got {data!r}")
    kind = data.get("kind")
    if kind is None:
        raise FaultSpecError(f"{at}fault without 'kind' (one of {', '.join(KINDS)})")
    kind = _choice(source, "kind", kind, tuple(KINDS))
    allowed = KINDS[kind]
    kw: dict[str, Any] = {"kind": kind, "source": source}
    for key, v in data.items():
        if key == "kind":
            continue
        if key not in allowed:
            hint = difflib.get_close_matches(str(key), allowed, n=1)
            extra = f" (did you mean {hint[0]!r}?)" if hint else ""
            raise _err(source, str(key), v, f"unknown key for a {kind} fault{extra}; "
                                            f"known: {', '.join(allowed)}")
        name, parse = _FIELDS[key]
        kw[name] = parse(source, key, v)
    spec = FaultSpec(**kw)
    _check_spec(spec, data, source)
    return spec


def _check_spec(spec: FaultSpec, data: dict, source: str) -> None:
    """What no single key can say wrong: missing keys, keys that do not go together."""
    at = f"{source}: " if source else ""
    kind = spec.kind
    if kind in STATIC_KINDS:
        for key in ("axis", "index", "abort" if kind == "sdo_abort" else "value"):
            if key not in data:
                raise FaultSpecError(f"{at}{kind} fault needs {key}=")
        return
    if spec.at is None and spec.p is None:
        if "p" not in KINDS[kind]:
            raise FaultSpecError(f"{at}{kind} fault needs at= (s after the first SYNC)")
        raise FaultSpecError(f"{at}{kind} fault needs at= (s after the first SYNC) or "
                             f"p= (a probability)")
    if kind == "flood":
        if spec.id is None:
            raise FaultSpecError(f"{at}flood fault needs id= (the CAN id it puts on the "
                                 "bus, e.g. id=0x001)")
        if spec.id in _FLOOD_BROADCAST_IDS:
            raise _err(source, "id", data["id"],
                       f"the drives' {_FLOOD_BROADCAST_IDS[spec.id]} id: a flood needs an "
                       "id foreign to the drives")
    if kind == "delay" and "ms" not in data:
        raise FaultSpecError(f"{at}delay fault needs ms= (the delay in milliseconds)")
    framed = kind in _FRAME_FAULTS
    if framed and spec.id is not None and ("frame" in data or "axis" in data):
        raise FaultSpecError(f"{at}{kind} fault: give id= or frame=/axis=, not both")
    if framed and spec.axis is not None and spec.frame in ("sync", "nmt", "any"):
        raise _err(source, "axis", spec.axis,
                   f"frame={spec.frame} is not a per-node frame (use tpdo, rpdo, emcy "
                   "or heartbeat)")
    if kind == "drive_fault" and spec.code == 0:
        raise _err(source, "code", "0x0000", "0x0000 is 'no error', not a fault")


def check_for_bus(specs: tuple[FaultSpec, ...] | list[FaultSpec], timing: BusTiming,
                  node_ids: tuple[int, ...] = ()) -> None:
    """What only the bus can tell of a spec: a flood's rate against the bit rate (at most
    the frames of its size the bus carries a second), its id against the drives' (the
    CANopen ids of ``node_ids``). Raises :class:`FaultSpecError`."""
    for s in specs:
        if s.kind != "flood":
            continue
        t_frame = timing.frame_time_s(s.dlc)
        if s.hz * t_frame > 1.0 + 1e-12:
            max_hz = math.floor(10.0 / t_frame) / 10.0
            rate = f"{timing.bitrate} bit/s"
            if timing.fd:
                rate += (f" CAN FD (data phase {timing.data_bitrate or timing.bitrate} "
                         "bit/s)")
            raise _err(s.source, "hz", int(s.hz) if s.hz.is_integer() else s.hz,
                       f"more than the bus carries: a frame of {s.dlc} data bytes is "
                       f"{timing.frame_bits(s.dlc)} bits (worst-case stuffing), so a "
                       f"{rate} bus takes at most {max_hz:g} of them a second")
        for axis, node in zip("xy", node_ids):
            if s.id is not None and s.id - node in _NODE_FUNCTION_CODES:
                raise _err(s.source, "id", f"0x{s.id:03X}",
                           f"an id of drive {axis} (node {node}: 0x{s.id - node:03X} + "
                           f"{node}): a flood needs an id foreign to the drives")


def static_faults(specs: list[FaultSpec], node_ids: tuple[int, int]) -> tuple[list[FaultSpec], tuple[str, ...],
                                                                             tuple[str, ...]]:
    """The specs the injector runs, and the static ones as ``drives.od_values`` and
    ``drives.sdo_aborts`` items (``NODE:INDEX:SUB=VALUE``) of the nodes' builds."""
    values, aborts = [], []
    for s in specs:
        node = node_ids[0 if s.axis == "x" else 1]
        if s.kind == "od_value":
            values.append(f"{node}:0x{s.index:04X}:{s.sub}={s.value}")
        elif s.kind == "sdo_abort":
            aborts.append(f"{node}:0x{s.index:04X}:{s.sub}=0x{s.abort:08X}")
    return [s for s in specs if s.kind not in STATIC_KINDS], tuple(values), tuple(aborts)


def parse_cli(text: str, source: str = "--fault") -> FaultSpec:
    """``KIND[:key=value,...]``, e.g. ``drop:frame=tpdo,axis=x,at=1.0,count=3``."""
    text = text.strip()
    kind, _, rest = text.partition(":")
    data: dict[str, Any] = {"kind": kind.strip()}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        if "=" not in item:
            raise FaultSpecError(f"{source} {text!r}: expected key=value, got {item!r}")
        k, v = item.split("=", 1)
        data[k.strip()] = v.strip()
    return parse_spec(data, f"{source} {text}")


def parse_specs(items: Any, source: str) -> tuple[FaultSpec, ...]:
    """A YAML list of specs (mappings, or ``KIND:k=v`` strings)."""
    if items is None:
        return ()
    if not isinstance(items, (list, tuple)):
        raise FaultSpecError(
            f"{source}: faults must be a list, got {type(items).__name__}")
    out = []
    for i, item in enumerate(items):
        where = f"{source}: faults[{i}]"
        if isinstance(item, FaultSpec):
            out.append(item)
        elif isinstance(item, str):
            out.append(parse_cli(item, where))
        else:
            out.append(parse_spec(item, where))
    return tuple(out)


def load_faults_file(path: str | Path) -> tuple[FaultSpec, ...]:
    from .inputs import InputError, load_yaml_file

    p = Path(path)
    try:
        data = load_yaml_file(p)
    except InputError as exc:
        raise FaultSpecError(exc.where(str(p))) from None
    if isinstance(data, dict):
        unknown = set(data) - {"faults"}
        if unknown:
            raise FaultSpecError(f"{p}: unknown key {sorted(unknown)[0]!r} (a faults "
                                 f"file holds a list, or a mapping with 'faults:')")
        data = data.get("faults")
    return parse_specs(data, str(p))


# ---------------------------------------------------------------------------- injecting

class _State:
    """Per-spec run-time state."""

    __slots__ = ("spec", "ids", "fired", "burst", "active", "until", "held",
                 "hold_timer", "value", "started")

    def __init__(self, spec: FaultSpec, ids: frozenset[int] | None):
        self.spec = spec
        self.ids = ids          # frame faults: matching ids (None: every frame)
        self.fired = 0          # events / bursts started
        self.burst = 0          # frames left in the current burst
        self.active = False     # windows: on now
        self.until = math.inf   # windows / frame windows: end on the fault clock
        self.held: list[tuple[Any, Any]] = []
        self.hold_timer: Any = None
        self.value: Any = None  # stuck count / jump offset
        self.started = False


class _Flood:
    """A flood's run-time state. Its frames due after ``dt_us`` of it: ``floor(hz x dt)``,
    in integers (``hz`` as the exact fraction of its decimal value: 0.3 is 3/10)."""

    __slots__ = ("spec", "started", "active", "t0_us", "t0_wall", "for_us", "sent",
                 "num", "den", "timer")

    def __init__(self, spec: FaultSpec):
        self.spec = spec
        self.started = False
        self.active = False
        self.t0_us = 0          # lockstep: its start on the fault clock
        self.t0_wall = 0.0      # real time: its start, perf_counter
        self.for_us = None if spec.for_s is None else int(round(spec.for_s * 1e6))
        self.sent = 0
        hz = Fraction(repr(spec.hz))
        self.num = hz.numerator
        self.den = hz.denominator * 1_000_000
        self.timer: Any = None

    def due(self, dt_us: int) -> int:
        """The frames due by ``dt_us`` after the start (capped at ``for``)."""
        if self.for_us is not None and dt_us > self.for_us:
            dt_us = self.for_us
        return (self.num * dt_us) // self.den if dt_us > 0 else 0


class FaultInjector:
    """Applies the specs to one simulated stage on one hub. :meth:`install` hooks it in.

    ``server``: the hub's socketcand server, whose TCP clients ``disconnect`` closes,
    or a list of servers (the socketcand and the unixcan server: a host on either is a
    client; None or empty: there are no clients, e.g. on a kernel CAN channel)."""

    def __init__(self, specs: tuple[FaultSpec, ...] | list[FaultSpec], *, hub: Any,
                 stage: Any, server: Any = None, seed: int = 0, log: Any = sys.stderr):
        self.specs = tuple(specs)
        self.hub = hub
        self.stage = stage
        self.servers: tuple[Any, ...] = (
            () if server is None else tuple(server) if isinstance(server, (list, tuple))
            else (server,))
        self.server = self.servers[0] if self.servers else None
        self.lockstep = bool(stage.lockstep)
        self.period_us = int(stage.period_us)
        self.period_s = self.period_us * 1e-6
        self.rng = random.Random(seed ^ 0x5EED)
        self.log = log
        self.node_ids = tuple(n.node_id for n in stage.nodes)  # axis order
        self.n_sync = 0
        self.t0: float | None = None  # perf_counter of the first SYNC
        self.events: list[dict[str, Any]] = []
        self.counts = {"dropped": 0, "delayed": 0, "reordered": 0, "refused": 0,
                       "stuck_samples": 0, "jumped_samples": 0,
                       "heartbeats_suppressed": 0, "flood_frames": 0}
        self.last_heartbeat_mono_ns: dict[int, int] = {}
        check_for_bus(self.specs, hub.timing, self.node_ids)
        self._states = [_State(s, self._ids(s)) for s in self.specs if s.kind != "flood"]
        self._frame_states = [s for s in self._states if s.spec.kind in _FRAME_FAULTS]
        self._other = [s for s in self._states if s.spec.kind not in _FRAME_FAULTS]
        self._floods = [_Flood(s) for s in self.specs if s.kind == "flood"]
        #: The floods' bus attachment (their node), made at the first SYNC.
        self._flood_att: Any = None
        # The frame being put back on the bus (not filtered again).
        self._skip: Any = None
        #: Lockstep: frames a delay took, with the SYNC number they go out before.
        self._delayed: list[tuple[int, Any, Any]] = []

    # ------------------------------------------------------------------ set-up
    def _ids(self, s: FaultSpec) -> frozenset[int] | None:
        if s.kind not in _FRAME_FAULTS:
            return None
        if s.id is not None:
            return frozenset((s.id,))
        nodes = (self.node_ids if s.axis is None
                 else (self.node_ids["xy".index(s.axis)],))
        base = {"tpdo": 0x180, "rpdo": 0x200, "emcy": 0x080, "heartbeat": 0x700}
        if s.frame == "sync":
            return frozenset((0x080,))
        if s.frame == "nmt":
            return frozenset((0x000,))
        if s.frame in base:
            return frozenset(base[s.frame] + n for n in nodes)
        return None  # any

    def install(self) -> FaultInjector:
        self.hub.fault_filter = self.on_put
        self.stage.sample_filter = self.on_samples
        for s in self.specs:
            self._print({"event": "armed", **s.as_dict()})
        return self

    # ------------------------------------------------------------------ clock
    def now_s(self) -> float:
        """The fault clock: seconds since the first SYNC (-1 before it)."""
        if self.t0 is None:
            return -1.0
        if self.lockstep:
            return (self.n_sync - 1) * self.period_s
        return _perf() - self.t0

    # ------------------------------------------------------------------ logging
    def _print(self, rec: dict[str, Any]) -> None:
        try:
            print("firmware_sim fault: " + json.dumps(rec, default=str), file=self.log,
                  flush=True)
        except (OSError, ValueError):
            pass

    def _event(self, st: _State | _Flood, what: str, **extra: Any) -> None:
        rec = {"kind": st.spec.kind, "event": what, "t_s": round(self.now_s(), 6),
               "sync": self.n_sync, "mono_ns": time.monotonic_ns(), **extra}
        if st.spec.axis is not None:
            rec.setdefault("axis", st.spec.axis)
        if len(self.events) < 1000:
            self.events.append(rec)
        self._print(rec)

    # ----------------------------------------------------------------- timing of a spec
    def _due(self, st: _State, t: float) -> bool:
        """Whether a (not yet started) event/window/burst starts now."""
        s = st.spec
        if s.at is not None and t < s.at:
            return False
        if s.p is None:
            return True
        return self.rng.random() < s.p

    # ------------------------------------------------------------------ the bus hook
    def on_put(self, f: Any, src: Any) -> bool:
        """Called by the hub for every frame before it goes on the bus. True: the
        injector took it (dropped, delayed or held)."""
        if f is self._skip:
            self._skip = None
            return False
        cid = f.can_id
        is_sync = _is_sync(f)
        if is_sync:
            self.n_sync += 1
            if self._delayed:
                self._release_delayed()
            if self.t0 is None:
                self.t0 = _perf()
                if self._floods and self._flood_att is None:
                    # Attached now, after the stage's members: it hears each SYNC after
                    # the drives, so its frames follow their answers on the bus.
                    self._flood_att = self.hub.attach("fault-flood", self._on_flood_sync,
                                                      accept=frozenset((0x080,)))
            if self._on_sync(src):
                self._sync_taken(f)
                return True
        t = self.now_s()
        if self._window_takes(f, src, t):
            if is_sync:
                self._sync_taken(f)
            return True
        if 0x701 <= cid <= 0x77F and not f.extended:
            self.last_heartbeat_mono_ns[cid - 0x700] = time.monotonic_ns()
        if self._frame_fault_takes(f, src, t):
            if is_sync:
                self._sync_taken(f)
            return True
        return False

    def _sync_taken(self, f: Any) -> None:
        """A SYNC that a fault took (refused, dropped, delayed, held, consumed) still
        counts on the fault clock: the floods put on this cycle's share now (its frames
        face the same faults), not all at the next SYNC that gets through."""
        if self._flood_att is not None:
            self._on_flood_sync(f)

    def _window_takes(self, f: Any, src: Any, t: float) -> bool:
        """Whether an active window takes ``f`` (bus off, a heartbeat stopped); the
        windows that are over end here."""
        for st in self._other:
            s = st.spec
            if not st.active:
                continue
            if t >= st.until:
                st.active = False
                self._event(st, "end")
                continue
            if s.kind == "bus_off":
                if s.who == "all" or _is_client(src):
                    self.counts["refused"] += 1
                    self._gone(f)
                    return True
            elif s.kind == "heartbeat_stop":
                node = self.node_ids["xy".index(s.axis or "x")]
                if f.can_id == 0x700 + node and not f.extended:
                    self.counts["heartbeats_suppressed"] += 1
                    return True
        return False

    def _frame_fault_takes(self, f: Any, src: Any, t: float) -> bool:
        """Whether a drop, delay or reorder takes ``f``. A frame that another reorder
        held back for goes on now, before what was held."""
        cid = f.can_id
        held_release: list[_State] = []
        for st in self._frame_states:
            if st.held and not (st.ids is None or cid in st.ids):
                held_release.append(st)
                continue
            if st.ids is not None and cid not in st.ids:
                continue
            if f.extended:
                continue
            if self._frame_selected(st, t) and self._take(st, f, src):
                return True
        if held_release:
            self._reinject(f, src)
            for st in held_release:
                self._release(st)
            return True
        return False

    def _take(self, st: _State, f: Any, src: Any) -> bool:
        s = st.spec
        cid = f.can_id
        if s.kind == "drop":
            self.counts["dropped"] += 1
            self._event(st, "dropped", id=f"0x{cid:03X}")
            self._gone(f)
            return True
        if s.kind == "delay":
            self.counts["delayed"] += 1
            self._event(st, "delayed", id=f"0x{cid:03X}", ms=s.ms)
            if self.lockstep:
                # on the fault clock, as every lockstep time: it reaches the bus just before
                # the SYNC ms later, however slow the wall clock runs
                due = self.n_sync + max(1, round(s.ms * 1e-3 / self.period_s))
                self._delayed.append((due, f, src))
            else:
                self.hub.reactor.call_at(_perf() + s.ms * 1e-3,
                                         lambda f=f, src=src: self._reinject(f, src))
            return True
        if s.kind == "reorder":
            self.counts["reordered"] += 1
            self._event(st, "held", id=f"0x{cid:03X}")
            st.held.append((f, src))
            if st.hold_timer is None:
                st.hold_timer = self.hub.reactor.call_at(
                    _perf() + _REORDER_MAX_HOLD_S, lambda st=st: self._release(st))
            return True
        return False

    def _gone(self, f: Any) -> None:
        """A frame taken for good: a SYNC's period still passes on the stage (lockstep)."""
        if _is_sync(f):
            self.stage.sync_lost()

    def _frame_selected(self, st: _State, t: float) -> bool:
        s = st.spec
        if st.burst > 0:
            st.burst -= 1
            return True
        if s.for_s is not None and s.at is not None and s.p is None:
            # every matching frame in [at, at + for)
            return s.at <= t < s.at + s.for_s
        if s.at is not None and s.p is None:
            if st.fired:
                return False
            if t < s.at:
                return False
            st.fired = 1
            st.burst = s.count - 1
            return True
        # probabilistic (inside the window if one is given)
        if s.at is not None and t < s.at:
            return False
        if s.for_s is not None and s.at is not None and t >= s.at + s.for_s:
            return False
        if self.rng.random() < (s.p or 0.0):
            st.fired += 1
            st.burst = s.count - 1
            return True
        return False

    def _release_delayed(self) -> None:
        due = [d for d in self._delayed if d[0] <= self.n_sync]
        self._delayed = [d for d in self._delayed if d[0] > self.n_sync]
        for _, f, src in due:
            self._reinject(f, src)

    def _reinject(self, f: Any, src: Any) -> None:
        self._skip = f
        try:
            self.hub.reinject(f, src)
        finally:
            if self._skip is f:
                self._skip = None

    def _release(self, st: _State) -> None:
        if st.hold_timer is not None:
            st.hold_timer.cancel()
            st.hold_timer = None
        held, st.held = st.held, []
        for f, src in held:
            self._event(st, "released", id=f"0x{f.can_id:03X}")
            self._reinject(f, src)

    # ------------------------------------------------------------------ events, on SYNC
    def _on_sync(self, src: Any) -> bool:
        """Start what is due at this SYNC. True: the SYNC itself is consumed."""
        t = self.now_s()
        consumed = False
        for st in self._other:
            s = st.spec
            if s.kind in _WINDOWS:
                if st.active or st.started and s.p is None:
                    continue
                if self._due(st, t):
                    st.started = True
                    st.active = True
                    st.until = t + s.for_s if s.for_s is not None else math.inf
                    extra: dict[str, Any] = {}
                    if s.kind == "heartbeat_stop":
                        node = self.node_ids["xy".index(s.axis or "x")]
                        last = self.last_heartbeat_mono_ns.get(node)
                        if last is not None:
                            extra["last_heartbeat_mono_ns"] = last
                    if s.kind == "stuck_encoder":
                        st.value = None  # latched at the next sample
                    self._event(st, "start", **extra)
                continue
            if st.fired >= s.count:
                continue
            if not self._due(st, t):
                continue
            st.fired += 1
            axis = "xy".index(s.axis or "x")
            node = self.stage.nodes[axis]
            if s.kind == "drive_fault":
                self._event(st, "injected", code=f"0x{s.code:04X}", node=node.node_id)
                node.inject_fault(s.code, s.detail, persistent=s.persistent)
            elif s.kind == "node_reset":
                self._event(st, "injected", node=node.node_id)
                node.on_frame(Frame(0x000, bytes((0x81, node.node_id)), False, _perf(),
                                    time.time()))
            elif s.kind == "encoder_jump":
                st.value = (st.value or 0) + int(round(s.mm * self.stage.counts_per_mm))
                self._event(st, "injected", counts=st.value, mm=s.mm)
            elif s.kind == "disconnect":
                only = src if s.who == "host" and _is_client(src) else None
                n = sum(srv.disconnect_clients("fault injection: disconnect", only)
                        for srv in self.servers)
                self._event(st, "injected", clients=n, who=s.who)
                consumed = True
        # a window that began at this SYNC may refuse the SYNC itself
        return consumed

    # ------------------------------------------------------------------ floods
    def _on_flood_sync(self, f: Any) -> None:
        """A SYNC on the bus (after the drives heard it): the floods due start; in
        lockstep each active one puts on its share of the cycle this SYNC begins."""
        if f.extended or len(f.data) != 1:
            return
        t = self.now_s()
        for fl in self._floods:
            if not fl.started:
                if fl.spec.at is not None and t < fl.spec.at:
                    continue
                self._flood_start(fl)
            if fl.active and self.lockstep:
                self._flood_cycle(fl)

    def _flood_start(self, fl: _Flood) -> None:
        s = fl.spec
        fl.started = fl.active = True
        if self.lockstep:
            fl.t0_us = (self.n_sync - 1) * self.period_us
        else:
            fl.t0_wall = _perf()
            fl.timer = self.hub.reactor.call_at(fl.t0_wall + self._flood_tick_s(fl),
                                                lambda fl=fl: self._flood_tick(fl))
        self._event(fl, "start", id=f"0x{s.id or 0:03X}", hz=s.hz, dlc=s.dlc)

    def _flood_cycle(self, fl: _Flood) -> None:
        """Lockstep: the frames due by the end of the cycle that begins now (a SYNC at
        or after the flood's end puts on what is left and ends it)."""
        t_us = (self.n_sync - 1) * self.period_us - fl.t0_us
        if fl.for_us is not None and t_us >= fl.for_us:
            self._flood_emit(fl, fl.due(fl.for_us))
            self._flood_end(fl)
            return
        self._flood_emit(fl, fl.due(t_us + self.period_us))

    @staticmethod
    def _flood_tick_s(fl: _Flood) -> float:
        return max(_FLOOD_TICK_S, 1.0 / fl.spec.hz)

    def _flood_tick(self, fl: _Flood) -> None:
        """Real time: what is due on the wall clock, then the next tick (or the end)."""
        fl.timer = None
        if not fl.active:
            return
        now = _perf()
        dt_us = int((now - fl.t0_wall) * 1e6)
        self._flood_emit(fl, fl.due(dt_us))
        if fl.for_us is not None and dt_us >= fl.for_us:
            self._flood_end(fl)
            return
        nxt = now + self._flood_tick_s(fl)
        if fl.for_us is not None:
            nxt = min(nxt, fl.t0_wall + fl.for_us * 1e-6)
        fl.timer = self.hub.reactor.call_at(nxt, lambda fl=fl: self._flood_tick(fl))

    def _flood_emit(self, fl: _Flood, target: int) -> None:
        """Put the flood's frames on the bus up to ``target`` in all (each carries its
        number, little-endian, cut to ``dlc``)."""
        if target <= fl.sent or self._flood_att is None:
            return
        send = self._flood_att.send
        cid = fl.spec.id or 0
        n = fl.spec.dlc
        counts = self.counts
        for k in range(fl.sent, target):
            fl.sent = k + 1
            counts["flood_frames"] += 1
            send(cid, k.to_bytes(8, "little")[:n])

    def _flood_end(self, fl: _Flood) -> None:
        fl.active = False
        if fl.timer is not None:
            fl.timer.cancel()
            fl.timer = None
        self._event(fl, "end", frames=fl.sent)

    # ----------------------------------------------------------------- the encoder hook
    def on_samples(self, counts: tuple[int, int]) -> tuple[int, int]:
        c = [counts[0], counts[1]]
        for st in self._other:
            s = st.spec
            axis = "xy".index(s.axis or "x")
            if s.kind == "stuck_encoder":
                if st.active and self.now_s() >= st.until:
                    st.active = False
                    self._event(st, "end")
                if st.active:
                    if st.value is None:
                        st.value = c[axis]
                        self._event(st, "latched", counts=st.value)
                    else:
                        self.counts["stuck_samples"] += 1
                    c[axis] = st.value
            elif s.kind == "encoder_jump" and st.value:
                self.counts["jumped_samples"] += 1
                c[axis] += st.value
        return c[0], c[1]

    # ------------------------------------------------------------------ info
    def stats(self) -> dict[str, Any]:
        return {"specs": [s.as_dict() for s in self.specs], "counts": dict(self.counts),
                "syncs_seen": self.n_sync, "events": self.events[:200]}


def _is_client(src: Any) -> bool:
    """Whether ``src`` is a client of the bus's servers (the host: socketcand over TCP
    or unixcan), not a drive or the kernel link."""
    return isinstance(src, (Client, UnixClient))


def _is_sync(f: Any) -> bool:
    """A SYNC frame (with its counter byte, as the host sends it)."""
    return f.can_id == 0x080 and not f.extended and len(f.data) == 1
