"""The userspace CAN bus: a socketcand-protocol TCP server on loopback, plus in-process nodes.

Why a bus of our own: the lab PC has SocketCAN, CI and most laptops do not. python-can's own
``socketcand`` client reaches this server (``can.Bus(interface="socketcand", host="127.0.0.1",
port=29536, channel="vcan0", tcp_tune=True)``), so the host, ``python -m can.logger -i
socketcand ...`` and ``python -m can.viewer`` all work unchanged.

Semantics of a real bus: every member sees every frame the others put on the bus, never its
own. Members are TCP clients (after ``< rawmode >``), internal attachments (the simulated
drives, by function call) and at most one link to a kernel CAN interface
(:class:`SocketCanLink`).

The socketcand protocol as python-can's client speaks it (can/interfaces/socketcand)::

    server: < hi >            client: < open vcan0 >    server: < ok >
    client: < rawmode >       server: < ok >
    client: < send 080 1 1 >  (id 3 hex digits standard / 8 extended, DLC hex, bytes hex)
    server: < frame 181 1702490000.123456 0100000037020000 >

The client checks ``< hi >`` and each ``< ok >`` with one ``recv`` compared for equality, so
those three go out alone, and frames for a client are held for :data:`RAWMODE_GRACE_S` after
its rawmode ``< ok >`` (queued, not dropped). Frames to one client are batched per loop pass
into one TCP write (both TPDOs of a SYNC arrive in one segment). A client that has never sent
a frame only listens (a trace logger, candump): its frames are formatted and written in
batches at most :data:`LISTENER_BATCH_S` apart, after the pass's other work, each line with
its own bus timestamp - so a trace costs the 1 kHz cycle nothing but a write every 5 ms.
The hub never waits for a client: what its socket does not take is kept in memory, up to
:data:`MAX_BACKLOG_BYTES` for a client that sends and :data:`MAX_LISTENER_BACKLOG_BYTES` for
a listener (a trace that reads slower than a lockstep bus runs catches up at the end); beyond
that the client is dropped with a log line. ``< echo >`` is answered after every frame queued
for the client: a trace reads up to the echo to know it has all (pumhil.recorder.TraceLogger).
At exit the backlogs go out (for up to :data:`EXIT_DRAIN_S`), then each connection is closed
gracefully: the client reads to the end, then EOF.

Single-threaded: one selector loop (:class:`Reactor`, epoll), non-blocking sockets,
TCP_NODELAY. At most ``max_clients`` TCP clients (64): one more gets a socketcand error line
instead of ``< hi >`` and is closed. A client that disconnects is dropped, a malformed line is
counted and ignored, and the others keep running.
"""

from __future__ import annotations

import errno
import heapq
import itertools
import logging
import os
import select
import selectors
import signal
import socket
import sys
import time
import traceback
from collections import deque
from collections.abc import Callable
from typing import Any

from .bustime import BusLoad, BusTiming

__all__ = [
    "DEFAULT_CHANNEL",
    "DEFAULT_PORT",
    "Attachment",
    "BusError",
    "Frame",
    "Hub",
    "PortInUseError",
    "Reactor",
    "SocketCanLink",
    "socketcan_available",
]

log = logging.getLogger("firmware_sim.bus")

DEFAULT_PORT = 29536
DEFAULT_CHANNEL = "vcan0"
#: How long frames for a client are held after its rawmode ``< ok >`` (see module doc).
RAWMODE_GRACE_S = 0.02
#: A client that has never sent a frame only listens (a trace, candump): its frames go out
#: in batches at most this far apart, so a listener costs one write per batch instead of one
#: per loop pass - a syscall on the simulator's critical path, and a wake-up of the listening
#: process competing for the CPU with the loop. Frame lines carry their own timestamps.
LISTENER_BATCH_S = 0.005
#: A client that sends frames (the host) and leaves more than this unread is too slow for
#: the bus: it is dropped.
MAX_BACKLOG_BYTES = 4 << 20
#: A listener may fall much further behind: a trace logger reads slower than a lockstep bus
#: runs, and catches up when the run ends. Its backlog is kept in memory up to this, never
#: waited for; beyond it the listener is dropped, with a log line.
MAX_LISTENER_BACKLOG_BYTES = 64 << 20
#: At exit, how long the clients' backlogs may take to go out (python -m firmware_sim's
#: parent, pumhil, waits 2 s after SIGTERM).
EXIT_DRAIN_S = 1.0
#: TCP clients served at once unless the hub is told otherwise (``bus.max_clients``).
DEFAULT_MAX_CLIENTS = 64
#: Refused clients logged one by one; later ones are only counted (a connection flood must
#: not flood the log too).
MAX_REFUSALS_LOGGED = 10
#: How long accepting pauses when the process is out of file descriptors.
ACCEPT_PAUSE_S = 0.1
#: Clients whose end is kept for :meth:`Hub.stats`.
MAX_CLIENT_LOG = 100
#: A line longer than this without ``>`` is garbage.
MAX_LINE = 512

#: select()'s limit: descriptors from here on need epoll.
_FD_SETSIZE = 1024

_now = time.perf_counter
_wall = time.time

#: Tracebacks printed per process; later errors are only counted (a caller that pipes stderr
#: and never reads it must not block the bus once the pipe is full).
MAX_TRACEBACKS = 10
_tracebacks_printed = 0


def report_error(what: str) -> None:
    """Print ``what`` and the current traceback to stderr, the first MAX_TRACEBACKS times."""
    global _tracebacks_printed
    _tracebacks_printed += 1
    if _tracebacks_printed <= MAX_TRACEBACKS:
        print(f"firmware_sim: {what}:\n{traceback.format_exc()}", file=sys.stderr, flush=True)
        if _tracebacks_printed == MAX_TRACEBACKS:
            print("firmware_sim: further errors are counted in the stats, not printed",
                  file=sys.stderr, flush=True)


class BusError(RuntimeError):
    """The bus could not be set up (clear message for the user)."""


class PortInUseError(BusError):
    pass


class Frame:
    """One CAN frame on the bus. ``t``: ``time.perf_counter()`` when it was put on the bus;
    ``wall``: ``time.time()`` then (the socketcand timestamp); ``t_out``: when it was handed to
    the TCP clients / the kernel (set at the flush after it); ``seq``: bus-wide order."""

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


# ---------------------------------------------------------------------------- the loop

def _noop() -> None:
    pass


class _Timer:
    __slots__ = ("t", "fn", "cancelled")

    def __init__(self, t: float, fn: Callable[[], Any]):
        self.t = t
        self.fn = fn
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class Reactor:
    """A single-threaded selector loop with timers (``time.perf_counter`` clock).

    ``run()`` returns after :meth:`stop` (callable from a signal handler or another thread).
    """

    def __init__(self) -> None:
        # epoll (DefaultSelector): select() fails on a descriptor >= 1024. But epoll rounds its
        # timeout up to whole milliseconds, and the stage needs sub-millisecond timers (its
        # catch-up between SYNCs), so a timed wait is a select() on the epoll fd alone
        # (readable when one of its fds is), then a poll of the events (_select).
        self.sel = selectors.DefaultSelector()
        fd = getattr(self.sel, "fileno", lambda: -1)()
        self._timed_fds = [fd] if 0 <= fd < _FD_SETSIZE else None
        self._timers: list[tuple[float, int, _Timer]] = []
        self._seq = itertools.count()
        self._after: list[Callable[[], None]] = []
        self._running = False
        self._stop = False
        self._spin_from = 0.0
        self._spin_to = 0.0
        #: Called on each idle pass while spinning (the stage steps its plant there).
        self.on_spin: Callable[[], None] | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self.sel.register(self._wake_r, selectors.EVENT_READ, self._on_wake)
        self.loop_errors = 0

    # timers
    def call_at(self, t: float, fn: Callable[[], Any]) -> _Timer:
        h = _Timer(t, fn)
        heapq.heappush(self._timers, (t, next(self._seq), h))
        return h

    def call_later(self, dt: float, fn: Callable[[], Any]) -> _Timer:
        return self.call_at(_now() + dt, fn)

    def spin_window(self, t_from: float, t_to: float) -> None:
        """Busy-poll (select with timeout 0) from ``t_from`` to ``t_to``, calling
        :attr:`on_spin` on idle passes: for an event expected then (the next SYNC). On a VM,
        waking a halted CPU and running cold code costs several times the whole SYNC -> TPDO
        path; a bounded spin keeps both warm."""
        self._spin_from = t_from
        self._spin_to = t_to

    def after_events(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` at the end of every loop pass, in the order added (the hub flushes its
        writes there)."""
        self._after.append(fn)

    def remove_after(self, fn: Callable[[], None]) -> None:
        if fn in self._after:
            self._after.remove(fn)

    # waking / stopping
    def wakeup_fd(self) -> int:
        return self._wake_w.fileno()

    def _on_wake(self, mask: int) -> None:
        try:
            while self._wake_r.recv(4096):
                pass
        except (BlockingIOError, InterruptedError):
            pass

    def stop(self) -> None:
        self._stop = True
        try:
            self._wake_w.send(b"\0")
        except OSError:
            pass

    def run(self, until: float | None = None) -> None:
        """Serve until :meth:`stop` (or until ``perf_counter() >= until``). A stop requested
        before ``run`` (a signal during start-up) is kept: ``run`` then returns at once."""
        self._running = True
        timers = self._timers
        after = self._after
        try:
            while not self._stop:
                now = _now()
                if until is not None and now >= until:
                    break
                if timers:
                    timeout = max(0.0, timers[0][0] - now)
                    if until is not None:
                        timeout = min(timeout, max(0.0, until - now))
                elif until is not None:
                    timeout = max(0.0, until - now)
                else:
                    timeout = None
                spinning = False
                if now < self._spin_to:
                    if now >= self._spin_from:
                        timeout = 0.0
                        spinning = True
                    elif timeout is None or timeout > self._spin_from - now:
                        timeout = self._spin_from - now
                events = self._select(timeout)
                for key, mask in events:
                    self._call(key.data, mask)
                if spinning and not events and self.on_spin is not None:
                    self._call(self.on_spin)
                if timers:
                    now = _now()
                    while timers and timers[0][0] <= now:
                        _, _, h = heapq.heappop(timers)
                        if not h.cancelled:
                            self._call(h.fn)
                for fn in after:
                    self._call(fn)
        finally:
            self._running = False

    def _select(self, timeout: float | None) -> list:
        """The selector's events, waiting at most ``timeout`` s to the microsecond."""
        if timeout and self._timed_fds is not None:
            select.select(self._timed_fds, (), (), timeout)
            timeout = 0.0
        return self.sel.select(timeout)

    def _call(self, fn: Callable[..., Any], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # noqa: BLE001 - one bad callback must not stop the bus
            self.loop_errors += 1
            report_error("error in the bus loop (the bus keeps running)")

    def close(self) -> None:
        try:
            self.sel.unregister(self._wake_r)
        except (KeyError, ValueError):
            pass
        self._wake_r.close()
        self._wake_w.close()
        self.sel.close()


# ---------------------------------------------------------------------------- members

class Attachment:
    """An in-process node on the bus. ``on_frame(frame)`` is called for every frame the other
    members put on the bus; :meth:`send` puts one on it."""

    __slots__ = ("hub", "name", "on_frame", "frames_sent", "reject", "accept")

    def __init__(self, hub: Hub, name: str, on_frame: Callable[[Frame], None],
                 reject: frozenset[int] = frozenset(), accept: frozenset[int] | None = None):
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


class _Client:
    __slots__ = ("sock", "addr", "state", "rbuf", "wbuf", "out", "out_bytes", "hold_until",
                 "name", "frames_in", "frames_out", "errors", "write_registered", "lazy")

    def __init__(self, sock: socket.socket, addr: Any):
        self.sock = sock
        self.addr = addr
        self.state = "hello"  # hello -> open (bcm mode) -> raw
        self.rbuf = b""
        #: Frames queued since the last write (lines, or a listener's Frame objects)...
        self.wbuf: list[bytes | Frame] = []
        #: ... and formatted bytes the socket has not taken yet, oldest first.
        self.out: deque[bytes | memoryview] = deque()
        self.out_bytes = 0
        self.hold_until = 0.0
        self.name = f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr)
        self.frames_in = 0
        self.frames_out = 0
        self.errors = 0
        self.write_registered = False
        #: wbuf holds Frame objects too (a listener's, formatted when its batch goes out)
        self.lazy = False


def _format_frame(f: Frame) -> bytes:
    # An empty payload still gets its field separator: python-can's client splits on spaces
    # and indexes the data field.
    return (b"< frame %08X %.6f %s >" if f.extended else b"< frame %03X %.6f %s >") % (
        f.can_id, f.wall, f.data.hex().upper().encode("ascii"))


def _materialise(wbuf: list) -> bytes:
    return b"".join(x if x.__class__ is bytes else _format_frame(x) for x in wbuf)


def _end_gracefully(sock: socket.socket) -> None:
    """Read away what the peer sent and half-close: a socket closed with unread input sends
    a reset, and the frames still in its send queue would be lost."""
    try:
        sock.setblocking(False)
        for _ in range(64):
            if not sock.recv(65536):
                break
    except OSError:  # nothing more to read (EAGAIN), or the peer is gone
        pass
    try:
        sock.shutdown(socket.SHUT_WR)
    except OSError:
        pass


class Hub:
    """The bus. With ``port`` given it serves socketcand on ``host:port`` (``port=0``: any free
    port, see :attr:`port`); without, it is in-process only (e.g. with a :class:`SocketCanLink`).

    Statistics (:meth:`stats`): frames and payload bytes put on the bus, errors (malformed
    lines, protocol violations, dropped clients), modelled bus load from :mod:`.bustime`.
    """

    def __init__(self, reactor: Reactor, *, channel: str = DEFAULT_CHANNEL,
                 timing: BusTiming | None = None, host: str = "127.0.0.1",
                 port: int | None = DEFAULT_PORT, rawmode_grace_s: float = RAWMODE_GRACE_S,
                 max_clients: int = DEFAULT_MAX_CLIENTS):
        self.reactor = reactor
        self.channel = channel
        self.timing = timing or BusTiming()
        self.host = host
        self.rawmode_grace_s = rawmode_grace_s
        self._attachments: list[Attachment] = []
        self._clients: dict[int, _Client] = {}
        self._raw: list[_Client] = []
        self._links: list[Any] = []
        self._queue: deque[tuple[Frame, Any]] = deque()
        self._pumping = False
        self._dirty: set[_Client] = set()
        self._unflushed: list[Frame] = []
        self._seq = 0
        self._t0 = _now()
        self.load = BusLoad(self.timing.bitrate, t0=self._t0)
        self.n_frames = 0
        self.n_bytes = 0
        self.n_errors = 0
        self.n_malformed = 0
        self.n_clients_total = 0
        self.n_clients_dropped = 0
        self.n_delivery_errors = 0
        #: TCP clients served at once; one more is refused (socketcand error line, log line).
        self.max_clients = max_clients
        self.n_clients_refused = 0
        #: How each TCP client ended (the first MAX_CLIENT_LOG): frames in and out, why.
        self.client_log: list[dict[str, Any]] = []
        self._listener: socket.socket | None = None
        self._accept_paused = False
        self.port: int | None = None
        self._hold_timer = None
        #: Fault injection (firmware_sim/faults.py): ``fault_filter(frame, src)`` is called for
        #: every frame before it goes on the bus; True means it took the frame (dropped,
        #: delayed, held) and may put it on later with :meth:`reinject`.
        self.fault_filter: Callable[[Frame, Any], bool] | None = None
        self._managed_until = 0.0  # until then a stage flushes the listeners (flush_listeners)
        self._managed_timer: _Timer | None = None
        if port is not None:
            self._listen(host, port)
        reactor.after_events(self.flush)
        reactor.after_events(self._flush_listeners_hook)

    # ------------------------------------------------------------------ server socket
    def _listen(self, host: str, port: int) -> None:
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        s = socket.socket(family, socket.SOCK_STREAM)
        try:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, port))
            s.listen(16)
        except OSError as exc:
            s.close()
            if exc.errno == errno.EADDRINUSE:
                raise PortInUseError(
                    f"port {port} on {host} is already in use (another socketcand or "
                    f"firmware_sim?); choose another with --port, or --port 0 for any free "
                    f"port") from None
            raise BusError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
        s.setblocking(False)
        self._listener = s
        self.port = s.getsockname()[1]
        self.reactor.sel.register(s, selectors.EVENT_READ, self._on_accept)

    def _on_accept(self, mask: int) -> None:
        assert self._listener is not None
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.n_errors += 1
                log.warning("firmware_sim: accept failed: %s", exc)
                if exc.errno in (errno.EMFILE, errno.ENFILE):
                    self._pause_accepting()  # else the pending connection spins the loop
                return
            if len(self._clients) >= self.max_clients:
                self._refuse(sock, addr)
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = _Client(sock, addr)
            self._clients[sock.fileno()] = c
            self.n_clients_total += 1
            self.reactor.sel.register(sock, selectors.EVENT_READ,
                                      lambda m, c=c: self._on_client(c, m))
            self._send_now(c, b"< hi >")

    def _refuse(self, sock: socket.socket, addr: Any) -> None:
        """One client too many: a socketcand error line instead of ``< hi >``, then close."""
        self.n_clients_refused += 1
        name = f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr)
        if self.n_clients_refused <= MAX_REFUSALS_LOGGED:
            more = ("; further refusals are only counted"
                    if self.n_clients_refused == MAX_REFUSALS_LOGGED else "")
            log.warning("firmware_sim: client %s refused: this bus serves at most %d clients "
                        "(bus.max_clients)%s", name, self.max_clients, more)
        try:
            sock.setblocking(False)
            sock.send(b"< error too many clients: this bus serves at most %d >"
                      % self.max_clients)
        except OSError:
            pass
        sock.close()

    def _pause_accepting(self) -> None:
        """Out of file descriptors: stop accepting for a while (the backlog waits)."""
        if self._accept_paused or self._listener is None:
            return
        self._accept_paused = True
        self.reactor.sel.unregister(self._listener)
        self.reactor.call_later(ACCEPT_PAUSE_S, self._resume_accepting)

    def _resume_accepting(self) -> None:
        self._accept_paused = False
        if self._listener is not None:
            self.reactor.sel.register(self._listener, selectors.EVENT_READ, self._on_accept)

    # ------------------------------------------------------------------ client I/O
    def _send_now(self, c: _Client, data: bytes) -> None:
        """A protocol reply: alone in its write (the client compares whole reads), after
        every frame queued for the client."""
        if c.wbuf or c.out:
            self._write(c)
            if c.sock.fileno() < 0:
                return
        if c.out:  # still backlogged: keep the order
            c.out.append(data)
            c.out_bytes += len(data)
            return
        n = self._try_send(c, data)
        if n is None:
            return
        if n < len(data):
            c.out.append(memoryview(data)[n:])
            c.out_bytes += len(data) - n
            self._want_write(c, True)

    def _try_send(self, c: _Client, data: bytes) -> int | None:
        """The bytes the socket took (0: its buffer is full); None: the client was dropped."""
        try:
            return c.sock.send(data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            self._drop(c, "send failed")
            return None

    def _on_client(self, c: _Client, mask: int) -> None:
        if mask & selectors.EVENT_WRITE:
            self._write(c)
            if c.sock.fileno() < 0:
                return
        if mask & selectors.EVENT_READ:
            try:
                data = c.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(c, "connection reset")
                return
            if not data:
                self._drop(c, None)
                return
            self._parse(c, c.rbuf + data if c.rbuf else data)

    def _parse(self, c: _Client, buf: bytes) -> None:
        pos = 0
        n = len(buf)
        while pos < n:
            start = buf.find(b"<", pos)
            if start < 0:
                if buf[pos:].strip():
                    self._bad(c, "bytes outside < >")
                pos = n
                break
            if buf[pos:start].strip():
                self._bad(c, "bytes outside < >")
            end = buf.find(b">", start)
            if end < 0:
                if n - start > MAX_LINE:
                    self._bad(c, "line too long")
                    pos = n
                else:
                    pos = start
                break
            self._message(c, buf[start + 1:end])
            if c.sock.fileno() < 0:  # dropped while handling
                return
            pos = end + 1
        c.rbuf = buf[pos:] if pos < n else b""

    def _bad(self, c: _Client, why: str) -> None:
        c.errors += 1
        self.n_errors += 1
        self.n_malformed += 1
        log.debug("client %s: %s", c.name, why)

    def _message(self, c: _Client, body: bytes) -> None:
        parts = body.split()
        if not parts:
            self._bad(c, "empty message")
            return
        cmd = parts[0]
        if cmd == b"send":
            if c.state == "hello":
                self._protocol_violation(c, "send before open")
                return
            self._client_send(c, parts)
        elif cmd == b"open":
            if c.state != "hello":
                self._bad(c, "second open")
                return
            want = parts[1].decode("ascii", "replace") if len(parts) == 2 else ""
            if want != self.channel:
                self._send_now(c, f"< error could not open bus {want!r}: this server has "
                                  f"{self.channel!r} >".encode("ascii", "replace"))
                self._drop(c, f"asked for channel {want!r}")
                return
            c.state = "open"
            self._send_now(c, b"< ok >")
        elif cmd == b"rawmode":
            if c.state == "hello":
                self._protocol_violation(c, "rawmode before open")
                return
            if c.state != "raw":
                self._send_now(c, b"< ok >")
                c.state = "raw"
                c.hold_until = _now() + self.rawmode_grace_s
                self._raw.append(c)
                self._arm_hold_timer(c.hold_until)
        elif cmd == b"bcmmode":
            if c.state == "raw":
                self._raw.remove(c)
                c.state = "open"
            self._send_now(c, b"< ok >")
        elif cmd == b"echo":
            self._send_now(c, b"< echo >")
        else:
            if c.state == "hello":
                self._protocol_violation(c, f"{cmd!r} before open")
                return
            self._bad(c, f"unsupported command {cmd!r}")

    def _protocol_violation(self, c: _Client, why: str) -> None:
        self.n_errors += 1
        self._drop(c, why)

    def _client_send(self, c: _Client, parts: list[bytes]) -> None:
        # < send ID LEN B0 .. >
        try:
            if len(parts) < 3:
                raise ValueError("too few fields")
            sid = parts[1]
            can_id = int(sid, 16)
            extended = len(sid) > 3
            dlc = int(parts[2], 16)
            if not 0 <= dlc <= 8 or len(parts) != 3 + dlc:
                raise ValueError("length field and byte count disagree")
            if extended:
                if len(sid) > 8 or can_id > 0x1FFFFFFF:
                    raise ValueError("extended id out of range")
            elif can_id > 0x7FF:
                raise ValueError("standard id out of range")
            data = None
            if dlc:
                try:  # python-can's client writes two hex digits per byte
                    data = bytes.fromhex(b" ".join(parts[3:]).decode("ascii"))
                except (ValueError, UnicodeDecodeError):
                    data = None
                if data is not None and len(data) != dlc:
                    data = None
            if data is None:
                data = bytes(int(b, 16) for b in parts[3:])  # ValueError if a byte > 255
        except ValueError as exc:
            self._bad(c, f"malformed send: {exc}")
            return
        c.frames_in += 1
        t = _now()
        self._seq += 1
        self._put(Frame(can_id, data, extended, t, _wall(), self._seq), c)

    def _want_write(self, c: _Client, on: bool) -> None:
        if on == c.write_registered:
            return
        c.write_registered = on
        ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0)
        try:
            self.reactor.sel.modify(c.sock, ev, lambda m, c=c: self._on_client(c, m))
        except (KeyError, ValueError, OSError):
            pass

    def _write(self, c: _Client) -> None:
        """Format what was queued, then hand the socket as much of the backlog as it takes;
        the rest waits (for the socket to be writable), up to the client's limit."""
        if c.wbuf:
            data = _materialise(c.wbuf) if c.lazy else (
                c.wbuf[0] if len(c.wbuf) == 1 else b"".join(c.wbuf))
            c.wbuf = []
            c.lazy = False
            c.out.append(data)
            c.out_bytes += len(data)
        out = c.out
        while out:
            chunk = out[0]
            n = self._try_send(c, chunk)
            if n is None:
                return
            c.out_bytes -= n
            if n < len(chunk):  # the socket is full: the rest stays, without a copy
                out[0] = memoryview(chunk)[n:]
                break
            out.popleft()
        if not out:
            self._want_write(c, False)
        elif not self._over_limit(c):
            self._want_write(c, True)

    def _over_limit(self, c: _Client) -> bool:
        """Drop ``c`` (and say so) if its backlog is over its limit."""
        limit = MAX_BACKLOG_BYTES if c.frames_in else MAX_LISTENER_BACKLOG_BYTES
        if c.out_bytes <= limit:
            return False
        who = "a client that sends" if c.frames_in else "a listener"
        self._drop(c, f"too slow: {c.out_bytes >> 20} MiB of frames not read ({who}; "
                      f"the limit is {limit >> 20} MiB)", warn=True)
        return True

    def _drop(self, c: _Client, why: str | None, warn: bool = False) -> None:
        """Close ``c``; ``why`` (None: it left) is counted and logged, on stderr if ``warn``."""
        if c.state == "closed":
            return
        if why is not None:
            self.n_clients_dropped += 1
            (log.warning if warn else log.info)("firmware_sim: client %s dropped: %s",
                                                c.name, why)
        self._note_closed(c, why)
        c.state = "closed"
        fd = c.sock.fileno()
        if fd >= 0:
            try:
                self.reactor.sel.unregister(c.sock)
            except (KeyError, ValueError):
                pass
            self._clients.pop(fd, None)
        try:
            c.sock.close()
        except OSError:
            pass
        if c in self._raw:
            self._raw.remove(c)
        self._dirty.discard(c)

    def _note_closed(self, c: _Client, why: str | None) -> None:
        if len(self.client_log) < MAX_CLIENT_LOG:
            self.client_log.append({"client": c.name, "frames_in": c.frames_in,
                                    "frames_out": c.frames_out, "end": why or "closed"})

    def _arm_hold_timer(self, t: float) -> None:
        if self._hold_timer is not None and not self._hold_timer.cancelled \
                and self._hold_timer.t <= t:
            return
        self._hold_timer = self.reactor.call_at(t, self._release_held)

    def _release_held(self) -> None:
        self._hold_timer = None
        now = _now()
        later = [c.hold_until for c in self._raw if c.hold_until > now]
        if later:
            self._arm_hold_timer(min(later))
        # flush() runs at the end of this loop pass

    # ------------------------------------------------------------------ the bus proper
    def attach(self, name: str, on_frame: Callable[[Frame], None],
               reject: frozenset[int] = frozenset(),
               accept: frozenset[int] | None = None) -> Attachment:
        """An in-process member. Its acceptance filter: standard ids in ``accept`` (None:
        every frame) and not in ``reject``."""
        a = Attachment(self, name, on_frame, frozenset(reject),
                       None if accept is None else frozenset(accept))
        self._attachments.append(a)
        return a

    def detach(self, a: Attachment) -> None:
        if a in self._attachments:
            self._attachments.remove(a)

    def add_link(self, link: Any) -> None:
        self._links.append(link)

    def _put_internal(self, can_id: int, data: bytes, extended: bool, src: Any) -> Frame:
        if not 0 <= len(data) <= 8:
            raise ValueError(f"classic CAN carries 0..8 bytes, got {len(data)}")
        self._seq += 1
        f = Frame(can_id, data, extended, _now(), _wall(), self._seq)
        self._unflushed.append(f)
        self._put(f, src)
        return f

    def put_external(self, f: Frame, src: Any) -> None:
        """A frame from a link (kernel bus): onto this bus for everyone but ``src``."""
        self._seq += 1
        f.seq = self._seq
        self._put(f, src)

    def _put(self, f: Frame, src: Any) -> None:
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

    def _deliver(self, f: Frame, src: Any) -> None:
        n = len(f.data)
        self.n_frames += 1
        self.n_bytes += n
        self.load.add(f.t, self.timing.bits_fast(n) if not f.extended and n <= 8
                      else self.timing.frame_bits(n, f.extended))
        if self._raw:
            line = None
            for c in self._raw:
                if c is src:
                    continue
                if c.frames_in:
                    if line is None:
                        line = _format_frame(f)
                    c.wbuf.append(line)
                elif line is not None:
                    c.wbuf.append(line)
                else:  # a listener: formatted with its batch, off the cycle's path
                    c.wbuf.append(f)
                    c.lazy = True
                c.frames_out += 1
                self._dirty.add(c)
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
        for link in self._links:
            if link is not src:
                link.transmit(f)

    def reinject(self, f: Frame, src: Any) -> None:
        """Fault injection: put a frame the filter took onto the bus now (a new bus time and
        sequence number; the filter is not asked again if it says so itself)."""
        f.t = _now()
        f.wall = _wall()
        self._seq += 1
        f.seq = self._seq
        f.t_out = 0.0
        if isinstance(src, Attachment):
            self._unflushed.append(f)
        self._put(f, src)

    def disconnect_clients(self, why: str, only: Any = None) -> int:
        """Fault injection: close every TCP client's connection (the server going away, as
        the clients see it; the hub keeps listening), or only the client ``only``. Returns
        how many were closed."""
        clients = [c for c in self._clients.values() if only is None or c is only]
        for c in clients:
            self._drop(c, why)
        return len(clients)

    def flush(self) -> None:
        """Hand queued frames to the TCP clients: one write per client (end of a loop pass).
        Listeners (clients that never sent a frame) are left to :meth:`flush_listeners`."""
        if self._dirty:
            now = _now()
            dirty = self._dirty
            self._dirty = set()
            for c in dirty:  # a write can drop its client: iterate over the old set
                if c.hold_until > now or not c.frames_in:
                    self._dirty.add(c)
                    continue
                self._write(c)
        if self._unflushed:
            t = _now()
            for f in self._unflushed:
                f.t_out = t
            self._unflushed = []

    def flush_listeners(self, managed: bool = False) -> None:
        """The listeners' batches, one write each at most :data:`LISTENER_BATCH_S` apart. The
        reactor's hook after :meth:`flush` calls it; a lockstep stage calls it itself with
        ``managed`` once per cycle, when the host is busy computing, and the hook then holds
        off while the stage keeps calling (SYNCs keep coming)."""
        now = _now()
        if managed:
            self._managed_until = now + 2 * LISTENER_BATCH_S
        if not self._dirty:
            return
        for c in [c for c in self._dirty if not c.frames_in and c.hold_until <= now]:
            self._dirty.discard(c)
            self._write(c)
            if c.state == "raw":
                c.hold_until = now + LISTENER_BATCH_S
                self._arm_hold_timer(c.hold_until)

    def flush_all(self, drain_s: float = EXIT_DRAIN_S) -> None:
        """At exit: every client's queued frames now, held (rawmode grace, a listener's batch)
        or not, and the backlog of a listener that reads slowly, waiting up to ``drain_s``."""
        for c in list(self._dirty):
            c.hold_until = 0.0
        self.flush()
        self.flush_listeners()
        deadline = _now() + drain_s
        for c in [c for c in self._clients.values() if c.out]:
            self._drain(c, deadline)

    def _drain(self, c: _Client, deadline: float) -> None:
        """Block until ``c``'s backlog is in its socket, or ``deadline`` (then say so)."""
        try:
            while c.out:
                left = deadline - _now()
                if left <= 0:
                    raise TimeoutError
                c.sock.settimeout(left)
                chunk = c.out.popleft()
                c.sock.sendall(chunk)
                c.out_bytes -= len(chunk)
        except OSError:  # a timeout, or the client is gone
            log.warning("firmware_sim: client %s: %d kB of frames not read before exit",
                        c.name, (c.out_bytes + 1023) >> 10)
        finally:
            if c.sock.fileno() >= 0:
                c.sock.setblocking(False)

    def _flush_listeners_hook(self) -> None:
        if not self._dirty:
            return
        until = self._managed_until
        if _now() >= until:
            self.flush_listeners()
        elif self._managed_timer is None or self._managed_timer.t < until:
            # SYNCs may stop: a pass then, whose hook writes what the stage did not.
            self._managed_timer = self.reactor.call_at(until, _noop)

    # ------------------------------------------------------------------ info / teardown
    @property
    def clients(self) -> int:
        return len(self._clients)

    def stats(self) -> dict[str, Any]:
        now = _now()
        return {
            "frames": self.n_frames,
            "bytes": self.n_bytes,
            "errors": self.n_errors,
            "malformed": self.n_malformed,
            "bits": self.load.total_bits,
            "bus_load": round(self.load.load(now), 6),
            "bus_load_mean": round(self.load.mean_load(now), 6),
            "clients": len(self._clients),
            "clients_total": self.n_clients_total,
            "clients_dropped": self.n_clients_dropped,
            "clients_refused": self.n_clients_refused,
            "delivery_errors": self.n_delivery_errors,
            "bitrate": self.timing.bitrate,
            "client_log": self.client_log,
        }

    def close(self) -> None:
        """Close every connection gracefully (what was sent still arrives, then EOF)."""
        for c in list(self._clients.values()):
            _end_gracefully(c.sock)
            self._drop(c, None)
        if self._listener is not None:
            try:
                self.reactor.sel.unregister(self._listener)
            except (KeyError, ValueError):
                pass
            self._listener.close()
            self._listener = None
        for link in self._links:
            link.close()
        self._links = []


# ---------------------------------------------------------------------------- SocketCAN

def socketcan_available(channel: str = DEFAULT_CHANNEL) -> tuple[bool, str]:
    """Whether the kernel has CAN and ``channel`` can be opened: ``(ok, reason)``."""
    if not hasattr(socket, "AF_CAN") or not hasattr(socket, "CAN_RAW"):
        return False, "this Python has no AF_CAN (not Linux?)"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, f"the kernel has no CAN support (socket(AF_CAN): {exc.strerror or exc})"
    try:
        s.bind((channel,))
    except OSError as exc:
        return False, f"cannot open CAN interface {channel!r}: {exc.strerror or exc}"
    finally:
        s.close()
    return True, f"{channel} is available"


class SocketCanLink:
    """Bridges the hub's in-process nodes to a kernel CAN interface through python-can's
    ``socketcan`` interface: the nodes then sit on vcan0/can0 like any other node.

    ``bus``: an already open python-can bus instead (tests use ``interface="virtual"``); one
    without a file descriptor is polled every :data:`POLL_S`."""

    POLL_S = 0.0005

    def __init__(self, hub: Hub, channel: str, bus: Any = None):
        import can  # deferred: the hub alone does not need python-can

        if bus is None:
            ok, why = socketcan_available(channel)
            if not ok:
                raise BusError(f"interface socketcan: {why}")
            bus = can.Bus(interface="socketcan", channel=channel, receive_own_messages=False)
        self.hub = hub
        self.channel = channel
        self.bus = bus
        self._can = can
        self.n_rx = 0
        self.n_tx = 0
        self.n_tx_errors = 0
        self._poll = None
        self._fd: int | None = None
        try:
            self._fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            self._fd = None
        hub.add_link(self)
        if self._fd is not None and self._fd >= 0:
            hub.reactor.sel.register(self._fd, selectors.EVENT_READ, self._on_readable)
        else:
            self._poll = hub.reactor.call_later(self.POLL_S, self._on_poll)

    def _on_poll(self) -> None:
        self._poll = self.hub.reactor.call_later(self.POLL_S, self._on_poll)
        self._on_readable(0)

    def _on_readable(self, mask: int) -> None:
        while True:
            msg = self.bus.recv(0.0)
            if msg is None:
                return
            if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
                continue
            self.n_rx += 1
            f = Frame(msg.arbitration_id, bytes(msg.data), msg.is_extended_id, _now(),
                      msg.timestamp or _wall())
            self.hub.put_external(f, self)

    def transmit(self, f: Frame) -> None:
        msg = self._can.Message(arbitration_id=f.can_id, data=f.data,
                                is_extended_id=f.extended)
        try:
            self.bus.send(msg, timeout=0.01)
            self.n_tx += 1
        except self._can.CanError as exc:
            self.n_tx_errors += 1
            log.warning("socketcan send failed: %s", exc)
        f.t_out = _now()

    def close(self) -> None:
        if self._poll is not None:
            self._poll.cancel()
            self._poll = None
        if self._fd is not None and self._fd >= 0:
            try:
                self.hub.reactor.sel.unregister(self._fd)
            except (KeyError, ValueError, OSError):
                pass
        self.bus.shutdown()


def install_signal_handlers(reactor: Reactor) -> None:
    """SIGINT/SIGTERM stop ``reactor`` cleanly (its wake-up socket interrupts the select)."""
    def handler(signum: int, frame: Any) -> None:
        reactor.stop()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    signal.set_wakeup_fd(reactor.wakeup_fd(), warn_on_full_buffer=False)


if os.name != "posix":  # pragma: no cover
    log.warning("firmware_sim.bus is only tested on Linux")
