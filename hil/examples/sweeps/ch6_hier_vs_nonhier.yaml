# Ch.6, Table 6.2's argument as a measurement: at one processor speed, how fast can each scheme's loop
# run, and what precision does each then reach on the 3-DOF arm (n = 3)?
#   hil sweep examples/sweeps/ch6_hier_vs_nonhier.yaml [--out DIR]
#   hil opcount                  # the same model's affordable periods for n = 3 and n = 6 (no 6-DOF arm here)
# The processor: the sec. 2.5 rig, 1.36 ms per sample of the non-hierarchical law at n = 2 (464 operations
# with p = 1) -> 2931 ns per operation (hil.timing.opcount.thesis_rig_time_per_operation(1), rounded).
# Each scheme runs at the shortest period whose computation fits (hil.timing.opcount.affordable_period_ns,
# `hil opcount` prints them; tests/sweep/test_example_sweeps.py checks these numbers against it):
# - ch6_case_i (non-hierarchical, single rate): 137 n - 15 + p + 112 n - 20 = 713 operations per sample
#   -> T = 713 x 2931 ns = 2.089803 ms, the computation delay the operation-count model gives (= T).
# - ch6_case_ii (hierarchical, T_low = 16 T_high as in case (ii)): per lower period the lower loop's 30 + 38
#   operations plus 1/16 of the upper loop's 607 + 488 (rounded up: 38 + 31; the upper loop computes in
#   the background, preempted by the lower loop, its result used one upper period later as (6.13) does)
#   = 68 + 69 = 137 operations -> T_high = 137 x 2931 ns = 0.401547 ms, T_low = 6.424752 ms; the lower
#   loop's computation delay is those 137 operations (explicit counts of the opcount model: = T_high).
# Deterministic timing (no jitter): one seed.
name: ch6_hier_vs_nonhier
description: case (i) vs case (ii) at the fastest loop each affords on the sec. 2.5 rig's processor
seeds: 1
set:
  duration_s: 3.0
  firmware.computation_delay_s: 0.0
  timing.computation.lower.kind: opcount
  timing.computation.lower.time_per_op_s: 2.931e-6
vary:
  base:
    ch6_case_i:
      firmware.period_s: 0.002089803
      timing.computation.lower.p: 1
    ch6_case_ii:
      firmware.period_s: 0.000401547
      firmware.upper_period_s: 0.006424752
      timing.computation.lower.mul: 68
      timing.computation.lower.add: 69
executor:
  outputs: summary
