"""The device profiles pumhil drives and the PDO mappings it gives each (pure data).

* ``pumhil-bridge``: docs/protocol.md's firmware, fixed mappings, no SDO;
* ``cia402``: a CiA 402 drive in cyclic synchronous torque (mode 10, 0x6071, per mille of the
  rated torque) or velocity (mode 9, 0x60FF); TPDO1 0x6064 + 0x6041 on every SYNC, RPDO1
  0x6040 + the set-point acting on receipt;
* ``cia401+cia406``: a CiA 401 analog output module's 0x6411:01 (RPDO1, on receipt) and a CiA 406
  encoder's 0x6004 (TPDO1 on SYNC), one node or two per axis; the host keeps the CiA 402 state.

Commissioning (pumhil.ops.commission) writes these mappings by SDO; the loop decodes with the
layout built from what the device reads back (pumhil.protocol.pdo_layout).
"""

from __future__ import annotations

from .pdo_layout import AxisLayout, mapping_entry, rpdo_layout, tpdo_layout

__all__ = ["PROFILES", "SETPOINTS", "BRIDGE_TPDO", "BRIDGE_RPDO", "CIA402_TPDO", "CIA402_RPDO",
           "CIA402_MODES", "CIA401_RPDO", "CIA406_TPDO", "default_command_per_v",
           "bridge_axis_layout", "tpdo_entries", "rpdo_entries"]

PROFILES = ("pumhil-bridge", "cia402", "cia401+cia406")
SETPOINTS = ("torque", "velocity")

BRIDGE_TPDO = (mapping_entry(0x6064, 0, 32), mapping_entry(0x6041, 0, 16), mapping_entry(0x2001, 0, 16))
BRIDGE_RPDO = (mapping_entry(0x6040, 0, 16), mapping_entry(0x2000, 0, 16))
CIA402_TPDO = (mapping_entry(0x6064, 0, 32), mapping_entry(0x6041, 0, 16))
CIA402_RPDO = {"torque": (mapping_entry(0x6040, 0, 16), mapping_entry(0x6071, 0, 16)),
               "velocity": (mapping_entry(0x6040, 0, 16), mapping_entry(0x60FF, 0, 32))}
#: 0x6060 modes of operation: cyclic synchronous torque / velocity
CIA402_MODES = {"torque": 10, "velocity": 9}
CIA401_RPDO = (mapping_entry(0x6411, 1, 16),)
CIA406_TPDO = (mapping_entry(0x6004, 0, 32),)

#: set-point units per volt when the config gives none: the bridge's mV; 402 torque: per mille
#: of a rated torque of 1 V (commissioning sets 0x6072 max torque to 10 V's 10000 per mille,
#: so the set-point has the bridge's 1 mV resolution); 402 velocity: 0.1 mV a unit; 401:
#: 0x7FFF is +10 V.
_COMMAND_PER_V = {("pumhil-bridge", "torque"): 1000.0, ("pumhil-bridge", "velocity"): 1000.0,
                  ("cia402", "torque"): 1000.0, ("cia402", "velocity"): 10000.0,
                  ("cia401+cia406", "torque"): 3276.7, ("cia401+cia406", "velocity"): 3276.7}


def default_command_per_v(profile: str, setpoint: str = "torque") -> float:
    return _COMMAND_PER_V[(profile, setpoint)]


def tpdo_entries(profile: str) -> tuple[int, ...]:
    """The TPDO1 mapping pumhil uses with ``profile``."""
    return {"pumhil-bridge": BRIDGE_TPDO, "cia402": CIA402_TPDO, "cia401+cia406": CIA406_TPDO}[profile]


def rpdo_entries(profile: str, setpoint: str = "torque") -> tuple[int, ...]:
    """The RPDO1 mapping pumhil uses with ``profile``."""
    if profile == "cia402":
        return CIA402_RPDO[setpoint]
    return {"pumhil-bridge": BRIDGE_RPDO, "cia401+cia406": CIA401_RPDO}[profile]


def bridge_axis_layout(node: int) -> AxisLayout:
    """docs/protocol.md's TPDO1/RPDO1 of the bridge on ``node``: ``<iHH`` and ``<Hh``."""
    return AxisLayout(tpdo_layout(0x180 + node, BRIDGE_TPDO, f"node {node} TPDO1"),
                      rpdo_layout(0x200 + node, BRIDGE_RPDO, 1000.0, f"node {node} RPDO1"),
                      (node,))
