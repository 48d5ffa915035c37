"""What the socketcand server (:mod:`.socketcand`) and the unixcan server (:mod:`.unixcan`)
share: a :class:`~.hub.Port` serving stream clients on the :class:`~.reactor.Reactor`.

Both keep the hub's rules the same way, so they live here once: at most ``max_clients``
clients (one more gets the protocol's refusal and is closed, the first
:data:`MAX_REFUSALS_LOGGED` with a log line); accepting pauses for :data:`ACCEPT_PAUSE_S`
when the process is out of file descriptors; a read may end inside a message (``rbuf``
keeps the rest); a client that has never sent a frame only listens, and its frames go out
in batches at most :data:`LISTENER_BATCH_S` apart; the server never waits for a client:
what its socket does not take is kept in memory up to :data:`MAX_BACKLOG_BYTES` (a sender)
or :data:`MAX_LISTENER_BACKLOG_BYTES` (a listener), then the client is dropped with a log
line; at exit the backlogs go out for up to :data:`~.hub.EXIT_DRAIN_S`, then each
connection is closed gracefully. Each protocol's module keeps its own parts: the greeting
and the refusal, parsing, framing, and how its frames are queued.
"""

from __future__ import annotations

import errno
import logging
import selectors
import socket
import time
from abc import ABC, abstractmethod
from collections import deque
from typing import Any, ClassVar, Generic, TypeVar

from .hub import EXIT_DRAIN_S, Frame, Hub
from .reactor import Timer

__all__ = ["ACCEPT_PAUSE_S", "DEFAULT_MAX_CLIENTS", "LISTENER_BATCH_S", "MAX_BACKLOG_BYTES",
           "MAX_CLIENT_LOG", "MAX_LISTENER_BACKLOG_BYTES", "MAX_REFUSALS_LOGGED",
           "StreamClient", "StreamServer"]

#: A client that has never sent a frame only listens (a trace, candump): its frames go
#: out in batches at most this far apart, so a listener costs one write per batch
#: instead of one per loop pass - a syscall on the simulator's critical path, and a
#: wake-up of the listening process competing for the CPU with the loop.
LISTENER_BATCH_S = 0.005
#: A client that sends frames (the host) and leaves more than this unread is too slow
#: for the bus: it is dropped.
MAX_BACKLOG_BYTES = 4 << 20
#: A listener may fall much further behind: a trace logger reads slower than a lockstep
#: bus runs, and catches up when the run ends. Its backlog is kept in memory up to this,
#: never waited for; beyond it the listener is dropped, with a log line.
MAX_LISTENER_BACKLOG_BYTES = 64 << 20
#: Clients served at once unless the server is told otherwise (``bus.max_clients``).
DEFAULT_MAX_CLIENTS = 64
#: Refused clients logged one by one; later ones are only counted (a connection flood
#: must not flood the log too).
MAX_REFUSALS_LOGGED = 10
#: How long accepting pauses when the process is out of file descriptors.
ACCEPT_PAUSE_S = 0.1
#: Clients whose end is kept for :meth:`StreamServer.stats`.
MAX_CLIENT_LOG = 100
#: Bytes read from a client per readable event.
READ_BYTES = 1 << 16

_now = time.perf_counter


def _noop() -> None:
    pass


def _end_gracefully(sock: socket.socket) -> None:
    """Read away what the peer sent and half-close: a TCP socket closed with unread input
    sends a reset, and what is still in its send queue would be lost; so the client reads
    everything, then EOF."""
    try:
        sock.setblocking(False)
        for _ in range(64):
            if not sock.recv(READ_BYTES):
                break
    except OSError:  # nothing more to read (EAGAIN), or the peer is gone
        pass
    try:
        sock.shutdown(socket.SHUT_WR)
    except OSError:
        pass


class StreamClient:
    """One connection: its state, what it sent, what waits for it."""

    __slots__ = ("sock", "name", "state", "rbuf", "out", "out_bytes", "hold_until",
                 "frames_in", "frames_out", "errors", "write_registered", "callback")

    def __init__(self, sock: socket.socket, name: str, state: str):
        self.sock = sock
        self.name = name
        self.state = state  # the protocol's states, the last one "closed"
        self.rbuf = b""
        #: Bytes the socket has not taken yet, oldest first.
        self.out: deque[bytes | memoryview] = deque()
        self.out_bytes = 0
        #: Nothing is written before this (a listener's next batch, a grace).
        self.hold_until = 0.0
        self.frames_in = 0
        self.frames_out = 0
        self.errors = 0
        self.write_registered = False
        #: The selector's callback for the socket.
        self.callback: Any = None


C = TypeVar("C", bound=StreamClient)


class StreamServer(ABC, Generic[C]):
    """The machinery of a server of stream clients on ``hub``'s reactor; a protocol
    subclasses it (:class:`~.socketcand.SocketcandServer`,
    :class:`~.unixcan.UnixCanServer`) and calls :meth:`_serve` with its listening socket.

    Statistics (:meth:`stats`): errors, malformed input, the clients served, dropped and
    refused, and how each one ended."""

    #: The protocol module's logger, so each server's lines keep their source.
    _log: ClassVar[logging.Logger]
    _ACCEPT_FAILED_LOG: ClassVar[str]
    #: Formatted with the client's name, max_clients and the "only counted" note.
    _REFUSED_LOG: ClassVar[str]
    #: Whether a client that sends waits for its ``hold_until`` too (socketcand's
    #: rawmode grace); a listener always does.
    _HOLD_SENDERS: ClassVar[bool] = False

    def __init__(self, hub: Hub, max_clients: int):
        self.hub = hub
        self.reactor = hub.reactor
        #: Clients served at once; one more is refused (the protocol's refusal, a log
        #: line).
        self.max_clients = max_clients
        self._clients: dict[int, C] = {}
        #: The clients the bus's frames are queued for.
        self._members: list[C] = []
        self._dirty: set[C] = set()
        self.n_errors = 0
        self.n_malformed = 0
        self.n_clients_total = 0
        self.n_clients_dropped = 0
        self.n_clients_refused = 0
        #: How each client ended (the first MAX_CLIENT_LOG): frames in and out, why.
        self.client_log: list[dict[str, Any]] = []
        self._listener: socket.socket | None = None
        self._accept_paused = False
        self._hold_timer: Timer | None = None
        # Until then a stage flushes the listeners itself (flush_listeners).
        self._managed_until = 0.0
        self._managed_timer: Timer | None = None

    # ------------------------------------------------------------------ the protocol's
    @abstractmethod
    def _peer_name(self, sock: socket.socket, addr: Any) -> str:
        """The client's name in log lines and :attr:`client_log`."""

    @abstractmethod
    def _new_client(self, sock: socket.socket, addr: Any) -> C:
        """The client of an accepted connection (non-blocking already)."""

    @abstractmethod
    def _greet(self, c: C) -> None:
        """The first thing a client gets, once its socket is watched."""

    @abstractmethod
    def _refusal(self) -> bytes:
        """What a client beyond ``max_clients`` gets before it is closed."""

    @abstractmethod
    def _parse(self, c: C, buf: bytes) -> None:
        """Act on what ``c`` sent; what ends inside a message goes back to ``c.rbuf``."""

    @abstractmethod
    def _write(self, c: C) -> None:
        """What is queued for ``c`` onto ``c.out`` in the protocol's framing, then
        :meth:`_send_out`."""

    @abstractmethod
    def _keeps_batching(self, c: C) -> bool:
        """Whether a listener just written to gets a next batch (a hold until then)."""

    @abstractmethod
    def deliver(self, f: Frame, src: object) -> None:
        """The hub's frame ``f`` (not from ``src``) to every client, in the protocol's form."""

    @abstractmethod
    def flush_all(self, drain_s: float = EXIT_DRAIN_S) -> None:
        """At exit: every client's queued frames out, for up to ``drain_s``."""

    # ------------------------------------------------------------------ server socket
    def _serve(self, listener: socket.socket) -> None:
        """Accept on ``listener`` (listening already) and become a port of the hub."""
        listener.setblocking(False)
        self._listener = listener
        self.reactor.sel.register(listener, selectors.EVENT_READ, self._on_accept)
        self.hub.add_port(self)
        # After the hub's flush (registered when the hub was made): senders first.
        self.reactor.after_events(self._flush_listeners_hook)

    def _on_accept(self, mask: int) -> None:
        assert self._listener is not None
        while True:
            try:
                sock, addr = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.n_errors += 1
                self._log.warning(self._ACCEPT_FAILED_LOG, exc)
                if exc.errno in (errno.EMFILE, errno.ENFILE):
                    # else the pending connection spins the loop
                    self._pause_accepting()
                return
            if len(self._clients) >= self.max_clients:
                self._refuse(sock, addr)
                continue
            sock.setblocking(False)
            c = self._new_client(sock, addr)
            c.callback = lambda m, c=c: self._on_client(c, m)
            self._clients[sock.fileno()] = c
            self.n_clients_total += 1
            self.reactor.sel.register(sock, selectors.EVENT_READ, c.callback)
            self._greet(c)

    def _refuse(self, sock: socket.socket, addr: Any) -> None:
        """One client too many: the protocol's refusal instead of its greeting, then
        close."""
        name = self._peer_name(sock, addr)
        self.n_clients_refused += 1
        if self.n_clients_refused <= MAX_REFUSALS_LOGGED:
            more = ("; further refusals are only counted"
                    if self.n_clients_refused == MAX_REFUSALS_LOGGED else "")
            self._log.warning(self._REFUSED_LOG, name, self.max_clients, more)
        try:
            sock.setblocking(False)
            sock.send(self._refusal())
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
            self.reactor.sel.register(self._listener, selectors.EVENT_READ,
                                      self._on_accept)

    # ------------------------------------------------------------------ input
    def _on_client(self, c: C, mask: int) -> None:
        if mask & selectors.EVENT_WRITE:
            self._write(c)
            if c.state == "closed":
                return
        if mask & selectors.EVENT_READ:
            try:
                data = c.sock.recv(READ_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(c, "connection reset")
                return
            if not data:
                self._drop(c, None)
                return
            self._parse(c, c.rbuf + data if c.rbuf else data)

    # ------------------------------------------------------------------ output
    def _want_write(self, c: C, on: bool) -> None:
        if on == c.write_registered:
            return
        c.write_registered = on
        ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0)
        try:
            self.reactor.sel.modify(c.sock, ev, c.callback)
        except (KeyError, ValueError, OSError):
            pass

    def _send_out(self, c: C) -> None:
        """Hand the socket as much of ``c``'s backlog as it takes; the rest waits (for
        the socket to be writable), up to the client's limit."""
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

    def _try_send(self, c: C, data: bytes | memoryview) -> int | None:
        """The bytes the socket took (0: its buffer is full); None: the send failed
        (:meth:`_send_failed` has dealt with the client)."""
        try:
            return c.sock.send(data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            self._send_failed(c)
            return None

    def _send_failed(self, c: C) -> None:
        self._drop(c, "send failed")

    def _over_limit(self, c: C) -> bool:
        """Drop ``c`` (and say so) if its backlog is over its limit."""
        limit = MAX_BACKLOG_BYTES if c.frames_in else MAX_LISTENER_BACKLOG_BYTES
        if c.out_bytes <= limit:
            return False
        who = "a client that sends" if c.frames_in else "a listener"
        self._drop(c, f"too slow: {c.out_bytes >> 20} MiB of frames not read ({who}; "
                      f"the limit is {limit >> 20} MiB)", warn=True)
        return True

    def _drop(self, c: C, why: str | None, warn: bool = False) -> None:
        """Close ``c``; ``why`` (None: it left) is counted and logged, on stderr if
        ``warn``."""
        if c.state == "closed":
            return
        if why is not None:
            self.n_clients_dropped += 1
            (self._log.warning if warn else self._log.info)(
                "firmware_sim: client %s dropped: %s", c.name, why)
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
        if c in self._members:
            self._members.remove(c)
        self._dirty.discard(c)

    def _note_closed(self, c: C, why: str | None) -> None:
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
        later = [c.hold_until for c in self._members if c.hold_until > now]
        if later:
            self._arm_hold_timer(min(later))
        # the flushes at the end of this loop pass write what is due

    # ------------------------------------------------------------------ the Port
    def flush(self) -> None:
        """One write per client that sends (end of a loop pass); listeners (clients
        that never sent a frame) are left to :meth:`flush_listeners`."""
        if self._dirty:
            now = _now() if self._HOLD_SENDERS else None
            dirty = self._dirty
            self._dirty = set()
            for c in dirty:  # a write can drop its client: iterate over the old set
                if not c.frames_in or (now is not None and c.hold_until > now):
                    self._dirty.add(c)
                    continue
                self._write(c)

    def flush_listeners(self, managed: bool = False) -> None:
        """The listeners' batches, one write each at most :data:`LISTENER_BATCH_S`
        apart. The reactor's hook after :meth:`flush` calls it; a lockstep stage calls
        it itself with ``managed`` once per cycle, when the host is busy computing, and
        the hook then holds off while the stage keeps calling (SYNCs keep coming)."""
        now = _now()
        if managed:
            self._managed_until = now + 2 * LISTENER_BATCH_S
        if not self._dirty:
            return
        for c in [c for c in self._dirty if not c.frames_in and c.hold_until <= now]:
            self._dirty.discard(c)
            self._write(c)
            if self._keeps_batching(c):
                c.hold_until = now + LISTENER_BATCH_S
                self._arm_hold_timer(c.hold_until)

    def _flush_listeners_hook(self) -> None:
        if not self._dirty:
            return
        until = self._managed_until
        if _now() >= until:
            self.flush_listeners()
        elif self._managed_timer is None or self._managed_timer.t < until:
            # SYNCs may stop: a pass then, whose hook writes what the stage did not.
            self._managed_timer = self.reactor.call_at(until, _noop)

    def _drain_backlogs(self, drain_s: float) -> None:
        """At exit, after the last writes: every backlog, waiting up to ``drain_s``."""
        deadline = _now() + drain_s
        for c in [c for c in self._clients.values() if c.out]:
            self._drain(c, deadline)

    def _drain(self, c: C, deadline: float) -> None:
        """Block until ``c``'s backlog is in its socket, or ``deadline`` (then say
        so)."""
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
            self._log.warning("firmware_sim: client %s: %d kB of frames not read before "
                              "exit", c.name, (c.out_bytes + 1023) >> 10)
        finally:
            if c.sock.fileno() >= 0:
                c.sock.setblocking(False)

    # ------------------------------------------------------------------ fault injection
    def disconnect_clients(self, why: str, only: Any = None) -> int:
        """Fault injection: close every client's connection (the server going away, as
        the clients see it; the server keeps listening), or only the client ``only``.
        Returns how many were closed."""
        clients = [c for c in self._clients.values() if only is None or c is only]
        for c in clients:
            self._drop(c, why)
        return len(clients)

    # ------------------------------------------------------------------ info / teardown
    @property
    def clients(self) -> int:
        return len(self._clients)

    def stats(self) -> dict[str, Any]:
        return {
            "errors": self.n_errors,
            "malformed": self.n_malformed,
            "clients": len(self._clients),
            "clients_total": self.n_clients_total,
            "clients_dropped": self.n_clients_dropped,
            "clients_refused": self.n_clients_refused,
            "client_log": self.client_log,
        }

    def close(self) -> None:
        """Close every connection gracefully (what was sent still arrives, then EOF),
        then the listening socket."""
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
