name: ch2_adaptive_robust
description: |
  Thesis sec. 2.5 Experiment I: adaptive robust control (2.6), (2.10), (2.20), (2.21) of the 2-link
  direct-drive arm (l1 = 0.25 m, l2 = 0.30 m), sampled at 1.36 ms as on the rig. The rig's true
  parameters are not printed: the nominal physical parameters below reproduce the printed
  estimates phi^ = (1.8, 0.48, 0.49) exactly, and the plant's real values are a documented
  perturbation within the +-20 % the text mentions (m2 +15 %, I2 -10 %, I1 +10 %; phi = (1.989,
  0.552, 0.513)). The end-effector path (2.33) x = 0.35 cos(pi t), y = 0.35 is mapped to joint space
  by inverse kinematics (elbow theta2 > 0).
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
  scheme: ch2_adaptive_robust
  period_s: 0.00136
  eps_P: 0.03
  eps_V: 0.6
  adapt_eps: 0.0299
  adapt_rho: 0.35
  gamma0: 0.0
  adapt_delta: 0.01
# no design section: the adaptive scheme estimates gamma on line (2.21) and has no worst cases,
# so design.state_set does not apply
metrics:
  bound_after_s: 2.0     # Theorem 2.2 holds after some finite time; the thesis sees it after 2 s
