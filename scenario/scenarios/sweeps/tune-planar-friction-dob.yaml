# Tuning (docs/TUNING.md, "One tuning procedure"): the disturbance observer's Q-filter
# bandwidth on planar-friction, on the same tuning excitation, seeds and duration as NRIC's
# K_P in tune-planar-friction-nric.yaml: 6 values x 2 seeds = 12 runs of 10 s (hil tune planar-friction).
scenario: planar-friction
duration_s: 10
grid:
  world.forces.0.phase: [[1.0, 2.5]]
  world.forces.1.phase: [[0.7, 1.9]]
  controller.dob.bandwidth_hz: [20.0, 40.0, 80.0, 160.0, 320.0, 640.0]
seeds: [1, 2]
compensation: [dob]
