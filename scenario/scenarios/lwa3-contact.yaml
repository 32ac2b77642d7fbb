# A contact task on the LWA3 (lwa3-sinusoid's arm, plant and gains, 333 Hz): a constant push
# of 20 N presses the end effector down (-z) onto a stiff table 10 mm below its start, while
# an operator's hand moves it along x and sines push it along y, so that the impedance is
# still identified on x and y during the contact. At rest the desired impedance K_z = 1000
# N/m in series with the table predicts a contact force k_w (F - K_z d) / (K_z + k_w): 5 N
# at k_w = 1e3 N/m, 9.90 N at 1e5 (hil inspect's contact figures; issue 33).
name: lwa3-contact
description: "7-DOF LWA3 pushed down onto a stiff table (z) while an operator moves it along x and sines along y"
robot:
  gravity: true
  model: lwa3
  # the base turned 90 deg from home: the arm reaches along +y, so x is tangential and
  # Lambda_xx stays within 5% over +-5 cm (6.15-6.42 kg); along the reach (home's x) it
  # spans 6.3-23.5 kg, which the constant-Lambda comparison (paper footnote 4) cannot follow
  q0: [1.5708, 0.5, 0.0, 1.3, 0.0, 0.8, 0.0]
bus:
  spec: auto
run:
  rate_hz: 333
  duration_s: 25.0
  mode: lockstep
  tare_s: 0.5
controller:
  law: projection              # eq. (7)
  impedance:
    stiffness: [50.0, 1000.0, 1000.0]
    damping: [30.0, 300.0, 300.0]
    nullspace_damping: 2.0     # D_n [N m s/rad]
  nric:
    enabled: true
    gamma: 0.3
    # per joint (K_a + 1/gamma^2) ~ 0.3 M_ii / T, M_ii ~ N^2 J_m (the one-cycle-delay cap
    # is about M/T): big gains where the reflected inertia is big, so the residual friction
    # error breakaway / ((K_a + 1/gamma^2) K_P) stays ~1e-3 rad on the 600:1 joints
    k_aux: [490.0, 490.0, 140.0, 140.0, 30.0, 4.0, 4.0]
    k_p: [50.0, 50.0, 50.0, 50.0, 50.0, 50.0, 50.0]   # K_P T = 0.15
  nominal:
    mass_scale: 1.0
    # rotor inertia from the modules' data sheets, 10% below the true N^2 J_m: without it the
    # nominal wrist (M_77 ~ 5e-4 kg m^2) is unstable under the 333 Hz zero-order hold
    armature: [4.86, 4.86, 1.458, 1.458, 0.432, 0.1215, 0.1215]
  friction_ff:                 # the friction_ff baseline's own nominal model: 80% of the truth below
    coulomb: [9.6, 9.6, 4.32, 4.32, 1.28, 0.96, 0.96]     # [N m] joint side (truth N F_c: 12, 12, 5.4, 5.4, 1.6, 1.2, 1.2)
    viscous: [6.56, 6.56, 2.02, 2.02, 0.672, 0.448, 0.448] # [N m s/rad] (truth N^2 sigma2 + b_j: 8.2, 8.2, 2.53, 2.53, 0.84, 0.56, 0.56)
plant:
  ideal: false
  substep_s: 2.0e-4           # 0.2 ms: bristle mode omega h ~ 1 (planar) / 0.7 (LWA3) < 2
  mass_scale: 1.05
  drives:
    - &lwa3_big {gear_ratio: 600.0, rotor_inertia: 1.5e-5, torque_constant: 0.05, resistance: 0.8,
                 supply_voltage: 48.0, current_limit: 15.0, efficiency: 0.8, torque_scale: 0.05, rated_torque: 370.0}
    - *lwa3_big
    - &lwa3_mid {gear_ratio: 450.0, rotor_inertia: 8.0e-6, torque_constant: 0.04, resistance: 1.2,
                 supply_voltage: 48.0, current_limit: 10.0, efficiency: 0.8, torque_scale: 0.01, rated_torque: 176.0}
    - *lwa3_mid
    - {gear_ratio: 400.0, rotor_inertia: 3.0e-6, torque_constant: 0.025, resistance: 2.5,
       supply_voltage: 48.0, current_limit: 5.0, efficiency: 0.8, torque_scale: 0.01, rated_torque: 41.6}
    - {gear_ratio: 300.0, rotor_inertia: 1.5e-6, torque_constant: 0.02, resistance: 3.5,
       supply_voltage: 48.0, current_limit: 4.0, efficiency: 0.8, torque_scale: 0.01, rated_torque: 20.1}
    - {gear_ratio: 300.0, rotor_inertia: 1.5e-6, torque_constant: 0.02, resistance: 3.5,
       supply_voltage: 48.0, current_limit: 2.0, efficiency: 0.8, torque_scale: 0.01, rated_torque: 9.6}
  friction:
    - &lwa3_fr_big {coulomb: 0.02, stiction: 0.026, stribeck_velocity: 20.0, viscous: 2.0e-5, sigma0: 200.0, sigma1: 0.3, joint_damping: 1.0}
    - *lwa3_fr_big
    - &lwa3_fr_mid {coulomb: 0.012, stiction: 0.016, stribeck_velocity: 20.0, viscous: 1.0e-5, sigma0: 150.0, sigma1: 0.2, joint_damping: 0.5}
    - *lwa3_fr_mid
    - &lwa3_fr_small {coulomb: 0.004, stiction: 0.005, stribeck_velocity: 20.0, viscous: 4.0e-6, sigma0: 80.0, sigma1: 0.1, joint_damping: 0.2}
    - *lwa3_fr_small
    - *lwa3_fr_small
world:
  forces:
    # x: the operator's hand (two lines below the x axis' sqrt(50 / 6.2) / 2 pi = 0.45 Hz,
    # faster than lwa3-sinusoid's 0.08 and 0.25 Hz so that 25 s hold four whole periods of
    # each: hil.frequency judges Z(jw) x); y: lwa3-sinusoid's two sines
    - {kind: operator, axis: x, amplitude: [0.04, 0.02], frequency: [0.2, 0.35], stiffness: 400.0, damping: 20.0, start_s: 0.5}
    - {kind: sines, axis: y, amplitude: [25.0, 10.0], frequency: [0.3, 0.8], start_s: 0.5}
    # z: the push down (ramped in over 0.5 s after the tare window) onto the table: a
    # unilateral spring-damper 10 mm below the start (evaluated at every plant substep,
    # sim_target/world.py); its stiffness is what robustness-lwa3-contact sweeps
    - {kind: constant, axis: z, amplitude: [-20.0], start_s: 0.5, ramp_s: 0.5}
    - {kind: wall, axis: z, position: -0.01, stiffness: 1.0e+4, damping: 50.0, ramp_s: 0.0}
  sensor:
    noise_n: 0.1
    noise_nm: 0.005
    offset_n: [0.5, -0.3, 1.2]
