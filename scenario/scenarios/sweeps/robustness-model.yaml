# Robustness to the nominal model's error (issue 20, docs/ROBUSTNESS.md): the controller's
# link masses 0.8-1.3x the URDF (the true links are 1.1x) and its rotor inertia 0-1.2x the
# truth (0.03 kg m^2 per joint at the joint), for impedance control alone, NRIC, the
# disturbance observer and friction feedforward, three sensor-noise seeds.
# 3 x 3 x 4 x 3 = 108 runs of 25 s (hil sweep robustness-model).
scenario: planar-friction
duration_s: 25
grid:
  controller.nominal.mass_scale: [0.8, 1.1, 1.3]
  controller.nominal.armature: [[0.0, 0.0, 0.0], [0.018, 0.018, 0.018], [0.036, 0.036, 0.036]]
seeds: [0, 1, 2]
compensation: [none, nric, dob, friction_ff]
