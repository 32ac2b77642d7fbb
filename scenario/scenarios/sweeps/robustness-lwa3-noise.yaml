# The LWA3 at its 333 Hz (lwa3-sinusoid): the F/T sensor's force noise 0.1 N (the scenario's),
# 1 N and 4 N standard deviation (world.sensor.noise_n), which NRIC's auxiliary input and the
# disturbance observer both see through the measured wrench. NRIC against the disturbance
# observer; the seeds vary the excitation's phases (world.phase_spread 1) and the noise.
# 3 x 2 x 3 = 18 runs of 52 s (hil robustness --study lwa3-noise): four whole periods of the operator's
# 0.08 Hz line on x after the tare and the first second, so Z(jw) x is judged.
# NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  world.sensor.noise_n: [0.1, 1.0, 4.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
