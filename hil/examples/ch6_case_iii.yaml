name: ch6_case_iii
description: |
  Thesis Fig. 6.5, Table 6.5 case (iii): hierarchical robust control II of the 3-DOF arm of sec. 6.6,
  upper loop T_low = 8 ms (linearizing input, desired samples, switching gain), lower loop
  T_high = 0.5 ms (switching input), p = 3, eps = 0.002. Fine resolutions (24-bit encoder,
  1e-5 N m torque steps) so that the claims of Theorem 6.1 can be checked.
duration_s: 3.0
arm:
  model: three_dof
  parameters:            # Tables 6.3 and 6.4 (kg, kg m^2, m)
    I1z: 0.4
    m2: 8.0
    I2x: 0.4
    I2y: 0.4
    I2z: 0.4
    lg2: 0.25
    la: 0.5
    lg3: 0.25
    m3: {real: 6.0, nominal: 9.0, range: [6.0, 12.0]}
    I3x: {real: 0.3, nominal: 0.6, range: [0.3, 0.9]}
    I3y: {real: 0.3, nominal: 0.6, range: [0.3, 0.9]}
    I3z: {real: 0.3, nominal: 0.6, range: [0.3, 0.9]}
  limits: {theta_max: 3.141592653589793, dtheta_max: 2.0, ddtheta_max: 5.0}
trajectory:              # (6.54)
  type: cosine
  offset: [-1.0, 0.0, -1.0]
  amplitude: [0.5, -0.5, -0.5]
  period_s: 6.0
plant:
  integrator: rk4
  substep_s: 1.0e-4      # the thesis used Euler at 0.1 ms
sensors:
  encoder_counts_per_rev: 16777216
actuators:
  rated_torque_nm: 100.0
  torque_unit: 1.0e-7
  max_torque_nm: 100.0
firmware:
  scheme: ch6_hierarchical
  period_s: 0.0005       # T_high
  upper_period_s: 0.008  # T_low
  lam: 1.0
  eps: 0.002
  k: 0.3
  p: 3.0
design:
  # tube: g_max (6.28) over the set the bound keeps the state in (||e|| <= eps, ||de|| <= 2 lam eps
  # around the trajectory), self-consistent here because the run starts on the trajectory
  # (initial_error 0, inside the tube) and the tube fits in the joint box: g_max ~ 5.6 and (6.44)
  # holds. The literal box (6.3)-(6.4) (`mechanical`) gives g_max ~ 80, gamma ~ 0.014 > eps lam:
  # Theorem 6.1 would guarantee nothing at this eps. Both are shown by `hil design`
  state_set: tube
  # Table 6.5's constants; `hil design` shows the computed worst cases beside them
  overrides: {alpha: 0.58, beta: 2.22, a: [1.518, 0.794, 0.478, 3.399, 3.569, 1.700, 1.194]}
  printed: {alpha: 0.58, beta: 2.22, a: [1.518, 0.794, 0.478, 3.399, 3.569, 1.700, 1.194], gamma: 1.5e-3, rho: 8.0e-6}
bus:
  # one frame per joint per direction (cia402) needs 151 % of a 1 Mbit/s bus every 0.5 ms, and even
  # the bit-packed classic layout 132 %: this run uses one CAN FD frame per direction (all joints),
  # data phase 5 Mbit/s, which fits (`hil run` prints the load of every layout)
  layout: fd
  bitrate: 1000000
  data_bitrate: 5000000
