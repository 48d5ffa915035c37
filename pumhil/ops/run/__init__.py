"""``pumhil run``: one experiment at 1 kHz over the CAN bus, leaving a run folder.

``plan`` validates every input into a :class:`RunPlan` (exit 2, nothing started); ``execute``
runs it (processes, files, the safe end); ``signals`` holds the stop signals and the output.
"""

from pumhil.ops.run.execute import STOP_GRACE_S, execute
from pumhil.ops.run.plan import (
                                 RunPlan,
                                 bus_source,
                                 claim_run_folder,
                                 lockstep_latency_s,
                                 prepare,
                                 probe_bus,
                                 resolve_bus_kwargs,
                                 sim_fault_args,
)
from pumhil.ops.run.signals import STOP_SIGNALS, Interrupted, Output, StopSignals

__all__ = ["RunPlan", "prepare", "execute", "resolve_bus_kwargs", "lockstep_latency_s",
           "claim_run_folder", "bus_source", "sim_fault_args", "probe_bus", "StopSignals",
           "Interrupted", "Output", "STOP_SIGNALS", "STOP_GRACE_S"]
