# Zero stiffness with a hand: lwa3-sinusoid with K_x = 0 (controller.impedance.stiffness
# [0, 1000, 1000], the controller of lwa3-zero-stiffness, the paper's zero-stiffness axis,
# whose pushes have no hand), the operator's hand coupled on x at k_h 150, 400 (the
# scenario's), 1000 and 3000 N/m (world.forces[0].stiffness, its damping the scenario's
# 20 N s/m). Why: an arm asked for no stiffness has nothing of its own to hold it; it
# follows the hand, which alone sets where it rests, and the force it feels is D_x v +
# Lambda a alone; a K that friction or the compensation leaves shows as a force against
# the displacement the hand imposes. At 3000 N/m the coupled loop is past its edge (tried
# with --set, NRIC, 4 s: joint 3 past its velocity limit at 1.3 s; robustness-lwa3-hand.yaml
# says why). Holds means here: no fault, no resync, Z(jw) x coherent at the hand's lines
# (its variance-fraction test is not judged on x: the desired impedance is a damper, which
# integrates any force offset the tare leaves into a drift off the lines), D_x within 10% of
# the 30 N s/m asked and K_x near 0: |K_x| at most hil/robustness.py's ZERO_K_TOL_N_M (a zero
# has no relative error; the identified K_x is committed as the k_x column); x's slope ratio
# is shown, not judged (a damper's displacement is in quadrature with the force: no e-f
# slope to compare); y and z as in every study. NRIC against
# the disturbance observer; the seeds vary the excitation's phases (world.phase_spread 1)
# and the sensor noise. 4 x 2 x 3 = 24 runs of 52 s (hil robustness --study
# lwa3-hand-zero): four whole periods of x's 0.08 Hz line after the tare and the first
# second, so that Z(jw) x is judged.
# NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  controller.impedance.stiffness: [[0.0, 1000.0, 1000.0]]
  world.forces.0.stiffness: [150.0, 400.0, 1000.0, 3000.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
