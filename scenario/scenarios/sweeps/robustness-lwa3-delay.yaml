# The LWA3 at its 333 Hz (lwa3-sinusoid): the delay from SYNC to the torque acting 1 cycle
# (the bus's own, the one NRIC's delay matching assumes), 3 and 8 cycles (plant.delay_cycles
# holds the command in the drives: 3, 9 and 24 ms), no controller knowing of the extra delay.
# NRIC against the disturbance observer; the seeds vary the excitation's phases
# (world.phase_spread 1) and the sensor noise. 3 x 2 x 3 = 18 runs of 52 s (hil robustness --study lwa3-delay): four whole periods of the operator's
# 0.08 Hz line on x after the tare and the first second, so Z(jw) x is judged.
# NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  plant.delay_cycles: [1, 3, 8]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
