"""A kernel without CAN: one diagnosis, one message, one fix, one exit code for every command.

``pumhil check`` reports it as an error of its ``kernel CAN`` check (exit 4), ``pumhil run``
(and ``accept``) when the configured SocketCAN bus cannot be opened because of it
(:class:`BusUnavailable`, exit 4 as well: the bus cannot be had, no input of the command is
wrong). Both take their text from :func:`kernel_can_problem` and :data:`KERNEL_CAN_FIX`.
"""

from __future__ import annotations

import socket

from pumhil.config.schema import ConfigError
from pumhil.exitcodes import EXIT_BUS_FAILURE

__all__ = ["KERNEL_CAN_FIX", "kernel_can_problem", "BusUnavailable"]

#: What to do on a kernel without CAN (a container, a cloud VM, WSL without the modules).
KERNEL_CAN_FIX = ("sudo modprobe can && sudo modprobe can_raw; a kernel without CAN (a container, "
                  "a cloud VM) reaches no adapter: for vcan0, run the command in a user-mode Linux "
                  "guest that has kernel CAN (tools/vcan-uml pumhil ...), or use the simulated "
                  "drives on their userspace bus (--sim)")


def kernel_can_problem() -> str | None:
    """Why this kernel has no SocketCAN (``this kernel has no CAN: ...``), or None when a
    PF_CAN raw socket opens."""
    if not hasattr(socket, "AF_CAN"):
        return "this kernel has no CAN: this Python has no socket.AF_CAN (not Linux?)"
    try:
        socket.socket(socket.PF_CAN, socket.SOCK_RAW, socket.CAN_RAW).close()
    except OSError as exc:
        return f"this kernel has no CAN: a PF_CAN raw socket does not open ({exc.strerror or exc})"
    return None


class BusUnavailable(ConfigError):
    """The bus cannot be opened on this machine (a kernel without CAN): exit 4, with the fix.

    A :class:`ConfigError` so that every caller that reports a bus that does not open (as a
    bad input) still reports this one; ``pumhil`` exits with :attr:`exit_code`."""

    exit_code = EXIT_BUS_FAILURE

    def __init__(self, source: str, key: str, message: str, fix: str):
        super().__init__(source, key, f"{message}; fix: {fix}")
        self.fix = fix
