"""The step kinds, one class each, in the one table the script reader and the runner use.

Each kind owns its settings (``keys``), its metrics, its validation (``prepare``), its run and
its checks. A new kind is a module here and a line in :data:`KINDS`.
"""

from __future__ import annotations

from pumhil.ops.accept.kinds.base import Context, StepKind
from pumhil.ops.accept.kinds.compare import Compare
from pumhil.ops.accept.kinds.drive_fault import DriveFault
from pumhil.ops.accept.kinds.experiment import Experiment
from pumhil.ops.accept.kinds.move import Move
from pumhil.ops.accept.kinds.nodes import Nodes
from pumhil.ops.accept.kinds.soft_limit import SoftLimit
from pumhil.ops.accept.kinds.stop import Stop
from pumhil.ops.accept.metrics import Metrics

__all__ = ["KINDS", "STEP_KEYS", "STEP_METRICS", "COMMON_KEYS", "Context", "StepKind"]

#: every step kind by its name in a script, in the order the messages list them
KINDS: dict[str, type[StepKind]] = {k.kind: k for k in (Nodes, Move, Experiment, SoftLimit,
                                                         DriveFault, Stop, Compare)}
#: the settings every step takes: its name in the report, and stage overrides for it alone
COMMON_KEYS = ("name", "set")
#: each kind's settings, as a script may give them
STEP_KEYS: dict[str, tuple[str, ...]] = {n: (*COMMON_KEYS, *k.keys) for n, k in KINDS.items()}
#: each kind's metrics (thresholds: name -> (unit, what))
STEP_METRICS: dict[str, Metrics] = {n: k.metrics for n, k in KINDS.items()}
