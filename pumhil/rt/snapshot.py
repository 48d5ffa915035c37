"""The loop's snapshot hook: a small state vector published ~15 Hz for a dashboard.

The loop pushes one row of :data:`FIELDS` every ``1 / loop.snapshot_hz`` seconds of run time
into a :class:`pumhil.rt.ring.ShmRing` (a few rows deep). It never waits: if no one has read the
previous snapshots and the ring is full, the new one is dropped. A consumer in any process
attaches by name and reads the newest row::

    reader = SnapshotReader(name)       # the name is in the run folder's snapshot.json
    snap = reader.latest()              # dict of FIELDS, or None if nothing new
    reader.close()

``pumhil run`` prints its one-line-per-second progress from the same ring; a rich dashboard
(another process) can read it instead.
"""

from __future__ import annotations

from pumhil.rt.ring import ShmRing

__all__ = ["FIELDS", "PHASES", "SnapshotReader", "SNAPSHOT_ROWS"]

#: Phase codes, shared with the records' ``phase`` column.
PHASES = ("enable", "lead_in", "experiment", "ramp_down", "disable", "stopping")

FIELDS = (
    "cycle",            # cycles since the loop started
    "phase",            # index into PHASES
    "t_s",              # experiment time (NaN outside the experiment and the ramp-down)
    "pos_x_mm", "pos_y_mm",
    "ref_x_mm", "ref_y_mm",
    "err_x_um", "err_y_um",
    "u_x_v", "u_y_v",
    "lateness_us",      # of the latest cycle
    "lateness_max_us",  # worst since the previous snapshot
    "host_max_us",      # worst last-TPDO-to-RPDOs-sent since the previous snapshot
    "overruns",         # since the start
    "records_dropped",  # loop -> recorder ring
    "missing_samples",  # cycles with a missing TPDO, since the start
    "safety",           # pumhil.rt.safety.Reason code (0: running)
    "status_x", "status_y",
    "nmt_x", "nmt_y",   # the NMT state of each drive's latest heartbeat (-1: none yet)
    "frames_sent", "frames_received",  # the loop's bus counters since the start
    "bus_load",         # measured over the latest load window (fraction; NaN before the first)
    "t_start_ns",       # the loop's start (time.monotonic_ns): metrics.json's wall_s counts from it
)

SNAPSHOT_ROWS = 8


class SnapshotReader:
    def __init__(self, name: str):
        self.ring = ShmRing.attach(name)
        if self.ring.width != len(FIELDS):
            raise ValueError(f"snapshot ring {name} has {self.ring.width} fields, "
                             f"expected {len(FIELDS)}")

    def latest(self) -> dict[str, float] | None:
        row = self.ring.latest()
        if row is None:
            return None
        return dict(zip(FIELDS, row.tolist()))

    @property
    def dropped(self) -> int:
        return self.ring.dropped

    def close(self) -> None:
        self.ring.close()
