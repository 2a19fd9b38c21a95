# 1 % loss of drive 1's TPDO1 (0x181) and 10 % of drive 2's (0x182) on the way to the firmware (fault
# injection `drop`, seeded). A tick whose TPDO set is incomplete computes nothing and sends no RPDO (the
# drives hold the last torque): counted as missed feedback. In lockstep the draws are exact (one per
# received frame of the id, from faults.seed), so the counts in the summary (bus.ignored_frames.firmware:
# injected_drop_0x181 / _0x182, timing missed feedback) are the injected ones, run after run.
#   hil run examples/faults/lossy_feedback.yaml
# Based on ch5_fig5_4 (the thesis's Fig. 5.4 loop), 1 s.
name: lossy_feedback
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
faults:
  seed: 7
  inject:
  - kind: drop
    id: 385
    probability: 0.01
  - kind: drop
    id: 386
    probability: 0.1
