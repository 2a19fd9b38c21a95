"""Timing models: distributions, strict monotonicity of the SYNC instants, reproducibility and
independence of the seeded draws, node clocks, overrun policy, identity model, op-count delays."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hil.errors import ConfigError
from hil.timing import (
    ClockSpec,
    Empirical,
    Fixed,
    NodeClock,
    NormalDelay,
    NormalJitter,
    OpCountDelay,
    OverrunCounter,
    OverrunPolicy,
    Periodic,
    TimingModel,
    TimingSpec,
    Uniform,
    jitter_from_instants,
    parse_timing,
    seeded_generator,
    sync_gap_lower_bound,
)

T = 1_000_000  # 1 ms


def build(spec, **kw):
    args = dict(period_ns=T, upper_ratio=1, n_ticks=1000, n_joints=2, scheme="ch5_digital_robust")
    args.update(kw)
    return TimingModel.build(spec, **args)


def jitter_of(model, n):
    k = np.arange(1, n, dtype=np.int64)
    return model.sample_instants(1, n) - k * model.period_ns


def delays_of(model, loop, n, step=1):
    return np.array([model.computation_delay(loop, k) for k in range(0, n * step, step)], dtype=np.int64)


def within(x, mean, sd, n, z=5.0):
    """|sample mean - mean| within z standard errors (fixed seeds: a deterministic check)."""
    return abs(float(np.mean(x)) - mean) <= z * sd / math.sqrt(n)


# ---------------------------------------------------------------------------------------------
# distributions


def test_uniform_jitter_range_and_moments():
    lo, hi, n = -20_000, 30_000, 60_000
    j = jitter_of(build(TimingSpec(sync_jitter=Uniform(lo, hi)), seed=11), n)
    assert j.min() >= lo and j.max() <= hi
    var = ((hi - lo + 1) ** 2 - 1) / 12  # discrete uniform over the integers of [lo, hi]
    assert within(j, (lo + hi) / 2, math.sqrt(var), j.size)
    assert abs(j.var() / var - 1) < 0.03
    # the ends are reachable: a narrow range is hit at both ends
    j2 = jitter_of(build(TimingSpec(sync_jitter=Uniform(-3, 3)), seed=1), 2000)
    assert set(j2.tolist()) == set(range(-3, 4))


def _clamped_normal_var(sigma, c):
    a = c / sigma
    phi = math.exp(-a * a / 2) / math.sqrt(2 * math.pi)
    tail = 0.5 * math.erfc(a / math.sqrt(2))  # P(X > c)
    return sigma**2 * ((1 - 2 * tail) - 2 * a * phi) + 2 * c * c * tail


def test_normal_jitter_is_clamped_with_the_analytic_moments():
    sigma, clip, n = 10_000, 15_000, 80_000
    j = jitter_of(build(TimingSpec(sync_jitter=NormalJitter(sigma, clip)), seed=3), n)
    assert j.min() == -clip and j.max() == clip
    var = _clamped_normal_var(sigma, clip)
    assert within(j, 0.0, math.sqrt(var), j.size)
    assert abs(j.var() / var - 1) < 0.03
    # the atoms at +-clip carry the tails: P(round(X) >= clip) = P(X >= clip - 0.5)
    tail = 0.5 * math.erfc((clip - 0.5) / sigma / math.sqrt(2))
    for side in (clip, -clip):
        frac = np.mean(j == side)
        assert abs(frac - tail) <= 5 * math.sqrt(tail * (1 - tail) / j.size)


def test_normal_delay_clamped_at_zero_and_max():
    mean, sigma, mx, n = 50_000, 40_000, 120_000, 50_000
    d = delays_of(build(TimingSpec(computation={"lower": NormalDelay(mean, sigma, mx)}), n_ticks=n), "lower", n)
    assert d.min() == 0 and d.max() == mx
    p0 = 0.5 * math.erfc((mean + 0.5) / sigma / math.sqrt(2))  # P(X < 0.5) -> 0
    assert abs(np.mean(d == 0) - p0) <= 5 * math.sqrt(p0 * (1 - p0) / n)
    # no upper clamp: the mean of a normal clamped below only
    d2 = delays_of(build(TimingSpec(computation={"lower": NormalDelay(500_000, 1_000)})), "lower", 20_000)
    assert d2.min() >= 0 and within(d2, 500_000, 1_000, d2.size)


def test_uniform_and_fixed_delays():
    d = delays_of(build(TimingSpec(computation={"lower": Uniform(100, 200)})), "lower", 30_000)
    assert d.min() == 100 and d.max() == 200
    assert within(d, 150.0, math.sqrt((101**2 - 1) / 12), d.size)
    f = build(TimingSpec(computation={"lower": Fixed(12_345)}))
    assert {f.computation_delay("lower", k) for k in range(3000)} == {12_345}


def test_empirical_resample_uses_only_the_samples_equally_often():
    samples = (10, 20, 35, 70, 1000)
    n = 50_000
    d = delays_of(build(TimingSpec(computation={"lower": Empirical(samples)})), "lower", n)
    values, counts = np.unique(d, return_counts=True)
    assert tuple(values.tolist()) == samples
    p = 1 / len(samples)
    assert np.all(np.abs(counts / n - p) <= 5 * math.sqrt(p * (1 - p) / n))


def test_empirical_sequence_replays_in_order_and_must_cover_the_run():
    seq = tuple(int(x) for x in np.random.default_rng(0).integers(0, 50_000, 3000))
    m = build(TimingSpec(computation={"lower": Empirical(seq, mode="sequence")}), n_ticks=3000)
    assert tuple(delays_of(m, "lower", 3000).tolist()) == seq
    with pytest.raises(ConfigError, match=r"timing\.computation\.lower\.file: the sequence has 3000 samples"):
        build(TimingSpec(computation={"lower": Empirical(seq, mode="sequence")}), n_ticks=3001)


def test_recorded_sync_instants_are_replayed_exactly():
    rng = np.random.default_rng(5)
    instants = 7_000 + np.cumsum(rng.integers(T - 300_000, T + 300_000, size=2500))
    j = jitter_from_instants(instants, T)
    assert j[0] == 0
    m = build(TimingSpec(sync_jitter=Empirical.from_array(j, mode="sequence", source="trace")), n_ticks=2500)
    assert np.array_equal(m.sample_instants(0, 2500), instants - instants[0])
    with pytest.raises(ValueError, match="strictly increasing"):
        jitter_from_instants(np.array([0, 5, 5]), T)


# ---------------------------------------------------------------------------------------------
# strict monotonicity


@settings(max_examples=200, deadline=None)
@given(
    period=st.integers(100, 10_000_000),
    ppb=st.integers(-1_000_000, 1_000_000),
    amp_frac=st.floats(0.0, 0.24),
    lo_frac=st.floats(0.0, 1.0),
    slack=st.integers(0, 3),
)
def test_sync_instants_strictly_increase_under_the_worst_allowed_jitter(period, ppb, amp_frac, lo_frac, slack):
    """The adversary: a periodic term of period 2T at phase pi/2 (+A, -A, +A, ...) and a replayed
    jitter sequence alternating hi, lo in step with it, at the limit `build` accepts: every gap is
    >= 1 and the smallest is the bound (+1 where the floor of the drift term rounds up)."""
    amp = int(amp_frac * period)
    drift = (period * ppb) // 1_000_000_000
    span = period + drift - 2 * amp - 1 - slack
    if span < 0:
        return
    lo = -int(lo_frac * span)
    hi = lo + span
    n = 64
    seq = [0] + [hi if k % 2 == 0 else lo for k in range(1, n)]
    spec = TimingSpec(sync_jitter=Empirical(tuple(seq), mode="sequence"),
                      sync_periodic=Periodic(amp, 2 * period, math.pi / 2), sync_drift_ppb=ppb)
    bound = sync_gap_lower_bound(spec, period)
    assert bound == 1 + slack  # (the t_1 - t_0 bound is larger by the amplitude)
    m = build(spec, period_ns=period, n_ticks=n)
    gaps = np.diff(m.sample_instants(0, n))
    assert gaps.min() >= 1
    assert bound <= gaps.min() <= bound + 1
    # one ns more of jitter span and the same config is rejected
    worse = replace(spec, sync_jitter=Empirical(tuple([0] + [hi + 1 + slack if k % 2 == 0 else lo
                                                             for k in range(1, n)]), mode="sequence"))
    with pytest.raises(ConfigError, match=r"timing\.sync_jitter: could reorder SYNCs"):
        build(worse, period_ns=period, n_ticks=n)


@settings(max_examples=50, deadline=None)
@given(period=st.integers(1000, 2_000_000), seed=st.integers(0, 2**32))
def test_random_jitter_at_the_limit_stays_strictly_increasing(period, seed):
    clip = (period - 2) // 2  # span 2 clip = period - 2 < period - 1
    spec = TimingSpec(sync_jitter=NormalJitter(std_ns=period, clip_ns=clip))
    m = build(spec, period_ns=period, n_ticks=2000, seed=seed)
    assert np.diff(m.sample_instants(0, 2000)).min() >= 1
    with pytest.raises(ConfigError):
        build(TimingSpec(sync_jitter=NormalJitter(std_ns=1, clip_ns=(period + 1) // 2)), period_ns=period)


def test_periodic_and_drift_components():
    spec = TimingSpec(sync_periodic=Periodic(20_000, 40 * T, 0.3), sync_drift_ppb=50_000)  # 50 ppm
    m = build(spec, n_ticks=100)
    for k in (1, 7, 40, 99):
        kt = k * T
        expected = kt + kt * 50_000 // 10**9 + round(20_000 * math.sin(2 * math.pi * kt / (40 * T) + 0.3))
        assert m.sample_instant(k) == expected
    assert m.sample_instant(0) == 0
    # numpy tick numbers: k T drift_ppb exceeds int64 at k T = 1e13 ns and 1000 ppm
    fast = build(TimingSpec(sync_drift_ppb=1_000_000), n_ticks=10)
    assert fast.sample_instant(np.int64(10**7)) == 10**13 + 10**10


# ---------------------------------------------------------------------------------------------
# reproducibility and independence


FULL = {
    "seed": 9,
    "sync_jitter": {"kind": "uniform", "low_s": -1.0e-4, "high_s": 1.0e-4},
    "computation": {"lower": {"kind": "normal", "mean_s": 2.0e-4, "std_s": 5.0e-5}},
}


def test_same_seed_same_sequences_and_order_does_not_matter():
    a = build(parse_timing(FULL, "cfg.yaml"), n_ticks=5000)
    b = build(parse_timing(FULL, "cfg.yaml"), n_ticks=5000)
    backwards = [b.sample_instant(k) for k in reversed(range(5000))][::-1]
    assert backwards == a.sample_instants(0, 5000).tolist()
    assert delays_of(a, "lower", 3000).tolist() == [b.computation_delay("lower", k) for k in range(3000)]
    c = build(parse_timing(FULL, "cfg.yaml"), n_ticks=5000, seed=10)
    assert not np.array_equal(c.sample_instants(0, 5000), a.sample_instants(0, 5000))
    # the build seed overrides the spec's; the run length does not change the draws
    d = build(parse_timing({**FULL, "seed": 0}, "cfg.yaml"), n_ticks=100_000, seed=9)
    assert np.array_equal(d.sample_instants(0, 5000), a.sample_instants(0, 5000))


def test_adding_a_model_does_not_change_another_models_draws():
    only_jitter = build(parse_timing({"seed": 9, "sync_jitter": FULL["sync_jitter"]}, "cfg.yaml"))
    only_delay = build(parse_timing({"seed": 9, "computation": FULL["computation"]}, "cfg.yaml"))
    both = build(parse_timing({
        **FULL,
        "clocks": {"plant": {"offset_s": 1.0e-6, "drift_ppm": 10.0}},
        "frame_loss": {0x181: {"probability": 0.1}},
    }, "cfg.yaml"))
    assert np.array_equal(both.sample_instants(0, 1000), only_jitter.sample_instants(0, 1000))
    assert delays_of(both, "lower", 1000).tolist() == delays_of(only_delay, "lower", 1000).tolist()
    # and the upper loop of a hierarchical run has its own stream
    h = dict(scheme="ch6_hierarchical", upper_ratio=4, n_ticks=4000)
    up = {"kind": "normal", "mean_s": 2.0e-4, "std_s": 5.0e-5}
    one = build(parse_timing({"seed": 9, "computation": {"upper": up}}, "cfg.yaml"), **h)
    two = build(parse_timing({"seed": 9, "computation": {"upper": up, "lower": up}}, "cfg.yaml"), **h)
    assert delays_of(one, "upper", 900, 4).tolist() == delays_of(two, "upper", 900, 4).tolist()
    assert delays_of(two, "upper", 900, 4).tolist() != delays_of(two, "lower", 900).tolist()


def test_seeded_generator_streams_are_distinct_and_stable():
    draws = {
        key: seeded_generator(3, *key).integers(0, 2**62, 4).tolist()
        for key in [("a", "draws", 0), ("a", "draws", 1), ("b", "draws", 0), ("a", "other", 0)]
    }
    assert len({tuple(v) for v in draws.values()}) == 4
    assert seeded_generator(3, "a", "draws", 0).integers(0, 2**62, 4).tolist() == draws[("a", "draws", 0)]
    assert seeded_generator(4, "a", "draws", 0).integers(0, 2**62, 4).tolist() != draws[("a", "draws", 0)]


# ---------------------------------------------------------------------------------------------
# clocks


OFFSETS = st.integers(-10**9, 10**9)
DRIFTS = st.integers(-1_000_000, 1_000_000)
TIMES = st.integers(-10**12, 10**13)


@given(offset=OFFSETS, ppb=DRIFTS, t=TIMES)
def test_clock_round_trip(offset, ppb, t):
    c = NodeClock(offset, ppb)
    back = c.to_global(c.to_local(t))
    if ppb >= 0:
        assert back == t
    else:
        assert t - 1 <= back <= t
    if ppb <= 0:
        assert c.to_local(c.to_global(t)) == t
    # to_global(L) is the first global ns whose local reading is >= L
    g = c.to_global(t)
    assert c.to_local(g) >= t > c.to_local(g - 1)
    # the affine model local = offset + t (1 + ppb 1e-9), to within the 1 ns of the floor (exact rationals:
    # a float product loses the last ns at t ~ 1e13)
    from fractions import Fraction

    assert 0 <= (offset + Fraction(t) * (10**9 + ppb) / 10**9) - c.to_local(t) < 1


@given(offset=st.integers(-1000, 1000), ppb=st.sampled_from([-400_000, -1, 0, 1, 250_000]), t0=st.integers(-500, 500))
def test_to_global_matches_a_brute_force_search(offset, ppb, t0):
    c = NodeClock(offset, ppb)
    L = c.to_local(t0) + 1
    brute = next(t for t in range(t0 - 5000, t0 + 5000) if c.to_local(t) >= L)
    assert c.to_global(L) == brute
    assert c.to_local(t0 + 1) >= c.to_local(t0)


def test_drive_samples_at_its_clock_reading_of_the_time_stamp():
    spec = parse_timing({"clocks": {"plant": {"offset_s": 3.0e-6, "drift_ppm": -20.0}}}, "cfg.yaml")
    m = build(spec, n_ticks=6000)
    plant = m.node_clock("plant")
    assert m.node_clock("firmware").is_identity and m.node_clock("elsewhere").is_identity
    for k in (1, 10, 5999):
        s = m.drive_sample_instant("plant", k)
        assert plant.to_local(s) >= m.sample_instant(k) > plant.to_local(s - 1)
    # offset ahead -> samples early; slow clock -> later and later
    assert m.drive_sample_instant("plant", 1) == T - 3000 + math.ceil((T - 3000) * 20e-6)
    dev = [m.drive_sample_instant("plant", k) - m.sample_instant(k) for k in range(0, 6000, 500)]
    assert dev == sorted(dev) and dev[-1] > dev[0]
    assert np.all(np.diff([m.drive_sample_instant("plant", k) for k in range(6000)]) >= 1)


def test_clock_that_leaves_its_sync_is_rejected():
    spec = parse_timing({"clocks": {"plant": {"drift_ppm": 100.0}}}, "cfg.yaml")
    build(spec, n_ticks=4000)  # 100 ppm over 4 s = 400 us < T/2
    with pytest.raises(ConfigError, match=r"^cfg\.yaml: timing\.clocks\.plant: the drive would sample"):
        build(spec, n_ticks=6000)  # 600 us
    with pytest.raises(ConfigError, match=r"timing\.clocks\.plant"):
        build(parse_timing({"clocks": {"plant": {"offset_s": 5.0e-4}}}, "cfg.yaml"))


# ---------------------------------------------------------------------------------------------
# overruns


@given(ready=st.integers(0, 10**7), next_tick=st.integers(0, 10**7))
def test_overrun_policies(ready, next_tick):
    for kind in ("skip", "late", "abort_hold"):
        d = OverrunPolicy(kind).decide(ready, next_tick)
        assert d.overrun == (ready > next_tick)
        if not d.overrun:
            assert (d.action, d.apply_at_ns, d.busy_until_ns) == ("apply", ready, ready)
        elif kind == "late":
            assert (d.action, d.apply_at_ns, d.busy_until_ns) == ("apply", ready, ready)
        elif kind == "skip":
            assert (d.action, d.apply_at_ns, d.busy_until_ns) == ("drop", None, ready)
        else:
            assert (d.action, d.apply_at_ns, d.busy_until_ns) == ("abort", None, next_tick)


def test_overruns_are_counted_per_loop():
    spec = parse_timing({"overrun": {"upper": "abort_hold", "lower": "skip"}}, "cfg.yaml")
    m = build(spec, scheme="ch6_hierarchical", upper_ratio=4)
    for ready in (10, 200, 150, 90):
        m.decide("lower", ready, 100)
    m.decide("upper", 500, 400)
    assert m.counters["lower"].to_dict() == {"decisions": 4, "overruns": 2, "applied_late": 0, "dropped": 2,
                                             "aborted": 0}
    assert m.counters["upper"].aborted == 1 and m.counters["upper"].decisions == 1
    assert m.to_dict()["overruns"]["lower"]["dropped"] == 2
    c = OverrunCounter()
    c.record(OverrunPolicy("late").decide(5, 4))
    assert (c.overruns, c.applied_late) == (1, 1)
    with pytest.raises(ValueError):
        OverrunPolicy("drop")


# ---------------------------------------------------------------------------------------------
# identity, op counts, build-time errors


def test_identity_model_returns_the_nominal_values():
    m = TimingModel.none(period_ns=T, upper_ratio=8, n_ticks=100, scheme="ch6_hierarchical",
                         computation_delay_ns=12_000)
    assert m.is_identity
    assert [m.sample_instant(k) for k in range(100)] == [k * T for k in range(100)]
    assert [m.drive_sample_instant("plant", k) for k in range(100)] == [k * T for k in range(100)]
    assert {m.computation_delay("lower", k) for k in range(100)} == {12_000}
    assert {m.computation_delay("upper", k) for k in range(0, 100, 8)} == {0}
    assert m.release_instant("lower", 5, 5 * T) == 5 * T + 12_000
    assert build(parse_timing(None, "cfg.yaml")).is_identity
    assert build(parse_timing({"seed": 4, "overrun": "skip"}, "cfg.yaml")).is_identity
    assert build(TimingSpec(computation={"lower": Fixed(0)})).is_identity
    assert not build(TimingSpec(computation={"lower": Fixed(1)})).is_identity
    assert not build(TimingSpec(sync_jitter=Uniform(0, 1))).is_identity
    assert not build(TimingSpec(clocks={"plant": ClockSpec(1, 0)})).is_identity
    assert not build(parse_timing({"frame_loss": {0x181: {"indices": [3]}}}, "cfg.yaml")).is_identity
    assert not build(parse_timing({"frame_loss": {"default": {"probability": 0.5}}}, "cfg.yaml")).is_identity
    with pytest.raises(ValueError, match="not an upper-loop tick"):
        m.computation_delay("upper", 3)


def test_opcount_delay_is_table_6_1_times_the_time_per_operation():
    spec = TimingSpec(computation={"upper": OpCountDelay(300, 200), "lower": OpCountDelay(300, 200, p=3)})
    m = build(spec, scheme="ch6_hierarchical", upper_ratio=16, n_joints=3)
    assert m.computation_delay("upper", 16) == 607 * 300 + 488 * 200
    assert m.computation_delay("lower", 1) == (29 + 3) * 300 + 38 * 200
    assert m.to_dict()["opcount"]["lower"] == {"mul": 32, "add": 38, "delay_ns": 32 * 300 + 38 * 200}
    nh = build(TimingSpec(computation={"lower": OpCountDelay(1000, 1000, p=0)}), scheme="ch6_nonhierarchical",
               n_joints=6)
    assert nh.computation_delay("lower", 0) == 1459 * 1000
    explicit = build(TimingSpec(computation={"lower": OpCountDelay(10, 20, mul=5, add=7)}))
    assert explicit.computation_delay("lower", 0) == 5 * 10 + 7 * 20


@pytest.mark.parametrize(
    "spec, kw, message",
    [
        (TimingSpec(computation={"lower": OpCountDelay(1, 1, p=0)}, source="cfg.yaml"), {},
         r"^cfg\.yaml: timing\.computation\.lower: Table 6\.1 counts exist for"),
        (TimingSpec(computation={"lower": OpCountDelay(1, 1)}, source="cfg.yaml"),
         {"scheme": "ch6_nonhierarchical"}, r"^cfg\.yaml: timing\.computation\.lower\.p: missing required field"),
        (TimingSpec(computation={"upper": OpCountDelay(1, 1, p=1)}, source="cfg.yaml"),
         {"scheme": "ch6_hierarchical", "upper_ratio": 2}, r"timing\.computation\.upper\.p: .* has no p"),
        (TimingSpec(computation={"upper": Fixed(1)}, source="cfg.yaml"), {},
         r"^cfg\.yaml: timing\.computation\.upper: scheme ch5_digital_robust has no upper loop"),
        (TimingSpec(computation={"lower": Fixed(1)}, source="cfg.yaml"), {"computation_delay_ns": 5},
         r"timing\.computation\.lower: firmware\.computation_delay_s is also set"),
        (TimingSpec(sync_jitter=Uniform(-T // 2, T // 2), source="cfg.yaml"), {},
         r"^cfg\.yaml: timing\.sync_jitter: could reorder SYNCs"),
        (TimingSpec(sync_periodic=Periodic(T // 2, 10 * T), source="cfg.yaml"), {},
         r"timing\.sync_periodic\.amplitude_s: could reorder"),
        (TimingSpec(sync_jitter=Empirical((0, 1, 2), mode="sequence"), source="cfg.yaml"), {"n_ticks": 4},
         r"timing\.sync_jitter\.file: the sequence has 3 samples, the run needs 4"),
    ],
)
def test_build_errors_are_one_line_with_the_key(spec, kw, message):
    with pytest.raises(ConfigError, match=message) as e:
        build(spec, **kw)
    assert "\n" not in str(e.value)
