# The firmware dies at t = 0.5 s (fault injection `kill`): the drives' RPDO timeout (0x1400:5 = 1 ms)
# starts their fault reaction (EMCY 0x8250, quick stop to zero torque, FAULT in the statusword), and
# the SYNC watchdog and the heartbeat consumer would follow. In lockstep the run's clock (the TIME frames)
# goes on after the death, so the drives act on exact bus time: every drive's torque is zero 1.25 ms after
# the last SYNC (first TIME frame after the 1 ms timeout, TIME frames T/4 apart), within 2 SYNC periods.
#   hil run examples/faults/firmware_dies.yaml      (the arm then coasts: the verdict is bound_violated)
# In real time (--mode realtime) the 1 ms RPDO timeout (one period) trips on the first late RPDO: use
# examples/faults/firmware_dies_realtime.yaml there.
# Based on ch5_fig5_4 (the thesis's Fig. 5.4 loop), 1 s.
name: firmware_dies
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
  seed: 1
  watchdogs:
    rpdo_timeout_ms: 1
    sync_watchdog_periods: 3
  inject:
  - kind: kill
    node: firmware
    at_s: 0.5
