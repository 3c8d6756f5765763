# The 3-DOF PUMA-560-like elbow arm of puma560-3dof-1k.yaml (the same arm, bounds and gains) over a drive bus: one
# ODrive axis per joint (CAN Simple, node ids 2, 3, 4), the controller driving each as it drives the two-link
# arm's (Clear_Errors -> CLOSED_LOOP_CONTROL -> torque mode, Set_Input_Torque every period, the axis watchdog).
# 500 Hz: three axes at 1 kHz need 81 % of 1 Mbit/s (refused, over 80 %); at 500 Hz 41 %. The torque LSB is a
# power of two (1/128 N m) so that f32 carries every torque exactly and gear 1 keeps the estimates' f32 rev exact:
# lockstep is bit-identical to `bsm-hil sim` of this file (tests/test_arm_drives.py).
name: puma-odrive
description: PUMA-560-like elbow arm (3 joints, wrist held) over three ODrive axes (CAN Simple), BSM law at 500 Hz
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
  rate_hz: 500
  xi0: 1.0
  input_map: computed_torque
  zeta_max: 0.999
  torque_lsb: 0.0078125  # 1/128 N m: every torque on this grid is exact in Set_Input_Torque's f32 (docs/arm.md)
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
bus: {profile: odrive-cansimple, node_ids: [2, 3, 4]}
