# A grid campaign (pumhil campaign, docs/campaigns.md): the feedback bandwidth of each axis
# (section 4.3: k1 = k2 = ks = 2 pi bandwidth) on the 10 Hz circle, over the simulated classic-CAN
# bus (compare --bus-model), for the three controllers.
#
# 3 controllers x 3 x 3 bandwidths = 27 runs of 2.5 s simulated time: ~10 s on 2 cores.
description: "10 Hz circle over classic CAN: X and Y feedback bandwidth"
experiments: [circle-10hz]
controllers: [pid, smc_eso, asmc]
latency_us: [bus]
duration_s: 2.5
grid:
  controllers.feedback.bandwidth_hz.x: [40.0, 70.0, 100.0]
  controllers.feedback.bandwidth_hz.y: [40.0, 60.0, 80.0]
