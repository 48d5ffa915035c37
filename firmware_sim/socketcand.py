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
:data:`~.streamserver.LISTENER_BATCH_S` apart, after the pass's other work, each line
with its own bus timestamp - so a trace costs the 1 kHz cycle nothing but a write every
5 ms. The server never waits for a client: what its socket does not take is kept in
memory, up to :data:`~.streamserver.MAX_BACKLOG_BYTES` for a client that sends and
:data:`~.streamserver.MAX_LISTENER_BACKLOG_BYTES` for a listener (a trace that reads
slower than a lockstep bus runs catches up at the end); beyond that the client is
dropped with a log line. ``< echo >`` is answered after every frame queued for the
client: a trace reads up to the echo to know it has all
(pumhil.ops.recorder.TraceLogger). At exit the backlogs go out (for up to
:data:`~.hub.EXIT_DRAIN_S`), then each connection is closed gracefully: the client reads
to the end, then EOF.

Non-blocking sockets on the simulator's :class:`~.reactor.Reactor`, TCP_NODELAY. At most
``max_clients`` TCP clients (64): one more gets a socketcand error line instead of
``< hi >`` and is closed. A client that disconnects is dropped, a malformed line is
counted and ignored, and the others keep running. The client machinery it shares with
the unixcan server (accepting, refusing, backlogs, batches, dropping) is
:mod:`.streamserver`'s.
"""

from __future__ import annotations

import errno
import logging
import socket
import time
from typing import Any

from .hub import EXIT_DRAIN_S, BusError, Frame, Hub
from .streamserver import ACCEPT_PAUSE_S as ACCEPT_PAUSE_S
from .streamserver import DEFAULT_MAX_CLIENTS as DEFAULT_MAX_CLIENTS
from .streamserver import LISTENER_BATCH_S as LISTENER_BATCH_S
from .streamserver import MAX_BACKLOG_BYTES as MAX_BACKLOG_BYTES
from .streamserver import MAX_CLIENT_LOG as MAX_CLIENT_LOG
from .streamserver import MAX_LISTENER_BACKLOG_BYTES as MAX_LISTENER_BACKLOG_BYTES
from .streamserver import MAX_REFUSALS_LOGGED as MAX_REFUSALS_LOGGED
from .streamserver import StreamClient, StreamServer

__all__ = ["DEFAULT_PORT", "Client", "PortInUseError", "SocketcandServer"]

log = logging.getLogger("firmware_sim.socketcand")

DEFAULT_PORT = 29536
#: How long frames for a client are held after its rawmode ``< ok >`` (see module doc).
RAWMODE_GRACE_S = 0.02
#: A line longer than this without ``>`` is garbage.
MAX_LINE = 512

_now = time.perf_counter
_wall = time.time


class PortInUseError(BusError):
    pass


def _addr_name(addr: Any) -> str:
    return f"{addr[0]}:{addr[1]}" if isinstance(addr, tuple) else str(addr)


class Client(StreamClient):
    """One TCP connection: its protocol state, what it sent, what waits for it."""

    __slots__ = ("addr", "wbuf", "lazy")

    def __init__(self, sock: socket.socket, addr: Any):
        super().__init__(sock, _addr_name(addr), "hello")  # hello -> open (bcm mode) -> raw
        self.addr = addr
        #: Frames queued since the last write (lines, or a listener's Frame objects),
        #: formatted onto ``out`` when written.
        self.wbuf: list[bytes | Frame] = []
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


class SocketcandServer(StreamServer[Client]):
    """A :class:`~.hub.Port` of ``hub``: socketcand on ``host:port`` (``port=0``: any
    free port, see :attr:`port`).

    Statistics (:meth:`stats`): errors (malformed lines, protocol violations, failed
    accepts), the clients served, dropped and refused, and how each one ended."""

    _log = log
    _ACCEPT_FAILED_LOG = "firmware_sim: accept failed: %s"
    _REFUSED_LOG = ("firmware_sim: client %s refused: this bus serves at most %d "
                    "clients (bus.max_clients)%s")
    _HOLD_SENDERS = True

    def __init__(self, hub: Hub, *, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 rawmode_grace_s: float = RAWMODE_GRACE_S,
                 max_clients: int = DEFAULT_MAX_CLIENTS):
        super().__init__(hub, max_clients)
        self.host = host
        self.rawmode_grace_s = rawmode_grace_s
        self.port: int | None = None
        self._serve(self._listen(host, port))

    # ------------------------------------------------------------------ server socket
    def _listen(self, host: str, port: int) -> socket.socket:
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
        self.port = s.getsockname()[1]
        return s

    def _peer_name(self, sock: socket.socket, addr: Any) -> str:
        return _addr_name(addr)

    def _new_client(self, sock: socket.socket, addr: Any) -> Client:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        return Client(sock, addr)

    def _greet(self, c: Client) -> None:
        self._send_now(c, b"< hi >")

    def _refusal(self) -> bytes:
        """A socketcand error line instead of ``< hi >``."""
        return b"< error too many clients: this bus serves at most %d >" % self.max_clients

    # ---------------------------------------------------- protocol: what a client sends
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
                self._members.append(c)
                self._arm_hold_timer(c.hold_until)
        elif cmd == b"bcmmode":
            if c.state == "raw":
                self._members.remove(c)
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

    def _write(self, c: Client) -> None:
        """Format what was queued onto the backlog and hand the socket what it takes."""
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
        self._send_out(c)

    def _keeps_batching(self, c: Client) -> bool:
        return c.state == "raw"

    # ------------------------------------------------------------------ the Port
    def deliver(self, f: Frame, src: object) -> None:
        """Queue ``f`` for every raw-mode client but its sender (written at the
        flush)."""
        if not self._members:
            return
        line = None
        for c in self._members:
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

    def flush_all(self, drain_s: float = EXIT_DRAIN_S) -> None:
        """At exit: every client's queued frames now, held (rawmode grace, a listener's
        batch) or not, and the backlog of a listener that reads slowly, waiting up to
        ``drain_s``."""
        for c in list(self._dirty):
            c.hold_until = 0.0
        self.flush()
        self.flush_listeners()
        self._drain_backlogs(drain_s)
