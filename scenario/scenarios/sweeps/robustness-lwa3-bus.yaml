# The LWA3 at its 333 Hz (lwa3-sinusoid) on a lossy bus: each cyclic TPDO to the master and each
# torque RPDO to the drives lost with the same probability, 0, 5, 10, 20 and 30% (bus.loss, drawn
# from run.seed on streams of their own, from cycle 1 on; one seed loses the same frames under
# both compensations). A lost TPDO makes its joint stale for the cycle (the master reuses its
# last values, NRIC's auxiliary input decays for it; the F/T sensor's force is held); a lost RPDO
# leaves the drive on the torque it latched last, one more cycle of delay at random. Past the
# stale-TPDO time (20 ms: a node's 8th lost TPDO in a row) the master stops the run, whatever
# the compensation: in 52 s (17316 cycles, 8 nodes) that is expected in about 30% of the runs
# at 20% loss and in every run at 30% (a Monte Carlo of that rule, 400 runs a level: none at
# 10%, 5% at 15%), so the sweep ends where the bus itself breaks every method. NRIC against
# the disturbance observer; the seeds vary the excitation's phases (world.phase_spread 1), the
# noise and the losses.
# 5 x 2 x 3 = 30 runs of 52 s (hil robustness --study lwa3-bus): four whole periods of the
# operator's 0.08 Hz line on x after the tare and the first second, so Z(jw) x is judged.
# NRIC and the DOB run at the gains hil tune chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  bus.loss:
    - {tpdo: 0.0, rpdo: 0.0}
    - {tpdo: 0.05, rpdo: 0.05}
    - {tpdo: 0.1, rpdo: 0.1}
    - {tpdo: 0.2, rpdo: 0.2}
    - {tpdo: 0.3, rpdo: 0.3}
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [nric, dob]
