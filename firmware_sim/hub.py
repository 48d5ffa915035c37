"""The bus itself, in memory: its members, the fan-out of every frame, its statistics.

Semantics of a real bus: every member sees every frame the others put on the bus, never
its own, in one bus-wide order. Members are in-process nodes (:class:`Attachment`: the
simulated drives and the stage's clock, called by function) and ports, the ways off this
process (:class:`Port`: the socketcand server and its TCP clients, :mod:`.socketcand`;
the unixcan server, :mod:`.unixcan`; a link to a kernel CAN channel, :mod:`.kernel`).

A frame put on the bus from inside a delivery (a drive answering the SYNC) is queued and
delivered after the current one, so every member sees the same order. Fault injection
(:mod:`.faults`) sees every frame first (:attr:`Hub.fault_filter`).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

from .bustime import BusLoad, BusTiming
from .reactor import Reactor, report_error

__all__ = ["DEFAULT_CHANNEL", "EXIT_DRAIN_S", "Attachment", "BusError", "Frame", "Hub",
           "Port"]

DEFAULT_CHANNEL = "vcan0"
#: At exit, how long the ports' backlogs may take to go out (python -m firmware_sim's
#: parent, pumhil, waits 2 s after SIGTERM).
EXIT_DRAIN_S = 1.0

_now = time.perf_counter
_wall = time.time


class BusError(RuntimeError):
    """The bus could not be set up (clear message for the user)."""


class Frame:
    """One CAN frame on the bus.

    ``t``: ``time.perf_counter()`` when it was put on the bus; ``wall``: ``time.time()``
    then (the socketcand timestamp); ``t_out``: when it was handed to the TCP clients /
    the kernel (set at the flush after it); ``seq``: bus-wide order."""

    __slots__ = ("can_id", "data", "extended", "t", "wall", "seq", "t_out")

    def __init__(self, can_id: int, data: bytes, extended: bool = False, t: float = 0.0,
                 wall: float = 0.0, seq: int = 0):
        self.can_id = can_id
        self.data = data
        self.extended = extended
        self.t = t
        self.wall = wall
        self.seq = seq
        self.t_out = 0.0

    @property
    def dlc(self) -> int:
        return len(self.data)

    def __repr__(self) -> str:
        cid = f"{self.can_id:08X}" if self.extended else f"{self.can_id:03X}"
        return f"Frame({cid}#{self.data.hex().upper()}, seq={self.seq})"


class Port(Protocol):
    """A way off the in-process bus (the socketcand server, a kernel CAN link).

    The hub hands it every frame (:meth:`deliver`; ``src``: who put it on the bus, which
    may be the port itself or one of its clients) and drives its output: :meth:`flush`
    at the end of every loop pass, :meth:`flush_listeners` when the stage says the host
    is busy, :meth:`flush_all` at exit."""

    def deliver(self, f: Frame, src: object) -> None: ...
    def flush(self) -> None: ...
    def flush_listeners(self, managed: bool) -> None: ...
    def flush_all(self, drain_s: float) -> None: ...
    def stats(self) -> dict[str, Any]: ...
    def close(self) -> None: ...


class Attachment:
    """An in-process node on the bus. ``on_frame(frame)`` is called for every frame the
    other members put on the bus; :meth:`send` puts one on it."""

    __slots__ = ("hub", "name", "on_frame", "frames_sent", "reject", "accept")

    def __init__(self, hub: Hub, name: str, on_frame: Callable[[Frame], None],
                 reject: frozenset[int] = frozenset(),
                 accept: frozenset[int] | None = None):
        self.hub = hub
        self.name = name
        self.on_frame = on_frame
        self.frames_sent = 0
        #: The member's acceptance filter (standard ids): ``accept`` (None: all) minus
        #: ``reject``. Extended frames pass only without ``accept``.
        self.reject = reject
        self.accept = accept

    def send(self, can_id: int, data: bytes, extended: bool = False) -> Frame:
        self.frames_sent += 1
        return self.hub._put_internal(can_id, bytes(data), extended, self)

    def detach(self) -> None:
        self.hub.detach(self)


class Hub:
    """The bus on ``channel``, run by ``reactor``; ``timing`` models its bit rate.

    Statistics (:meth:`stats`): frames and payload bytes put on the bus, delivery
    errors, the modelled bus load (:mod:`.bustime`), and each port's own."""

    def __init__(self, reactor: Reactor, *, channel: str = DEFAULT_CHANNEL,
                 timing: BusTiming | None = None):
        self.reactor = reactor
        self.channel = channel
        self.timing = timing or BusTiming()
        self._attachments: list[Attachment] = []
        self._ports: list[Port] = []
        # Their deliver methods, bound once: the fan-out calls them for every frame.
        self._delivers: tuple[Callable[[Frame, object], None], ...] = ()
        self._queue: deque[tuple[Frame, Any]] = deque()
        self._pumping = False
        self._unflushed: list[Frame] = []
        self._seq = 0
        self.load = BusLoad(self.timing.bitrate, t0=_now())
        self.n_frames = 0
        self.n_bytes = 0
        self.n_delivery_errors = 0
        #: Fault injection (firmware_sim/faults.py): ``fault_filter(frame, src)`` is
        #: called for every frame before it goes on the bus; True means it took the
        #: frame (dropped, delayed, held) and may put it on later with :meth:`reinject`.
        self.fault_filter: Callable[[Frame, Any], bool] | None = None
        reactor.after_events(self.flush)

    # ------------------------------------------------------------------ members
    def attach(self, name: str, on_frame: Callable[[Frame], None],
               reject: frozenset[int] = frozenset(),
               accept: frozenset[int] | None = None) -> Attachment:
        """An in-process member. Its acceptance filter: standard ids in ``accept``
        (None: every frame) and not in ``reject``."""
        a = Attachment(self, name, on_frame, frozenset(reject),
                       None if accept is None else frozenset(accept))
        self._attachments.append(a)
        return a

    def detach(self, a: Attachment) -> None:
        if a in self._attachments:
            self._attachments.remove(a)

    def add_port(self, port: Port) -> None:
        self._ports.append(port)
        self._delivers = tuple(p.deliver for p in self._ports)

    # ------------------------------------------------------------------ frames
    def _put_internal(self, can_id: int, data: bytes, extended: bool,
                      src: Attachment) -> Frame:
        if not 0 <= len(data) <= 8:
            raise ValueError(f"classic CAN carries 0..8 bytes, got {len(data)}")
        self._seq += 1
        f = Frame(can_id, data, extended, _now(), _wall(), self._seq)
        self._unflushed.append(f)
        self._put(f, src)
        return f

    def put_external(self, f: Frame, src: object) -> None:
        """A frame from a port (a TCP client, the kernel bus): onto this bus for
        everyone but ``src``."""
        self._seq += 1
        f.seq = self._seq
        self._put(f, src)

    def reinject(self, f: Frame, src: object) -> None:
        """Fault injection: put a frame the filter took onto the bus now (a new bus time
        and sequence number; the filter is not asked again if it says so itself)."""
        f.t = _now()
        f.wall = _wall()
        self._seq += 1
        f.seq = self._seq
        f.t_out = 0.0
        if isinstance(src, Attachment):
            self._unflushed.append(f)
        self._put(f, src)

    def _put(self, f: Frame, src: object) -> None:
        if self.fault_filter is not None and self.fault_filter(f, src):
            return
        self._queue.append((f, src))
        if self._pumping:
            return
        self._pumping = True
        try:
            q = self._queue
            while q:
                self._deliver(*q.popleft())
        finally:
            self._pumping = False

    def _deliver(self, f: Frame, src: object) -> None:
        n = len(f.data)
        self.n_frames += 1
        self.n_bytes += n
        self.load.add(f.t, self.timing.bits_fast(n) if not f.extended and n <= 8
                      else self.timing.frame_bits(n, f.extended))
        cid = f.can_id
        ext = f.extended
        for a in self._attachments:
            if a is src:
                continue
            acc = a.accept
            if acc is not None:
                if ext or cid not in acc:
                    continue
            elif not ext and cid in a.reject:
                continue
            try:
                a.on_frame(f)
            except Exception:  # noqa: BLE001 - a node's bug must not take the bus down
                self.n_delivery_errors += 1
                report_error(f"node {a.name} failed on {f!r}")
        for deliver in self._delivers:
            deliver(f, src)

    # ------------------------------------------------------------------ output
    def flush(self) -> None:
        """End of a loop pass: the ports hand out what they queued, then the frames put
        on the bus in this pass count as out (their ``t_out``)."""
        for p in self._ports:
            p.flush()
        if self._unflushed:
            t = _now()
            for f in self._unflushed:
                f.t_out = t
            self._unflushed = []

    def flush_listeners(self, managed: bool = False) -> None:
        """The ports' batched output now (socketcand's listeners); ``managed``: the
        stage calls this once per lockstep cycle, while the host computes."""
        for p in self._ports:
            p.flush_listeners(managed)

    def flush_all(self, drain_s: float = EXIT_DRAIN_S) -> None:
        """At exit: everything queued, waiting up to ``drain_s`` for slow readers."""
        for p in self._ports:
            p.flush_all(drain_s)
        self.flush()

    # ------------------------------------------------------------------ info / teardown
    def stats(self) -> dict[str, Any]:
        now = _now()
        st: dict[str, Any] = {
            "frames": self.n_frames,
            "bytes": self.n_bytes,
            "bits": self.load.total_bits,
            "bus_load": round(self.load.load(now), 6),
            "bus_load_mean": round(self.load.mean_load(now), 6),
            "delivery_errors": self.n_delivery_errors,
            "bitrate": self.timing.bitrate,
        }
        for p in self._ports:
            st.update(p.stats())
        return st

    def close(self) -> None:
        """Close every port (what was sent still arrives)."""
        for p in self._ports:
            p.close()
        self._ports = []
        self._delivers = ()
