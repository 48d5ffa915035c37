"""The phases of a run, in order. Shared by the loop, the records, the snapshots and compare."""

from __future__ import annotations

import enum

__all__ = ["Phase", "PHASE_LABELS"]


class Phase(enum.IntEnum):
    """The value is what records.csv's ``phase`` column and the snapshot carry."""

    ENABLE = 0      # CiA 402 enable sequence, 0 V
    LEAD_IN = 1     # minimum-jerk move to the trajectory's start, controller running
    EXPERIMENT = 2
    RAMP_DOWN = 3   # commands ramped to 0 V after the experiment
    DISABLE = 4     # the normal end: 0 V + disable until the drives report disabled
    STOPPING = 5    # a trip or a stop request: the same, from any phase

    @property
    def label(self) -> str:
        return self.name.lower()

    @property
    def controlled(self) -> bool:
        """The controller runs (lead-in, experiment, ramp-down)."""
        return Phase.LEAD_IN <= self <= Phase.RAMP_DOWN

    @property
    def ending(self) -> bool:
        """0 V with the disable controlword (disable, stopping)."""
        return self >= Phase.DISABLE


PHASE_LABELS = tuple(p.label for p in Phase)
