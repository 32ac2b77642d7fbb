# NRIC's gains on the LWA3 at 333 Hz across the stability edge of docs/TUNING.md's rule
# K_P T <= 0.2: K_P 40, 80 (hil tune's choice), 160 and 320 1/s on every joint (K_P T 0.12,
# 0.24, 0.48, 0.96) and gamma 0.05, 0.1 and 0.3 (the scenario's; 1/gamma^2 = 400, 100 and 11
# N m s/rad beside each joint's K_a). Three seeds, which vary the excitation's phases
# (world.phase_spread 1) and the sensor noise. 4 x 3 x 3 = 36 runs of 52 s (hil robustness
# --study lwa3-gains): four whole periods of x's 0.08 Hz line, so every axis is judged.
scenario: lwa3-sinusoid
duration_s: 52
grid:
  controller.nric.k_p: [[40.0, 40.0, 40.0, 40.0, 40.0, 40.0, 40.0], [80.0, 80.0, 80.0, 80.0, 80.0, 80.0, 80.0],
                        [160.0, 160.0, 160.0, 160.0, 160.0, 160.0, 160.0],
                        [320.0, 320.0, 320.0, 320.0, 320.0, 320.0, 320.0]]
  controller.nric.gamma: [0.05, 0.1, 0.3]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric]
