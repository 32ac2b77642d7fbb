# The LWA3 at its 333 Hz (lwa3-sinusoid): the F/T sensor's force noise 0.1 N (the scenario's),
# 1 N and 4 N standard deviation (world.sensor.noise_n), which NRIC's auxiliary input and the
# disturbance observer both see through the measured wrench. NRIC against the disturbance
# observer; the seeds vary the excitation's phases (world.phase_spread 1) and the noise.
# 3 x 2 x 3 = 18 runs of 16 s (hil robustness --study lwa3-noise): too short for four periods
# of the operator's 0.08 Hz line on x, so no point holds better than "not judged".
scenario: lwa3-sinusoid
duration_s: 16
grid:
  world.sensor.noise_n: [0.1, 1.0, 4.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
