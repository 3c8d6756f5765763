# A 3-DOF elbow arm: the first three joints of a PUMA-560-like arm (config/arm/urdf/puma560_like.urdf, written
# by scripts/dh_urdf.py from Armstrong, Khatib and Burdick 1986 as tabulated in Corke's Robotics Toolbox), tip
# link3: the wrist's three joints are held at 0 and ride along as one rigid body. The armature is each motor's
# rotor inertia times its gear ratio squared from the same table (Jm = 200e-6 kg m^2; G = 62.6, 107.8, 53.7).
# Digital BSM law at 1 kHz, 10 kHz plant, 17-bit encoders, 0.15 ms each way, 50 us jitter; bounds tight enough
# that the constraints matter (docs/arm.md has the margins measured).
name: puma560-3dof-1k
description: PUMA-560-like elbow arm (3 joints, wrist held), digital BSM law at 1 kHz, 10 kHz plant
model: {urdf: urdf/puma560_like.urdf, base: base_link, tip: link3, gravity: [0.0, 0.0, -9.81]}
joints:
  - {name: waist, kb1: 0.01, kb2: 0.04, rho: 3.0, epsilon: 20.0, torque_limit: 97.6, gain_floor: 20.0,
     ref_amp: 0.6, ref_omega: 0.8, q0: 0.002, dq0: 0.485, armature: 0.784,
     disturbance: [{amp: 3.0, omega: 20.0}]}
  - {name: shoulder, kb1: 0.01, kb2: 0.04, rho: 3.0, epsilon: 20.0, torque_limit: 186.4, gain_floor: 20.0,
     ref_amp: 0.4, ref_omega: 1.0, ref_offset: -0.5, q0: -0.498, dq0: 0.405, armature: 2.325,
     disturbance: [{amp: 5.0, omega: 15.0}]}
  - {name: elbow, kb1: 0.01, kb2: 0.04, rho: 3.0, epsilon: 20.0, torque_limit: 89.4, gain_floor: 20.0,
     ref_amp: 0.5, ref_omega: 1.2, ref_offset: 0.5, q0: 0.502, dq0: 0.605, armature: 0.577,
     disturbance: [{amp: 3.0, omega: 25.0}]}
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
  torque_lsb: 0.01  # N m per count: the bus profile's int16 torque carries +-327.7 N m (docs/arm.md)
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
