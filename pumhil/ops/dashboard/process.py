"""The dashboard process: it reads the loop's snapshots and the CSV's tail, renders at
``refresh_hz`` in the alternate screen, and turns ``q`` or Ctrl-C into a stop request to the
loop. It never talks to the loop otherwise, and never kills it."""

from __future__ import annotations

import os
import signal
import sys
import time
from multiprocessing.connection import Connection
from pathlib import Path
from types import FrameType
from typing import Any

from pumhil.ops.dashboard.ending import stall_hint
from pumhil.ops.dashboard.feeds import RecordsTail, SnapshotFeed, poll_inputs, take_records
from pumhil.ops.dashboard.panels import final_line, final_style, render
from pumhil.ops.dashboard.state import DashSpec, DashState
from pumhil.ops.dashboard.terminal import Keys
from pumhil.rt.osrt import set_parent_death_signal

__all__ = ["main", "STOP_KEYS"]

#: What can stop a run from the dashboard; the shared stop key is the index + 1 (0: none).
STOP_KEYS = ("q", "Ctrl-C")


def main(spec: DashSpec, conn: Connection, stop_key: Any = None) -> None:
    """Entry of the dashboard process; ``conn`` brings the run's end (:meth:`Dashboard.finish`),
    ``stop_key`` (shared with pumhil run) takes the key that stopped the run."""
    _step_aside(spec.loop_cpu)
    state = DashState(spec)
    stops = _Stops(state, spec.loop_pid, stop_key)
    keys = Keys()
    snapshots = SnapshotFeed(spec.snapshot_ring)
    tail = RecordsTail(Path(spec.run_dir) / "records.csv")
    console = _console()
    try:
        _refresh_until_the_end(state, stops, keys, snapshots, tail, conn, console)
        # back on the normal screen: leave the last frame and the final state line there
        if state.final is not None:
            console.print(render(state))
            console.print(final_line(state.final, spec), style=final_style(state.final),
                          highlight=False)
            hint = stall_hint(state.final)
            if hint:
                console.print(f"hint: {hint}", style="yellow", highlight=False)
    finally:
        keys.close()
        tail.close()
        snapshots.close()


def _step_aside(loop_cpu: int | None) -> None:
    """Out of the loop's way: nice 10, off the loop's CPU (``loop_cpu``, else the last), and
    never outliving ``pumhil run``."""
    try:
        os.nice(10)
    except OSError:
        pass
    try:
        cpus = sorted(os.sched_getaffinity(0))
        cpu = loop_cpu if loop_cpu is not None else cpus[-1]
        others = {c for c in cpus if c != cpu}
        if others:
            os.sched_setaffinity(0, others)
    except (OSError, AttributeError):
        pass
    set_parent_death_signal(signal.SIGTERM)


class _Stops:
    """``q`` and Ctrl-C ask the loop to stop (SIGINT to it: its own safe stop path); SIGTERM
    (``pumhil run`` gave up waiting for the final frame) ends the dashboard. The first stop's
    key goes to ``stop_key`` before the signal: the loop's stop text can only name SIGINT, and
    pumhil run names the key from it (:meth:`Dashboard.stop_text`)."""

    def __init__(self, state: DashState, loop_pid: int, stop_key: Any = None):
        self.state = state
        self.loop_pid = loop_pid
        self.stop_key = stop_key
        self.quit = False
        signal.signal(signal.SIGINT, self._on_sigint)
        signal.signal(signal.SIGTERM, self._on_sigterm)

    def request(self, why: str) -> None:
        if self.state.stop_requested is None:
            self.state.stop_requested = why
            if self.stop_key is not None:
                self.stop_key.value = STOP_KEYS.index(why) + 1
        try:
            os.kill(self.loop_pid, signal.SIGINT)
        except ProcessLookupError:
            pass

    def on_keys(self, keys: bytes) -> None:
        if b"q" in keys or b"Q" in keys:
            self.request("q")
        if b"\x03" in keys:
            self.request("Ctrl-C")

    def _on_sigint(self, signum: int, frame: FrameType | None) -> None:
        # Ctrl-C reached the whole foreground group (the loop too); make sure the loop got it
        self.request("Ctrl-C")

    def _on_sigterm(self, signum: int, frame: FrameType | None) -> None:
        self.quit = True


def _console() -> Any:
    from rich.console import Console

    # COLUMNS/LINES are a snapshot from whoever exported them (a shell, at its start): rich
    # prefers them to the terminal's real size, which would also freeze the size on a resize
    environ = {k: v for k, v in os.environ.items() if k not in ("COLUMNS", "LINES")}
    return Console(file=sys.__stdout__, force_terminal=True, _environ=environ)


def _refresh_until_the_end(state: DashState, stops: _Stops, keys: Keys, snapshots: SnapshotFeed,
                           tail: RecordsTail, conn: Connection, console: Any) -> None:
    """Poll, render, pace; until the run's end arrives (then its last records and a final
    frame) or SIGTERM."""
    from rich.live import Live

    period = 1.0 / state.spec.refresh_hz
    with Live(render(state), console=console, screen=True, auto_refresh=False,
              redirect_stdout=False, redirect_stderr=False, transient=False) as live:
        next_t = time.monotonic()
        while not stops.quit:
            poll_inputs(state, snapshots, tail, time.monotonic())
            stops.on_keys(keys.read())
            if conn.poll(0):
                state.final = _the_end(conn)
                take_records(state, tail)
                live.update(render(state), refresh=True)
                return
            live.update(render(state), refresh=True)
            next_t = _pace(next_t + period)


def _the_end(conn: Connection) -> dict[str, Any]:
    """How the run ended, as ``pumhil run`` sent it (or that it went away)."""
    try:
        msg: dict[str, Any] = conn.recv()
        return msg
    except (EOFError, OSError):
        return {"status": "fault", "stop_reason": "pumhil run went away"}


def _pace(next_t: float) -> float:
    """Sleep until ``next_t``; late, start again from now (no burst of catch-up frames)."""
    delay = next_t - time.monotonic()
    if delay < 0:
        next_t = time.monotonic()
        delay = 0.0
    time.sleep(delay)
    return next_t
