"""The link to a kernel CAN channel (vcan0, can0) through python-can's ``socketcan``.

With it the hub's in-process nodes sit on the kernel's bus like any other node: the lab
PC's SocketCAN, or a vcan in a VM (tools/vcan-uml). python-can is imported only here.
"""

from __future__ import annotations

import logging
import selectors
import socket
import time
from typing import Any

from .hub import DEFAULT_CHANNEL, BusError, Frame, Hub
from .reactor import Timer

__all__ = ["SocketCanLink", "socketcan_available"]

log = logging.getLogger("firmware_sim.kernel")

_now = time.perf_counter
_wall = time.time


def socketcan_available(channel: str = DEFAULT_CHANNEL) -> tuple[bool, str]:
    """Whether the kernel has CAN and ``channel`` can be opened: ``(ok, reason)``."""
    if not hasattr(socket, "AF_CAN") or not hasattr(socket, "CAN_RAW"):
        return False, "this Python has no AF_CAN (not Linux?)"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return False, ("the kernel has no CAN support "
                       f"(socket(AF_CAN): {exc.strerror or exc})")
    try:
        s.bind((channel,))
    except OSError as exc:
        return False, f"cannot open CAN interface {channel!r}: {exc.strerror or exc}"
    finally:
        s.close()
    return True, f"{channel} is available"


class SocketCanLink:
    """A :class:`~.hub.Port`: the hub's frames to a kernel CAN channel and back.

    ``bus``: an already open python-can bus instead (tests use ``interface="virtual"``);
    one without a file descriptor is polled every :data:`POLL_S`."""

    POLL_S = 0.0005

    def __init__(self, hub: Hub, channel: str, bus: Any = None):
        import can  # deferred: the hub alone does not need python-can

        if bus is None:
            ok, why = socketcan_available(channel)
            if not ok:
                raise BusError(f"interface socketcan: {why}")
            bus = can.Bus(interface="socketcan", channel=channel,
                          receive_own_messages=False)
        self.hub = hub
        self.channel = channel
        self.bus = bus
        self._can = can
        self.n_rx = 0
        self.n_tx = 0
        self.n_tx_errors = 0
        self._poll: Timer | None = None
        self._fd: int | None = None
        try:
            self._fd = bus.fileno()
        except (NotImplementedError, AttributeError, OSError):
            self._fd = None
        hub.add_port(self)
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

    # ------------------------------------------------------------------ the Port
    def deliver(self, f: Frame, src: object) -> None:
        if src is not self:
            self.transmit(f)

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

    # Every frame goes out in transmit(): nothing is ever queued here.
    def flush(self) -> None:
        pass

    def flush_listeners(self, managed: bool) -> None:
        pass

    def flush_all(self, drain_s: float) -> None:
        pass

    def stats(self) -> dict[str, Any]:
        return {}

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
