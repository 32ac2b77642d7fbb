# Tuning (docs/TUNING.md, "One tuning procedure"): NRIC's K_P on lwa3-sinusoid, on the
# tuning excitation (the shipped operator and forces at other phases, the sim's seeds 1
# and 2; the evaluation of docs/RESULTS.md is the shipped phases 0, seed 0). 6 values x 2
# seeds = 12 runs of 10 s, as its twin tune-lwa3-sinusoid-dob.yaml (hil tune lwa3-sinusoid).
scenario: lwa3-sinusoid
duration_s: 10
grid:
  world.forces.0.phase: [[1.0, 2.5]]
  world.forces.1.phase: [[0.7, 1.9]]
  world.forces.2.phase: [[2.2, 0.4]]
  controller.nric.k_p: [[30.0, 30.0, 30.0, 30.0, 30.0, 30.0, 30.0],
                        [50.0, 50.0, 50.0, 50.0, 50.0, 50.0, 50.0],
                        [65.0, 65.0, 65.0, 65.0, 65.0, 65.0, 65.0],
                        [80.0, 80.0, 80.0, 80.0, 80.0, 80.0, 80.0],
                        [100.0, 100.0, 100.0, 100.0, 100.0, 100.0, 100.0],
                        [130.0, 130.0, 130.0, 130.0, 130.0, 130.0, 130.0]]
seeds: [1, 2]
compensation: [nric]
