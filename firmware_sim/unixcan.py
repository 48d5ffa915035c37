"""The unixcan server: the hub's frames to local clients over a Unix stream socket, in
binary records - a bus client as cheap as a kernel CAN socket.

Served next to the socketcand server (:mod:`.socketcand`), on the same hub: frames cross
between both kinds of client, so python-can's ``can.logger``/``can.viewer`` and pumhil's
trace on socketcand see every frame a unixcan client sends, and the other way round.
``python -m firmware_sim --unixcan PATH`` (``@name``: Linux's abstract namespace, no file)
starts it and prints ``unixcan=PATH`` in its ready line; pumhil's python-can interface
``unixcan`` (pumhil/ops/unixcan.py) is its client::

    can.Bus(interface="unixcan", channel="vcan0", path=PATH)

The wire format, both ways: 16-byte records laid out as SocketCAN's ``struct can_frame``,
little-endian: ``u32 can_id`` (``CAN_EFF_FLAG`` for an extended id; ``CAN_RTR_FLAG``,
``CAN_ERR_FLAG``), ``u8 dlc``, three pad bytes, eight data bytes; records back to back, a
read may end inside one. No time stamps: the receiver stamps at read (here a frame's bus
time is when its read returned). Records with ``CAN_ERR_FLAG`` are control records: the
server's hello (data ``b"unixcan\\x01"``) is the first record on every connection and
tells the client that it is a member of the bus; a client beyond ``max_clients`` gets a
refusal (``b"toomany\\x00"``) and is closed. From a client, a record with
``CAN_ERR_FLAG``/``CAN_RTR_FLAG`` or a DLC above 8 is counted as malformed and ignored (this
bus carries classic data frames).

The hub's rules, as the socketcand server keeps them: every frame the others put on the
bus, never the client's own; one write per client per loop pass (the records of a pass go
out together: both TPDOs of a SYNC in one read); a client that has never sent a frame only
listens, and its records go out in batches at most
:data:`~.socketcand.LISTENER_BATCH_S` apart, or when a lockstep stage flushes the
listeners (``flush_listeners(managed=True)``) while the host computes. The server never
waits for a client: what its socket does not take is kept in memory up to
:data:`~.socketcand.MAX_BACKLOG_BYTES` (a sender) or
:data:`~.socketcand.MAX_LISTENER_BACKLOG_BYTES` (a listener), then the client is dropped
with a log line. At exit the backlogs go out for up to :data:`~.hub.EXIT_DRAIN_S`, then
each connection is closed gracefully, and the socket's file is removed.
"""

from __future__ import annotations

import errno
import logging
import os
import selectors
import socket
import stat
import struct
import time
from collections import deque
from typing import Any

from .hub import EXIT_DRAIN_S, BusError, Frame, Hub
from .reactor import Timer
from .socketcand import (
    ACCEPT_PAUSE_S,
    DEFAULT_MAX_CLIENTS,
    LISTENER_BATCH_S,
    MAX_BACKLOG_BYTES,
    MAX_CLIENT_LOG,
    MAX_LISTENER_BACKLOG_BYTES,
    MAX_REFUSALS_LOGGED,
)

__all__ = ["HELLO", "RECORD", "REFUSED", "UnixCanServer", "UnixClient", "socket_address"]

log = logging.getLogger("firmware_sim.unixcan")

#: One frame on the wire: SocketCAN's struct can_frame (can_id, dlc, 3 pad, data[8]).
RECORD = struct.Struct("<IB3x8s")
_SIZE = RECORD.size
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x000007FF
HELLO = b"unixcan\x01"
REFUSED = b"toomany\x00"
_HELLO_RECORD = RECORD.pack(CAN_ERR_FLAG, 8, HELLO)
_REFUSED_RECORD = RECORD.pack(CAN_ERR_FLAG, 8, REFUSED)
#: Bytes read from a client per readable event.
_READ_BYTES = 1 << 16

_pack = RECORD.pack
_unpack_from = RECORD.unpack_from
_now = time.perf_counter
_wall = time.time


def socket_address(path: str) -> str | bytes:
    """The ``AF_UNIX`` address of ``path``: ``@name`` is Linux's abstract namespace."""
    if path.startswith("@"):
        return b"\0" + path[1:].encode()
    return path


def _noop() -> None:
    pass


def _peer_name(sock: socket.socket, n: int) -> str:
    """``pid N`` of the connecting process (SO_PEERCRED), else a serial number."""
    try:
        cred = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                               struct.calcsize("3i"))
        pid = struct.unpack("3i", cred)[0]
        return f"unixcan pid {pid}"
    except (OSError, AttributeError, struct.error):
        return f"unixcan #{n}"


def _end_gracefully(sock: socket.socket) -> None:
    """Read away what the peer sent and half-close: the records still in the socket then
    reach the client, and it reads EOF after them."""
    try:
        sock.setblocking(False)
        for _ in range(64):
            if not sock.recv(_READ_BYTES):
                break
    except OSError:
        pass
    try:
        sock.shutdown(socket.SHUT_WR)
    except OSError:
        pass


class UnixClient:
    """One unixcan connection: what it sent, what waits for it."""

    __slots__ = ("sock", "name", "state", "rbuf", "wbuf", "out", "out_bytes",
                 "hold_until", "frames_in", "frames_out", "errors", "write_registered",
                 "callback")

    def __init__(self, sock: socket.socket, name: str):
        self.sock = sock
        self.name = name
        self.state = "member"  # -> (leaving ->) closed
        self.rbuf = b""
        #: Records queued since the last write...
        self.wbuf: list[bytes] = []
        #: ... and bytes the socket has not taken yet, oldest first.
        self.out: deque[bytes | memoryview] = deque()
        self.out_bytes = 0
        #: A listener's next batch is not written before this.
        self.hold_until = 0.0
        self.frames_in = 0
        self.frames_out = 0
        self.errors = 0
        self.write_registered = False
        self.callback: Any = None


class UnixCanServer:
    """A :class:`~.hub.Port` of ``hub``: unixcan on the Unix socket ``path`` (``@name``:
    abstract), at most ``max_clients`` clients at once.

    Statistics (:meth:`stats`, under ``unixcan``): the socket, errors, malformed records,
    the clients served, dropped and refused, and how each one ended."""

    def __init__(self, hub: Hub, path: str, *, max_clients: int = DEFAULT_MAX_CLIENTS):
        self.hub = hub
        self.reactor = hub.reactor
        self.path = path
        self.max_clients = max_clients
        self._clients: dict[int, UnixClient] = {}
        self._members: list[UnixClient] = []
        self._dirty: set[UnixClient] = set()
        self.n_errors = 0
        self.n_malformed = 0
        self.n_clients_total = 0
        self.n_clients_dropped = 0
        self.n_clients_refused = 0
        self.client_log: list[dict[str, Any]] = []
        self._listener: socket.socket | None = None
        self._accept_paused = False
        self._owns_file = False
        self._hold_timer: Timer | None = None
        self._managed_until = 0.0
        self._managed_timer: Timer | None = None
        self._listen(path)
        hub.add_port(self)
        # After the hub's flush (registered when the hub was made): senders first.
        self.reactor.after_events(self._flush_listeners_hook)

    # ------------------------------------------------------------------ server socket
    def _listen(self, path: str) -> None:
        if not path or path == "@":
            raise BusError("--unixcan needs a socket path (or @name for an abstract one)")
        abstract = path.startswith("@")
        if not abstract:
            self._clear_stale(path)
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.bind(socket_address(path))
            s.listen(16)
        except OSError as exc:
            s.close()
            if exc.errno == errno.EADDRINUSE:
                raise BusError(f"unixcan socket {path} is already in use (another "
                               f"firmware_sim?); choose another with --unixcan") from None
            raise BusError(f"cannot listen on unixcan socket {path}: "
                           f"{exc.strerror or exc}") from None
        self._owns_file = not abstract
        s.setblocking(False)
        self._listener = s
        self.reactor.sel.register(s, selectors.EVENT_READ, self._on_accept)

    @staticmethod
    def _clear_stale(path: str) -> None:
        """A socket file nobody listens on (a killed simulator's) is removed; a live one or
        any other file is an error."""
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return
        except OSError as exc:
            raise BusError(f"unixcan socket {path}: {exc.strerror or exc}") from None
        if not stat.S_ISSOCK(st.st_mode):
            raise BusError(f"unixcan socket {path}: a file that is not a socket is there")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.settimeout(0.5)
            probe.connect(path)
        except OSError:
            try:
                os.unlink(path)
            except OSError:
                pass
            return
        finally:
            probe.close()
        raise BusError(f"unixcan socket {path} is already in use (another firmware_sim?); "
                       f"choose another with --unixcan")

    def _on_accept(self, mask: int) -> None:
        assert self._listener is not None
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self.n_errors += 1
                log.warning("firmware_sim: unixcan accept failed: %s", exc)
                if exc.errno in (errno.EMFILE, errno.ENFILE):
                    self._pause_accepting()
                return
            name = _peer_name(sock, self.n_clients_total + self.n_clients_refused + 1)
            if len(self._clients) >= self.max_clients:
                self._refuse(sock, name)
                continue
            sock.setblocking(False)
            c = UnixClient(sock, name)
            c.callback = lambda m, c=c: self._on_client(c, m)
            self._clients[sock.fileno()] = c
            self._members.append(c)
            self.n_clients_total += 1
            self.reactor.sel.register(sock, selectors.EVENT_READ, c.callback)
            # The hello first: from here on every frame put on the bus is queued for it.
            c.out.append(_HELLO_RECORD)
            c.out_bytes += _SIZE
            self._write(c)

    def _refuse(self, sock: socket.socket, name: str) -> None:
        self.n_clients_refused += 1
        if self.n_clients_refused <= MAX_REFUSALS_LOGGED:
            more = ("; further refusals are only counted"
                    if self.n_clients_refused == MAX_REFUSALS_LOGGED else "")
            log.warning("firmware_sim: client %s refused: this bus serves at most %d "
                        "unixcan clients (bus.max_clients)%s", name, self.max_clients, more)
        try:
            sock.setblocking(False)
            sock.send(_REFUSED_RECORD)
        except OSError:
            pass
        sock.close()

    def _pause_accepting(self) -> None:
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
    def _on_client(self, c: UnixClient, mask: int) -> None:
        if mask & selectors.EVENT_WRITE:
            self._write(c)
            if c.state == "closed":
                return
        if mask & selectors.EVENT_READ:
            try:
                data = c.sock.recv(_READ_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop(c, "connection reset")
                return
            if not data:
                self._drop(c, None)
                return
            self._parse(c, c.rbuf + data if c.rbuf else data)

    def _parse(self, c: UnixClient, buf: bytes) -> None:
        """The whole records in ``buf`` onto the bus, all stamped with this read's time;
        the rest of a record read in part waits for the next read."""
        n = len(buf)
        whole = n - n % _SIZE
        t, w = _now(), _wall()
        put = self.hub.put_external
        for off in range(0, whole, _SIZE):
            raw, dlc, data = _unpack_from(buf, off)
            if raw & (CAN_ERR_FLAG | CAN_RTR_FLAG) or dlc > 8:
                c.errors += 1
                self.n_errors += 1
                self.n_malformed += 1
                log.debug("client %s: malformed record %08X dlc %d", c.name, raw, dlc)
                continue
            if raw & CAN_EFF_FLAG:
                f = Frame(raw & CAN_EFF_MASK, data[:dlc], True, t, w)
            else:
                f = Frame(raw & CAN_SFF_MASK, data[:dlc], False, t, w)
            c.frames_in += 1
            put(f, c)
            if c.state == "closed":  # dropped while the frame was delivered (a fault)
                return
        c.rbuf = buf[whole:] if whole < n else b""

    # ------------------------------------------------------------------ output
    def _want_write(self, c: UnixClient, on: bool) -> None:
        if on == c.write_registered:
            return
        c.write_registered = on
        ev = selectors.EVENT_READ | (selectors.EVENT_WRITE if on else 0)
        try:
            self.reactor.sel.modify(c.sock, ev, c.callback)
        except (KeyError, ValueError, OSError):
            pass

    def _write(self, c: UnixClient) -> None:
        """What was queued, in one write; what the socket does not take waits (for it to
        be writable), up to the client's limit."""
        wbuf = c.wbuf
        out = c.out
        if wbuf:
            data = wbuf[0] if len(wbuf) == 1 else b"".join(wbuf)
            c.wbuf = []
            if not out:  # the usual case: one send, all taken
                try:
                    n = c.sock.send(data)
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError:
                    self._peer_gone(c)
                    return
                if n == len(data):
                    return
                out.append(memoryview(data)[n:] if n else data)
                c.out_bytes += len(data) - n
            else:
                out.append(data)
                c.out_bytes += len(data)
        while out:
            chunk = out[0]
            try:
                n = c.sock.send(chunk)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._peer_gone(c)
                return
            c.out_bytes -= n
            if n < len(chunk):
                out[0] = memoryview(chunk)[n:]
                break
            out.popleft()
        if not out:
            self._want_write(c, False)
        elif not self._over_limit(c):
            self._want_write(c, True)

    def _peer_gone(self, c: UnixClient) -> None:
        """A send failed: the client has closed its end (EPIPE, ECONNRESET). What it sent
        before it left is still in the socket - a host's last NMT stop - and still goes on
        the bus: nothing more is queued for it, and its input is read to the end (out of
        the flush that found it gone), then it is dropped."""
        if c.state != "member":
            return
        c.state = "leaving"
        if c in self._members:
            self._members.remove(c)
        self._dirty.discard(c)
        c.wbuf = []
        c.out.clear()
        c.out_bytes = 0
        self._want_write(c, False)
        self.reactor.call_later(0.0, lambda: self._read_to_the_end(c))

    def _read_to_the_end(self, c: UnixClient) -> None:
        for _ in range(64):
            if c.state == "closed":
                return
            try:
                data = c.sock.recv(_READ_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if not data:
                self._drop(c, None)  # it left, and everything it sent is on the bus
                return
            self._parse(c, c.rbuf + data if c.rbuf else data)
        self._drop(c, "send failed")

    def _over_limit(self, c: UnixClient) -> bool:
        limit = MAX_BACKLOG_BYTES if c.frames_in else MAX_LISTENER_BACKLOG_BYTES
        if c.out_bytes <= limit:
            return False
        who = "a client that sends" if c.frames_in else "a listener"
        self._drop(c, f"too slow: {c.out_bytes >> 20} MiB of frames not read ({who}; "
                      f"the limit is {limit >> 20} MiB)", warn=True)
        return True

    def _drop(self, c: UnixClient, why: str | None, warn: bool = False) -> None:
        if c.state == "closed":
            return
        if why is not None:
            self.n_clients_dropped += 1
            (log.warning if warn else log.info)("firmware_sim: client %s dropped: %s",
                                                c.name, why)
        if len(self.client_log) < MAX_CLIENT_LOG:
            self.client_log.append({"client": c.name, "frames_in": c.frames_in,
                                    "frames_out": c.frames_out, "end": why or "closed"})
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
        # the listeners' hook at the end of this loop pass writes what is due

    # ------------------------------------------------------------------ the Port
    def deliver(self, f: Frame, src: object) -> None:
        """Queue ``f`` for every client but its sender (written at the flush)."""
        members = self._members
        if not members:
            return
        rec = None
        dirty = self._dirty
        for c in members:
            if c is src:
                continue
            if rec is None:
                rec = _pack(f.can_id | CAN_EFF_FLAG if f.extended else f.can_id,
                            len(f.data), f.data)
            c.wbuf.append(rec)
            c.frames_out += 1
            dirty.add(c)

    def flush(self) -> None:
        """One write per client that sends (end of a loop pass); listeners are left to
        :meth:`flush_listeners`."""
        if self._dirty:
            dirty = self._dirty
            self._dirty = set()
            for c in dirty:  # a write can drop its client: iterate over the old set
                if not c.frames_in:
                    self._dirty.add(c)
                    continue
                self._write(c)

    def flush_listeners(self, managed: bool = False) -> None:
        """The listeners' batches, one write each at most ``LISTENER_BATCH_S`` apart (the
        socketcand server's rule: the reactor's hook after :meth:`flush` calls this; a
        lockstep stage calls it with ``managed`` once per cycle, while the host
        computes, and the hook then holds off)."""
        now = _now()
        if managed:
            self._managed_until = now + 2 * LISTENER_BATCH_S
        if not self._dirty:
            return
        for c in [c for c in self._dirty if not c.frames_in and c.hold_until <= now]:
            self._dirty.discard(c)
            self._write(c)
            if c.state != "closed":
                c.hold_until = now + LISTENER_BATCH_S
                self._arm_hold_timer(c.hold_until)

    def _flush_listeners_hook(self) -> None:
        if not self._dirty:
            return
        until = self._managed_until
        if _now() >= until:
            self.flush_listeners()
        elif self._managed_timer is None or self._managed_timer.t < until:
            self._managed_timer = self.reactor.call_at(until, _noop)

    def flush_all(self, drain_s: float = EXIT_DRAIN_S) -> None:
        """At exit: every client's queued records now, then the backlogs, waiting up to
        ``drain_s``."""
        for c in list(self._dirty):
            c.hold_until = 0.0
            if c.state != "closed":
                self._write(c)
        self._dirty = set()
        deadline = _now() + drain_s
        for c in [c for c in self._clients.values() if c.out]:
            self._drain(c, deadline)

    def _drain(self, c: UnixClient, deadline: float) -> None:
        try:
            while c.out:
                left = deadline - _now()
                if left <= 0:
                    raise TimeoutError
                c.sock.settimeout(left)
                chunk = c.out.popleft()
                c.sock.sendall(chunk)
                c.out_bytes -= len(chunk)
        except OSError:
            log.warning("firmware_sim: client %s: %d kB of frames not read before exit",
                        c.name, (c.out_bytes + 1023) >> 10)
        finally:
            if c.sock.fileno() >= 0:
                c.sock.setblocking(False)

    # ------------------------------------------------------------------ fault injection
    def disconnect_clients(self, why: str, only: Any = None) -> int:
        """Close every client's connection (or only ``only``'s); returns how many."""
        clients = [c for c in self._clients.values() if only is None or c is only]
        for c in clients:
            self._drop(c, why)
        return len(clients)

    # ------------------------------------------------------------------ info / teardown
    @property
    def clients(self) -> int:
        return len(self._clients)

    def stats(self) -> dict[str, Any]:
        return {"unixcan": {
            "path": self.path,
            "errors": self.n_errors,
            "malformed": self.n_malformed,
            "clients": len(self._clients),
            "clients_total": self.n_clients_total,
            "clients_dropped": self.n_clients_dropped,
            "clients_refused": self.n_clients_refused,
            "client_log": self.client_log,
        }}

    def close(self) -> None:
        """Close every connection gracefully, then the socket (and remove its file)."""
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
            if self._owns_file:
                try:
                    os.unlink(self.path)
                except OSError:
                    pass
                self._owns_file = False
