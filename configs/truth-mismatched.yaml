# configs/truth-mismatched.yaml -- a simulated stage unlike its model (issue 17).
#
# firmware_sim/truth.yaml with three changes, everything else as there (the file is complete:
# a truth file has no defaults). Select it with `--set simulation.truth=configs/truth-mismatched.yaml`
# (pumhil run --sim, pumhil compare; relative to the working directory).
#   * input gain b0 -25 % on X: b0_factor 0.6 -> 0.45 (4940 * 0.45 = 2223 mm/s^2 per V);
#   * input gain b0 +25 % on Y: b0_factor 0.8 -> 1.0 (2299 mm/s^2 per V, the identified value);
#   * Coulomb friction x1.5 on both axes, and the static friction with it, so that the
#     break-away stays 1.2x Coulomb (static must be >= Coulomb): X 3750/4125, static 4950;
#     Y 1980/1800, static 2400 mm/s^2. In volts of the true gains: X break-away 2.2 V (was 1.1),
#     Y 1.0 V (was 0.87).
# benchmarks/bench_asmc_plus.py runs the 5 Hz circle and the 2 Hz triangle on it.
#
plant:
  # Fixed integration sub-steps per 1 ms control period (h = 1 ms / substeps). 10 gives
  # h = 100 us, 1/50 of the fastest time constant (pole at ~200 rad/s -> 5 ms), and fits the
  # speed budget (~10 us per simulated ms). The linear part is discretised exactly, so h only
  # matters for friction/coupling, held over one sub-step: halving h moves a 1 s response by
  # ~0.003 % on the test's pinned stage (tests/firmware_sim/test_plant.py), < 0.01 % with the
  # values below. Validated >= 10.
  substeps_per_ms: 10

  # C-185 analog command input range: +-10 V. Commands are clamped here before the dead zone.
  u_max_v: 10.0

  # Stroke of each PUM stage is +-10 mm (paper sec. 4.1). Inelastic: velocity into the stop
  # is zeroed on contact; the mover can never pass.
  hard_stop_mm: 10.0

  # Karnopp stick-slip zero-velocity band. Inside |qd| <= band the axis sticks (qd := 0)
  # while the net driving acceleration is below static friction. 1 um/s is 10 encoder counts
  # per second: far below any tracking velocity of the paper (>= ~6 mm/s peak at 1 Hz, 1 mm),
  # but well above float round-off. Sign reversals within one sub-step are clamped to zero
  # separately, so the band does not need to be wide to catch them.
  zero_velocity_band_mm_s: 0.001

  x:
    # Identified X model, eq (29): Gx = 4940 / (s^2 + 202 s + 248.4).
    b0_mm_s2_per_v: 4940.0
    a1_per_s: 202.0
    a0_per_s2: 248.4
    # Model mismatch (truth = identified * factor): the host's nominal model keeps the
    # identified b0, so the controllers' feedforward over-estimates the stage's gain, as an
    # identification done at another operating point (preload, temperature) would.
    b0_factor: 0.45     # 0.6 in firmware_sim/truth.yaml: -25 %
    a1_factor: 1.0
    a0_factor: 1.0

    # Where the mover starts (and where reset() returns by default): homed to mid-travel.
    initial_position_mm: 0.0

    # Friction f(qd), mm/s^2. Master switch for every term of f (Coulomb, offset, viscous,
    # static/Stribeck); false makes the axis the pure linear model.
    friction_enabled: true
    # Coulomb level opposing motion, asymmetric as the paper found in open loop (eq (3)).
    # A PUM drives by friction at its stator contact: sliding friction is a large part of the
    # drive force, which is what makes PID's error at 1 Hz as large as the paper found.
    coulomb_pos_mm_s2: 3750.0   # 2500 x 1.5: ~1.7 V of true drive input (b0 * 0.45)
    coulomb_neg_mm_s2: 4125.0   # 2750 x 1.5
    # eq (7)'s f_x2: a constant acceleration whatever the motion (cable drag, tilt of the
    # base); ~ -0.005 V. Small, but it is what the ASMC's constant estimate must absorb.
    offset_mm_s2: -15.0
    # Viscous friction on top of the identified a1 (mm/s^2 per mm/s). The identification
    # absorbed most viscous loss into a1 = 202; this is the ~1 % remainder it did not see.
    viscous_mm_s2_per_mm_s: 2.0
    # Static friction and Stribeck drop. The Stribeck velocity 1 mm/s makes friction fall to
    # Coulomb within a few mm/s, i.e. within the first milliseconds of a reversal at the
    # paper's speeds. Must be >= both Coulomb levels. false: pure Coulomb with a stick phase
    # at the Coulomb level.
    stribeck_enabled: true
    static_mm_s2: 4950.0        # 3300 x 1.5: break-away 1.2x Coulomb, ~2.2 V
    stribeck_velocity_mm_s: 1.0

    # Drive dead zone on the input voltage (symmetric): |u| <= dead_zone_v gives 0, outside it
    # the output is shifted linear, u - sign(u)*dead_zone_v: the amplitude below which the
    # C-185 does not excite the piezo at all.
    dead_zone_enabled: true
    dead_zone_v: 0.1            # calibrated: 1 % of full scale

    # Input disturbance d_in(t) in volts, added to u_eff. Zero here: the paper's robustness
    # disturbance (0.1 + 0.01 sin(2 pi t - pi/6) + 0.01 sin(10 pi t) V on X) is added by the
    # host experiment through set_input_disturbance(); written here it would read:
    #   offset_v: 0.1
    #   sines:
    #     - {amplitude_v: 0.01, frequency_hz: 1.0, phase_rad: -0.5235987755982988}
    #     - {amplitude_v: 0.01, frequency_hz: 5.0, phase_rad: 0.0}
    disturbance:
      offset_v: 0.0
      sines: []

  y:
    # Identified Y model, eq (28): Gy = 2299 / (s^2 + 182.7 s + 460.8).
    b0_mm_s2_per_v: 2299.0
    a1_per_s: 182.7
    a0_per_s2: 460.8
    # Mismatch factors, as on X.
    b0_factor: 1.0      # 0.8 in firmware_sim/truth.yaml: +25 % (the identified gain)
    a1_factor: 1.0
    a0_factor: 1.0

    # Homed to mid-travel, as X.
    initial_position_mm: 0.0

    # All friction terms on, as X.
    friction_enabled: true
    # Y's asymmetry the other way round from X's.
    coulomb_pos_mm_s2: 1980.0   # 1320 x 1.5: ~0.86 V of true drive input
    coulomb_neg_mm_s2: 1800.0   # 1200 x 1.5
    # eq (3)'s f_y2, ~ +0.0065 V.
    offset_mm_s2: 12.0
    # ~1 % of a1 = 182.7, as on X.
    viscous_mm_s2_per_mm_s: 1.5
    # Same reasoning as X.
    stribeck_enabled: true
    static_mm_s2: 2400.0        # 1600 x 1.5: break-away 1.2x Coulomb, ~1.0 V
    stribeck_velocity_mm_s: 1.0

    # Same drive electronics (C-185) as X, so the same dead zone.
    dead_zone_enabled: true
    dead_zone_v: 0.1            # calibrated, as X

    # No disturbance in the truth; the host experiment adds its own at runtime.
    disturbance:
      offset_v: 0.0
      sines: []

  # Unilateral coupling Y -> X (eq (8)): Y's stator rides on X's mover, so Y's drive reaction
  # leaks into X through the non-orthogonality of the two guides; X never acts on Y.
  #   coupling on X = c1*sign(ydot) + c2 + k_acc*yddot + k_vel_per_s*ydot   (mm/s^2)
  coupling_y_to_x:
    # 120 mm/s^2 ~ 0.04 V on X: under 4 % of X's break-away, so with the default friction an
    # X axis at rest and commanded 0 V stays stuck against it, but once X moves (or in closed
    # loop) it is a real, direction-dependent disturbance the ASMC's c1 estimate must learn.
    c1_mm_s2: 120.0
    # eq (8)'s constant. Zero: it is indistinguishable from plant.x.offset_mm_s2 (the paper
    # lumps both into d_n = f_x2 + c2), and acts even when Y is still.
    c2_mm_s2: 0.0
    # Inertial part (dimensionless, X mm/s^2 per Y mm/s^2): reaction of Y's mover on X through
    # ~2 mrad of non-orthogonality. At the paper's hardest case (1 mm, 10 Hz circle,
    # yddot ~ 3950 mm/s^2) this is ~8 mm/s^2, i.e. ~2.7 mV on X: small, as documented.
    k_acc: 0.002
    # Viscous part (1/s): drag of Y's cable and guide on X. At 63 mm/s (1 mm, 10 Hz) ~3 mm/s^2.
    k_vel_per_s: 0.05

encoder:
  # Integrated linear encoder of the C-185 stages: 0.1 um per count (paper sec. 4.1).
  resolution_um: 0.1
  # Gaussian noise (std) added to the true position before quantisation: the interpolation
  # jitter of a sin/cos encoder, about a count, so a still axis dithers by a count or two as
  # a real one does. Deterministic per plant seed. 0.0 turns it off (pure quantisation).
  noise_um: 0.1                # calibrated: one count rms, the C-185 encoder's interpolation jitter
