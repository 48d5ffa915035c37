"""The simulator's event loop: one thread, one selector, timers, end-of-pass hooks.

Everything in ``python -m firmware_sim`` runs on it: the hub's sockets, the drives'
timers, the stage's plant stepping. Its clock is ``time.perf_counter()``. A callback
that raises is counted in :attr:`Reactor.loop_errors` and reported
(:func:`report_error`); the loop goes on.
"""

from __future__ import annotations

import heapq
import itertools
import select
import selectors
import socket
import sys
import time
import traceback
from collections.abc import Callable
from typing import Any

__all__ = ["Reactor", "Timer", "report_error"]

#: select()'s limit: descriptors from here on need epoll.
_FD_SETSIZE = 1024

_now = time.perf_counter

#: Tracebacks printed per process; later errors are only counted (a caller that pipes
#: stderr and never reads it must not block the bus once the pipe is full).
MAX_TRACEBACKS = 10
_tracebacks_printed = 0


def report_error(what: str) -> None:
    """Print ``what`` and the current traceback to stderr, the first MAX_TRACEBACKS
    times."""
    global _tracebacks_printed
    _tracebacks_printed += 1
    if _tracebacks_printed <= MAX_TRACEBACKS:
        print(f"firmware_sim: {what}:\n{traceback.format_exc()}", file=sys.stderr,
              flush=True)
        if _tracebacks_printed == MAX_TRACEBACKS:
            print("firmware_sim: further errors are counted in the stats, not printed",
                  file=sys.stderr, flush=True)


class Timer:
    """A pending :meth:`Reactor.call_at`; :meth:`cancel` keeps it from running."""

    __slots__ = ("t", "fn", "cancelled")

    def __init__(self, t: float, fn: Callable[[], Any]):
        self.t = t
        self.fn = fn
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class Reactor:
    """A single-threaded selector loop with timers (``time.perf_counter`` clock).

    ``run()`` returns after :meth:`stop` (callable from a signal handler or another
    thread).
    """

    def __init__(self) -> None:
        # epoll (DefaultSelector): select() fails on a descriptor >= 1024. But epoll
        # rounds its timeout up to whole milliseconds, and the stage needs
        # sub-millisecond timers (its catch-up between SYNCs), so a timed wait is a
        # select() on the epoll fd alone (readable when one of its fds is), then a poll
        # of the events (_select).
        self.sel = selectors.DefaultSelector()
        fd = getattr(self.sel, "fileno", lambda: -1)()
        self._timed_fds = [fd] if 0 <= fd < _FD_SETSIZE else None
        self._timers: list[tuple[float, int, Timer]] = []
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
    def call_at(self, t: float, fn: Callable[[], Any]) -> Timer:
        h = Timer(t, fn)
        heapq.heappush(self._timers, (t, next(self._seq), h))
        return h

    def call_later(self, dt: float, fn: Callable[[], Any]) -> Timer:
        return self.call_at(_now() + dt, fn)

    def spin_window(self, t_from: float, t_to: float) -> None:
        """Busy-poll (select with timeout 0) from ``t_from`` to ``t_to``, calling
        :attr:`on_spin` on idle passes: for an event expected then (the next SYNC).

        On a VM, waking a halted CPU and running cold code costs several times the whole
        SYNC -> TPDO path; a bounded spin keeps both warm."""
        self._spin_from = t_from
        self._spin_to = t_to

    def after_events(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` at the end of every loop pass, in the order added (the hub flushes
        its writes there)."""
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
        """Serve until :meth:`stop` (or until ``perf_counter() >= until``). A stop
        requested before ``run`` (a signal during start-up) is kept: ``run`` then
        returns at once."""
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
