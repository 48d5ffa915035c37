"""The operating system's real-time knobs, in one place: CPU affinity, SCHED_FIFO, memory
locking, timer slack, the parent-death signal, per-thread nice values. Each returns or warns
instead of raising: a step that is not permitted must never keep a run from starting safely.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import threading

__all__ = ["GRANT", "STOP_SIGNALS", "libc", "set_timer_slack_ns", "set_parent_death_signal",
           "pin_to", "set_fifo", "lock_memory", "setup_realtime", "set_threads",
           "start_without_stop_signals"]

#: The signals that stop a run safely (pumhil/ops/run/signals.py handles them).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT)

#: How to grant what a real-time step needs, for the warnings.
GRANT = ("run as root, or `sudo setcap cap_sys_nice,cap_ipc_lock+ep "
         "$(readlink -f $(which python3))`, or raise `ulimit -r` / `ulimit -l`")

_PR_SET_PDEATHSIG, _PR_SET_TIMERSLACK = 1, 29
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def set_timer_slack_ns(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK) for the calling thread. A normal task's sleeps end up to 50 us
    late by default (merged wake-ups); SCHED_FIFO tasks have none. Needs no privilege."""
    try:
        rc: int = libc().prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0)
        return rc == 0
    except (OSError, AttributeError):
        return False


def set_parent_death_signal(sig: int = signal.SIGTERM) -> bool:
    """If the parent dies (even by SIGKILL) this process gets ``sig``."""
    try:
        rc: int = libc().prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)
        return rc == 0
    except (OSError, AttributeError):
        return False


def pin_to(cpu: int | None) -> str | None:
    """Pin the calling thread to ``cpu`` (None: the last CPU); a warning or None."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[-1] if cpu is None else cpu})
    except (OSError, AttributeError, ValueError) as exc:
        return f"CPU affinity not set ({exc}); the loop may migrate between CPUs"
    return None


def set_fifo(priority: int) -> str | None:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as exc:
        return (f"SCHED_FIFO priority {priority} not permitted ({exc}): the loop runs at "
                f"normal priority; to grant it: {GRANT}")
    return None


def lock_memory() -> str | None:
    """mlockall(MCL_CURRENT | MCL_FUTURE): no page fault delays a cycle."""
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
        if os.geteuid() != 0 and soft != resource.RLIM_INFINITY and soft < (1 << 30):
            raise PermissionError(f"RLIMIT_MEMLOCK is {soft} bytes")
        c = libc()
        if c.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
            raise OSError(ctypes.get_errno(), os.strerror(ctypes.get_errno()))
    except (OSError, AttributeError, ImportError) as exc:
        return f"mlockall not done ({exc}): page faults may delay cycles; to grant it: {GRANT}"
    return None


def setup_realtime(priority: int, cpu: int | None, enable: bool = True,
                   fifo: bool = True) -> list[str]:
    """SCHED_FIFO at ``priority`` (unless not ``fifo``), pinned to ``cpu``, mlockall, no timer
    slack; returns a one-line warning per step that was not permitted."""
    if not enable:
        return ["real-time scheduling off (loop.realtime: false)"]
    steps = [pin_to(cpu)]
    set_timer_slack_ns(1)
    if fifo:
        steps.append(set_fifo(priority))
    steps.append(lock_memory())
    return [w for w in steps if w]


def set_threads(cpus: set[int], nice: int, pid: int | None = None) -> None:
    """CPU affinity and nice value of every thread of this process, or of process ``pid``
    (both are per thread on Linux; threads started later inherit the starting thread's)."""
    try:
        tids = os.listdir(f"/proc/{pid or 'self'}/task")
    except OSError:
        return  # the process has ended
    for tid in tids:
        try:
            os.sched_setaffinity(int(tid), cpus)
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        except OSError:
            pass  # a thread that just ended, or a nice value only root may lower again


def start_without_stop_signals(thread: threading.Thread) -> None:
    """Start a helper thread with :data:`STOP_SIGNALS` blocked in it (a thread inherits its
    starter's mask): a signal sent to the process goes to the main thread, where Python runs
    its handlers, and never interrupts a helper's system call."""
    old = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        thread.start()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)
