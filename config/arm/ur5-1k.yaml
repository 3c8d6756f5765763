# A 6-DOF arm from its URDF (config/arm/urdf/ur5_like.urdf: UR5 DH, masses and centres of mass as Universal Robots
# publishes them, cylinder inertias; scripts/dh_urdf.py) under the digital BSM law at 1 kHz with a 10 kHz plant,
# 17-bit encoders, 0.15 ms each way, 50 us jitter. Each joint follows its own sinusoid about a pose where gravity
# loads the shoulder and elbow (tens of N m), and a disturbance torque of a few percent of its limit acts on it.
# The bounds are tight enough that the constraints matter: see docs/arm.md for the margins measured.
name: ur5-1k
description: UR5-like 6-DOF arm from its URDF, digital BSM law at 1 kHz, 10 kHz plant
model: {urdf: urdf/ur5_like.urdf, base: base_link, tip: tool0, gravity: [0.0, 0.0, -9.81]}
joints:
  - {name: shoulder_pan, kb1: 0.01, kb2: 0.04, rho: 3.0, epsilon: 20.0, torque_limit: 150.0, gain_floor: 20.0,
     ref_amp: 0.6, ref_omega: 0.8, q0: 0.002, dq0: 0.485, armature: 1.0,
     disturbance: [{amp: 3.0, omega: 20.0}]}
  - {name: shoulder_lift, kb1: 0.01, kb2: 0.04, rho: 3.0, epsilon: 20.0, torque_limit: 150.0, gain_floor: 20.0,
     ref_amp: 0.4, ref_omega: 1.0, ref_offset: -1.2, q0: -1.198, dq0: 0.405, armature: 1.0,
     disturbance: [{amp: 5.0, omega: 15.0}]}
  - {name: elbow, kb1: 0.01, kb2: 0.04, rho: 3.0, epsilon: 20.0, torque_limit: 150.0, gain_floor: 20.0,
     ref_amp: 0.5, ref_omega: 1.1, ref_offset: 1.2, q0: 1.202, dq0: 0.555, armature: 0.5,
     disturbance: [{amp: 3.0, omega: 25.0}]}
  - {name: wrist_1, kb1: 0.01, kb2: 0.05, rho: 3.0, epsilon: 20.0, torque_limit: 28.0, gain_floor: 20.0,
     ref_amp: 0.6, ref_omega: 1.3, ref_offset: -1.5, q0: -1.497, dq0: 0.785, armature: 0.1,
     disturbance: [{amp: 0.3, omega: 30.0}]}
  - {name: wrist_2, kb1: 0.01, kb2: 0.05, rho: 3.0, epsilon: 20.0, torque_limit: 28.0, gain_floor: 20.0,
     ref_amp: 0.6, ref_omega: 1.5, q0: 0.003, dq0: 0.905, armature: 0.1,
     disturbance: [{amp: 0.2, omega: 35.0}]}
  - {name: wrist_3, kb1: 0.01, kb2: 0.05, rho: 3.0, epsilon: 20.0, torque_limit: 28.0, gain_floor: 20.0,
     ref_amp: 0.8, ref_omega: 1.7, q0: 0.003, dq0: 1.365, armature: 0.1,
     disturbance: [{amp: 0.05, omega: 40.0}]}
plant:
  rate_hz: 10000
sensors:
  encoder_cpr: 131072
  delay_up_s: 0.00015
  delay_down_s: 0.00015
  jitter_s: 0.00005
controller:
  law: bsm
  rate_hz: 1000
  xi0: 1.0
  input_map: computed_torque
  zeta_max: 0.999
  torque_lsb: 0.001
observer:
  kind: eso
  eso_order: 2
  eso_bandwidth: 120.0
  input_term: model
digital:
  switching: implicit
  implicit_horizon: 8.0
  disturbance_ff: true
  actuator_scaling: true
run:
  duration_s: 20.0
  seed: 0
