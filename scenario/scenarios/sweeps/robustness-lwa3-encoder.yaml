# The joint encoders' resolution on the LWA3 (lwa3-sinusoid, 333 Hz), coarse to fine: 4096,
# 16384, 65536 and 1048576 counts per joint revolution (plant.encoder_counts: 12 to 20 bits,
# a position quantum of 1.5 mrad to 6 urad), each drive's velocity the difference of two
# quantised samples over the 3 ms period (a velocity quantum of 0.51 rad/s to 2 mrad/s), what
# every controller and the identification see (the end effector's pose and velocity are the
# controller's, from the sampled joints). NRIC against the disturbance observer; the seeds
# vary the excitation's phases (world.phase_spread 1) and the sensor noise. 4 x 2 x 3 = 24
# runs of 52 s (hil robustness --study lwa3-encoder): four whole periods of x's 0.08 Hz line.
# NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  plant.encoder_counts: [4096, 16384, 65536, 1048576]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
