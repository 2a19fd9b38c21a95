# ch5_fig5_4.yaml (hil/examples) cut to 1 s, ground truth every 10th integrator step (a small golden trace).
# The golden real-time trace tests/data/twin_ch5_fig5_4.mcap was recorded from this file with
#   hil run tests/data/twin_ch5_fig5_4.yaml --mode realtime --out DIR && cp DIR/trace.mcap tests/data/twin_ch5_fig5_4.mcap
name: twin_ch5_fig5_4
description: 'Thesis Fig. 5.4: digital robust control (5.37), (5.38), (5.45) of the
  2-link arm of sec. 5.5,

  T = 1 ms, kappa = 0, w = 0.992 (the lower end of the allowable window of Theorem
  5.2).

  Resolutions are far finer than a real drive''s (24-bit encoder, 1e-5 N m torque
  steps) so that

  the thesis''s claims can be checked; see ch5_fig5_4_realistic.yaml for a real drive''s.

  '
duration_s: 1.0
arm:
  model: two_link_planar
  parameters:
    m1: 5.0
    I1: 0.104
    l1: 0.5
    lg1: 0.25
    m2:
      real: 5.0
      nominal: 6.0
      range:
      - 5.0
      - 7.0
    I2:
      real: 0.104
      nominal: 0.125
      range:
      - 0.104
      - 0.1456
    l2: 0.5
    lg2: 0.25
  limits:
    theta_max: 3.141592653589793
    dtheta_max: 0.7
    ddtheta_max: 3.0
  initial_error:
  - 0.02
  - 0.0
trajectory:
  type: cosine
  offset:
  - 0.0
  - -1.0
  amplitude:
  - -0.5
  - -0.5
  period_s: 6.0
plant:
  integrator: rk4
  substep_s: 0.0001
  record_decimation: 10
sensors:
  encoder_counts_per_rev: 16777216
actuators:
  rated_torque_nm: 100.0
  torque_unit: 1.0e-07
  max_torque_nm: 100.0
firmware:
  scheme: ch5_digital_robust
  period_s: 0.001
  lam: 1.0
  k1: -1.0
  k2: -1.0
  q1: 0.01
  q2: 0.0
  q3: 0.01
  omega_d: 0.065
  omega_0: 0.08
  w: 0.992
  kappa: 0.0
design:
  state_set: tube
  overrides:
    alpha_m: 1.032
    alpha_M: 1.25
    nu: 3.0e-07
    T_p: 1.0e-05
    g_bar: 0.47
    g_max: 1.0
  printed:
    eps_t: 0.004357
    alpha_m: 1.032
    alpha_M: 1.25
    nu: 3.0e-07
    T_p: 1.0e-05
    g_bar: 0.47
    g_max: 1.0
    w_max: 2.12
    eps_min_plus_eps_t: 0.0575
    w_bar: 1.252
    w_under: 0.992
    omega: 0.065
bus:
  transport: local
