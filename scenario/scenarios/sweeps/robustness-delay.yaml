# Delay from SYNC to the torque acting: 1 cycle (the bus's own: the command of SYNC k acts
# from SYNC k+1), 2 and 3 cycles (plant.delay_cycles holds it in the drives), at the
# scenario's 1 kHz; no controller knows of the extra delay. Every compensation, three seeds.
# 3 x 4 x 3 = 36 runs of 42 s (hil robustness --study delay): four whole periods of x's 0.1 Hz line after the tare and
# the first second, so Z(jw) x is judged; the seeds vary the excitation's phases (world.phase_spread 1)
# and the sensor noise.
# NRIC and the DOB run at the gains hil tune chose for planar-friction (scenario/tuned.yaml, docs/TUNING.md).
scenario: planar-friction
duration_s: 42
tuned: planar-friction
grid:
  plant.delay_cycles: [1, 2, 3]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [none, nric, dob, friction_ff]
