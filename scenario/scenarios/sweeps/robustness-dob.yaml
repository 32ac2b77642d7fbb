# The disturbance observer's Q-filter bandwidth (its one gain), at the bus's own one-cycle delay:
# 5 x 3 = 15 runs of 25 s (hil sweep robustness-dob).
scenario: planar-friction
duration_s: 25
grid:
  controller.dob.bandwidth_hz: [5.0, 10.0, 20.0, 40.0, 80.0]
seeds: [0, 1, 2]
compensation: [dob]
