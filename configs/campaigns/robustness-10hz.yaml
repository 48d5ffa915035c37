# A campaign (pumhil campaign, docs/campaigns.md): how the paper's gains on the 10 Hz circle
# stand up to a stage whose input gains are not what the nominal model says, on the dSPACE
# latency and over the classic-CAN bus, for the three controllers.
#
# 3 controllers x 2 latencies x 3 bandwidths x 12 draws x 2 seeds = 432 runs, each 2.5 s of
# simulated time (the evaluation window's first 0.5 s): about 2 minutes on 2 cores.
description: "10 Hz circle: feedback bandwidth and true input gains, dSPACE latency and classic CAN"
experiments: [circle-10hz]
controllers: [pid, smc_eso, asmc]
seeds: 2                       # the simulated stage's noise seeds 0 and 1
latency_us: [stage, bus]       # simulation.latency_s (50 µs), and compare --bus-model's classic CAN
duration_s: 2.5
set:                           # fixed for every run: stage keys as --set takes them, truth.* the simulator's
  truth.encoder.noise_um: 0.1
grid:                          # every combination
  controllers.feedback.bandwidth_hz.x: [60.0, 80.0, 100.0]
monte_carlo:                   # n draws, each with every grid point
  n: 12
  seed: 1
  vary:
    truth.plant.x.b0_factor: {dist: uniform, min: 0.4, max: 1.0}
    truth.plant.y.b0_factor: {dist: normal, mean: 0.8, std: 0.1, min: 0.5, max: 1.1}
