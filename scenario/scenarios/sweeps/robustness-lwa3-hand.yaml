# The operator's hand on the LWA3 (lwa3-sinusoid, 333 Hz: x is the hand's axis, K_x 50 N/m,
# D_x 30 N s/m asked): the hand's stiffness k_h 150, 400 (the scenario's), 1000 and
# 3000 N/m (world.forces[0].stiffness: a relaxed to a co-contracted arm, then a stiff grip)
# and its damping d_h 5 and 50 N s/m (world.forces[0].damping, about the scenario's 20).
# Why: the hand is the environment the arm is coupled to. The force is the hand's spring
# stretched as the arm lags, so stick-slip shows as f against e with the slope -k_h
# (docs/RESULTS.md, "Identification": friction_ff's negative K at 400 N/m), and coupled
# stability is at stake at the stiff end: the coupled x mode sqrt((K_x + k_h) / Lambda_x)
# goes from 0.9 to 3.5 Hz (Lambda_x ~ 6.2 kg), and the sim holds the hand's force over each
# 3 ms period (evaluated at its start), a lag acting as a negative damping of about
# k_h T / 2 (0.2 to 4.5 N s/m) against D_x plus d_h. Tried with --set (NRIC, 4 s): at
# d_h 5 the coupled loop holds at 1500 N/m and diverges at 2000 and 3000 (joint 3 past its
# 1.5 rad/s limit within 1.7 s, with the phases at 0 too, so not the hand's start), while
# d_h 50 holds 3000: the sweep straddles that edge. Holds still means the arm renders its
# own K_x and D_x (its force against its own displacement), whatever the hand. NRIC
# against the disturbance observer; the seeds vary the excitation's phases
# (world.phase_spread 1) and the sensor noise. 4 x 2 x 2 x 3 = 48 runs of 52 s (hil
# robustness --study lwa3-hand): four whole periods of x's 0.08 Hz line after the tare and
# the first second, so that Z(jw) x is judged.
# NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  world.forces.0.stiffness: [150.0, 400.0, 1000.0, 3000.0]
  world.forces.0.damping: [5.0, 50.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
