# A delay that varies from cycle to cycle on the LWA3 at its 333 Hz (lwa3-sinusoid): each
# command acts 1 + x cycles after the SYNC it was computed at, x drawn per cycle uniform in
# {0, ..., J} (plant.delay_jitter_cycles J = 0, 1, 2 and 4: 3 ms fixed, 3-6, 3-9 and 3-15 ms),
# the commands kept in order (a late one holds back the next, as one sender's frames on a
# bus); J = 0 is the bus's own fixed delay, the one NRIC's delay matching assumes, and no
# controller knows of the rest. NRIC against the disturbance observer; the seeds vary the
# draws, the excitation's phases (world.phase_spread 1) and the sensor noise. 4 x 2 x 3 = 24
# runs of 52 s (hil robustness --study lwa3-jitter): four whole periods of x's 0.08 Hz line,
# so every axis is judged. NRIC and the DOB run at the gains hil tune chose for
# lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  plant.delay_jitter_cycles: [0, 1, 2, 4]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
