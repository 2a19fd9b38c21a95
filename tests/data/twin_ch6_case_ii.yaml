# ch6_case_ii.yaml (hil/examples) cut to 1 s, ground truth every 10th integrator step (a small golden trace).
# The golden real-time trace tests/data/twin_ch6_case_ii.mcap was recorded from this file with
#   hil run tests/data/twin_ch6_case_ii.yaml --mode realtime --out DIR && cp DIR/trace.mcap tests/data/twin_ch6_case_ii.mcap
name: twin_ch6_case_ii
description: 'Thesis Fig. 6.4, Table 6.5 case (ii): hierarchical robust control I
  of the 3-DOF arm of sec. 6.6,

  upper loop T_low = 8 ms (linearizing input, desired samples, switching gain), lower
  loop

  T_high = 0.5 ms (switching input), p = 1, eps = 0.0045. Fine resolutions (24-bit
  encoder,

  1e-5 N m torque steps) so that the claims of Theorem 6.1 can be checked.

  '
duration_s: 1.0
arm:
  model: three_dof
  parameters:
    I1z: 0.4
    m2: 8.0
    I2x: 0.4
    I2y: 0.4
    I2z: 0.4
    lg2: 0.25
    la: 0.5
    lg3: 0.25
    m3:
      real: 6.0
      nominal: 9.0
      range:
      - 6.0
      - 12.0
    I3x:
      real: 0.3
      nominal: 0.6
      range:
      - 0.3
      - 0.9
    I3y:
      real: 0.3
      nominal: 0.6
      range:
      - 0.3
      - 0.9
    I3z:
      real: 0.3
      nominal: 0.6
      range:
      - 0.3
      - 0.9
  limits:
    theta_max: 3.141592653589793
    dtheta_max: 2.0
    ddtheta_max: 5.0
trajectory:
  type: cosine
  offset:
  - -1.0
  - 0.0
  - -1.0
  amplitude:
  - 0.5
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
  scheme: ch6_hierarchical
  period_s: 0.0005
  upper_period_s: 0.008
  lam: 1.0
  eps: 0.0045
  k: 0.3
  p: 1.0
design:
  state_set: tube
  overrides:
    alpha: 0.58
    beta: 2.22
    a:
    - 1.518
    - 0.794
    - 0.478
    - 3.399
    - 3.569
    - 1.7
    - 1.194
  printed:
    alpha: 0.58
    beta: 2.22
    a:
    - 1.518
    - 0.794
    - 0.478
    - 3.399
    - 3.569
    - 1.7
    - 1.194
    gamma: 0.0015
    rho: 8.0e-06
bus:
  layout: fd
  bitrate: 1000000
  data_bitrate: 5000000
  transport: local
