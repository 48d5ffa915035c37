# firmware_sim/sim.yaml -- the simulator's own settings (bus, drives, clock).
# The plant's truth is separate: firmware_sim/truth.yaml (python -m firmware_sim --truth FILE).
# Read and validated by firmware_sim/config.py; command-line flags override these.

bus:
  # auto: a kernel CAN interface (python-can "socketcan") where the kernel has `channel`,
  #       else the userspace hub (a socketcand server) on host:port.
  # hub | socketcan: force one.
  interface: auto
  host: 127.0.0.1          # the hub listens on loopback only
  port: 29536              # socketcand's own port; 0 = any free port (printed at start)
  channel: vcan0           # the channel name clients open
  bitrate: 1000000         # nominal bit rate of the timing model (bit/s)
  fd: false                # CAN FD timing model (frames still travel as classic)
  data_bitrate: null       # CAN FD data-phase bit rate (null: no bit rate switch)
  max_clients: 64          # the hub's TCP clients at once; one more is refused

drives:
  node_ids:
    x: 1
    y: 2
  heartbeat_ms: 100        # heartbeat producer period; 0 disables it
  watchdog_periods: 5      # command watchdog: SYNCs (or periods of wall time) without an RPDO
  limit_switch_mm: 9.9     # limit switches at +-this (inside the +-10 mm hard stops)

clock:
  # realtime: the plant follows the wall clock. lockstep: each SYNC advances one period.
  mode: realtime
  period_s: 0.001
  host_time_s: 0.0002      # host time of the latency model on the lockstep clock
  # Real time: busy-poll from 0.7 to 1.3 periods after each SYNC so the reply runs on a warm
  # CPU (on a VM a halted vCPU wakes slowly, even for SCHED_FIFO). Lockstep: a 0.2 ms poll
  # for the host's RPDOs after each cycle's TPDOs. auto: on where the machine has more than one CPU. on | off.
  spin: auto

seed: 0                    # the plant's noise seed
