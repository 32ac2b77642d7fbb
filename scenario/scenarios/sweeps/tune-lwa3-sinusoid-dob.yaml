# Tuning (docs/TUNING.md, "One tuning procedure"): the disturbance observer's Q-filter
# bandwidth on lwa3-sinusoid, on the same tuning excitation, seeds and duration as NRIC's
# K_P in tune-lwa3-sinusoid-nric.yaml: 6 values x 2 seeds = 12 runs of 10 s (hil tune lwa3-sinusoid).
scenario: lwa3-sinusoid
duration_s: 10
grid:
  world.forces.0.phase: [[1.0, 2.5]]
  world.forces.1.phase: [[0.7, 1.9]]
  world.forces.2.phase: [[2.2, 0.4]]
  controller.dob.bandwidth_hz: [5.0, 10.0, 20.0, 40.0, 80.0, 160.0]
seeds: [1, 2]
compensation: [dob]
