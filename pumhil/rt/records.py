"""The per-cycle record: one fixed-width row of float64 per cycle, loop -> recorder.

Shared by the loop (which packs the row) and the recorder (which writes it as a CSV line):
the order of :data:`BASE_COLUMNS` is the order of the values in the row, followed by the
controller's telemetry (``Controller.telemetry_names()``, prefixed ``tel_``).

Integer-valued columns (counts, statuswords, monotonic nanosecond stamps) are exact in a
float64 up to 2**53 (monotonic ns: 104 days of uptime) and are written as integers.
"""

from __future__ import annotations

__all__ = ["BASE_COLUMNS", "INT_COLUMNS", "record_columns", "col"]

BASE_COLUMNS = (
    "cycle",              # index since the loop started
    "phase",              # pumhil.rt.snapshot.PHASES index
    "t_s",                # experiment time from the drives' sample clock (NaN outside)
    "t_run_s",            # time since the first cycle, from the drives' sample clock
    "dt_s",               # true period of this sample (the controller's dt)
    "ref_x_mm", "ref_y_mm", "ref_vx_mm_s", "ref_vy_mm_s", "ref_ax_mm_s2", "ref_ay_mm_s2",
    "counts_x", "counts_y",       # unwrapped encoder counts
    "pos_x_mm", "pos_y_mm",
    "vel_x_mm_s", "vel_y_mm_s",
    "u_ctrl_x_v", "u_ctrl_y_v",   # controller output
    "u_x_v", "u_y_v",             # sent: + disturbance, saturated, slew-limited (0 when stopped);
                                  # in a cycle without samples: what the drives still hold
    "cw_x", "cw_y",               # controlword sent (last sent, when none was)
    "status_x", "status_y",       # statusword received
    "sample_time_x_us", "sample_time_y_us",
    "missing",                    # bit 0: no fresh X sample, bit 1: no fresh Y sample
    "t_deadline_ns", "t_sync_ns", "t_tpdo_x_ns", "t_tpdo_y_ns", "t_ctrl_ns", "t_rpdo_ns",
    # (t_tpdo_* 0: no TPDO this cycle; t_rpdo_ns 0: no RPDO sent, a cycle without samples)
    "lateness_us",                # SYNC sent - deadline
    "host_us",                    # last TPDO received -> both RPDOs sent
    "overrun",                    # 1: a late cycle
    "safety",                     # pumhil.rt.safety.Reason code latched so far (0: none)
)

INT_COLUMNS = frozenset({
    "cycle", "phase", "counts_x", "counts_y", "cw_x", "cw_y", "status_x", "status_y",
    "sample_time_x_us", "sample_time_y_us", "missing", "t_deadline_ns", "t_sync_ns",
    "t_tpdo_x_ns", "t_tpdo_y_ns", "t_ctrl_ns", "t_rpdo_ns", "overrun", "safety",
})

_INDEX = {name: i for i, name in enumerate(BASE_COLUMNS)}


def col(name: str) -> int:
    """Index of a base column in the row."""
    return _INDEX[name]


def record_columns(telemetry_names: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    return BASE_COLUMNS + tuple(f"tel_{n}" for n in telemetry_names)
