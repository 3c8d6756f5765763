# digital-1k (see that file) from a reaching start: |zeta(0)| = 0.8 on both joints.
name: digital-1k-reaching
description: digital-1k from a reaching start, |zeta(0)| = 0.8
model: {m1: 0.2, m2: 0.6, l1: 0.6, l2: 0.3, g: 9.8, m12: corrected, coriolis: sin, upsilon5: m2_g_l2}
plant:
  rate_hz: 10000
  q0: [0.2, 0.108]           # D1(0) = [0.2, 0.108], D2(0) = [0.4, 0.162]: s(0) = 0.8 Ks (reaching)
  dq0: [1.3, 1.162]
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
  input_map: computed_torque
  zeta_max: 0.999
  torque_limit: [12.0, 5.0]
  torque_lsb: 0.001
observer:
  kind: eso
  eso_bandwidth: 200.0      # all poles at -200 rad/s (0.2 rad per 1 ms tick)
  eso_order: 2              # estimate the disturbance and its rate
  input_term: model
  x2_init: [1.3, 1.162]     # observer starts on the true velocity: the controller sees zeta(0) = 0.8
digital:
  switching: implicit
  implicit_horizon: 8.0     # s decays over ~8 ms inside the boundary layer
  disturbance_ff: true
  delay_compensation_s: 0.0   # measured: no gain here (docs/digital.md)
  gain_cap: 0.0
  actuator_scaling: true    # u2 of both joints scaled together to fit the torque limits
run:
  duration_s: 20.0
  seed: 0
