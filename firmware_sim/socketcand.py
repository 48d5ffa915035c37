"""The socketcand server: the hub's frames to TCP clients on loopback, and theirs back.

Why a bus of our own: the lab PC has SocketCAN, CI and most laptops do not. python-can's
own ``socketcand`` client reaches this server::

    can.Bus(interface="socketcand", host="127.0.0.1", port=29536, channel="vcan0",
            tcp_tune=True)

so the host, ``python -m can.logger -i socketcand ...`` and ``python -m can.viewer`` all
work unchanged. A TCP client is a member of the bus after ``< rawmode >``: it gets every
frame the others put on it, never its own.

The socketcand protocol as python-can's client speaks it (can/interfaces/socketcand)::

    server: < hi >            client: < open vcan0 >    server: < ok >
    client: < rawmode >       server: < ok >
    client: < send 080 1 1 >  (id: 3 hex digits standard, 8 extended; DLC hex; bytes
                               hex)
    server: < frame 181 1702490000.123456 0100000037020000 >

The client checks ``< hi >`` and each ``< ok >`` with one ``recv`` compared for
equality, so those three go out alone, and frames for a client are held for
:data:`RAWMODE_GRACE_S` after its rawmode ``< ok >`` (queued, not dropped). Frames to
one client are batched per loop pass into one TCP write (both TPDOs of a SYNC arrive in
one segment). A client that has never sent a frame only listens (a trace logger,
candump): its frames are formatted and written in batches at most
:data:`LISTENER_BATCH_S` apart, after the pass's other work, each line with its own bus
timestamp - so a trace costs the 1 kHz cycle nothing but a write every 5 ms. The server
never waits for a client: what its socket does not take is kept in memory, up to
:data:`MAX_BACKLOG_BYTES` for a client that sends and :data:`MAX_LISTENER_BACKLOG_BYTES`
for a listener (a trace that reads slower than a lockstep bus runs catches up at the
end); beyond that the client is dropped with a log line. ``< echo >`` is answered after
every frame queued for the client: a trace reads up to the echo to know it has all
(pumhil.ops.recorder.TraceLogger). At exit the backlogs go out (for up to
:data:`~.hub.EXIT_DRAIN_S`), then each connection is closed gracefully: the client reads
to the end, then EOF.

Non-blocking sockets on the simulator's :class:`~.reactor.Reactor`, TCP_NODELAY. At most
``max_clients`` TCP clients (64): one more gets a socketcand error line instead of
``< hi >`` and is closed. A client that disconnects is dropped, a malformed line is
counted and ignored, and the others keep running.
"""

from __future__ import annotations

import errno
import logging
import selectors
import socket
import time
from collections import deque
from typing import Any

from .hub import EXIT_DRAIN_S, BusError, Frame, Hub
from .reactor import Timer

__all__ = ["DEFAULT_PORT", "Client", "PortInUseError", "SocketcandServer"]

log = logging.getLogger("firmware_sim.socketcand")

DEFAULT_PORT = 29536
#: How long frames for a client are held after its rawmode ``< ok >`` (see module doc).
RAWMODE_GRACE_S = 0.02
#: A client that has never sent a frame only listens (a trace, candump): its frames go
#: out in batches at most this far apart, so a listener costs one write per batch
#: instead of one per loop pass - a syscall on the simulator's critical path, and a
#: wake-up of the listening process competing for the CPU with the loop. Frame lines
#: carry their own timestamps.
LISTENER_BATCH_S = 0.005
#: A client that sends frames (the host) and leaves more than this unread is too slow
#: for the bus: it is dropped.
MAX_BACKLOG_BYTES = 4 << 20
#: A listener may fall much further behind: a trace logger reads slower than a lockstep
#: bus runs, and catches up when the run ends. Its backlog is kept in memory up to this,
#: never waited for; beyond it the listener is dropped, with a log line.
MAX_LISTENER_BACKLOG_BYTES = 64 << 20
#: TCP clients served at once unless the server is told otherwise (``bus.max_clients``).
DEFAULT_MAX_CLIENTS = 64
#: Refused clients logged one by one; later ones are only counted (a connection flood
#: must not flood the log too).
MAX_REFUSALS_LOGGED = 10
#: How long accepting pauses when the process is out of file descriptors.
ACCEPT_PAUSE_S = 0.1
#: Clients whose end is kept for :meth:`SocketcandServer.stats`.
MAX_CLIENT_LOG = 100
#: A line longer than this without ``>`` is garbage.
MAX_LINE = 512

_now = time.perf_counter
_wall = time.time


class PortInUseError(BusError):
    pass


def _noop() -> None:
    pass


class Client:
    """One TCP connection: its protocol state, what it sent, what waits for it."""

    __slots__ = ("sock", "addr", "state", "rbuf", "wbuf", "out", "out_bytes",
                 "hold_until", "name", "frames_in", "frames_out", "errors",
                 "write_registered", "lazy")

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
        #: wbuf holds Frame objects too (a listener's, formatted when its batch goes
        #: out)
        self.lazy = False


def _format_frame(f: Frame) -> bytes:
    # An empty payload still gets its field separator: python-can's client splits on
    # spaces and indexes the data field.
    return (b"< frame %08X %.6f %s >" if f.extended else b"< frame %03X %.6f %s >") % (
        f.can_id, f.wall, f.data.hex().upper().encode("ascii"))


def _materialise(wbuf: list) -> bytes:
    return b"".join(x if x.__class__ is bytes else _format_frame(x) for x in wbuf)


def _end_gracefully(sock: socket.socket) -> None:
    """Read away what the peer sent and half-close: a socket closed with unread input
    sends a reset, and the frames still in its send queue would be lost."""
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



class SocketcandServer:
    """A :class:`~.hub.Port` of ``hub``: socketcand on ``host:port`` (``port=0``: any
    free port, see :attr:`port`).

    Statistics (:meth:`stats`): errors (malformed lines, protocol violations, failed
    accepts), the clients served, dropped and refused, and how each one ended."""

    def __init__(self, hub: Hub, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 rawmode_grace_s: float = RAWMODE_GRACE_S,
                 max_clients: int = DEFAULT_MAX_CLIENTS):
        self.hub = hub
        self.reactor = hub.reactor
        self.host = host
        self.rawmode_grace_s = rawmode_grace_s
        self._clients: dict[int, Client] = {}
        self._raw: list[Client] = []
        self._dirty: set[Client] = set()
        self.n_errors = 0
        self.n_malformed = 0
        self.n_clients_total = 0
        self.n_clients_dropped = 0
        #: TCP clients served at once; one more is refused (socketcand error line, log
        #: line).
        self.max_clients = max_clients
        self.n_clients_refused = 0
        #: How each TCP client ended (the first MAX_CLIENT_LOG): frames in and out, why.
        self.client_log: list[dict[str, Any]] = []
        self._listener: socket.socket | None = None
        self._accept_paused = False
        self.port: int | None = None
        self._hold_timer: Timer | None = None
        # Until then a stage flushes the listeners itself (flush_listeners).
        self._managed_until = 0.0
        self._managed_timer: Timer | None = None
        self._listen(host, port)
        hub.add_port(self)
        # After the hub's flush (registered when the hub was made): senders first.
        self.reactor.after_events(self._flush_listeners_hook)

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
                    f"firmware_sim?); choose another with --port, or --port 0 for any "
                    f"free port") from None
            raise BusError(
                f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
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
                    # else the pending connection spins the loop
                    self._pause_accepting()
                return
            if len(self._clients) >= self.max_clients:
                self._refuse(sock, addr)
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            c = Client(sock, addr)
            self._clients[sock.fileno()] = c
            self.n_clients_total += 1
            self.reactor.sel.register(sock, selectors.EVENT_READ,
                                      lambda m, c=c: self._on_client(c, m))
            self._send_now(c, b"< hi >")

    def _refuse(self, sock: socket.socket, addr: Any) -> None:
        """One client too many: a socketcand error line instead of ``< hi >``, then
        close."""
        self.n_clients_refused += 1
        name = f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr)
        if self.n_clients_refused <= MAX_REFUSALS_LOGGED:
            more = ("; further refusals are only counted"
                    if self.n_clients_refused == MAX_REFUSALS_LOGGED else "")
            log.warning("firmware_sim: client %s refused: this bus serves at most %d "
                        "clients (bus.max_clients)%s", name, self.max_clients, more)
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
            self.reactor.sel.register(self._listener, selectors.EVENT_READ,
                                      self._on_accept)

    # ---------------------------------------------------- protocol: what a client sends
    def _on_client(self, c: Client, mask: int) -> None:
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

    def _parse(self, c: Client, buf: bytes) -> None:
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

    def _bad(self, c: Client, why: str) -> None:
        c.errors += 1
        self.n_errors += 1
        self.n_malformed += 1
        log.debug("client %s: %s", c.name, why)

    def _message(self, c: Client, body: bytes) -> None:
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
            if want != self.hub.channel:
                err = (f"< error could not open bus {want!r}: this server has "
                       f"{self.hub.channel!r} >")
                self._send_now(c, err.encode("ascii", "replace"))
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

    def _protocol_violation(self, c: Client, why: str) -> None:
        self.n_errors += 1
        self._drop(c, why)

    def _client_send(self, c: Client, parts: list[bytes]) -> None:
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
                # ValueError if a byte > 255
                data = bytes(int(b, 16) for b in parts[3:])
        except ValueError as exc:
            self._bad(c, f"malformed send: {exc}")
            return
        c.frames_in += 1
        self.hub.put_external(Frame(can_id, data, extended, _now(), _wall()), c)

    # -------------------------------------------------- output: what waits for a client
    def _send_now(self, c: Client, data: bytes) -> None:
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

    def _try_send(self, c: Client, data: bytes | memoryview) -> int | None:
        """The bytes the socket took (0: its buffer is full); None: the client was
        dropped."""
        try:
            return c.sock.send(data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:
            self._drop(c, "send failed")
            return None

    def _want_write(self, c: Client, on: bool) -> None:
        if on == c.write_registered:
            return
        c.write_registered = on
        ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0)
        try:
            self.reactor.sel.modify(c.sock, ev, lambda m, c=c: self._on_client(c, m))
        except (KeyError, ValueError, OSError):
            pass

    def _write(self, c: Client) -> None:
        """Format what was queued, then hand the socket as much of the backlog as it
        takes; the rest waits (for the socket to be writable), up to the client's
        limit."""
        if c.wbuf:
            if c.lazy:
                data = _materialise(c.wbuf)
            else:  # a sender's: formatted lines only
                lines: list[bytes] = c.wbuf  # type: ignore[assignment]
                data = lines[0] if len(lines) == 1 else b"".join(lines)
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

    def _over_limit(self, c: Client) -> bool:
        """Drop ``c`` (and say so) if its backlog is over its limit."""
        limit = MAX_BACKLOG_BYTES if c.frames_in else MAX_LISTENER_BACKLOG_BYTES
        if c.out_bytes <= limit:
            return False
        who = "a client that sends" if c.frames_in else "a listener"
        self._drop(c, f"too slow: {c.out_bytes >> 20} MiB of frames not read ({who}; "
                      f"the limit is {limit >> 20} MiB)", warn=True)
        return True

    def _drop(self, c: Client, why: str | None, warn: bool = False) -> None:
        """Close ``c``; ``why`` (None: it left) is counted and logged, on stderr if
        ``warn``."""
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

    def _note_closed(self, c: Client, why: str | None) -> None:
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

    # ------------------------------------------------------------------ the Port
    def deliver(self, f: Frame, src: object) -> None:
        """Queue ``f`` for every raw-mode client but its sender (written at the
        flush)."""
        if not self._raw:
            return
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

    def flush(self) -> None:
        """Hand queued frames to the TCP clients: one write per client (end of a loop
        pass). Listeners (clients that never sent a frame) are left to
        :meth:`flush_listeners`."""
        if self._dirty:
            now = _now()
            dirty = self._dirty
            self._dirty = set()
            for c in dirty:  # a write can drop its client: iterate over the old set
                if c.hold_until > now or not c.frames_in:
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
            if c.state == "raw":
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

    def flush_all(self, drain_s: float = EXIT_DRAIN_S) -> None:
        """At exit: every client's queued frames now, held (rawmode grace, a listener's
        batch) or not, and the backlog of a listener that reads slowly, waiting up to
        ``drain_s``."""
        for c in list(self._dirty):
            c.hold_until = 0.0
        self.flush()
        self.flush_listeners()
        deadline = _now() + drain_s
        for c in [c for c in self._clients.values() if c.out]:
            self._drain(c, deadline)

    def _drain(self, c: Client, deadline: float) -> None:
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
            log.warning("firmware_sim: client %s: %d kB of frames not read before exit",
                        c.name, (c.out_bytes + 1023) >> 10)
        finally:
            if c.sock.fileno() >= 0:
                c.sock.setblocking(False)

    # ------------------------------------------------------------------ fault injection
    def disconnect_clients(self, why: str, only: Any = None) -> int:
        """Fault injection: close every TCP client's connection (the server going away,
        as the clients see it; the server keeps listening), or only the client ``only``.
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
