# The barrier sliding mode law exactly as printed (eqs. 18, 31-33): u = G^-1 (u1 + u2) with
# G = M^-1 and the model-free observer. The PLANT keeps the corrected readings A1-A3: the
# printed M12 is indefinite, so the printed model cannot be simulated as a physical arm.
name: paper-printed
description: The law exactly as printed (u = G^-1 (u1 + u2), model-free observer eq. 18), on the corrected plant
model:
  m1: 0.2
  m2: 0.6
  l1: 0.6
  l2: 0.3
  g: 9.8
  m12: corrected        # A1: v2 + v3 cos(beta)
  coriolis: sin         # A2: v3 sin(beta) [...]
  upsilon5: m2_g_l2     # A3: v5 = m2 g l2
plant:
  rate_hz: 10000
  # q*(0) = [0, 0], q*'(0) = [0.9, 1.0]. D1(0) = [0.03, 0.015], D2(0) = [0.0425, 0.018]
  # -> s(0) = [0.0875, 0.0405] = 0.1 Ks.
  q0: [0.03, 0.015]
  dq0: [0.9425, 1.018]
  torque_limit: [50.0, 50.0]
  disturbance:
    joint1: [{amp: 0.5, omega: 30.0}]
    joint2: [{amp: 0.8, omega: 15.0}]
sensors:
  encoder_cpr: 4194304    # 22 bit/rev (1.5 urad, negligible here); int24 on the bus covers +-2 rev
  delay_up_s: 0.0
  delay_down_s: 0.0
  jitter_s: 0.0
reference:
  amp: [1.0, 1.0]
  omega: [0.9, 1.0]
controller:
  law: bsm
  rate_hz: 10000
  rho: [1.5, 1.5]
  kb1: [0.25, 0.15]
  kb2: [0.5, 0.18]
  epsilon: [13.0, 6.0]
  xi0: 1.0              # A8
  xi1: 0.0
  h_mode: printed       # A6 as printed; h0 = h1 = 0 (no values given), so it vanishes
  smc_gain: [5.0, 3.0]
  input_map: printed    # A10: u = G^-1 (u1 + u2), G = M^-1
  zeta_max: 0.999       # A11
  torque_limit: [30.0, 30.0]
  torque_lsb: 0.001
observer:
  input_term: none      # eq. 18 as printed (with x2_hat restored, A4)
run:
  duration_s: 20.0
  seed: 0
