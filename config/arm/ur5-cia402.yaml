# The 6-DOF UR5-like arm of ur5-1k.yaml (the same arm, bounds and gains) over a CANopen bus: one CiA 402 servo node
# per joint in cyclic synchronous torque (node ids 2..7), the controller the master (NMT, SDO set-up, the 402
# state machine, SYNC, TPDO1/RPDO1 per node, heartbeats, EMCY). 500 Hz: six nodes at 1 kHz need 134 % of
# 1 Mbit/s (refused); at 500 Hz 67 %. Gear 8 with 16384 increments per motor rev is the encoder's 131072 counts
# per joint rev, and 1 per mille of the 1 N m rated torque x 8 is the law's 0.008 N m torque LSB, so the bus
# carries exactly what the law computes: lockstep is bit-identical to `bsm-hil sim` (tests/test_arm_drives.py).
name: ur5-cia402
description: UR5-like 6-DOF arm over six CiA 402 CST nodes (CANopen), BSM law at 500 Hz, 10 kHz plant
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
  rate_hz: 500
  xi0: 1.0
  input_map: computed_torque
  zeta_max: 0.999
  torque_lsb: 0.008  # N m: one per mille of the 1 N m rated torque x gear 8 (0x6071's step at the joint)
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
bus: {profile: cia402, node_ids: [2, 3, 4, 5, 6, 7], gear_ratio: [8, 8, 8, 8, 8, 8],
      encoder_increments: 16384, rated_torque_nm: 1.0}
