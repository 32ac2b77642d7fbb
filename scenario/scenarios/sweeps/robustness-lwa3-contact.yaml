# The LWA3 at its 333 Hz in contact (lwa3-contact): a 20 N push presses the end effector down
# onto a table 10 mm below its start, of stiffness k_w 1e3, 1e4 and 1e5 N/m (world.forces[3],
# a unilateral spring-damper of 50 N s/m evaluated at every plant substep), while an operator
# moves it along x and sines push it along y. z is judged by its contact (the contact force
# against k_w (F - K_z d) / (K_z + k_w) = 5, 9.09 and 9.90 N, its losses and its chatter),
# x and y by their impedance. All four compensations; the seeds vary the excitation's phases
# (world.phase_spread 1) and the sensor noise. 3 x 4 x 3 = 36 runs of 25 s (hil robustness
# --study lwa3-contact): four whole periods of each of the excitation's lines (x 0.2 and 0.35
# Hz, y 0.3 and 0.8 Hz) after the tare window and the first second, so Z(jw) x and y are judged.
# NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-contact
duration_s: 25
tuned: lwa3-sinusoid
grid:
  world.forces.3.stiffness: [1.0e+3, 1.0e+4, 1.0e+5]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [none, nric, dob, friction_ff]
