# Robustness to the nominal model's error (issue 20, docs/ROBUSTNESS.md): the controller's
# link masses 0.8-1.3x the URDF (the true links are 1.1x) and its rotor inertia 0-1.2x the
# truth (0.03 kg m^2 per joint at the joint), for impedance control alone, NRIC, the
# disturbance observer and friction feedforward, three seeds.
# 3 x 3 x 4 x 3 = 108 runs of 42 s (hil robustness --study model): four whole periods of x's 0.1 Hz line after the tare and
# the first second, so Z(jw) x is judged; the seeds vary the excitation's phases (world.phase_spread 1)
# and the sensor noise.
# NRIC and the DOB run at the gains hil tune chose for planar-friction (scenario/tuned.yaml, docs/TUNING.md).
scenario: planar-friction
duration_s: 42
tuned: planar-friction
grid:
  controller.nominal.mass_scale: [0.8, 1.1, 1.3]
  controller.nominal.armature: [[0.0, 0.0, 0.0], [0.018, 0.018, 0.018], [0.036, 0.036, 0.036]]
  world.phase_spread: [1.0]
seeds: [0, 1, 2]
compensation: [none, nric, dob, friction_ff]
