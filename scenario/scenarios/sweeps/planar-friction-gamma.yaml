# NRIC's L2-gain bound gamma and the true link masses on the paper's friction scenario,
# against impedance control alone, over three sensor-noise seeds (hil sweep planar-friction-gamma).
# 4 x 2 x 3 x 2 = 48 runs of 10 s.
scenario: planar-friction
duration_s: 10
grid:
  controller.nric.gamma: [0.2, 0.3, 0.5, 1.0]
  plant.mass_scale: [1.0, 1.3]
seeds: [0, 1, 2]
compensation: [nric, none]
