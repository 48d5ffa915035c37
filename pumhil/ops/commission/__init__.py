"""Commissioning standard CANopen devices before a run: what to write (plan.py), writing it
by SDO with the ``canopen`` package and reading it back (sdo.py)."""

from pumhil.ops.commission.plan import CommissionError, CommissionPlan, NodePlan, build_plan
from pumhil.ops.commission.sdo import Commissioned, commission

__all__ = ["CommissionError", "CommissionPlan", "NodePlan", "build_plan", "Commissioned", "commission"]
