# NRIC's gains across the stability edge of docs/TUNING.md's rule K_P T <= 0.2 (at 1 kHz:
# K_P 100-1000 1/s, K_P T 0.1-1.0) and gamma 0.05-0.3 (G = K_a + 1/gamma^2 = 420-31 N m s/rad),
# three seeds (the DOB's bandwidth: robustness-dob.yaml).
# 5 x 4 x 3 = 60 runs of 42 s (hil robustness --study gains): four whole periods of x's 0.1 Hz line after the tare and
# the first second, so Z(jw) x is judged; the seeds vary the excitation's phases (world.phase_spread 1)
# and the sensor noise.
scenario: planar-friction
duration_s: 42
grid:
  controller.nric.k_p: [[100.0, 100.0, 100.0], [200.0, 200.0, 200.0], [300.0, 300.0, 300.0],
                        [500.0, 500.0, 500.0], [1000.0, 1000.0, 1000.0]]
  controller.nric.gamma: [0.05, 0.1, 0.15, 0.3]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric]
