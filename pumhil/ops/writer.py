"""The CSV writer of one run (:class:`pumhil.ops.recorder.Recorder`) in a process of its own.

Formatting a row costs tens of µs of Python, a large share of a CPU at lockstep's speed. In
``pumhil run``'s own process that work held the interpreter lock against the parent's beat
thread (:class:`pumhil.rt.parentlink.Beater`): on a loaded machine the loop saw its parent
silent for seconds and stopped the run as ``parent_lost``. Here it only competes for a CPU.

The writer runs in a session of its own with the stop signals ignored (a Ctrl-C or Ctrl-Z
for the terminal's group must not cut the records short); it writes until the parent says
the loop has ended, and if the parent dies first, until the loop has closed the ring.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

from pumhil.ops.recorder import Recorder, RunningMetrics
from pumhil.rt.osrt import STOP_SIGNALS

__all__ = ["RecordWriter", "WriterFailed"]

#: Rows formatted per batch: the writer looks for the stop message between batches.
_BATCH_ROWS = 4096
#: With the parent gone, how long the writer waits for a row before it gives up on the loop.
_ORPHAN_IDLE_S = 5.0


class WriterFailed(RuntimeError):
    """The writer could not write (its message names the file and the OS error)."""


class RecordWriter:
    """Start with :meth:`start` and :meth:`wait_ready` (records.csv and its legend exist, or
    :class:`WriterFailed`), watch with :meth:`check`, end with :meth:`close`. ``ring`` is
    the record ring (the loop pushes, this writer's process pops)."""

    def __init__(self, path: Path, columns: tuple[str, ...], ring: Any,
                 flush_interval_s: float, evaluation_start_s: float,
                 evaluation_end_s: float | None):
        ctx = mp.get_context("spawn")
        self.path = Path(path)
        self.ring = ring
        # a pipe, not an Event: an Event's semaphore would start multiprocessing's resource
        # tracker here, outside StopSignals.spawning, where a SIGHUP to the group kills it
        self._conn, child = ctx.Pipe(duplex=True)
        self._child: Connection[Any, Any] | None = child
        self.proc = ctx.Process(
            target=_main, name="pumhil-records",
            args=(self.path, columns, ring.name, flush_interval_s, evaluation_start_s,
                  evaluation_end_s, child))
        self.error: str | None = None
        self.written = 0
        self.running: RunningMetrics | None = None
        self._done = False

    def start(self) -> RecordWriter:
        self.proc.start()
        if self._child is not None:
            self._child.close()
            self._child = None
        return self

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        """Until records.csv and its legend exist; raises :class:`WriterFailed`."""
        end = time.monotonic() + timeout_s
        while not self._receive(0.05) and self.error is None:
            if self.proc.exitcode is not None:
                self.error = (f"the CSV writer for {self.path} ended (exit "
                              f"{self.proc.exitcode}) before it started")
            elif time.monotonic() > end:
                self.error = (f"the CSV writer for {self.path} did not start within "
                              f"{timeout_s:g} s")
        if self.error is not None:
            self._end_process()
            raise WriterFailed(self.error)

    @property
    def dropped(self) -> int:
        """Rows the loop could not push (a full ring): counted in the ring itself."""
        return int(self.ring.dropped)

    def check(self) -> str | None:
        """The writer's error once it has failed; None while it works."""
        if self.error is None and not self._done:
            self._receive(0.0)
            if self.error is None and not self._done and self.proc.exitcode is not None:
                self.error = (f"the CSV writer for {self.path} ended "
                              f"(exit {self.proc.exitcode}) before the run")
        return self.error

    def close(self, timeout_s: float = 60.0) -> None:
        """Write what is left in the ring and end; raises :class:`WriterFailed`."""
        try:
            self._conn.send(("stop",))
        except OSError:
            pass  # the writer is gone: check() below says why
        end = time.monotonic() + timeout_s
        while not self._done and self.error is None and time.monotonic() < end:
            if not self._receive(min(0.5, max(0.0, end - time.monotonic()))):
                if self.proc.exitcode is not None:
                    self.check()
                    break
        self._end_process()
        if self.error is None and not self._done:
            self.error = f"the CSV writer for {self.path} did not finish within {timeout_s:g} s"
        if self.error is not None:
            raise WriterFailed(self.error)

    def _receive(self, timeout_s: float) -> bool:
        """One message from the writer, if one comes within ``timeout_s``."""
        try:
            if not self._conn.poll(timeout_s):
                return False
            kind, *payload = self._conn.recv()
        except (EOFError, OSError):
            return False
        if kind == "error":
            self.error, self.written, self.running = payload
        elif kind == "done":
            self.written, self.running = payload
            self._done = True
        return True

    def _end_process(self) -> None:
        self.proc.join(5.0)
        if self.proc.exitcode is None:
            self.proc.kill()
            self.proc.join(2.0)
        self._conn.close()


def _main(path: Path, columns: tuple[str, ...], ring_name: str, flush_interval_s: float,
          evaluation_start_s: float, evaluation_end_s: float | None,
          conn: Connection[Any, Any]) -> None:
    from pumhil.ops.run.signals import os_error_text
    from pumhil.rt.ring import ShmRing

    for sig in STOP_SIGNALS:  # (inherited blocked from StopSignals.spawning)
        signal.signal(sig, signal.SIG_IGN)
    try:
        os.setsid()  # Ctrl-Z for the terminal's group does not stop the records
    except OSError:
        pass
    parent = os.getppid()
    ring = ShmRing.attach(ring_name)
    rec: Recorder | None = None
    try:
        rec = Recorder(path, columns, ring, flush_interval_s,
                       RunningMetrics(columns, evaluation_start_s, evaluation_end_s))
        conn.send(("ready",))
        _drain(rec, ring, conn, parent)
        rec.close()
        conn.send(("done", rec.written, rec.running))
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which stops the run
        # what was written until then still makes the run's metrics
        conn.send(("error", f"cannot write {path}: {os_error_text(exc)}",
                   rec.written if rec else 0, rec.running if rec else None))
    finally:
        ring.close()
        conn.close()


def _drain(rec: Recorder, ring: Any, conn: Connection[Any, Any], parent: int) -> None:
    """Until the parent says stop (the loop has ended), then until the ring is empty."""
    idle_since = time.monotonic()
    stop = False
    while True:
        n = rec.poll(_BATCH_ROWS)
        if n:
            idle_since = time.monotonic()
            continue
        if stop:
            return
        if os.getppid() != parent and (ring.closed or
                                       time.monotonic() - idle_since > _ORPHAN_IDLE_S):
            return
        try:
            stop = conn.poll(0.02)  # the one message the parent sends: stop
        except (EOFError, OSError):
            stop = True
