# Paper Fig. 3(a): ideal torque sources, perfect nominal model. Control law (10).
name: planar-ideal
description: "3-DOF planar arm, ideal actuators, perfect model: impedance alone already exact (Fig. 3a)"
robot:
  gravity: false                # the arm moves in a horizontal plane
  model: planar3
bus:
  spec: auto
run:
  rate_hz: 1000
  duration_s: 25.0
  mode: lockstep
  tare_s: 0.5
controller:
  law: parameterization        # eq. (10)
  impedance:
    stiffness: [50.0, 1000.0]  # K [N/m], x and y
    damping: [30.0, 300.0]     # D [N s/m]
    nullspace_damping: 5.0     # k_nv [1/s] of the velocity suppression
  nric:
    enabled: true
    # one-cycle delay caps the loop gain: (K_a + 1/gamma^2) T < lambda_min(M) ~ 0.009-0.012
    # kg m^2 for this arm without rotor inertia, so K_a + 1/gamma^2 = 8.25 N m s/rad
    gamma: 0.4
    k_aux: [2.0, 2.0, 2.0]
    k_p: [20.0, 20.0, 20.0]
plant:
  ideal: true
world:
  forces:
    # Excitation designed for the identification (docs/RESULTS.md, "Excitation"): two
    # frequencies per axis so that k, d and m separate; all below each axis' natural
    # frequency sqrt(K/Lambda) (x 0.78 Hz, y 3.9 Hz) so that K e dominates m a; no frequency
    # shared between the axes (the off-diagonal Lambda_xy would correlate them); forces of
    # the order of the joints' breakaway torque seen at the end effector, so that without
    # NRIC stiction holds the arm for much of each cycle, as in the paper's Fig. 3(b)
    - {kind: sines, axis: x, amplitude: [3.0, 1.5], frequency: [0.1, 0.3], start_s: 0.5}
    - {kind: sines, axis: y, amplitude: [12.0, 6.0], frequency: [0.35, 0.95], start_s: 0.5}
