# The true friction 0.5-3x the shipped lwa3-sinusoid's (plant.friction_scale: every joint's
# Coulomb, breakaway and viscous friction, 300:1-600:1 gears), the controllers unchanged:
# friction_ff keeps its own model (80% of the unscaled truth), so its error grows with the
# scale. Every compensation, three seeds. 4 x 4 x 3 = 48 runs of 52 s (hil robustness
# --study lwa3-friction): four whole periods of x's 0.08 Hz line after the tare and the
# first second, so Z(jw) x is judged; the seeds vary the excitation's phases
# (world.phase_spread 1) and the sensor noise. NRIC and the DOB run at the gains hil tune
# chose for lwa3-sinusoid (scenario/tuned.yaml, docs/TUNING.md).
scenario: lwa3-sinusoid
duration_s: 52
tuned: lwa3-sinusoid
grid:
  plant.friction_scale: [0.5, 1.0, 2.0, 3.0]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [none, nric, dob, friction_ff]
