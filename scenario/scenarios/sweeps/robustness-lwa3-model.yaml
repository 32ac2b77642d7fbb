# The nominal model's error on the LWA3 (lwa3-sinusoid): the controller's link masses 0.8,
# 1.05 (the truth's) and 1.3x the URDF, and its rotor inertia (controller.nominal.armature,
# N^2 J_m at the joint) 0.5x, 0.9x (the scenario's data-sheet value) and 1.2x the truth's
# 5.4, 5.4, 1.62, 1.62, 0.48, 0.135, 0.135 kg m^2. NRIC against the disturbance observer,
# both of which integrate or invert that model; the seeds vary the excitation's phases
# (world.phase_spread 1) and the sensor noise. 3 x 3 x 2 x 3 = 54 runs of 52 s (hil
# robustness --study lwa3-model): four whole periods of x's 0.08 Hz line, so every axis is
# judged. NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid
# (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  controller.nominal.mass_scale: [0.8, 1.05, 1.3]
  controller.nominal.armature: [[2.7, 2.7, 0.81, 0.81, 0.24, 0.0675, 0.0675],
                                [4.86, 4.86, 1.458, 1.458, 0.432, 0.1215, 0.1215],
                                [6.48, 6.48, 1.944, 1.944, 0.576, 0.162, 0.162]]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
