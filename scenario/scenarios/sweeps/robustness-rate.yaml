# The control rate: 333, 500 and 1000 Hz with the scenario's gains (K_P T = 0.45, 0.3, 0.15:
# the first two beyond docs/TUNING.md's K_P T <= 0.2), every compensation, three seeds.
# 3 x 4 x 3 = 36 runs of 42 s (hil robustness --study rate): four whole periods of x's 0.1 Hz line after the tare and
# the first second, so Z(jw) x is judged; the seeds vary the excitation's phases (world.phase_spread 1)
# and the sensor noise.
# Not at the tuned gains (scenario/tuned.yaml): those were chosen at 1 kHz, and the DOB's 320 Hz is
# beyond the Nyquist rate of 333 and 500 Hz.
scenario: planar-friction
duration_s: 42
grid:
  run.rate_hz: [333.0, 500.0, 1000.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [none, nric, dob, friction_ff]
