# Ch.5 digital robust control (Fig. 5.4, T = 1 ms) against computation delay x SYNC jitter: where does
# ||e|| < omega (Theorem 5.2, designed assuming neither) stop holding?
#   hil sweep examples/sweeps/ch5_delay_jitter.yaml [--out DIR]
#   hil sweep examples/sweeps/ch5_delay_jitter.yaml --find-margin timing.computation.lower.delay_s
# The delay is the lower loop's computation time (timing.computation.lower, overrun policy `late`: a
# command not ready by the next SYNC is applied when ready, and the next computation waits for it);
# the SYNC jitter is normal, clipped at 0.4 ms. 2 s runs (the error peak of Fig. 5.4 is at 0.42 s).
name: ch5_delay_jitter
description: Ch.5 at T = 1 ms, computation delay x SYNC jitter, 5 seeds per point
base: ch5_fig5_4
seeds: 5
set:
  duration_s: 2.0
  firmware.computation_delay_s: 0.0
  timing.overrun: late
  timing.sync_jitter.kind: normal
  timing.sync_jitter.clip_s: 4.0e-4
  timing.computation.lower.kind: fixed
vary:
  timing.sync_jitter.std_s: [0, 25.0e-6, 50.0e-6, 100.0e-6, 200.0e-6]
  timing.computation.lower.delay_s: [0, 0.25T, 0.5T, 0.75T, 1.5T]
executor:
  outputs: summary        # each run keeps its summary.json only (no per-run trace / time series)
