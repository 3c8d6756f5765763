# The product's loop at 2 kHz: digital-1k.yaml's law and plant with the rate a number. Every gain is the same
# physical quantity as at 1 kHz: the Kalman-type ESO's noise model is per second (rate noise density) and per
# sample (the encoder's LSB^2 / 12), so its discrete gain follows from the rate; the implicit switching's
# horizon is in periods, so 8 ms is 16 periods here; the gain floor [rad/s^2], the delays [s] and the bounds are
# unchanged. Nothing was tuned on seeds (docs/digital.md, "one law across rates").
name: digital-2k
description: 2 kHz, 17-bit encoders, 0.15 ms each way, 50 us jitter, digital BSM law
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
  rate_hz: 2000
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
  kind: kalman              # Kalman-type ESO (docs/digital.md, round 2): gain from the encoder's noise
  eso_order: 2              # states q, q', d, d'
  encoder_cpr: 131072          # measurement noise LSB^2 / 12, LSB = 2 pi / cpr (the firmware's own encoder)
  kalman_rate_noise: 5.0e+5 # density of the white noise driving d'' [(rad/s^4)^2 s]
  kalman_init_sd: [0.05, 10.0, 500.0, 5000.0]  # prior sd of q', d, d', d'' at start: start-up gains (harsh-1k's, chosen on seeds 500..519)
  input_term: model
digital:
  switching: implicit
  implicit_horizon: 16.0    # joint 2: s decays over ~8 ms inside the boundary layer (16 periods of 0.5 ms)
  horizon_factor: [8.0, 1.0]  # joint 1 horizon x8 (64 ms, as at 1 kHz): its torque steps stay out of joint 2
  disturbance_ff: true
  delay_compensation_s: 0.0   # round 1's constant-acceleration prediction (off; the timeline replaces it)
  gain_cap: 0.0
  gain_floor: [10.0, 20.0]  # [rad/s^2] k >= this near zeta = 0 (A7 gives eps/2 = [6.5, 3]): the start-up transient
  actuator_scaling: true    # u2 of both joints scaled together to fit the torque limits
  sample_delay_s: 0.000175    # delay_up + mean sample age (jitter / 2): the sample's instant before the tick
  actuator_delay_s: 0.00015  # delay_down: when this tick's torque starts acting (prediction horizon)
plausibility:               # the firmware's encoder monitor (docs/safety.md); these are the defaults
  enabled: true
  max_speed: [10.0, 10.0]   # [rad/s] the joints' physical top speed: a faster change is a sensor fault
  max_accel: auto           # [rad/s^2] auto: 2x what the torque limits reach on the nominal model
  sample_jitter_s: 0.0001   # uncertainty of the sampling instant (must cover sensors.jitter_s)
  max_implausible: 2        # implausible samples within `window` that fault (each one is rejected)
  window: 20
  residual_limit: [4.0, 2.0]  # [N m] torque the nominal model may leave unexplained (measured max 1.7 / 1.1)
  residual_bandwidth: 50.0  # [rad/s] poles of the residual observer
  residual_hold: 3          # samples in a row over the limit that fault (stuck encoder, jammed joint)
  settle_s: 0.1             # judged from this long after enable
run:
  duration_s: 20.0
  seed: 0
