# The F/T sensor's bias drifting after the tare on the LWA3 (lwa3-sinusoid, 333 Hz): 0,
# 0.05, 0.2 and 1 N/s on each of the sensor's Fx, Fy, Fz (world.sensor.drift_n_s), from the
# end of the 0.5 s tare window on, which the controller's tare (the window's mean) cannot
# see: by the run's end 2.6, 10 and 52 N of bias that NRIC's nominal plant and the
# disturbance observer both take for a force, and that the identification's force (the tared
# wrench) carries too. NRIC against the disturbance observer; the seeds vary the excitation's
# phases (world.phase_spread 1) and the sensor noise. 4 x 2 x 3 = 24 runs of 52 s (hil
# robustness --study lwa3-drift): four whole periods of x's 0.08 Hz line, so every axis is judged.
# NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  world.sensor.drift_n_s: [[0.0, 0.0, 0.0], [0.05, 0.05, 0.05], [0.2, 0.2, 0.2], [1.0, 1.0, 1.0]]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
