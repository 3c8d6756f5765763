# The paper's example (config/paper.yaml) on the N-joint path: the arm from config/arm/urdf/paper_two_link.urdf
# through Pinocchio, the per-joint law of firmware_py.core.controller_n, the N-joint plant. Every setting is
# paper.yaml's; `bsm-hil sim` gives the same metrics (tests/test_arm.py, to 1e-9). Needs bsm-hil[urdf].
name: paper-urdf
description: Paper two-link example from its URDF (N-joint path), 10 kHz, start inside
model: {urdf: urdf/paper_two_link.urdf, base: base, tip: tool0, gravity: [0.0, 0.0, -9.8]}
joints:
  - {name: alpha, kb1: 0.25, kb2: 0.5, rho: 1.5, epsilon: 13.0, smc_gain: 5.0, torque_limit: 30.0,
     ref_amp: 1.0, ref_omega: 0.9, q0: 0.03, dq0: 0.9425, drive_limit: 50.0,
     disturbance: [{amp: 0.5, omega: 30.0}]}
  - {name: beta, kb1: 0.15, kb2: 0.18, rho: 1.5, epsilon: 6.0, smc_gain: 3.0, torque_limit: 30.0,
     ref_amp: 1.0, ref_omega: 1.0, q0: 0.015, dq0: 1.018, drive_limit: 50.0,
     disturbance: [{amp: 0.8, omega: 15.0}]}
plant:
  rate_hz: 10000
sensors:
  encoder_cpr: 4194304
  delay_up_s: 0.0
  delay_down_s: 0.0
  jitter_s: 0.0
controller:
  law: bsm
  rate_hz: 10000
  xi0: 1.0
  xi1: 0.0
  h_mode: "off"
  input_map: torque
  zeta_max: 0.999
  torque_lsb: 0.001
observer:
  input_term: input
  lambda2_init: 150.0
  lambda2_min: 150.0
  lambda2_max: 1000.0
  gamma: 20.0
  filter_tau: 0.01
  alpha_eq: 0.6
  levant_ratio: 1.5
run:
  duration_s: 20.0
  seed: 0
