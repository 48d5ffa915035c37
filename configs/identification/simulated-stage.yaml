# The simulated stage's own model: DIR/stage.yaml of `pumhil identify --sim --lockstep --out DIR`
# (benchmarks/bench_identify_tune.py, docs/identification.md), configs/stage.yaml with axes.x/y's
# b0, a1, a0 identified; simulated-stage.json beside it is the fit's identification.json.
# The host's view of the stage: what pumhil knows, not what the stage is.
# The simulator's "truth" lives in firmware_sim/truth.yaml and differs on purpose: a controller
# tuned on its own model would prove nothing against it.

axes:
  x:
    node_id: 1
    # Eq (29): G_x = 4940 / (s^2 + 202 s + 248.4), identified on the paper's stage.
    b0: 2963.7    # pumhil identify (was 4940.0)
    a1: 203.98    # pumhil identify (was 202.0)
    a0: 248.39    # pumhil identify (was 248.4)
    resolution_um: 0.1     # C-185 integrated linear encoder
    direction: 1
    offset_mm: 0.0
  y:
    node_id: 2
    # Eq (28): G_y = 2299 / (s^2 + 182.7 s + 460.8).
    b0: 1838.8    # pumhil identify (was 2299.0)
    a1: 184.16    # pumhil identify (was 182.7)
    a0: 460.81    # pumhil identify (was 460.8)
    resolution_um: 0.1
    direction: 1
    offset_mm: 0.0

limits:
  hard_stroke_mm: 10.0
  # Half a millimetre of margin: at 60 mm/s (the 10 Hz circle) a stop decelerating at
  # braking_mm_s2 needs under 1 mm, and the supervisor checks that distance as it goes.
  soft_stroke_mm: 9.5
  velocity_mm_s: 100.0
  # The 10 Hz, 1 mm circle needs (2 pi 10)^2 * 1 = 3948 mm/s^2.
  acceleration_mm_s2: 5000.0
  command_v: 10.0
  slew_v_per_s: 20000.0
  following_error_mm: 0.2
  encoder_jump_mm: 0.5
  braking_mm_s2: 2000.0

controllers:
  feedback:
    # Section 4.3: k1 = k2 = ks = diag(w_cy, w_cx), w_cy = 2 pi 80, w_cx = 2 pi 100; PID and
    # SMC-ESO use the same feedback gains for a fair comparison.
    bandwidth_hz: {x: 100.0, y: 80.0}
    beta: {x: 0.001, y: 0.001}
  asmc:
    gamma_x: [10.0, 10.0, 1000.0, 10.0, 1.0]
    gamma_y: [10.0, 10.0, 1000.0, 10.0]
    coupling_adaptation: true
    projection: false
    boundary_layer: null
  # ASMC+ (docs/controllers.md, pumhil/controllers/asmc_plus.py): ASMC with the settings above,
  # and the changes (P1)-(P8) of issue 17, each switched off by its key. All off (projection,
  # gain_adaptation, friction_feedforward, breakaway, matched_velocity_error,
  # desired_regressor false, feedforward_lead_s {x: 0, y: 0}, gamma_x/gamma_y null) it is ASMC.
  asmc_plus:
    # The friction rate 10x ASMC's on X (3x on Y): its regressor is the desired velocity's sign,
    # which no encoder count flips (benchmarks/bench_asmc_plus.py, docs/benchmarks.md).
    gamma_x: [10.0, 10.0, 10000.0, 10.0, 1.0]
    gamma_y: [10.0, 10.0, 3000.0, 10.0]
    projection: true                 # (P1) onto the boxes below
    box_x:                           # [min, max], physical units (the gain is adapted)
      a1_per_s: [0.0, 1000.0]
      a0_per_s2: [0.0, 2000.0]
      f1_mm_s2: [-10000.0, 0.0]      # Coulomb friction opposes the motion
      c1_mm_s2: [-2000.0, 2000.0]
      f2c2_mm_s2: [-2000.0, 2000.0]
      fs_mm_s2: [-5000.0, 0.0]
      b0_mm_s2_per_v: [1000.0, 20000.0]   # 0.2x to 4x the identified 4940
    box_y:
      a1_per_s: [0.0, 1000.0]
      a0_per_s2: [0.0, 2000.0]
      f1_mm_s2: [-5000.0, 0.0]
      f2_mm_s2: [-2000.0, 2000.0]
      fs_mm_s2: [-3000.0, 0.0]
      b0_mm_s2_per_v: [500.0, 10000.0]    # 0.2x to 4x the identified 2299
    leakage_per_s: 0.0               # (P2) sigma-modification, off
    gain_adaptation: true            # (P3) 1/b0 of the feedforward
    gamma_b0inv_v_s4_mm3: {x: 3.0e-8, y: 3.0e-8}
    friction_feedforward: true       # (P4) friction columns on the desired velocity
    friction_velocity_scale_mm_s: null   # (P4) sign (null) or tanh(w / scale)
    breakaway: true                  # (P5) static-friction excess at reversals
    breakaway_velocity_mm_s: 1.0
    gamma_breakaway: {x: 1000.0, y: 1000.0}
    feedforward_lead_s: null         # (P6) null: bus latency + half a period, per axis
    matched_velocity_error: true     # (P7)
    desired_regressor: true          # (P8)
  smc_eso:
    observer_bandwidth_hz: 150.0
  velocity_lowpass_hz: null
  delay_compensation_s: 0.0

simulation:
  # The paper's dSPACE DS1104 samples and drives through its own ADC/DAC within one interrupt:
  # we assume 50 µs from encoder sample to new output voltage.
  latency_s: 0.00005
  seed: 0

# The CAN bus of `pumhil run` without --sim (with --sim the simulator's own bus is used).
# Unset (null) keys fall back to python-can's configuration: ~/.canrc, CAN_INTERFACE,
# CAN_CHANNEL, CAN_BITRATE; the command line (-i, -c, -b, --bus-kwargs) overrides both.
bus:
  interface: null          # e.g. socketcan on the lab PC
  channel: null            # e.g. can0
  bitrate: 1000000         # also the bit rate of the bus-load estimate
  host: null               # socketcand only
  port: null               # socketcand only
  kwargs: {}

loop:
  period_s: 0.001          # the drives' 1 kHz
  # Sleep until spin_s before each deadline, then busy-wait: time.sleep overshoots by
  # 50-100 us on a stock kernel, the spin takes that out.
  spin_s: 0.0002
  sample_timeout_s: 0.0006 # both TPDOs within this after SYNC, or the sample counts as missing
  lockstep_sample_timeout_s: 0.5
  host_time_s: 0.0002      # --sim --lockstep: host time in the simulator's latency model
  realtime: true           # SCHED_FIFO + affinity + mlockall, where permitted
  priority: 80
  cpu: null                # null: the last CPU
  sim_realtime: true       # --sim: the simulator at priority - 1 on another CPU
  sim_transport: unixcan   # --sim: the loop's bus client (unixcan or socketcand)
  enable_timeout_s: 0.5
  lead_in_speed_mm_s: 2.0  # gentle: the move to the start runs at ~2 mm/s mean
  lead_in_min_s: 0.1
  lead_in_tolerance_mm: 0.001
  ramp_down_s: 0.05
  disable_wait_s: 0.02
  snapshot_hz: 15.0
  record_ring_rows: 16384  # 16 s of cycles between the loop and the CSV writer
  flush_interval_s: 0.1

safety:
  heartbeat_timeout_s: 1.0
  heartbeat_period_s: 0.1  # the drives' producer heartbeat time
  heartbeat_loss_periods: 3
  missing_samples_limit: 3
  max_consecutive_overruns: 5
  late_threshold_s: 0.0005
  reset_faults_on_start: true
