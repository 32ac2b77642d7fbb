# The disturbance observer's Q-filter bandwidth (its one gain) on the LWA3 at 333 Hz, at the
# bus's own one-cycle delay: 10, 20 (its default), 40, 80 (hil tune's choice) and 160 Hz.
# Three seeds, which vary the excitation's phases (world.phase_spread 1) and the sensor
# noise. 5 x 3 = 15 runs of 52 s (hil robustness --study lwa3-dob): four whole periods of
# x's 0.08 Hz line, so every axis is judged.
scenario: lwa3-sinusoid
duration_s: 52
grid:
  controller.dob.bandwidth_hz: [10.0, 20.0, 40.0, 80.0, 160.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [dob]
