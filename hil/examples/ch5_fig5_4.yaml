name: ch5_fig5_4
description: |
  Thesis Fig. 5.4: digital robust control (5.37), (5.38), (5.45) of the 2-link arm of sec. 5.5,
  T = 1 ms, kappa = 0, w = 0.992 (the lower end of the allowable window of Theorem 5.2).
  Resolutions are far finer than a real drive's (24-bit encoder, 1e-5 N m torque steps) so that
  the thesis's claims can be checked; see ch5_fig5_4_realistic.yaml for a real drive's.
duration_s: 6.0
arm:
  model: two_link_planar
  parameters:            # Tables 5.1 and 5.2 (kg, kg m^2, m)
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
trajectory:              # (5.118)
  type: cosine
  offset: [0.0, -1.0]
  amplitude: [-0.5, -0.5]
  period_s: 6.0
plant:
  integrator: rk4
  substep_s: 1.0e-4      # the thesis used Euler at 0.1 ms
sensors:
  encoder_counts_per_rev: 16777216      # 24 bit
actuators:
  rated_torque_nm: 100.0
  torque_unit: 1.0e-7                   # 1e-5 N m per count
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
  # tube: the thesis's own state sets for sec. 5.5 ((5.115)-(5.116), sec. 5.4.2), self-consistent
  # here: eps_0 + eps_t = 0.034 <= omega_0 = 0.08 (e(0) inside), the bound omega = 0.065 <= omega_0
  # (the state stays inside), the tube inside the joint box (5.90)-(5.91). The worst cases are all
  # given (printed), so the reading changes only the computed values shown beside them; the
  # mechanical box would give g_max < 0 (5.A12)
  state_set: tube
  # the thesis's printed worst cases (sec. 5.5); `hil design` shows the computed ones beside them
  overrides: {alpha_m: 1.032, alpha_M: 1.250, nu: 3.0e-7, T_p: 1.0e-5, g_bar: 0.47, g_max: 1.0}
  printed: {eps_t: 4.357e-3, alpha_m: 1.032, alpha_M: 1.250, nu: 3.0e-7, T_p: 1.0e-5, g_bar: 0.47,
            g_max: 1.0, w_max: 2.12, eps_min_plus_eps_t: 0.0575, w_bar: 1.252, w_under: 0.992, omega: 0.065}
