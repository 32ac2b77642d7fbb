# The control rate: 333, 500 and 1000 Hz with the scenario's gains (K_P T = 0.45, 0.3, 0.15:
# the first two beyond docs/TUNING.md's K_P T <= 0.2), every compensation, three seeds.
# 3 x 4 x 3 = 36 runs of 25 s (hil sweep robustness-rate).
scenario: planar-friction
duration_s: 25
grid:
  run.rate_hz: [333.0, 500.0, 1000.0]
seeds: [0, 1, 2]
compensation: [none, nric, dob, friction_ff]
