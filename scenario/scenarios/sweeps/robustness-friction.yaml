# The true friction 0.5-3x the shipped planar-friction (plant.friction_scale: every joint's
# Coulomb, breakaway and viscous friction), the controllers unchanged: friction_ff keeps its
# own model (80% of the unscaled truth), so its error grows with the scale, as a real
# friction model's does with wear and temperature. Every compensation, three seeds.
# 4 x 4 x 3 = 48 runs of 42 s (hil robustness --study friction): four whole periods of x's 0.1 Hz line after the tare and
# the first second, so Z(jw) x is judged; the seeds vary the excitation's phases (world.phase_spread 1)
# and the sensor noise.
# NRIC and the DOB run at the gains hil tune chose for planar-friction (scenario/tuned.yaml, docs/TUNING.md).
scenario: planar-friction
duration_s: 42
tuned: planar-friction
grid:
  plant.friction_scale: [0.5, 1.0, 2.0, 3.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [none, nric, dob, friction_ff]
