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
refusal (``b"toomany\\x00"``) and is closed. A client's echo request (``CAN_ERR_FLAG``, DLC 8,
data ``b"echo"`` and a u32 token) is answered with the same record after every frame queued
for that client before it: what socketcand's ``< echo >`` is for its clients, and what tells a
lockstep host that a TPDO which has not come will not come. Any other record from a client with
``CAN_ERR_FLAG``/``CAN_RTR_FLAG`` or a DLC above 8 is counted as malformed and ignored (this
bus carries classic data frames).

The hub's rules, the socketcand server's too (:mod:`.streamserver` keeps them for both):
every frame the others put on the bus, never the client's own; one write per client per
loop pass (the records of a pass go out together: both TPDOs of a SYNC in one read); a
client that has never sent a frame only listens, and its records go out in batches at
most :data:`~.streamserver.LISTENER_BATCH_S` apart, or when a lockstep stage flushes the
listeners (``flush_listeners(managed=True)``) while the host computes. The server never
waits for a client: what its socket does not take is kept in memory up to
:data:`~.streamserver.MAX_BACKLOG_BYTES` (a sender) or
:data:`~.streamserver.MAX_LISTENER_BACKLOG_BYTES` (a listener), then the client is dropped
with a log line. At exit the backlogs go out for up to :data:`~.hub.EXIT_DRAIN_S`, then
each connection is closed gracefully, and the socket's file is removed.
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import stat
import struct
import time
from typing import Any

from .hub import EXIT_DRAIN_S, BusError, Frame, Hub
from .streamserver import DEFAULT_MAX_CLIENTS, READ_BYTES, StreamClient, StreamServer

__all__ = ["ECHO", "HELLO", "RECORD", "REFUSED", "UnixCanServer", "UnixClient", "socket_address"]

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
ECHO = b"echo"
_HELLO_RECORD = RECORD.pack(CAN_ERR_FLAG, 8, HELLO)
_REFUSED_RECORD = RECORD.pack(CAN_ERR_FLAG, 8, REFUSED)

_pack = RECORD.pack
_unpack_from = RECORD.unpack_from
_now = time.perf_counter
_wall = time.time


def socket_address(path: str) -> str | bytes:
    """The ``AF_UNIX`` address of ``path``: ``@name`` is Linux's abstract namespace."""
    if path.startswith("@"):
        return b"\0" + path[1:].encode()
    return path


def _peer_cred_name(sock: socket.socket, n: int) -> str:
    """``pid N`` of the connecting process (SO_PEERCRED), else a serial number."""
    try:
        cred = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED,
                               struct.calcsize("3i"))
        pid = struct.unpack("3i", cred)[0]
        return f"unixcan pid {pid}"
    except (OSError, AttributeError, struct.error):
        return f"unixcan #{n}"


class UnixClient(StreamClient):
    """One unixcan connection: what it sent, what waits for it."""

    __slots__ = ("wbuf",)

    def __init__(self, sock: socket.socket, name: str):
        super().__init__(sock, name, "member")  # -> (leaving ->) closed
        #: Records queued since the last write, joined onto ``out`` when written.
        self.wbuf: list[bytes] = []


class UnixCanServer(StreamServer[UnixClient]):
    """A :class:`~.hub.Port` of ``hub``: unixcan on the Unix socket ``path`` (``@name``:
    abstract), at most ``max_clients`` clients at once.

    Statistics (:meth:`stats`, under ``unixcan``): the socket, errors, malformed records,
    the clients served, dropped and refused, and how each one ended."""

    _log = log
    _ACCEPT_FAILED_LOG = "firmware_sim: unixcan accept failed: %s"
    _REFUSED_LOG = ("firmware_sim: client %s refused: this bus serves at most %d "
                    "unixcan clients (bus.max_clients)%s")

    def __init__(self, hub: Hub, path: str, *, max_clients: int = DEFAULT_MAX_CLIENTS):
        super().__init__(hub, max_clients)
        self.path = path
        self._owns_file = False
        self._serve(self._listen(path))

    # ------------------------------------------------------------------ server socket
    def _listen(self, path: str) -> socket.socket:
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
        return s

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

    def _peer_name(self, sock: socket.socket, addr: Any) -> str:
        return _peer_cred_name(sock, self.n_clients_total + self.n_clients_refused + 1)

    def _new_client(self, sock: socket.socket, addr: Any) -> UnixClient:
        c = UnixClient(sock, self._peer_name(sock, addr))
        self._members.append(c)
        return c

    def _greet(self, c: UnixClient) -> None:
        # The hello first: from here on every frame put on the bus is queued for it.
        c.out.append(_HELLO_RECORD)
        c.out_bytes += _SIZE
        self._write(c)

    def _refusal(self) -> bytes:
        return _REFUSED_RECORD

    # ------------------------------------------------------------------ input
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
                if raw == CAN_ERR_FLAG and dlc == 8 and data[:4] == ECHO:
                    # after what this pass queued for the client, in the same write
                    c.wbuf.append(buf[off:off + _SIZE])
                    self._dirty.add(c)
                    continue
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
                    self._send_failed(c)
                    return
                if n == len(data):
                    return
                out.append(memoryview(data)[n:] if n else data)
                c.out_bytes += len(data) - n
            else:
                out.append(data)
                c.out_bytes += len(data)
        self._send_out(c)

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
                data = c.sock.recv(READ_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                break
            if not data:
                self._drop(c, None)  # it left, and everything it sent is on the bus
                return
            self._parse(c, c.rbuf + data if c.rbuf else data)
        self._drop(c, "send failed")

    def _send_failed(self, c: UnixClient) -> None:
        self._peer_gone(c)

    def _keeps_batching(self, c: UnixClient) -> bool:
        return c.state != "closed"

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

    def flush_all(self, drain_s: float = EXIT_DRAIN_S) -> None:
        """At exit: every client's queued records now, then the backlogs, waiting up to
        ``drain_s``."""
        for c in list(self._dirty):
            c.hold_until = 0.0
            if c.state != "closed":
                self._write(c)
        self._dirty = set()
        self._drain_backlogs(drain_s)

    # ------------------------------------------------------------------ info / teardown
    def stats(self) -> dict[str, Any]:
        return {"unixcan": {"path": self.path, **super().stats()}}

    def close(self) -> None:
        """Close every connection gracefully, then the socket (and remove its file)."""
        super().close()
        if self._owns_file:
            try:
                os.unlink(self.path)
            except OSError:
                pass
            self._owns_file = False
