name: ch2_robust
description: |
  Thesis sec. 2.5 Experiment II: robust control (2.6), (2.10), (2.11) of the same 2-link DD arm with
  gamma (2.9) computed from the +-20 % parameter region, eps_P = 0.2, eps_V = 4.0, sampled at 1.36 ms
  (the naive discretization Ch.5 warns about: expect heavy chattering, as the thesis saw).
duration_s: 6.0
arm:
  model: two_link_planar
  parameters:
    m1: 20.0
    lg1: 0.125
    l1: 0.25
    l2: 0.3
    lg2: 0.15
    I1: {real: 0.75625, nominal: 0.6875, range: [0.55, 0.825]}
    m2: {real: 14.72, nominal: 12.8, range: [10.24, 15.36]}
    I2: {real: 0.1818, nominal: 0.202, range: [0.1616, 0.2424]}
  limits: {theta_max: 3.141592653589793, dtheta_max: 5.0, ddtheta_max: 30.0}
trajectory:              # (2.33)
  type: two_link_cartesian_cosine
  l1: 0.25
  l2: 0.3
  x0: 0.0
  ax: 0.35
  y0: 0.35
  ay: 0.0
  omega: 3.141592653589793
  elbow: 1
plant:
  integrator: rk4
  substep_s: 4.0e-5      # 1.36 ms / 34
sensors:
  encoder_counts_per_rev: 16777216
actuators:
  rated_torque_nm: 100.0
  torque_unit: 1.0e-7
  max_torque_nm: 100.0
firmware:
  scheme: ch2_robust
  period_s: 0.00136
  eps_P: 0.2
  eps_V: 4.0
design:
  # state_set: not set, the Ch.2 gains do not use it: alpha, beta (2.3)-(2.4) must hold for any theta,
  # so they are always taken over the whole joint box
  printed: {gamma: 3.39, lam: 10.0}
