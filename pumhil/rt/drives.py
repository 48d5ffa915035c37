"""The host's end of the two drives' CAN protocol, over one python-can bus.

The CAN protocol (docs/protocol.md, pumhil.protocol) is the only contract with the drives:
this module never imports the simulator and works the same on SocketCAN with real C-185s and
on the userspace socketcand bus.

Hot path (once per cycle): :meth:`Drives.send_sync`, :meth:`Drives.receive_samples`,
:meth:`Drives.send_rpdos`. The arbitration ids are precomputed, the SYNC and RPDO
:class:`can.Message` objects are allocated once and only their ``data`` is rewritten, and
frames are classified by one dict lookup on the arbitration id.

Bus loss. python-can's socketcand client never raises when the server goes away: its
``recv`` sees an empty read, returns None and ``BusABC.recv`` spins until the timeout; its
``send`` raises ``OSError`` (not ``CanError``) once the peer has reset. So every send catches
both, receives are done in short slices, and when a sample is missing :meth:`Drives.closed`
peeks at the client's socket (an empty ``MSG_PEEK`` read is the orderly close). On SocketCAN
a downed interface raises ``CanOperationError`` from ``recv``/``send``, which is caught too.
"""

from __future__ import annotations

import errno
import logging
import socket
import time
from collections.abc import Callable
from typing import Any

import can

from pumhil.protocol.cia402 import apply_controlword
from pumhil.protocol.cobid import cob_id
from pumhil.protocol.codec import (
    FrameError,
    decode_emcy,
    decode_heartbeat,
    encode_nmt,
)
from pumhil.protocol.definitions import STATUSWORD_BASE, Function, NmtCommand, State
from pumhil.protocol.pdo_codec import rpdo_encoder, tpdo_decoder
from pumhil.protocol.pdo_layout import AxisLayout
from pumhil.protocol.profiles import bridge_axis_layout
from pumhil.protocol.timing import frame_bits

__all__ = ["BusLost", "CLOSED_BY_PEER", "first_line", "Drives", "open_bus", "quiet_python_can",
           "transient_send_error", "TPDO", "EMCY", "HEARTBEAT"]

TPDO, EMCY, HEARTBEAT = 1, 2, 3

#: :meth:`Drives.stats`: frame and error counters, the foreign ids seen, the last error.
BusStats = dict[str, int | str | dict[str, int]]

_mono = time.monotonic_ns
#: Longest single ``bus.recv`` wait: a closed socketcand connection makes recv spin, so long
#: waits are split into slices with a close check in between.
_RECV_SLICE_S = 0.005
#: A TPDO whose sample time is behind the last one taken (mod 65.536 ms) is a delayed one, if
#: that last one came less than this ago (beyond, the u16 clock can no longer tell).
_OLDER_WITHIN_NS = 30_000_000
#: Lockstep: a window still without both TPDOs this long after its SYNC asks the bus for an
#: echo. Far above the simulator's answer on a quiet machine (~0.2 ms), so that an echo is
#: rare; a lost TPDO then costs this, not the window (loop.lockstep_sample_timeout_s).
_ECHO_AFTER_NS = 2_000_000


_BITS = tuple(int(frame_bits(n)) for n in range(9))


#: What a connection closed by the other end (socketcand, unixcan) is called in a stop's text.
CLOSED_BY_PEER = "the bus connection was closed by the other end"


class BusLost(Exception):
    """The bus connection is gone (closed by the peer, or send/recv failed)."""


def first_line(exc: BaseException) -> str:
    """A library's error as one line for a user's message (python-can's texts can hold a
    whole traceback); the full text belongs in the run's log."""
    lines = [ln.strip() for ln in str(exc).splitlines() if ln.strip()]
    text = lines[0] if lines else type(exc).__name__
    return text if len(text) <= 200 else text[:197] + "..."


def quiet_python_can() -> None:
    """python-can's socketcand client logs a WARNING whenever one TCP read ends inside a
    frame ("Got incomplete message"), which at 1 kHz is routine; keep errors only."""
    logging.getLogger("can.interfaces.socketcand").setLevel(logging.ERROR)
    logging.getLogger("can.interfaces.socketcand.socketcand").setLevel(logging.ERROR)


def open_bus(kwargs: dict[str, Any]) -> can.BusABC:
    """``can.Bus(**kwargs)`` with the configuration already resolved by the caller
    (``ignore_config``: the parent process resolved python-can's config/env once). Our own
    interfaces (``faultbus``) come in by python-can's entry points, as any plug-in's."""
    quiet_python_can()
    return can.Bus(ignore_config=True, **kwargs)


def transient_send_error(exc: BaseException) -> bool:
    """A send error after which the bus may still work: the transmit queue was full
    (SocketCAN's ENOBUFS, "No buffer space available") or a backend timed out waiting for a
    free buffer. The frame is lost; the next one may go out."""
    if isinstance(exc, can.CanTimeoutError):
        return True
    return isinstance(exc, can.CanOperationError) and exc.error_code == errno.ENOBUFS


class Drives:
    """Both axes' drives on one bus. Axis 0 = x, 1 = y.

    Per-axis state of the latest cycle (read by the loop after :meth:`receive_samples`):
    ``fresh[i]`` (a TPDO arrived this cycle), ``counts[i]`` (raw int32), ``status[i]``,
    ``sample_us[i]``, ``t_rx_ns[i]``.

    ``on_emcy(t_ns, axis, code, register, detail)`` and ``on_heartbeat(t_ns, axis, state)``
    are called for those frames whenever they arrive (also while waiting for TPDOs).

    ``layouts``: each axis's PDOs (pumhil.protocol.pdo_layout; default: docs/protocol.md's
    bridge). A TPDO without a statusword reads the CiA 402 state the host keeps for a module without one
    (its controlwords through :func:`~pumhil.protocol.cia402.apply_controlword`; an EMCY is a
    fault); one without a sample time reads the SYNC clock (``sync_period_us`` per SYNC).
    :attr:`node_ids` is every node of both axes, X's first.
    """

    def __init__(self, bus: can.BusABC, node_ids: tuple[int, int],
                 transient_send_errors: int = 0,
                 layouts: tuple[AxisLayout, AxisLayout] | None = None, poll_s: float = 0.0,
                 lockstep: bool = False):
        self.bus = bus
        #: Up to this many consecutive sends may fail with a :func:`transient_send_error`:
        #: each drops its frame (counted) and the cycle goes on; one more is a lost bus.
        self.transient_send_errors = transient_send_errors
        self._send_error_run = 0
        if layouts is None:
            layouts = (bridge_axis_layout(node_ids[0]), bridge_axis_layout(node_ids[1]))
        self.layouts = layouts
        self.node_ids = tuple(n for lay in layouts for n in lay.nodes)
        self._sync = can.Message(arbitration_id=cob_id(Function.SYNC), data=bytearray(1),
                                 is_extended_id=False)
        self._rpdo = tuple(can.Message(arbitration_id=lay.rpdo.cob_id,
                                       data=bytearray(lay.rpdo.dlc), is_extended_id=False)
                           for lay in layouts)
        self._kind: dict[int, tuple[int, int]] = {}
        for axis, lay in enumerate(layouts):
            self._kind[lay.tpdo.cob_id] = (TPDO, axis)
            for n in lay.nodes:
                self._kind[cob_id(Function.EMCY, n)] = (EMCY, axis)
                self._kind[cob_id(Function.HEARTBEAT, n)] = (HEARTBEAT, axis)
        self._hb_axis = {cob_id(Function.HEARTBEAT, n): n for lay in layouts for n in lay.nodes}
        #: the host's CiA 402 state per axis, for modules without one (None: the drive's own)
        self.host_state: list[State | None] = [State.SWITCH_ON_DISABLED if lay.host_state_machine
                                               else None for lay in layouts]
        self._host_sw = [STATUSWORD_BASE[State.SWITCH_ON_DISABLED]] * 2
        self._host_cw = [0, 0]
        self._sample_period_us = layouts[0].sync_period_us
        self._sync_us = [0]  # the SYNC clock, us mod 65536 (a list: the decoders read it)
        # what a layout lacks is filled in by its decoder/encoder, so the hot path is the
        # bridge's whatever the profile
        self._decode = [self._decoder(a, lay) for a, lay in enumerate(layouts)]
        # A TPDO without a sample time cannot show that it is late: a window that ended
        # without it leaves it owed, and the next one of that axis is taken as that late one
        # (lockstep's drives answer every SYNC). The next SYNC's drain settles the count.
        self._untimed = [lay.tpdo.slot("sample_time") < 0 for lay in layouts]
        self._owed = [0, 0]
        # Lockstep: the drives answer each SYNC with a sample one period after the one before,
        # so a TPDO older than the newest SYNC's answer is a late answer to an earlier SYNC (a
        # simulator that stalled past the window, a delay fault), never this cycle's sample.
        # Counted per axis: the SYNCs sent since the one whose answer was taken last (in real
        # time too; only lockstep judges by it: there the drain before each SYNC takes late
        # TPDOs out instead).
        self._lockstep = lockstep
        self._syncs_since = [0, 0]
        #: lockstep over a bus that answers an echo after the frames it had queued (unixcan)
        self._echo_bus: Any = bus if lockstep and hasattr(bus, "request_echo") else None
        self._encode_x, self._encode_y = (self._encoder(a, lay) for a, lay in enumerate(layouts))
        # frames only this host may send: one on these ids that arrives was sent by another
        # master (the loop never receives its own frames: socketcand and SocketCAN send a
        # client's frames to the others only)
        self._own_ids = {cob_id(Function.SYNC): "SYNC",
                         **{lay.rpdo.cob_id: f"RPDO of node {lay.nodes[-1]}" for lay in layouts}}
        self.on_foreign: Callable[[int, int, str], Any] | None = None
        self.fresh = [False, False]
        self.counts = [0, 0]
        self.status = [0, 0]
        self.sample_us = [0, 0]
        self.t_rx_ns = [0, 0]
        self._have_sample = [False, False]
        self.on_emcy: Callable[[int, int, int, int, int], Any] | None = None
        self.on_heartbeat: Callable[[int, int, int], Any] | None = None
        # statistics
        self.frames_sent = 0
        self.frames_received = 0
        self.frames_other = 0       # frames of no configured node (other nodes, our echo...)
        self.other_ids: dict[int, int] = {}  # those frames by id
        self.foreign_own_id_frames = 0  # frames on our own ids that we did not send
        # worst-case bits of the traffic (pumhil.protocol.timing.frame_bits): the bus load
        # from what was seen on the bus, every id, not from the budget
        self.bits_sent = 0
        self.bits_received = 0
        self.malformed = 0
        self.late_tpdos = 0         # TPDOs that arrived after their cycle's sample window
        self.echo_windows = 0       # lockstep windows the bus's echo ended (TPDOs not sent)
        self.duplicate_tpdos = 0
        self.send_errors = 0
        self.frames_dropped = 0     # frames lost to a transient send error (not sent)
        self.bits_received = 0
        self.last_error = ""
        self.last_error_detail = ""
        #: the time stamp of heartbeats and EMCYs given to the callbacks; lockstep sets it to
        #: the simulated clock, so their timeouts count simulated periods (None: arrival time)
        self.event_clock: Callable[[], int] | None = None
        self._sock = _socketcand_socket(bus)
        self._send_batch = getattr(bus, "send_batch", None)
        #: busy-poll the sample window this long before a wait sleeps (0: never)
        self.poll_ns = int(poll_s * 1e9)

    # ------------------------------------------------------------------ sending
    def _send(self, msg: can.Message) -> bool:
        """One frame; False if a transient error dropped it."""
        try:
            self.bus.send(msg)
        except (can.CanError, OSError) as exc:
            self._send_failed(exc, 1)
            return False
        self._send_error_run = 0
        self.frames_sent += 1
        self.bits_sent += _BITS[msg.dlc]
        return True

    def _send_failed(self, exc: BaseException, frames: int) -> None:
        """A send that failed: its ``frames`` dropped if the error is transient and the run
        of them short enough, else the bus is lost."""
        self.send_errors += 1
        self.last_error = f"send failed: {first_line(exc)}"
        self.last_error_detail = f"send failed: {type(exc).__name__}: {exc}"
        if self._send_error_run < self.transient_send_errors and transient_send_error(exc):
            self._send_error_run += 1
            self.frames_dropped += frames
            return
        raise BusLost(self.last_error) from None

    def send_sync(self, counter: int) -> None:
        self._sync.data[0] = counter
        if self._send(self._sync):
            since = self._syncs_since
            since[0] += 1
            since[1] += 1
        clock = self._sync_us
        clock[0] = (clock[0] + self._sample_period_us) & 0xFFFF

    def send_rpdos(self, cw_x: int, u_x: float, cw_y: int, u_y: float) -> None:
        """Both RPDOs, X first (its id wins arbitration anyway); in one write where the bus
        can (``send_batch``: pumhil's unixcan interface to the simulator, one system call
        and one wake-up of the simulator for both)."""
        mx, my = self._rpdo
        mx.data[:] = self._encode_x(cw_x, u_x)
        my.data[:] = self._encode_y(cw_y, u_y)
        if self._send_batch is None:
            self._send(mx)
            self._send(my)
            return
        try:
            self._send_batch(self._rpdo)
        except (can.CanError, OSError) as exc:
            self._send_failed(exc, 2)
            return
        self._send_error_run = 0
        self.frames_sent += 2
        self.bits_sent += _BITS[mx.dlc] + _BITS[my.dlc]

    def send_rpdo(self, axis: int, cw: int, u: float) -> None:
        m = self._rpdo[axis]
        m.data[:] = (self._encode_x, self._encode_y)[axis](cw, u)
        self._send(m)

    def _decoder(self, axis: int, layout: AxisLayout) -> Callable[[Any], tuple[int, int, int]]:
        """The TPDO's decoder; what it lacks read from the host's state and SYNC clock."""
        base = tpdo_decoder(layout.tpdo)
        no_sw, no_st = layout.tpdo.slot("statusword") < 0, layout.tpdo.slot("sample_time") < 0
        if not (no_sw or no_st):
            return base
        host_sw, clock = self._host_sw, self._sync_us

        def decode(data: Any) -> tuple[int, int, int]:
            counts, sw, st = base(data)
            return counts, host_sw[axis] if no_sw else sw, clock[0] if no_st else st

        return decode

    def _encoder(self, axis: int, layout: AxisLayout) -> Callable[[int, float], bytes]:
        """The RPDO's encoder; a module without a state machine gets the host's in front."""
        base = rpdo_encoder(layout.rpdo)
        if not layout.host_state_machine:
            return base
        host = self._host_controlword
        return lambda cw, u: base(cw, host(axis, cw, u))

    def _host_controlword(self, axis: int, cw: int, u: float) -> float:
        """A module without a CiA 402 state machine: the host's own takes the controlword;
        the command is 0 V unless it is operation enabled (docs/protocol.md section 4.2)."""
        st = self.host_state[axis]
        if st is None:
            return u
        st = apply_controlword(st, cw, self._host_cw[axis])
        self._host_cw[axis] = cw
        self._set_host_state(axis, st)
        return u if st is State.OPERATION_ENABLED else 0.0

    def _set_host_state(self, axis: int, st: State) -> None:
        self.host_state[axis] = st
        self._host_sw[axis] = STATUSWORD_BASE[st]

    def send_nmt(self, command: NmtCommand, node: int) -> None:
        self._send(can.Message(arbitration_id=cob_id(Function.NMT), data=encode_nmt(command, node),
                               is_extended_id=False))

    # ------------------------------------------------------------------ receiving
    def _recv(self, timeout_s: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout_s)
        except (can.CanError, OSError) as exc:
            self.last_error = f"receive failed: {first_line(exc)}"
            self.last_error_detail = f"receive failed: {type(exc).__name__}: {exc}"
            raise BusLost(self.last_error) from None

    def _dispatch(self, msg: can.Message, t_ns: int) -> int:
        """Handle one frame; returns the axis+1 of a TPDO (0 otherwise)."""
        self.frames_received += 1
        self.bits_received += _BITS[msg.dlc if 0 <= msg.dlc <= 8 else 8]
        k = self._kind.get(msg.arbitration_id)
        if k is None or msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
            self._other(msg, t_ns)
            return 0
        kind, axis = k
        data = msg.data
        try:
            if kind == TPDO:
                counts, sw, st = self._decode[axis](data)
                if self._owed[axis]:
                    self._owed[axis] -= 1
                    self.late_tpdos += 1
                    return 0
                if self._have_sample[axis]:
                    newer_us = (st - self.sample_us[axis]) & 0xFFFF
                    if newer_us >= 0x8000 and t_ns - self.t_rx_ns[axis] < _OLDER_WITHIN_NS:
                        # older than the sample already taken: a TPDO delayed past its cycle
                        # that arrived in a later one's window - late, never used
                        self.late_tpdos += 1
                        return 0
                    # lockstep: newer than the last sample taken, but older than the answer
                    # to the newest SYNC (a period per SYNC sent since) - an earlier SYNC's,
                    # late. The same sample again (0) is stale, for the step to judge.
                    if (self._lockstep and 0 < newer_us
                            < self._syncs_since[axis] * self._sample_period_us < 0x8000):
                        self.late_tpdos += 1
                        return 0
                self._have_sample[axis] = True
                self._syncs_since[axis] = 0
                if self.fresh[axis]:
                    self.duplicate_tpdos += 1
                self.fresh[axis] = True
                self.counts[axis] = counts
                self.status[axis] = sw
                self.sample_us[axis] = st
                self.t_rx_ns[axis] = t_ns
                return axis + 1
            if self.event_clock is not None:
                t_ns = self.event_clock()
            if kind == EMCY:
                e = decode_emcy(data)
                if e.error_code and self.host_state[axis] is not None:
                    self._set_host_state(axis, State.FAULT)
                if self.on_emcy is not None:
                    self.on_emcy(t_ns, axis, e.error_code, e.error_register, e.detail)
                return 0
            state = decode_heartbeat(data)
            if self.on_heartbeat is not None:
                self.on_heartbeat(t_ns, axis, int(state))
        except FrameError:
            self.malformed += 1
        return 0

    def _other(self, msg: can.Message, t_ns: int) -> None:
        cid = msg.arbitration_id
        self.frames_other += 1
        self.other_ids[cid] = self.other_ids.get(cid, 0) + 1
        what = self._own_ids.get(cid)
        if what is not None and not msg.is_extended_id and not msg.is_error_frame:
            self.foreign_own_id_frames += 1
            if self.on_foreign is not None:
                if self.event_clock is not None:
                    t_ns = self.event_clock()
                self.on_foreign(t_ns, cid, what)

    def drain(self) -> None:
        """Handle everything that arrived since the last cycle (heartbeats, EMCYs). A TPDO
        found here missed its cycle's window: counted as late, not used."""
        while True:
            msg = self._recv(0.0)
            if msg is None:
                break
            if self._dispatch(msg, _mono()):
                self.late_tpdos += 1
                self.fresh[0] = self.fresh[1] = False
        # what was owed and is not here by the next SYNC is lost, not late
        self._owed[0] = self._owed[1] = 0

    def receive_samples(self, until_ns: int) -> bool:
        """Start a cycle's sample window (call right after the SYNC): wait until both TPDOs
        have arrived or ``until_ns``. Returns True if both came. In lockstep over a bus with
        an echo (unixcan), a window still open after :data:`_ECHO_AFTER_NS` asks for one:
        the echo comes after every frame the simulator had for this host, so its answer
        without the TPDOs ends the window then - a lost TPDO costs no wait."""
        fresh = self.fresh
        fresh[0] = fresh[1] = False
        recv = self._recv
        dispatch = self._dispatch
        now = _mono()
        poll_end = now + self.poll_ns if self.poll_ns else 0
        echo_bus = self._echo_bus
        ask_at = until_ns if echo_bus is None else min(now + _ECHO_AFTER_NS, until_ns)
        echo = 0  # the echo asked for this window (0: none yet; -1: it could not be sent)
        while True:
            now = _mono()
            if now >= until_ns:
                return self._window_ended()
            if now >= ask_at and not echo:
                echo = self._request_echo(echo_bus)
            left = ((until_ns if echo else ask_at) - now) * 1e-9
            # polling, the CPU stays with the loop and its caches warm for the step
            timeout = 0.0 if now < poll_end else (left if left < _RECV_SLICE_S else _RECV_SLICE_S)
            msg = recv(timeout)
            if msg is None:
                if echo > 0 and echo_bus.echoed == echo:
                    self.echo_windows += 1
                    return self._window_ended()
                if timeout and left > _RECV_SLICE_S and self.closed():
                    raise BusLost(CLOSED_BY_PEER)
                continue
            if dispatch(msg, _mono()) and fresh[0] and fresh[1]:
                return True

    def _request_echo(self, bus: Any) -> int:
        """The echo's token, or -1 if the bus would not take the request now (a full socket:
        the window then runs its course)."""
        try:
            return int(bus.request_echo())
        except (can.CanError, OSError):
            return -1

    def _window_ended(self) -> bool:
        """The window is over: what is queued still counts; an untimed TPDO not here is owed."""
        if self._take_queued():
            return True
        for axis in (0, 1):
            if self._untimed[axis] and not self.fresh[axis]:
                self._owed[axis] += 1
        return False

    def _take_queued(self) -> bool:
        """At the window's end, what is already queued: a TPDO that came while this process
        was not running (preempted after its SYNC) came in time; one still on the wire after
        the deadline is missing."""
        fresh, recv, dispatch = self.fresh, self._recv, self._dispatch
        while (msg := recv(0.0)) is not None:
            if dispatch(msg, _mono()) and fresh[0] and fresh[1]:
                return True
        return False

    def wait_heartbeats(self, timeout_s: float,
                        should_stop: Callable[[], Any] | None = None) -> list[int]:
        """Receive until every node has sent a heartbeat, ``timeout_s`` passed or
        ``should_stop()`` is true; returns the axes still silent (an axis of two nodes is
        silent until both have been heard)."""
        silent = set(self._hb_axis)
        prev = self.on_heartbeat
        last = [0]

        def hb(t_ns: int, axis: int, state: int) -> None:
            silent.discard(last[0])
            if prev is not None:
                prev(t_ns, axis, state)

        self.on_heartbeat = hb
        try:
            end = _mono() + int(timeout_s * 1e9)
            while silent:
                if should_stop is not None and should_stop():
                    break
                left = (end - _mono()) * 1e-9
                if left <= 0:
                    break
                msg = self._recv(min(left, 0.02))
                if msg is None:
                    if self.closed():
                        raise BusLost(CLOSED_BY_PEER)
                    continue
                last[0] = msg.arbitration_id
                self._dispatch(msg, _mono())
        finally:
            self.on_heartbeat = prev
        silent_nodes = {self._hb_axis[i] for i in silent}
        return [a for a, lay in enumerate(self.layouts) if silent_nodes & set(lay.nodes)]

    # ------------------------------------------------------------------ connection
    def closed(self) -> bool:
        """Whether the connection is known to be gone (socketcand: the peer closed it)."""
        s = self._sock
        if s is None:
            return False
        try:
            data = s.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError:
            return True
        return data == b""

    def shutdown(self) -> None:
        try:
            self.bus.shutdown()
        except Exception:  # noqa: BLE001 - closing a dead connection may fail any way
            pass

    def stats(self) -> BusStats:
        return {"frames_sent": self.frames_sent, "frames_received": self.frames_received,
                "frames_other": self.frames_other, "malformed": self.malformed,
                "late_tpdos": self.late_tpdos, "duplicate_tpdos": self.duplicate_tpdos,
                "echo_windows": self.echo_windows,
                "send_errors": self.send_errors, "frames_dropped": self.frames_dropped,
                "bits_sent": self.bits_sent, "bits_received": self.bits_received,
                "foreign_own_id_frames": self.foreign_own_id_frames,
                "other_ids": {f"0x{k:03X}": v for k, v in sorted(self.other_ids.items())[:64]},
                "last_error": self.last_error}


def _socketcand_socket(bus: can.BusABC) -> socket.socket | None:
    """The TCP socket of python-can's socketcand client (a name-mangled private attribute:
    the client has no public way to tell a closed connection from a quiet bus)."""
    s = getattr(bus, "_SocketCanDaemonBus__socket", None)
    return s if isinstance(s, socket.socket) else None
