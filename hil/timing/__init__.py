"""Seeded timing models for timing-jitter experiments in virtual time (config section `timing:`).

The runner has one tick schedule; the models here answer it at its named timing points, and nowhere
else. All instants are global (true-time) integer ns; the plant integrates in global time.

Per lower-loop tick k (period T; the upper loop of ch6_hierarchical ticks at k = i R, R = upper_ratio):

1. **sample instant** -- `TimingModel.sample_instant(k)`: the SYNC instant
   t_k = k T + floor(k T drift / 1e9) + periodic_k + j_k (t_0 = 0), from `timing.sync_jitter`
   (none | uniform | normal clamped | empirical), `timing.sync_periodic` and `timing.sync_drift_ppm`.
   Strictly increasing in k: `TimingModel.build` rejects a spec whose worst case could reorder two
   SYNCs (it never clamps a draw). Per-node clocks (`timing.clocks`, `node_clock(node)`:
   `to_local` / `to_global`): the drive of node `plant` samples at
   `drive_sample_instant("plant", k)`, when its own clock reads the firmware's time stamp of t_k.
2. **frame delivery time** -- SYNC, TPDOs and RPDOs on the wire, and frame loss: hil/timing/canbus.py
   (CAN wire timing, another module); the `timing.frame_loss` section is parsed here
   (`TimingSpec.frame_loss` per CAN ID and `frame_loss_default`) and becomes the rules of canbus.py's
   loss model (per ID: probability -> a float, burst -> its Gilbert-Elliott rule, indices -> its
   schedule), which draws from its own per-ID generators seeded from the same timing seed.
3. **computation delay per loop** -- `computation_delay(loop, k)`, loop "upper" | "lower":
   fixed | uniform | normal (clamped to >= 0) | empirical | opcount (Table 6.1's operation counts
   times a time per operation: `hil.timing.opcount`). Without `timing.computation.<loop>` the lower
   loop keeps the nominal `firmware.computation_delay_s` and the upper loop 0.
4. **release instant** -- `release_instant(loop, k, start_ns)` = start + computation delay: when the
   command is ready, the computation having started at `start_ns` (inputs delivered, processor free).
5. **overrun decision** -- `decide(loop, ready_ns, next_tick_ns)` by `timing.overrun.<loop>`
   (skip | late | abort_hold, `OverrunPolicy`): apply at ready, or drop and hold the old torque, or
   abort at the next tick and hold; counted per loop in `TimingModel.counters`. The command then
   goes out as RPDOs (point 2) and takes effect per `bus.actuation`.

Everything is a pure function of (spec, run parameters, seed): the random draws of a model come from
`seeded_generator(seed, model name, stream, block)` (numpy SeedSequence spawn keys hashed from the
names), so adding or changing one model never changes another's draws. `TimingModel.none(...)` is
the identity (`is_identity`), the default when `timing:` is absent. `TimingSpec.to_dict()` /
`TimingModel.to_dict()` hold every parameter and the seed for the trace metadata and summary.json.
"""

from .models import (
    IDENTITY_CLOCK,
    Decision,
    NodeClock,
    OverrunCounter,
    OverrunPolicy,
    TimingModel,
    jitter_from_instants,
    seeded_generator,
    sync_gap_lower_bound,
)
from .spec import (
    BernoulliLoss,
    ClockSpec,
    Empirical,
    Fixed,
    GilbertElliottLoss,
    IndexLoss,
    NoJitter,
    NormalDelay,
    NormalJitter,
    OpCountDelay,
    Periodic,
    TimingSpec,
    Uniform,
    parse_timing,
)

__all__ = [
    "IDENTITY_CLOCK",
    "BernoulliLoss",
    "ClockSpec",
    "Decision",
    "Empirical",
    "Fixed",
    "GilbertElliottLoss",
    "IndexLoss",
    "NoJitter",
    "NodeClock",
    "NormalDelay",
    "NormalJitter",
    "OpCountDelay",
    "OverrunCounter",
    "OverrunPolicy",
    "Periodic",
    "TimingModel",
    "TimingSpec",
    "Uniform",
    "jitter_from_instants",
    "parse_timing",
    "seeded_generator",
    "sync_gap_lower_bound",
]
