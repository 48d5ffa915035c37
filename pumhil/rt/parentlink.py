"""The link between ``pumhil run`` (the parent) and its loop process, in shared memory.

Signals alone cannot carry a stop request reliably: one that arrives before the loop process
has installed its handlers is lost, and a parent that fails or is stopped (Ctrl-Z, SIGSTOP, a
blocked write) sends nothing at all. So the parent also writes two words the loop reads every
cycle: a stop request (a :class:`pumhil.rt.safety.Reason` code, latched) and its own heartbeat
(monotonic ns). The loop stops the drives on a request, on a parent whose heartbeat is older
than ``safety.parent_timeout_s``, and on a parent that is gone (``getppid`` changed). A third
word is the go: the loop process starts while the parent still readies the recording, and
opens the bus only once the parent says go (:func:`await_go`).

Aligned 8-byte stores and loads are single instructions on x86-64: no lock is needed for
words with one writer each.
"""

from __future__ import annotations

import os
import time
from multiprocessing.sharedctypes import RawArray
from typing import Any

from pumhil.rt.osrt import start_without_stop_signals
from pumhil.rt.safety import Reason

__all__ = ["ParentLink", "StopWatch", "Beater", "await_go", "encode_request"]

_STOP, _BEAT, _GO = 0, 1, 2


class ParentLink:
    """Created by the parent (:meth:`create`), passed to the spawned loop process."""

    def __init__(self, words: Any, parent_pid: int):
        self._w = words
        self.parent_pid = parent_pid

    @classmethod
    def create(cls, ctx: Any) -> ParentLink:
        words = ctx.RawArray("q", 3) if ctx is not None else RawArray("q", 3)
        link = cls(words, os.getpid())
        link.beat()
        return link

    # ---------------------------------------------------------------- the parent's side
    def beat(self) -> None:
        self._w[_BEAT] = time.monotonic_ns()

    def go(self) -> None:
        """The recording is ready: the loop may open the bus."""
        self._w[_GO] = 1

    def request_stop(self, reason_code: int) -> None:
        """Latch the first request (a later one does not change the recorded reason)."""
        if self._w[_STOP] == 0:
            self._w[_STOP] = int(reason_code)

    # ---------------------------------------------------------------- the loop's side
    @property
    def go_given(self) -> bool:
        return bool(self._w[_GO])

    @property
    def stop_requested(self) -> int:
        return int(self._w[_STOP])

    def beat_age_ns(self, now_ns: int) -> int:
        return now_ns - int(self._w[_BEAT])

    def parent_alive(self) -> bool:
        return os.getppid() == self.parent_pid

    def __getstate__(self) -> dict[str, Any]:
        return {"w": self._w, "pid": self.parent_pid}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self._w, self.parent_pid = state["w"], state["pid"]


def encode_request(reason_code: int, signum: int = 0) -> int:
    """The stop word: the reason, and the signal that caused it (0: none)."""
    return int(reason_code) << 8 | (int(signum) & 0xFF)


class StopWatch:
    """Everything outside the control path that stops the loop, checked once per cycle: its
    own signals (``stop_flag[0]``: the signal's name), the parent's request, a parent that is
    gone or silent. Returns the first cause as ``(reason code, text)``."""

    #: getppid() is a system call: asked every this many checks (a few periods).
    PPID_EVERY = 8

    def __init__(self, stop_flag: list[str | None], link: ParentLink | None, timeout_s: float):
        self.stop_flag = stop_flag
        self.link = link
        self.timeout_ns = int(timeout_s * 1e9)
        self._n = 0

    def cause(self, now_ns: int, silence_ns: int | None = None) -> tuple[int, str] | None:
        """``silence_ns``: how long the parent may be silent (default: the timeout)."""
        if self.stop_flag[0]:
            return int(Reason.OPERATOR), f"operator stop ({self.stop_flag[0]})"
        link = self.link
        if link is None:
            return None
        word = link.stop_requested
        if word:
            return _requested(word)
        self._n += 1
        if self._n >= self.PPID_EVERY:
            self._n = 0
            if not link.parent_alive():
                return int(Reason.PARENT_LOST), "pumhil run (the parent process) is gone"
        age = link.beat_age_ns(now_ns)
        if age > (self.timeout_ns if silence_ns is None else silence_ns):
            return int(Reason.PARENT_LOST), (f"pumhil run (the parent process) silent for "
                                             f"{age / 1e6:.0f} ms (safety.parent_timeout_s "
                                             f"{self.timeout_ns / 1e9:g} s): stopped, hung or "
                                             f"overloaded")
        return None


    def parent_ok(self, now_ns: int) -> bool:
        """The parent is there and beating (always, without a link): it drains the rings."""
        link = self.link
        return link is None or (link.parent_alive()
                                and link.beat_age_ns(now_ns) <= self.timeout_ns)


#: Before the go the parent may be silent this long (at least its timeout): nothing is on the
#: bus yet, and a loaded machine can keep the parent's beat thread from the interpreter lock
#: while its main thread, niced, starts the writer and the simulator (CI under two CPU hogs:
#: "parent_lost ... before the bus was opened" after 0.25 s).
GO_SILENCE_S = 5.0


def await_go(watch: StopWatch, poll_s: float = 0.002) -> tuple[int, str] | None:
    """In the loop process, before the bus is opened: wait for the parent's go. Returns the
    cause if a stop (a signal, the parent's request, a parent gone, or silent for
    :data:`GO_SILENCE_S`) came first."""
    silence_ns = max(watch.timeout_ns, int(GO_SILENCE_S * 1e9))
    while True:
        cause = watch.cause(time.monotonic_ns(), silence_ns)
        if cause is not None or watch.link is None or watch.link.go_given:
            return cause
        time.sleep(poll_s)


def _requested(word: int) -> tuple[int, str]:
    import signal

    code, signum = word >> 8, word & 0xFF
    try:
        reason = Reason(code)
    except ValueError:
        reason = Reason.INTERNAL_ERROR
    if reason is Reason.OPERATOR:
        name = signal.Signals(signum).name if signum else "stop request"
        return int(reason), f"operator stop ({name})"
    return int(reason), "stop requested by pumhil run (see its error in the run folder)"


class Beater:
    """The parent's heartbeat, from a thread of its own (SCHED_FIFO priority 1 where
    permitted): a loaded machine can starve the niced main thread for longer than the loop's
    ``parent_timeout_s``, and that must not stop a run. It beats only while the main thread
    shows progress (:meth:`progress`) within ``stall_s``, so a parent whose supervision hangs
    still goes silent, and a stopped or dead one at once."""

    def __init__(self, link: ParentLink, period_s: float = 0.01, stall_s: float = 5.0,
                 wakeup_fd: int = -1, stop_code: int = 0):
        import threading

        self.link = link
        self.period_s = period_s
        # The signal wake-up fd (signal.set_wakeup_fd): the C-level handler writes the
        # signal's number there at once, whichever thread took it. Python runs the handler
        # itself only in the main thread, which a loaded machine can keep waiting for the
        # niced parent's turn; this thread runs first and passes the stop on.
        self.wakeup_fd = wakeup_fd
        self.stop_code = stop_code
        self.stall_ns = int(stall_s * 1e9)
        self._last = time.monotonic_ns()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="pumhil-parent-beat", daemon=True)

    def start(self) -> Beater:
        start_without_stop_signals(self._thread)  # it reads them from the wake-up fd
        return self

    def progress(self) -> None:
        self._last = time.monotonic_ns()
        self.link.beat()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(1.0)

    def _run(self) -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except (OSError, AttributeError):
            pass  # not permitted: a normal thread, still not behind the main thread's work
        import select

        fds = [self.wakeup_fd] if self.wakeup_fd >= 0 else []
        while not self._stop.is_set():
            ready = select.select(fds, [], [], self.period_s)[0] if fds else self._sleep()
            if ready:
                self._pass_on_signals()
            if time.monotonic_ns() - self._last < self.stall_ns:
                self.link.beat()

    def _sleep(self) -> list[int]:
        self._stop.wait(self.period_s)
        return []

    def _pass_on_signals(self) -> None:
        try:
            data = os.read(self.wakeup_fd, 64)
        except (BlockingIOError, OSError):
            return
        for signum in data:
            self.link.request_stop(encode_request(self.stop_code, signum))
