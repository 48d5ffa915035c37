"""The live dashboard of ``pumhil run`` on a terminal (rich), in a process of its own.

Why a process: one rich render of the tables takes a few milliseconds and rich's refresh
machinery would hold the GIL; the 1 kHz loop has its own process, and the dashboard must not
share the parent's either (the parent writes the CSV). The dashboard never talks to the loop
except to stop it:

* **in**: the loop's snapshot ring (~15 Hz, :class:`pumhil.rt.snapshot.SnapshotReader`; the
  loop never waits for it: a full ring drops the snapshot), and the tail of the run folder's
  ``records.csv`` that the parent flushes every 100 ms (every cycle: exact running RMS / max,
  lateness percentiles, the controller's adaptive estimates ``tel_theta_*`` - or, for a
  controller without any (PID, SMC-ESO, a plugin), its other telemetry ``tel_*``);
* **out**: the terminal (alternate screen while it runs, the final frame and a final state
  line printed on the normal screen at the end);
* **stop**: ``q`` (or Ctrl-C) sends SIGINT to the loop process: the loop's own stop path
  (zero command and disable controlword in the same cycle, then NMT stop). It never kills.
  The key goes to a value shared with ``pumhil run``, which names it in the stop's text.

Not a terminal (a pipe, CI, ``--no-dashboard``): no dashboard; ``pumhil run`` prints its one
plain progress line per second instead (``pumhil/ops/run.py``): exactly one of the two runs.

The modules:

========== ===========================================================================
state      :class:`DashSpec` (what the process needs) and :class:`DashState` (aggregates
           snapshots and record rows; pure)
feeds      the inputs: :class:`RecordsTail` (the CSV's new lines) and the snapshot ring
panels     :func:`render` (a rich renderable of the state, one function per panel),
           :func:`sparkline`, :func:`final_line`
ending     how the run ended, from metrics.json's keys: the stop in a few words, each drive's
           final state, the stall hint (also ``pumhil run``'s last line)
process    the dashboard process: its main loop, stop requests, pacing
terminal   keys in cbreak mode, the foreground check, the terminal's mode saved and restored
handle     ``pumhil run``'s side: :func:`wanted`, :func:`spec_for`, :class:`Dashboard`,
           :func:`maybe_start`
========== ===========================================================================
"""

from __future__ import annotations

from pumhil.ops.dashboard.feeds import RecordsTail
from pumhil.ops.dashboard.handle import Dashboard, maybe_start, spec_for, wanted
from pumhil.ops.dashboard.panels import SPARK, final_line, render, sparkline
from pumhil.ops.dashboard.state import DashSpec, DashState

__all__ = ["DashSpec", "DashState", "RecordsTail", "render", "sparkline", "Dashboard",
           "maybe_start", "wanted", "spec_for", "final_line", "SPARK"]
