# The digital-1k loop (1 kHz, 17-bit, 0.15 ms each way, 50 us jitter, [12, 5] N m) with the paper's
# law transcribed naively: explicit sign(s), gains as torques, super-twisting observer with the input
# term (the reading that holds at 10 kHz, config/paper.yaml). The baseline for docs/digital.md.
name: digital-1k-naive
description: digital-1k loop with the paper law transcribed naively (explicit sign, gains as torques, STO)
model: {m1: 0.2, m2: 0.6, l1: 0.6, l2: 0.3, g: 9.8, m12: corrected, coriolis: sin, upsilon5: m2_g_l2}
plant:
  rate_hz: 10000
  q0: [0.03, 0.015]          # D1(0) = [0.03, 0.015], D2(0) = [0.0425, 0.018]: s(0) = 0.1 Ks
  dq0: [0.9425, 1.018]
  torque_limit: [12.0, 5.0]
  disturbance:
    joint1: [{amp: 0.5, omega: 30.0}]
    joint2: [{amp: 0.8, omega: 15.0}]
sensors:
  encoder_cpr: 131072        # 17 bit/rev
  delay_up_s: 0.00015
  delay_down_s: 0.00015
  jitter_s: 0.00005
reference: {amp: [1.0, 1.0], omega: [0.9, 1.0]}
controller:
  law: bsm
  rate_hz: 1000
  rho: [1.5, 1.5]
  kb1: [0.25, 0.15]
  kb2: [0.5, 0.18]
  epsilon: [13.0, 6.0]
  xi0: 1.0
  xi1: 0.0
  h_mode: "off"
  smc_gain: [5.0, 3.0]
  input_map: torque
  zeta_max: 0.999
  torque_limit: [12.0, 5.0]
  torque_lsb: 0.001
observer:
  kind: super_twisting
  input_term: input
run:
  duration_s: 20.0
  seed: 0
