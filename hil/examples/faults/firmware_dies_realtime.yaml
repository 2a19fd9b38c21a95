# firmware_dies in real time: the firmware SIGKILLs itself at t = 0.5 s (fault injection `kill`); the
# launcher keeps the plant (and hub and recorder) running for the drives' watchdog time, so the drives'
# SYNC watchdog (5 periods here) starts their fault reaction: EMCY 0x8100, quick stop to zero torque, FAULT
# in the statusword (the trace's /run/event drive_emcy records), then the run ends with exit status 1.
# The lockstep example's tight values (RPDO timeout 1 ms = one period, SYNC watchdog 3 periods) trip in the
# first milliseconds of a real-time run on a loaded VM; these trip rarely, and the reaction then takes the
# watchdog time plus up to T/8 (the drives' time step while idle): see README "Drives ... fault reactions".
#   hil run examples/faults/firmware_dies_realtime.yaml --mode realtime
#   python -m tools.bench.bench_quickstop --runs 7             (last SYNC -> every drive's torque zero)
name: firmware_dies_realtime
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
    rpdo_timeout_ms: 0          # off: with T = 1 ms, a 1 ms RPDO timeout trips on any late RPDO in real time
    sync_watchdog_periods: 5    # 5 ms without SYNC: survives this VM's usual jitter, not its rare long stalls
  inject:
  - kind: kill
    node: firmware
    at_s: 0.5
