# Tuning (docs/TUNING.md, "One tuning procedure"): NRIC's K_P on planar-friction, on the
# tuning excitation (the shipped forces at other phases, the sim's seeds 1 and 2; the
# evaluation of docs/RESULTS.md is the shipped phases 0, seed 0). 6 values x 2 seeds = 12
# runs of 10 s, as its twin tune-planar-friction-dob.yaml (hil tune planar-friction).
scenario: planar-friction
duration_s: 10
grid:
  world.forces.0.phase: [[1.0, 2.5]]
  world.forces.1.phase: [[0.7, 1.9]]
  controller.nric.k_p: [[50.0, 50.0, 50.0], [100.0, 100.0, 100.0], [150.0, 150.0, 150.0], [200.0, 200.0, 200.0],
                        [300.0, 300.0, 300.0], [400.0, 400.0, 400.0]]
seeds: [1, 2]
compensation: [nric]
