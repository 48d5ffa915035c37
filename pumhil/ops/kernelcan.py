"""A bus that cannot be opened: one diagnosis, one message, one fix, one exit code (4) for
every command.

``pumhil check`` reports it as an error of its ``kernel CAN`` or ``bus`` check (exit 4),
``pumhil run`` and ``accept`` when the configured bus cannot be opened (:class:`BusUnavailable`,
exit 4 as well: the bus cannot be had). All take their texts from here: a kernel without CAN
(:func:`kernel_can_problem`, :data:`KERNEL_CAN_FIX`), nothing listening at a socketcand
address (:data:`SOCKETCAND_FIX`), any other backend's refusal (:func:`open_fix`).
"""

from __future__ import annotations

import socket

from pumhil.config.schema import ConfigError
from pumhil.exitcodes import EXIT_BUS_FAILURE

__all__ = ["KERNEL_CAN_FIX", "SOCKETCAND_FIX", "kernel_can_problem", "BusUnavailable",
           "bringup_fix", "open_fix"]

#: What to do on a kernel without CAN (a container, a cloud VM, WSL without the modules).
KERNEL_CAN_FIX = ("sudo modprobe can && sudo modprobe can_raw; a kernel without CAN (a container, "
                  "a cloud VM) reaches no adapter: for vcan0, run the command in a user-mode Linux "
                  "guest that has kernel CAN (tools/vcan-uml pumhil ...), or use the simulated "
                  "drives on their userspace bus (--sim)")


#: Nothing listens at the socketcand address.
SOCKETCAND_FIX = ("start the simulator (`pumhil sim` or `pumhil check --sim`) or fix "
                  "--bus-kwargs host=... port=...")


def bringup_fix(channel: str, bitrate: int) -> str:
    """The commands that bring a SocketCAN channel up at ``bitrate``."""
    return (f"sudo ip link set {channel} down; sudo ip link set {channel} type can bitrate "
            f"{bitrate} && sudo ip link set {channel} txqueuelen 1000 && "
            f"sudo ip link set up {channel}")


def open_fix(interface: str | None, channel: str | None, bitrate: int) -> str:
    """What to do when the backend refused to open the bus."""
    if interface == "socketcan" and channel:
        return bringup_fix(channel, bitrate)
    return "check the adapter, its driver and the bus flags (-i, -c, -b, --bus-kwargs)"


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
