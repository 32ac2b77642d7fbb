# Paper Fig. 3(b): motor model, 100:1 gears, stick-slip friction, joint damping. Law (10).
name: planar-friction
description: "3-DOF planar arm, RBE01811-class motors, 100:1, stick-slip friction: impedance alone too stiff, NRIC recovers (Fig. 3b)"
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
  law: parameterization
  impedance:
    stiffness: [50.0, 1000.0]
    damping: [30.0, 300.0]
    nullspace_damping: 5.0
  nric:
    enabled: true
    gamma: 0.3                 # 1/gamma^2 = 11.1 N m s/rad; 0.1 diverges on planar-ideal, held here in the gains sweep (docs/TUNING.md, ROBUSTNESS.md; the paper gives no gamma)
    k_aux: [20.0, 20.0, 20.0]
    k_p: [150.0, 150.0, 150.0] # K_P T = 0.15: residual stiction error breakaway / (G K_P) = 0.4 mrad
  nominal:
    mass_scale: 1.0
    armature: [0.0, 0.0, 0.0]  # the controller does not know the rotor inertia
  friction_ff:                 # the friction_ff baseline's own nominal model: 80% of the truth below
    coulomb: [1.2, 1.2, 1.2]   # [N m] joint side (truth 100 x 0.015 = 1.5; breakaway 2.0)
    viscous: [0.56, 0.56, 0.56] # [N m s/rad] (truth 100^2 x 2e-5 + 0.5 = 0.7)
plant:
  ideal: false
  substep_s: 2.0e-4           # 0.2 ms: bristle mode omega h ~ 1 (planar) / 0.7 (LWA3) < 2
  mass_scale: 1.1              # true links 10% heavier than the nominal model
  drives:
    # Kollmorgen RBE01811-C catalogue values (see docs/ROBOTS.md for the source): K_t
    # 0.121 N m/A (K_e 12.7 V/krpm), 0.753 ohm, 67 V design voltage, peak 3.04 N m,
    # continuous stall 0.856 N m; the rotor inertia is not in that source (kept, unverified)
    - &rbe01811
      gear_ratio: 100.0
      rotor_inertia: 3.0e-6    # motor side [kg m^2] -> 0.03 kg m^2 at the joint
      torque_constant: 0.121   # [N m/A]
      resistance: 0.753        # [ohm]
      supply_voltage: 67.0     # [V]
      current_limit: 25.1      # [A] = peak 3.04 N m / K_t -> 304 N m at the joint (x 0.9)
      current_bandwidth_hz: 2000.0
      efficiency: 0.9
      torque_scale: 0.01
      rated_torque: 77.0       # continuous stall 0.856 N m x 100 x 0.9 [N m]
    - *rbe01811
    - *rbe01811
  friction:
    - &planar_friction
      coulomb: 0.015           # motor side [N m] -> 1.5 N m at the joint
      stiction: 0.02           # breakaway [N m] -> 2.0 N m at the joint
      stribeck_velocity: 10.0  # motor side [rad/s]
      viscous: 2.0e-5          # motor side [N m s/rad] -> 0.2 N m s/rad at the joint
      sigma0: 100.0            # bristle stiffness, motor side [N m/rad]
      sigma1: 0.2
      joint_damping: 0.5       # [N m s/rad]
    - *planar_friction
    - *planar_friction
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
  sensor:
    noise_n: 0.05
    offset_n: [0.3, -0.2, 0.1]
