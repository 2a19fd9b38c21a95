# The golden trace's run: thesis Fig. 5.4 (ch5_fig5_4.yaml) cut to 20 ms, with a 0.2 ms computation
# delay (so the RPDOs and the second TIME frame sit at t_k + 0.2 ms) and the plant's ground truth every
# 1 ms (record_decimation 10 of the 0.1 ms sub-steps) to keep the committed file small.
# Regenerate golden.mcap with:  .venv/bin/python tests/trace/make_golden.py
name: golden
description: ch5_fig5_4 for 20 ms, computation delay 0.2 ms (golden trace of tests/trace)
duration_s: 0.02
arm:
  model: two_link_planar
  parameters:
    m1: 5.0
    I1: 0.104
    l1: 0.5
    lg1: 0.25
    m2: {real: 5.0, nominal: 6.0, range: [5.0, 7.0]}
    I2: {real: 0.104, nominal: 0.125, range: [0.104, 0.1456]}
    l2: 0.5
    lg2: 0.25
  limits: {theta_max: 3.141592653589793, dtheta_max: 0.7, ddtheta_max: 3.0}
  initial_error: [0.02, 0.0]
trajectory:
  type: cosine
  offset: [0.0, -1.0]
  amplitude: [-0.5, -0.5]
  period_s: 6.0
plant:
  integrator: rk4
  substep_s: 1.0e-4
  record_decimation: 10
sensors:
  encoder_counts_per_rev: 16777216
actuators:
  rated_torque_nm: 100.0
  torque_unit: 1.0e-7
  max_torque_nm: 100.0
firmware:
  scheme: ch5_digital_robust
  period_s: 0.001
  computation_delay_s: 0.0002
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
  overrides: {alpha_m: 1.032, alpha_M: 1.250, nu: 3.0e-7, T_p: 1.0e-5, g_bar: 0.47, g_max: 1.0}
