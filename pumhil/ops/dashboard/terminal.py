"""The terminal, both sides: the dashboard process reads the operator's keys in cbreak mode;
``pumhil run`` checks it owns the terminal before starting a dashboard, and puts the terminal
back if the dashboard died without doing so."""

from __future__ import annotations

import os
import select
import sys
import termios
import tty
from typing import Any

__all__ = ["Keys", "in_foreground", "save_tty", "restore_tty"]

#: What :func:`save_tty` keeps: the file descriptor and its termios attributes.
SavedTty = tuple[int, list[Any]]


class Keys:
    """The operator's keys, one by one and without echo (cbreak mode on ``/dev/tty``; Ctrl-C
    still raises SIGINT). No terminal: no keys, and nothing to restore."""

    def __init__(self) -> None:
        self.fd: int | None = None
        self._saved: list[Any] | None = None
        try:
            self.fd = os.open("/dev/tty", os.O_RDONLY | os.O_NONBLOCK)
            self._saved = termios.tcgetattr(self.fd)
            tty.setcbreak(self.fd)
        except (OSError, termios.error):
            if self.fd is not None:
                os.close(self.fd)
            self.fd = None

    def read(self) -> bytes:
        """The keys pressed since the last read (never waits)."""
        if self.fd is None:
            return b""
        try:
            ready, _, _ = select.select([self.fd], [], [], 0)
            return os.read(self.fd, 64) if ready else b""
        except OSError:
            return b""

    def close(self) -> None:
        """The terminal's mode as it was."""
        if self.fd is None:
            return
        try:
            if self._saved is not None:
                termios.tcsetattr(self.fd, termios.TCSADRAIN, self._saved)
        finally:
            os.close(self.fd)
            self.fd = None


def in_foreground() -> bool:
    """stdout is a terminal and this process is in its foreground process group."""
    try:
        fd = sys.stdout.fileno()
        # in a background process group (``cmd &``, under ``timeout``) every touch of the
        # terminal would stop the whole group with SIGTTOU: plain lines instead
        return os.isatty(fd) and os.tcgetpgrp(fd) == os.getpgrp()
    except (OSError, ValueError, AttributeError):
        return False


def save_tty() -> SavedTty | None:
    """stdin's terminal mode, if stdin is a terminal."""
    try:
        fd = sys.stdin.fileno()
        if os.isatty(fd):
            return fd, termios.tcgetattr(fd)
    except (OSError, ValueError, AttributeError):
        pass
    return None


def restore_tty(saved: SavedTty | None, left_screen: bool = True) -> None:
    """The terminal as it was before the dashboard (keys mode; and, if the dashboard died in
    the alternate screen, back to the normal screen with the cursor shown)."""
    if not saved:
        return
    try:
        termios.tcsetattr(saved[0], termios.TCSADRAIN, saved[1])
    except (OSError, ValueError):
        pass
    if left_screen:
        return
    out = sys.__stdout__
    try:
        if out is not None and os.isatty(out.fileno()):
            out.write("\x1b[?1049l\x1b[?25h\n")
            out.flush()
    except (OSError, ValueError, AttributeError):
        pass
