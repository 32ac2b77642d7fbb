# The disturbance observer's Q-filter bandwidth (its one gain), at the bus's own one-cycle delay:
# 5 x 3 = 15 runs of 42 s (hil robustness --study dob): four whole periods of x's 0.1 Hz line after the tare and
# the first second, so Z(jw) x is judged; the seeds vary the excitation's phases (world.phase_spread 1)
# and the sensor noise.
scenario: planar-friction
duration_s: 42
grid:
  controller.dob.bandwidth_hz: [5.0, 10.0, 20.0, 40.0, 80.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [dob]
