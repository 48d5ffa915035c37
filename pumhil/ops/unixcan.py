"""A python-can interface to the simulator's bus over a Unix stream socket, in binary records.

python-can's socketcand client formats every frame it sends as text, logs it and sets a socket
option, and parses text on the way back: some 17 µs a frame, more than a control cycle's
arithmetic. This interface speaks the simulator's second server (firmware_sim/unixcan.py, served
on the same bus as its socketcand server: frames cross between both kinds of client), and costs
what a kernel CAN socket costs: ``send`` is one ``struct.pack`` and one ``send``; the receive
path parses fixed-size records out of a buffer, with no text::

    can.Bus(interface="unixcan", channel="vcan0", path="/tmp/sim/bus.sock")  # or path="@name"

``path``: the socket's file, or ``@name`` for Linux's abstract namespace (no file at all; what
``pumhil run --sim`` uses). The interface is registered as a ``can.interface`` entry point in
pyproject.toml (``pumhil run`` opens it by name, as any python-can interface).

The wire format, both ways: 16-byte records laid out as SocketCAN's ``struct can_frame``,
little-endian: ``u32 can_id`` (with the ``CAN_EFF_FLAG``/``CAN_RTR_FLAG``/``CAN_ERR_FLAG`` bits),
``u8 dlc``, three pad bytes, eight data bytes. The stream carries records back to back; a read
may end inside one (the rest comes with the next read). No time stamps on the wire: the
receiver stamps a frame when it reads it (``time.time()``, as python-can's SocketCAN backend).
Records with ``CAN_ERR_FLAG`` are the server's control records, never frames: the first one on
a connection is the server's hello (data ``b"unixcan\\x01"``: protocol version 1), which tells
the client it is a member of the bus - every frame put on it from then on reaches it; a server
already serving its maximum of clients sends a refusal (``b"toomany\\x00"``) and closes.
:meth:`UnixCanBus.request_echo` sends an echo request (data ``b"echo"`` and a u32 token); the
server answers it after every frame it had queued for this client, and :attr:`UnixCanBus.echoed`
takes the token when ``recv`` reads the answer (that ``recv`` returns None at once). A lockstep
host asks for one when a TPDO is late: the answer without it means that it is lost.

Semantics as on SocketCAN: every frame the others put on the bus, never one's own; a send into
a full socket buffer (the simulator stalled and has stopped reading) fails at once with
``CanOperationError`` ``ENOBUFS``, as a full transmit queue does on SocketCAN (with a
``timeout`` it waits that long for room, then ``CanTimeoutError``); the simulator gone (EOF, a
reset) is a ``CanOperationError`` from ``recv`` and ``send``.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import struct
import time
from collections.abc import Sequence
from typing import Any

import can

__all__ = ["INTERFACE", "RECORD_SIZE", "ECHO", "HELLO", "REFUSED", "UnixCanBus", "encode", "decode",
           "socket_address", "register"]

INTERFACE = "unixcan"

#: One frame on the wire: SocketCAN's struct can_frame (can_id, dlc, 3 pad, data[8]).
RECORD = struct.Struct("<IB3x8s")
RECORD_SIZE = RECORD.size  # 16
CAN_EFF_FLAG = 0x80000000
CAN_RTR_FLAG = 0x40000000
CAN_ERR_FLAG = 0x20000000
CAN_EFF_MASK = 0x1FFFFFFF
CAN_SFF_MASK = 0x000007FF
#: The server's control records (CAN_ERR_FLAG set): its hello, and a refusal before it closes.
HELLO = b"unixcan\x01"
REFUSED = b"toomany\x00"
ECHO = b"echo"

#: How long the constructor waits for the server's hello.
CONNECT_TIMEOUT_S = 5.0
#: The receive buffer: this many bytes per read at most (4096 records).
_READ_BYTES = 1 << 16

_pack = RECORD.pack
_unpack_from = RECORD.unpack_from
_time = time.time
_select = select.select


def _message_by_init(t: float, cid: int, ext: bool, rtr: bool, dlc: int, data: bytearray,
                     channel: Any) -> can.Message:
    return can.Message(timestamp=t, arbitration_id=cid, is_extended_id=ext,
                       is_remote_frame=rtr, dlc=dlc, data=data, channel=channel, is_rx=True,
                       check=False)


_new = object.__new__
_Message = can.Message


def _message_by_slots(t: float, cid: int, ext: bool, rtr: bool, dlc: int, data: bytearray,
                      channel: Any) -> can.Message:
    """What ``_message_by_init`` makes, in half the time (Message.__init__ checks and
    converts its arguments; these are already what it would store)."""
    m = _new(_Message)
    m.timestamp = t
    m.arbitration_id = cid
    m.is_extended_id = ext
    m.is_remote_frame = rtr
    m.is_error_frame = False
    m.channel = channel
    m.dlc = dlc
    m.data = data
    m.is_fd = False
    m.is_rx = True
    m.bitrate_switch = False
    m.error_state_indicator = False
    return m


def _pick_message_factory() -> Any:
    """The slot-filling factory where it makes exactly what Message() makes (this
    python-can's Message has exactly those slots), else Message() itself."""
    slots = set(getattr(_Message, "__slots__", ())) - {"__weakref__"}
    if slots != {"timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
                 "is_error_frame", "channel", "dlc", "data", "is_fd", "is_rx",
                 "bitrate_switch", "error_state_indicator"}:
        return _message_by_init
    try:
        for args in ((1.5, 0x181, False, False, 2, bytearray(b"\x01\x02"), "vcan0"),
                     (2.5, 0x1ABCDEF, True, True, 0, bytearray(), None)):
            a, b = _message_by_slots(*args), _message_by_init(*args)
            if any(getattr(a, k) != getattr(b, k) or type(getattr(a, k)) is not type(getattr(b, k))
                   for k in slots):
                return _message_by_init
    except Exception:  # noqa: BLE001 - any surprise: the documented constructor
        return _message_by_init
    return _message_by_slots


_message = _pick_message_factory()


def encode(can_id: int, data: bytes | bytearray, extended: bool = False) -> bytes:
    """One frame as a record."""
    return _pack(can_id | CAN_EFF_FLAG if extended else can_id, len(data), bytes(data))


def decode(record: bytes | bytearray | memoryview) -> tuple[int, bytes, bool, int]:
    """``(can_id, data, extended, flags)`` of one record (``flags``: the RTR/ERR bits)."""
    raw, dlc, data = _unpack_from(record, 0)
    ext = bool(raw & CAN_EFF_FLAG)
    return (raw & (CAN_EFF_MASK if ext else CAN_SFF_MASK), data[:min(dlc, 8)], ext,
            raw & (CAN_RTR_FLAG | CAN_ERR_FLAG))


def socket_address(path: str) -> str | bytes:
    """The ``AF_UNIX`` address of ``path``: ``@name`` is Linux's abstract namespace."""
    if path.startswith("@"):
        return b"\0" + path[1:].encode()
    return path


def _record(msg: can.Message) -> bytes:
    """A frame as one wire record."""
    if msg.is_fd:
        raise can.CanOperationError("unixcan carries classic CAN frames only (no CAN FD)")
    cid = msg.arbitration_id
    if msg.is_extended_id:
        cid |= CAN_EFF_FLAG
    if msg.is_remote_frame:
        cid |= CAN_RTR_FLAG
    if msg.is_error_frame:
        cid |= CAN_ERR_FLAG
    try:
        return _pack(cid, msg.dlc, msg.data)
    except struct.error as exc:
        raise can.CanOperationError(f"unixcan: cannot send {msg}: {exc}") from None


class UnixCanBus(can.BusABC):
    """``interface="unixcan"``: a member of the simulator's bus over its Unix socket.

    ``path``: the server's socket (``@name``: abstract). ``channel``: shown in
    :attr:`channel_info` and on received messages (the server has one bus: any name reaches
    it). ``poll_s``: busy-poll the socket this long before a wait sleeps (0, the default:
    never) - only for a client with a CPU of its own, which then never pays a sleeping CPU's
    wake-up (17-25 us a frame on a VM); sharing a CPU, the poll takes it from the sender."""

    def __init__(self, channel: Any = None, path: str | None = None, *, poll_s: float = 0.0,
                 connect_timeout_s: float = CONNECT_TIMEOUT_S, can_filters: Any = None,
                 **kwargs: Any):
        if not path:
            raise can.CanInitializationError("unixcan needs path= (the simulator's socket, "
                                             "printed in its ready line as unixcan=...)")
        self.path = str(path)
        try:
            self.poll_s = float(poll_s)
        except (TypeError, ValueError):
            raise can.CanInitializationError(f"unixcan: poll_s={poll_s!r} is not a number of "
                                             f"seconds") from None
        if not 0.0 <= self.poll_s <= 0.1:
            raise can.CanInitializationError(f"unixcan: poll_s={poll_s!r}: expected 0 to "
                                             f"0.1 s")
        self.channel = channel
        self.channel_info = f"unixcan {self.path}" + (f" ({channel})" if channel else "")
        self._buf = bytearray(_READ_BYTES + RECORD_SIZE)
        self._view = memoryview(self._buf)
        self._pos = 0          # the next record's first byte in _buf
        self._end = 0          # one past the last byte read
        self._t_read = 0.0     # when the bytes in _buf were read
        self._eof = False
        self._closed = False
        #: control records after the hello (echo answers and any other; counted)
        self.control_records = 0
        #: the token of the last echo answer read (0: none yet)
        self.echoed = 0
        self._echo_token = 0
        self._echo_read = False
        self._sock = self._connect(connect_timeout_s)
        self._fd = self._sock.fileno()
        self._recv_into = self._sock.recv_into
        self._send = self._sock.send
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------ connection
    def _connect(self, timeout_s: float) -> socket.socket:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.settimeout(timeout_s)
            try:
                s.connect(socket_address(self.path))
            except OSError as exc:
                raise can.CanInitializationError(
                    f"unixcan: cannot connect to {self.path}: {exc.strerror or exc} (is the "
                    f"simulator running with --unixcan {self.path}?)", exc.errno) from None
            hello = b""
            end = time.monotonic() + timeout_s
            while len(hello) < RECORD_SIZE:
                left = end - time.monotonic()
                if left <= 0:
                    raise can.CanInitializationError(f"unixcan: no hello from {self.path} "
                                                     f"within {timeout_s:g} s")
                s.settimeout(left)
                try:
                    chunk = s.recv(RECORD_SIZE - len(hello))
                except TimeoutError:
                    continue
                except OSError as exc:
                    raise can.CanInitializationError(f"unixcan: {self.path}: "
                                                     f"{exc.strerror or exc}") from None
                if not chunk:
                    raise can.CanInitializationError(f"unixcan: {self.path} closed the "
                                                     f"connection before its hello")
                hello += chunk
            raw, _, data = _unpack_from(hello, 0)
            if raw & CAN_ERR_FLAG and data == REFUSED:
                raise can.CanInitializationError(f"unixcan: {self.path} refused the client: "
                                                 f"it serves its maximum of clients "
                                                 f"(bus.max_clients)")
            if not raw & CAN_ERR_FLAG or data[:7] != HELLO[:7]:
                raise can.CanInitializationError(f"unixcan: {self.path} is not a unixcan "
                                                 f"server (no hello)")
            if data != HELLO:
                raise can.CanInitializationError(f"unixcan: {self.path} speaks protocol "
                                                 f"version {data[7]}, this client {HELLO[7]}")
            s.setblocking(False)
        except BaseException:
            s.close()
            raise
        return s

    def fileno(self) -> int:
        """The socket: readable when a frame has arrived. A frame read ahead by a blocking
        ``recv`` sits in this object's buffer, not the socket's; ``recv(0)`` on an empty
        buffer reads one record at a time, so an event loop that waits on this descriptor
        and then calls ``recv(0)`` once per wake-up (can.Notifier with asyncio) misses
        nothing."""
        return self._fd

    # ------------------------------------------------------------------ send
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._write(_record(msg), timeout)

    def send_batch(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """Several frames in one write, in order: the loop's two RPDOs cost one system call
        and wake the simulator once (pumhil/rt/drives.py uses it where a bus has it)."""
        self._write(b"".join([_record(m) for m in msgs]), timeout)

    def _write(self, rec: bytes, timeout: float | None) -> None:
        try:
            n = self._send(rec)
        except BlockingIOError:
            n = self._send_blocked(rec, timeout)
        except OSError as exc:
            raise self._lost("transmit", exc) from None
        if n != len(rec):
            self._send_rest(rec, n)

    def _send_blocked(self, rec: bytes, timeout: float | None) -> int:
        """The socket buffer is full (the simulator stalled): ENOBUFS at once, as SocketCAN's
        full transmit queue; with a timeout, wait that long for room first."""
        if timeout is not None and timeout > 0:
            deadline = time.monotonic() + timeout
            while (left := deadline - time.monotonic()) > 0:
                _select((), (self._fd,), (), left)
                try:
                    return self._send(rec)
                except BlockingIOError:
                    continue
                except OSError as exc:
                    raise self._lost("transmit", exc) from None
            raise can.CanTimeoutError("unixcan: the simulator's socket buffer stayed full "
                                      f"for {timeout:g} s")
        raise can.CanOperationError(f"Failed to transmit: {os.strerror(errno.ENOBUFS)} "
                                    f"(the simulator is not reading)", errno.ENOBUFS)

    def _send_rest(self, rec: bytes, n: int) -> None:
        """A record the socket took in part: the stream must stay aligned, so the rest goes
        out whatever it takes (up to a second)."""
        view = memoryview(rec)[n:]
        deadline = time.monotonic() + 1.0
        while view:
            left = deadline - time.monotonic()
            if left <= 0:
                raise can.CanOperationError("unixcan: a record half sent and the simulator "
                                            "not reading: the connection is unusable")
            _select((), (self._fd,), (), left)
            try:
                view = view[self._send(view):]
            except BlockingIOError:
                continue
            except OSError as exc:
                raise self._lost("transmit", exc) from None

    def _lost(self, what: str, exc: OSError) -> can.CanOperationError:
        return can.CanOperationError(f"Failed to {what}: unixcan {self.path}: "
                                     f"{exc.strerror or exc}", exc.errno)

    def request_echo(self) -> int:
        """Ask the server for an echo: answered after every frame it had queued for this
        client. Returns its token; :attr:`echoed` takes it when the answer is read."""
        self._echo_token = self._echo_token % 0xFFFFFFFF + 1
        self._write(_pack(CAN_ERR_FLAG, 8, ECHO + self._echo_token.to_bytes(4, "little")), None)
        return self._echo_token

    # ------------------------------------------------------------------ receive
    def recv(self, timeout: float | None = None) -> can.Message | None:
        """Without filters (the 1 kHz loop's case) straight from the buffer and the socket,
        without python-can's generic receive loop; with filters through it."""
        if self._filters is not None:
            return super().recv(timeout)
        deadline = None
        while True:
            if self._end - self._pos >= RECORD_SIZE:
                msg = self._parse()
                if msg is not None:
                    return msg
                if self._echo_read:  # the answer a caller waits for: back to it now
                    self._echo_read = False
                    return None
                continue
            if not self._fill(timeout):
                return None
            if timeout is not None and timeout > 0:
                # a read of control records only (never after the hello): the rest of the
                # wait, not all of it again
                if deadline is None:
                    deadline = time.monotonic() + timeout
                timeout = max(0.0, deadline - time.monotonic())

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        while True:
            if self._end - self._pos >= RECORD_SIZE:
                msg = self._parse()
                if msg is not None:
                    return msg, False
                continue
            if not self._fill(timeout):
                return None, False

    def _parse(self) -> can.Message | None:
        """The record at the buffer's head as a message (None: a control record)."""
        pos = self._pos
        raw, dlc, data = _unpack_from(self._buf, pos)
        self._pos = pos + RECORD_SIZE
        if raw & CAN_ERR_FLAG:
            self.control_records += 1
            if data[:4] == ECHO:
                self.echoed = int.from_bytes(data[4:8], "little")
                self._echo_read = True
            return None
        if raw & CAN_EFF_FLAG:
            ext = True
            cid = raw & CAN_EFF_MASK
        else:
            ext = False
            cid = raw & CAN_SFF_MASK
        if dlc > 8:
            dlc = 8
        return _message(self._t_read, cid, ext, bool(raw & CAN_RTR_FLAG), dlc,
                        bytearray(data[:dlc]), self.channel)

    def _fill(self, timeout: float | None) -> bool:
        """Read what has arrived into the buffer, waiting up to ``timeout`` (None: for
        ever); False if nothing came. Raises at the end of the stream."""
        if self._eof or self._closed:
            raise can.CanOperationError(f"unixcan {self.path}: the simulator closed the "
                                        f"connection", errno.ECONNRESET)
        # what is left of a record read in part goes to the front
        pos, end = self._pos, self._end
        buf = self._buf
        if pos:
            rest = end - pos
            if rest:
                buf[:rest] = buf[pos:end]
            self._pos, self._end = 0, rest
            end = rest
        if timeout is None or timeout > 0:
            ready, left = self._poll(timeout) if self.poll_s else (False, timeout)
            if not ready and not _select((self._fd,), (), (), left)[0]:
                return False
            want = _READ_BYTES
        else:
            # recv(0) with nothing buffered: one record per call, so the descriptor stays
            # readable while frames are waiting (see fileno)
            want = RECORD_SIZE - end
        try:
            n = self._recv_into(self._view[end:end + want])
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as exc:
            self._eof = True
            raise self._lost("receive", exc) from None
        if not n:  # the end of the stream (a record cut short with it is lost with it)
            self._eof = True
            raise can.CanOperationError(f"unixcan {self.path}: the simulator closed the "
                                        f"connection", errno.ECONNRESET)
        self._end = end + n
        self._t_read = _time()
        return True

    def _poll(self, timeout: float | None) -> tuple[bool, float | None]:
        """Busy-poll the socket for up to ``poll_s`` (at most ``timeout``): whether it
        became readable, and what is left of ``timeout``. Waiting for an answer that comes
        within microseconds (lockstep's TPDOs), the loop then never pays a sleeping CPU's
        wake-up."""
        now = time.perf_counter
        t0 = now()
        end = t0 + (self.poll_s if timeout is None or timeout > self.poll_s else timeout)
        fds = (self._fd,)
        while True:
            if _select(fds, (), (), 0)[0]:
                return True, timeout
            t = now()
            if t >= end:
                return False, None if timeout is None else max(0.0, timeout - (t - t0))

    # ------------------------------------------------------------------ teardown
    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            super().shutdown()
        finally:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            self._sock.close()


def register() -> None:
    """Make ``interface="unixcan"`` known to python-can even without the entry point (an
    editable install made before it was added). Idempotent."""
    import can.interfaces as ifaces

    if INTERFACE in ifaces.BACKENDS:
        return
    ifaces.BACKENDS[INTERFACE] = ("pumhil.ops.unixcan", "UnixCanBus")
    ifaces.VALID_INTERFACES = frozenset(sorted(ifaces.BACKENDS))
    can.VALID_INTERFACES = ifaces.VALID_INTERFACES
    import can.util as util

    if hasattr(util, "VALID_INTERFACES"):
        util.VALID_INTERFACES = ifaces.VALID_INTERFACES
