"""A python-can interface that wraps another bus and makes its sends (or receives) fail.

Host-side fault injection: the errors python-can's backends raise, at a time, after a number
of frames or with a probability, so the loop's handling of them is tested without special
cases in the loop. It is a python-can interface like any other, ``interface="faultbus"``
(registered as a ``can.interface`` entry point in pyproject.toml, and by :func:`register` for
an install whose metadata predates it)::

    can.Bus(interface="faultbus", inner_interface="socketcand", channel="vcan0",
            host="127.0.0.1", port=29536, faults="send_error:after=2000,count=1,error=enobufs")

Every keyword but ``inner_interface``, ``faults`` and ``fault_seed`` goes to the inner bus.
``pumhil run --host-fault SPEC`` (repeatable) wraps whatever bus the run uses, the simulator's
or a real one.

Specs, ``KIND[:key=value,...]``, several separated by ``;``:

=================  =========================================================================
``send_error``     ``bus.send`` raises instead of sending
``recv_error``     ``bus.recv`` raises
``stall``          ``bus.send`` blocks ``ms=`` milliseconds, then sends: the host stalled (the
                   VM, a page fault, a debugger) - the loop late, whatever its priority
=================  =========================================================================

keys: ``at=S`` (seconds after the bus was opened) or ``after=N`` (the N-th call, 1-based) or
``p=P`` (each call with probability P); ``count=N`` consecutive calls fail (default 1; with
``p`` a burst); ``for=S`` every call in a window from ``at``; ``frame=sync|rpdo|nmt|any`` or
``id=0x201`` (send only); ``ms=`` (stall only, required); ``error=``:

* ``enobufs`` (default): ``can.CanOperationError("Failed to transmit: No buffer space
  available", errno.ENOBUFS)``, what SocketCAN raises when the interface's transmit queue is
  full (a short burst of traffic, or a bus that no longer acknowledges frames: bus-off);
* ``enetdown``: the same with ``ENETDOWN`` (the interface went down);
* ``timeout``: ``can.CanTimeoutError`` (backends that wait for a free transmit buffer);
* ``error``: a plain ``can.CanError``; ``oserror``: ``ConnectionResetError`` (socketcand's
  client when the server has gone).
"""

from __future__ import annotations

import difflib
import errno
import math
import random
import time
from dataclasses import dataclass
from typing import Any

import can

__all__ = ["FaultBus", "HostFault", "parse_host_faults", "wrap_bus_kwargs", "register",
           "INTERFACE"]

INTERFACE = "faultbus"
KINDS = ("send_error", "recv_error", "stall")
#: the call each kind acts on (``after=N`` counts that call's)
_SIDE = {"send_error": "send", "recv_error": "recv", "stall": "send"}
ERRORS = ("enobufs", "enetdown", "timeout", "error", "oserror")
_FRAMES = {"sync": lambda cid: cid == 0x080, "nmt": lambda cid: cid == 0x000,
           "rpdo": lambda cid: 0x201 <= cid <= 0x27F, "any": lambda cid: True}
_KEYS = ("at", "after", "p", "count", "for", "frame", "id", "error", "ms")


class HostFaultError(ValueError):
    """A bad host fault spec (the message names it, the key and the value)."""


@dataclass(frozen=True)
class HostFault:
    kind: str
    at: float | None = None
    after: int | None = None
    p: float | None = None
    count: int = 1
    for_s: float | None = None
    frame: str = "any"
    id: int | None = None
    error: str = "enobufs"
    ms: float | None = None
    text: str = ""

    def make_error(self) -> Exception:
        if self.error in ("enobufs", "enetdown"):
            code = errno.ENOBUFS if self.error == "enobufs" else errno.ENETDOWN
            what = "transmit" if self.kind == "send_error" else "receive"
            return can.CanOperationError(f"Failed to {what}: {errno_text(code)}", code)
        if self.error == "timeout":
            return can.CanTimeoutError("Transmit buffer full (injected)")
        if self.error == "oserror":
            return ConnectionResetError(errno.ECONNRESET, "Connection reset by peer (injected)")
        return can.CanError("injected CAN error")


def errno_text(code: int) -> str:
    import os

    return os.strerror(code)


def _parse_one(text: str) -> HostFault:
    text = text.strip()
    kind, _, rest = text.partition(":")
    kind = kind.strip()
    where = f"host fault {text!r}"
    if kind not in KINDS:
        hint = difflib.get_close_matches(kind, KINDS, n=1)
        raise HostFaultError(f"{where}: unknown kind {kind!r}"
                             + (f" (did you mean {hint[0]!r}?)" if hint else "")
                             + f"; known: {', '.join(KINDS)}")
    kw: dict[str, Any] = {"kind": kind, "text": text}
    for item in filter(None, (s.strip() for s in rest.split(","))):
        if "=" not in item:
            raise HostFaultError(f"{where}: expected key=value, got {item!r}")
        k, v = (s.strip() for s in item.split("=", 1))
        if k not in _KEYS:
            hint = difflib.get_close_matches(k, _KEYS, n=1)
            raise HostFaultError(f"{where}: unknown key {k!r}"
                                 + (f" (did you mean {hint[0]!r}?)" if hint else "")
                                 + f"; known: {', '.join(_KEYS)}")
        try:
            if k in ("at", "for", "p", "ms"):
                f = float(v)
                if not math.isfinite(f) or f < 0 or (k == "p" and not 0 < f <= 1) \
                        or (k in ("for", "ms") and f <= 0):
                    raise ValueError
                kw["for_s" if k == "for" else k] = f
            elif k in ("after", "count"):
                n = int(v, 0)
                if n < 1:
                    raise ValueError
                kw[k] = n
            elif k == "id":
                n = int(v, 0)
                if not 0 <= n <= 0x7FF:
                    raise ValueError
                kw[k] = n
            elif k == "frame":
                if v not in _FRAMES:
                    raise ValueError
                kw[k] = v
            elif k == "error":
                if v not in ERRORS:
                    raise ValueError
                kw[k] = v
        except ValueError:
            allowed = {"at": "a number of seconds >= 0", "for": "a number of seconds > 0",
                       "p": "a probability in (0, 1]", "after": "an integer >= 1",
                       "count": "an integer >= 1", "id": "a CAN id 0..0x7FF",
                       "frame": f"one of {', '.join(_FRAMES)}",
                       "error": f"one of {', '.join(ERRORS)}",
                       "ms": "a number of milliseconds > 0"}[k]
            raise HostFaultError(f"{where}: {k} = {v!r}: expected {allowed}") from None
    hf = HostFault(**kw)
    if sum(x is not None for x in (hf.at, hf.after, hf.p)) == 0:
        raise HostFaultError(f"{where}: needs at= (s after the bus opened), after= (the N-th "
                             f"call) or p= (a probability)")
    if hf.kind == "recv_error" and (hf.id is not None or hf.frame != "any"):
        raise HostFaultError(f"{where}: frame=/id= select sends only")
    if (hf.kind == "stall") != (hf.ms is not None):
        raise HostFaultError(f"{where}: ms= " + ("is required: how long the send blocks"
                                                  if hf.kind == "stall" else "is for stall only"))
    return hf


def parse_host_faults(specs: str | list[str] | tuple[str, ...] | None) -> tuple[HostFault, ...]:
    if not specs:
        return ()
    if isinstance(specs, str):
        specs = [s for s in specs.split(";") if s.strip()]
    return tuple(s if isinstance(s, HostFault) else _parse_one(s) for s in specs)


class _Injector:
    def __init__(self, faults: tuple[HostFault, ...], seed: int):
        self.faults = faults
        self.rng = random.Random(seed)
        self.t0 = time.monotonic()
        self.calls = {"send": 0, "recv": 0}
        self.left = [0] * len(faults)      # calls still to fail in the current burst
        self.started = [False] * len(faults)
        self.injected = 0

    def check(self, side: str, can_id: int | None) -> HostFault | None:
        """The fault that hits this ``side`` (send or recv) call, if one does."""
        n = self.calls[side] = self.calls[side] + 1
        t = time.monotonic() - self.t0
        for i, f in enumerate(self.faults):
            if _SIDE[f.kind] != side:
                continue
            if can_id is not None and (f.id is not None and can_id != f.id
                                       or not _FRAMES[f.frame](can_id)):
                continue
            hit = False
            if self.left[i] > 0:
                self.left[i] -= 1
                hit = True
            elif f.for_s is not None and f.at is not None and f.p is None:
                hit = f.at <= t < f.at + f.for_s
            elif f.p is not None:
                if (f.at is None or t >= f.at) and (f.after is None or n >= f.after) \
                        and self.rng.random() < f.p:
                    self.left[i] = f.count - 1
                    hit = True
            elif not self.started[i] and ((f.at is not None and t >= f.at)
                                          or (f.after is not None and n >= f.after)):
                self.started[i] = True
                self.left[i] = f.count - 1
                hit = True
            if hit:
                self.injected += 1
                return f
        return None


class FaultBus(can.BusABC):
    """``interface="faultbus"``: another python-can bus whose calls fail as configured."""

    def __init__(self, channel: Any = None, *, inner_interface: str | None = None,
                 faults: str | list[str] | None = None, fault_seed: int = 0,
                 can_filters: Any = None, **kwargs: Any):
        if not inner_interface or inner_interface == INTERFACE:
            raise can.CanInitializationError("faultbus needs inner_interface= (the bus it "
                                             "wraps, e.g. socketcand or socketcan)")
        try:
            specs = parse_host_faults(faults)
        except HostFaultError as exc:
            raise can.CanInitializationError(str(exc)) from None
        inner_kwargs = dict(kwargs)
        if channel is not None:
            inner_kwargs["channel"] = channel
        self.inner = can.Bus(interface=inner_interface, ignore_config=True, **inner_kwargs)
        self.faults = specs
        self._inj = _Injector(specs, int(fault_seed))
        self.channel_info = f"faultbus({getattr(self.inner, 'channel_info', inner_interface)})"
        # pumhil.rt.drives peeks at the socketcand client's socket to tell a closed connection
        # from a quiet bus; the wrapper presents the same socket.
        sock = getattr(self.inner, "_SocketCanDaemonBus__socket", None)
        if sock is not None:
            self._SocketCanDaemonBus__socket = sock  # one leading underscore: not mangled here
        super().__init__(channel=channel, can_filters=can_filters)

    @property
    def injected(self) -> int:
        return self._inj.injected

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        f = self._inj.check("send", msg.arbitration_id)
        if f is not None:
            if f.kind != "stall":
                raise f.make_error()
            assert f.ms is not None
            time.sleep(f.ms * 1e-3)
        self.inner.send(msg, timeout)

    def _recv_internal(self, timeout: float | None):
        f = self._inj.check("recv", None)
        if f is not None:
            raise f.make_error()
        return self.inner.recv(timeout), True

    def fileno(self) -> int:
        return self.inner.fileno()

    def shutdown(self) -> None:
        try:
            self.inner.shutdown()
        finally:
            super().shutdown()


def wrap_bus_kwargs(bus_kwargs: dict[str, Any], faults: list[str] | tuple[str, ...],
                    seed: int = 0) -> dict[str, Any]:
    """The python-can kwargs of ``bus_kwargs`` wrapped in a fault bus."""
    if not faults:
        return dict(bus_kwargs)
    out = {k: v for k, v in bus_kwargs.items() if k != "interface"}
    out["interface"] = INTERFACE
    out["inner_interface"] = bus_kwargs.get("interface")
    out["faults"] = ";".join(f.text if isinstance(f, HostFault) else f for f in faults)
    out["fault_seed"] = seed
    return out


def register() -> None:
    """Make ``interface="faultbus"`` known to python-can even without the entry point (an
    editable install made before it was added). Idempotent."""
    import can.interfaces as ifaces

    if INTERFACE in ifaces.BACKENDS:
        return
    ifaces.BACKENDS[INTERFACE] = ("pumhil.ops.faultbus", "FaultBus")
    ifaces.VALID_INTERFACES = frozenset(sorted(ifaces.BACKENDS))
    can.VALID_INTERFACES = ifaces.VALID_INTERFACES
    try:
        import can.util as util

        if hasattr(util, "VALID_INTERFACES"):
            util.VALID_INTERFACES = ifaces.VALID_INTERFACES
    except ImportError:
        pass
