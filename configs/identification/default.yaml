# pumhil identify's experiment (pumhil/offline/identify/spec.py, docs/identification.md).
# Per axis: a PID hold at hold_bandwidth_hz on a slow set-point sine, and a multisine added to
# the command. Checked on the stage file's model before anything moves (friction left out:
# the motion predicted is more than the stage makes), then run with the supervisor on and the
# soft stroke at window_mm.

# ±mm around 0: the runs' soft stroke and following-error limit
window_mm: 5.0
# command kept free for the hold on top of the multisine's peak (peak + this <= limits.command_v)
command_margin_v: 2.0

x:
  # The break-away of a preloaded PUM stage is about 1 V: 6 V peak (2.3 V RMS) keeps X moving
  # most of the time; 2-20 Hz are where a1 and b0 show (the corner a1/2pi is ~32 Hz).
  peak_v: 6.0
  band_hz: [2.0, 20.0]
  lines: 20
  resolution_hz: 0.2          # a 5 s period
  periods: 4                  # 20 s; the first period is the transient
  setpoint_amplitude_mm: 1.0  # a0 q needs positions across the window
  setpoint_frequency_hz: 0.1
  hold_bandwidth_hz: 15.0
y:
  peak_v: 6.0
  band_hz: [2.0, 20.0]
  lines: 20
  resolution_hz: 0.2
  periods: 4
  setpoint_amplitude_mm: 1.0
  setpoint_frequency_hz: 0.1
  hold_bandwidth_hz: 15.0

fit:
  smoothing_ms: 2.0
  min_velocity_mm_s: 2.5
  # lumped: the dead zone in the friction levels (F+- = friction + b0 d); estimate: fitted where
  # the data separate them (rarely under a hold: docs/identification.md)
  dead_zone: lumped
  dead_zone_max_v: 0.5
  holdout_share: 0.25
  min_moving_share: 0.15
