"""The stop signals and the output of one ``pumhil run``: from its first line to its last, a
signal or a failed write is a reason to stop safely, never an exception in the middle of the
stop sequence."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
from collections.abc import Iterator
from typing import Any

from pumhil.rt.drives import first_line
from pumhil.rt.osrt import STOP_SIGNALS as _STOP_SIGNALS
from pumhil.rt.parentlink import ParentLink, encode_request
from pumhil.rt.safety import Reason

__all__ = ["STOP_SIGNALS", "Interrupted", "StopSignals", "Output", "os_error_text"]


#: The signals that stop a run safely, from the start of ``pumhil run`` to its last line;
#: pumhil's helper threads block them (osrt.start_without_stop_signals).
STOP_SIGNALS = _STOP_SIGNALS
class Interrupted(Exception):
    """A stop signal while the inputs were being validated: nothing was started."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopSignals:
    """The stop signals' handlers of one ``pumhil run``. Until :meth:`arm` a signal raises
    :class:`Interrupted` (validation only, nothing to stop). Armed, a signal is recorded and
    passed to the loop through the parent link: a handler that raised could break off the
    stop sequence itself."""

    def __init__(self) -> None:
        self.received: list[int] = []
        self._link: ParentLink | None = None
        self._armed = False
        self._prev: dict[int, Any] = {}
        self._wake_r = self._wake_w = -1
        self._prev_wake = -1

    def install(self) -> StopSignals:
        for sig in STOP_SIGNALS:
            self._prev[sig] = signal.signal(sig, self._on_signal)
        # Python runs a handler in the main thread only; a signal the kernel hands to another
        # thread (the trace logger's, say) would wait for the main thread's next wake-up. The
        # wake-up fd makes that immediate: the supervision waits on it (:attr:`wakeup_fd`).
        self._wake_r, self._wake_w = os.pipe2(os.O_NONBLOCK | os.O_CLOEXEC)
        self._prev_wake = signal.set_wakeup_fd(self._wake_w, warn_on_full_buffer=False)
        return self

    @property
    def wakeup_fd(self) -> int:
        return self._wake_r

    def drain_wakeup(self) -> None:
        try:
            while os.read(self._wake_r, 64):
                pass
        except OSError:
            pass

    def restore(self) -> None:
        for sig, handler in self._prev.items():
            signal.signal(sig, handler)
        self._prev.clear()
        if self._wake_w >= 0:
            signal.set_wakeup_fd(self._prev_wake)
            os.close(self._wake_r)
            os.close(self._wake_w)
            self._wake_r = self._wake_w = -1

    def arm(self) -> None:
        self._armed = True

    @contextlib.contextmanager
    def spawning(self) -> Iterator[None]:
        """Around the start of a child process: the stop signals blocked in this thread,
        which the child inherits across exec, so that a Ctrl-C to the terminal's group
        stays pending in it until it has installed its own handlers (rt/loop.py
        process_main) instead of killing its interpreter's start-up with a traceback. Here
        they are never ignored: a signal that another thread takes (numpy's OpenBLAS starts
        some) still reaches this run's handler."""
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
        try:
            yield
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)

    def attach(self, link: ParentLink) -> None:
        """From now on signals reach the loop; one received before is passed on at once."""
        self._link = link
        if self.received:
            link.request_stop(encode_request(Reason.OPERATOR, self.received[0]))

    def _on_signal(self, signum: int, frame: Any) -> None:
        self.received.append(signum)
        if not self._armed:
            raise Interrupted(signum)
        if self._link is not None:
            self._link.request_stop(encode_request(Reason.OPERATOR, signum))


class Output:
    """The run's lines on stdout and stderr. A failed write to stdout (a closed pipe, a full
    disk, a hung-up terminal) must not raise into the run: it is recorded in :attr:`failed`
    and the run stops safely; stdout then goes to /dev/null so that the interpreter's last
    flush cannot fail either."""

    def __init__(self, quiet: bool = False):
        self.quiet = quiet
        self.failed: str | None = None

    def say(self, msg: str) -> None:
        if self.quiet or self.failed:
            return
        try:
            print(msg, flush=True)
        except (OSError, ValueError) as exc:
            self.failed = f"stdout: {os_error_text(exc)}"
            _silence(sys.stdout)

    @staticmethod
    def warn(msg: str) -> None:
        try:
            print(f"pumhil: {msg}", file=sys.stderr, flush=True)
        except (OSError, ValueError):
            _silence(sys.stderr)


def os_error_text(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        return f"{exc.strerror} (errno {exc.errno})"
    return first_line(exc)


def _silence(stream: Any) -> None:
    try:
        fd = os.open(os.devnull, os.O_WRONLY)
        os.dup2(fd, stream.fileno())
        os.close(fd)
    except (OSError, ValueError, AttributeError):
        pass
