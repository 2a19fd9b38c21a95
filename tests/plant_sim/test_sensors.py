"""Encoder and torque-actuator quantisation: round trips, floor semantics, saturation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from plant_sim.sensors import (
    Encoder,
    TorqueActuator,
    decoder,
    per_joint,
    round_half_away,
    sampler,
    torque_drive,
    torque_quantizer,
)

angles = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
cprs = st.integers(min_value=1, max_value=2**24)
counts32 = st.integers(min_value=-(2**31), max_value=2**31 - 1)


def _fp_slack(x: float) -> float:
    # rounding of theta * cpr / 2pi and back, relative to the magnitude involved
    return 1e-12 * max(1.0, abs(x))


# --- rounding helper


@pytest.mark.parametrize(
    ("x", "expected"),
    [
        (0.0, 0),
        (0.5, 1),
        (-0.5, -1),
        (1.5, 2),
        (2.5, 3),  # round() would give 2
        (-2.5, -3),
        (0.49999999999999994, 0),  # largest double below 0.5: x + 0.5 rounds up to 1.0
        (-0.49999999999999994, 0),
        (1e16 + 2, 10**16 + 2),
        (-7.4999, -7),
    ],
)
def test_round_half_away(x, expected):
    got = round_half_away(x)
    assert got == expected and type(got) is int


@given(st.floats(min_value=-1e12, max_value=1e12, allow_nan=False))
def test_round_half_away_properties(x):
    r = round_half_away(x)
    assert abs(r - x) <= 0.5
    assert round_half_away(-x) == -r


# --- encoder


def test_encoder_hand_values():
    enc = Encoder(4096)
    inc = 2 * math.pi / 4096
    assert enc.increment_rad == pytest.approx(inc)
    assert enc.rad_to_counts(0.0) == 0
    assert enc.rad_to_counts(0.3 * inc) == 0
    assert enc.rad_to_counts(1.7 * inc) == 1
    # negative angles floor towards -inf: the first increment below zero is -1, not 0
    assert enc.rad_to_counts(-1e-12) == -1
    assert enc.rad_to_counts(-0.3 * inc) == -1
    assert enc.rad_to_counts(-1.7 * inc) == -2
    assert enc.rad_to_counts(-0.001) == -1  # -0.652 increments
    assert enc.rad_to_counts(1.0) == 651  # 651.9 increments
    assert enc.rad_to_counts(-1.0) == -652
    assert enc.rad_to_counts(math.pi / 2 + 0.5 * inc) == 1024
    # velocity rounds half away from zero
    assert enc.rad_s_to_counts_s(0.4 * inc) == 0
    assert enc.rad_s_to_counts_s(0.6 * inc) == 1
    assert enc.rad_s_to_counts_s(-0.6 * inc) == -1
    assert enc.rad_s_to_counts_s(2.0) == 1304  # 1303.8 increments/s
    assert enc.counts_to_rad(1024) == pytest.approx(math.pi / 2, abs=1e-15)
    assert enc.counts_to_rad(1024, centre=True) == pytest.approx(math.pi / 2 + 0.5 * inc, abs=1e-15)
    assert enc.counts_s_to_rad_s(-4096) == pytest.approx(-2 * math.pi, abs=1e-15)


def test_encoder_returns_python_ints():
    enc = Encoder(1000)
    assert type(enc.rad_to_counts(1.234)) is int
    assert type(enc.rad_s_to_counts_s(-1.234)) is int


@given(cprs, angles)
def test_position_round_trip_within_one_increment(cpr, x):
    enc = Encoder(cpr)
    c = enc.rad_to_counts(x)
    inc = enc.increment_rad
    # lower edge: the angle is in [edge, edge + inc)
    edge = enc.counts_to_rad(c)
    assert edge - _fp_slack(x) <= x < edge + inc + _fp_slack(x)
    assert abs(edge - x) <= inc + _fp_slack(x)
    # centre: within half an increment either way
    assert abs(enc.counts_to_rad(c, centre=True) - x) <= 0.5 * inc + _fp_slack(x)


@given(cprs, angles)
def test_negative_angles_floor(cpr, x):
    enc = Encoder(cpr)
    c = enc.rad_to_counts(x)
    cn = enc.rad_to_counts(-x)
    # floor(-a) = -floor(a) - 1 unless a is an integer
    a = x * cpr / (2 * math.pi)
    if abs(a - round(a)) > 1e-6:
        assert cn == -c - 1
    if x < 0:
        assert c < 0


@given(cprs, counts32)
def test_counts_round_trip_through_centre_is_exact(cpr, c):
    enc = Encoder(cpr)
    assert enc.rad_to_counts(enc.counts_to_rad(c, centre=True)) == c


@given(cprs, st.floats(min_value=-1e4, max_value=1e4, allow_nan=False))
def test_velocity_round_trip_within_half_increment(cpr, v):
    enc = Encoder(cpr)
    n = enc.rad_s_to_counts_s(v)
    assert abs(enc.counts_s_to_rad_s(n) - v) <= 0.5 * enc.increment_rad + _fp_slack(v)
    assert enc.rad_s_to_counts_s(-v) == -n


@given(cprs, counts32)
def test_velocity_counts_round_trip_is_exact(cpr, n):
    enc = Encoder(cpr)
    assert enc.rad_s_to_counts_s(enc.counts_s_to_rad_s(n)) == n


def test_half_count_bias():
    """Decoding floor counts at the lower edge under-reads by half an increment on average; the
    centre decode is unbiased."""
    enc = Encoder(512)
    inc = enc.increment_rad
    x = np.random.default_rng(21).uniform(-10.0, 10.0, 20_000)
    lower = np.array([enc.counts_to_rad(enc.rad_to_counts(v)) for v in x]) - x
    centre = np.array([enc.counts_to_rad(enc.rad_to_counts(v), centre=True) for v in x]) - x
    assert lower.mean() == pytest.approx(-0.5 * inc, abs=0.02 * inc)
    assert centre.mean() == pytest.approx(0.0, abs=0.02 * inc)
    assert lower.max() <= 1e-12 and lower.min() > -inc
    assert np.abs(centre).max() <= 0.5 * inc + 1e-12


@pytest.mark.parametrize("bad", [0, -4096])
def test_encoder_rejects_bad_resolution(bad):
    with pytest.raises(ValueError):
        Encoder(bad)
    with pytest.raises(TypeError):
        Encoder(4096.0)


def test_encoder_rejects_non_finite():
    enc = Encoder(4096)
    with pytest.raises(ValueError):
        enc.rad_to_counts(math.nan)
    with pytest.raises(OverflowError):
        enc.rad_to_counts(math.inf)


# --- torque actuator


def test_actuator_hand_values():
    act = TorqueActuator(10.0, max_counts=2000)  # per mille of 10 N m, saturates at 200 % = 20 N m
    assert act.nm_per_count == pytest.approx(0.01)
    assert act.max_torque_nm == pytest.approx(20.0)
    assert act.from_nm(1.234) == 123
    assert act.from_nm(-1.234) == -123
    assert act.from_nm(0.005) == 1  # exactly half a count rounds away from zero
    assert act.from_nm(-0.005) == -1
    assert act.from_nm(0.00499) == 0
    assert act.from_nm(25.0) == 2000
    assert act.from_nm(-25.0) == -2000
    assert act.from_nm(math.inf) == 2000
    assert act.from_nm(-math.inf) == -2000
    assert act.to_nm(123) == pytest.approx(1.23)
    assert act.to_nm(5000) == pytest.approx(20.0)
    assert act.to_nm(-5000) == pytest.approx(-20.0)
    assert act.saturate_nm(-21.0) == pytest.approx(-20.0)
    assert act.saturate_nm(3.3) == 3.3
    with pytest.raises(ValueError):
        act.from_nm(math.nan)


def test_actuator_unit_is_configurable():
    act = TorqueActuator(2.0, 0.01, max_counts=100)  # per cent of 2 N m, +-2 N m
    assert act.from_nm(1.0) == 50
    assert act.to_nm(-50) == pytest.approx(-1.0)
    assert act.from_nm(3.0) == 100


def test_actuator_validation():
    with pytest.raises(TypeError):
        TorqueActuator(1.0, 0.001, 1000)  # max_counts is keyword-only: no silent positional mix-up
    for kwargs in ({"rated_torque_nm": 0.0}, {"rated_torque_nm": 1.0, "unit": -0.001}):
        with pytest.raises(ValueError):
            TorqueActuator(**kwargs, max_counts=1000)
    with pytest.raises(ValueError):
        TorqueActuator(1.0, max_counts=0)


rated = st.floats(min_value=0.01, max_value=1e3)
units = st.sampled_from([0.001, 0.01, 0.0001])
max_counts = st.integers(min_value=1, max_value=32767)


@given(rated, units, max_counts, st.floats(min_value=-1e6, max_value=1e6, allow_nan=False))
def test_actuator_round_trip_and_saturation(rated_nm, unit, mc, u):
    act = TorqueActuator(rated_nm, unit, max_counts=mc)
    c = act.from_nm(u)
    assert type(c) is int and -mc <= c <= mc
    back = act.to_nm(c)
    lsb = act.nm_per_count
    if abs(u) <= act.max_torque_nm:
        assert abs(back - u) <= 0.5 * lsb * (1 + 1e-9)
    else:
        assert c == (mc if u > 0 else -mc)
        assert back == pytest.approx(math.copysign(act.max_torque_nm, u))
    assert act.from_nm(-u) == -c
    assert abs(act.to_nm(c)) <= act.max_torque_nm


@given(rated, units, max_counts, st.integers(min_value=-(2**40), max_value=2**40))
def test_actuator_to_nm_saturates_any_command(rated_nm, unit, mc, c):
    act = TorqueActuator(rated_nm, unit, max_counts=mc)
    assert act.to_nm(c) == act.saturate(c) * act.nm_per_count
    assert act.saturate(c) == max(-mc, min(mc, c))
    if -mc <= c <= mc:
        assert act.from_nm(act.to_nm(c)) == c


def test_per_joint():
    enc = Encoder(100)
    assert per_joint(enc, 3, "encoders") == [enc, enc, enc]
    encs = [Encoder(1), Encoder(2)]
    assert per_joint(encs, 2, "encoders") == encs
    with pytest.raises(ValueError, match="encoders"):
        per_joint(encs, 3, "encoders")


# --- whole-vector forms (the hot paths' sampler / decoder / torque_quantizer) equal the per-joint methods


rates = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)


@given(st.lists(st.tuples(cprs, angles, rates), min_size=1, max_size=4))
def test_sampler_equals_the_per_joint_methods(joints):
    encs = [Encoder(c) for c, _, _ in joints]
    q = [x for _, x, _ in joints]
    dq = [v for _, _, v in joints]
    # ties of the velocity rounding, exactly: (k + 1/2) increments per second
    dq_ties = [(k + 0.5) * e.increment_rad * (1 if k % 2 else -1) for k, e in enumerate(encs)]
    for vel in (dq, dq_ties):
        pos_v = sampler(encs)(q, vel)
        assert pos_v == ([e.rad_to_counts(x) for e, x in zip(encs, q)], [e.rad_s_to_counts_s(v) for e, v in zip(encs, vel)])
        assert all(type(c) is int for c in pos_v[0] + pos_v[1])


@given(st.lists(st.tuples(cprs, counts32, counts32), min_size=1, max_size=4))
def test_decoder_equals_the_per_joint_methods(joints):
    encs = [Encoder(c) for c, _, _ in joints]
    pos = [p for _, p, _ in joints]
    vel = [v for _, _, v in joints]
    q, dq = decoder(encs)(pos, vel)
    assert q == [e.counts_to_rad(c, centre=True) for e, c in zip(encs, pos)]
    assert dq == [e.counts_s_to_rad_s(v) for e, v in zip(encs, vel)]


torques = st.one_of(st.floats(allow_nan=False), st.sampled_from([0.5e-3, -1.5e-3, 2.5e-3, -0.0]))


@given(st.lists(st.tuples(st.floats(min_value=0.01, max_value=500.0), st.integers(1, 32767), torques), min_size=1, max_size=4))
def test_torque_quantizer_equals_from_nm(joints):
    acts = [TorqueActuator(r, max_counts=m) for r, m, _ in joints]
    u = [x for _, _, x in joints]
    counts = torque_quantizer(acts)(u)
    assert counts == [a.from_nm(x) for a, x in zip(acts, u)]
    assert all(type(c) is int for c in counts)


def test_torque_quantizer_refuses_nan_as_from_nm_does():
    acts = [TorqueActuator(10.0, max_counts=1000)] * 2
    with pytest.raises(ValueError, match="NaN"):
        acts[1].from_nm(math.nan)
    with pytest.raises(ValueError, match="NaN"):
        torque_quantizer(acts)([0.0, math.nan])


@given(st.lists(st.tuples(st.floats(min_value=0.01, max_value=500.0), st.integers(1, 32767), counts32), min_size=1, max_size=4))
def test_torque_drive_equals_to_nm(joints):
    acts = [TorqueActuator(r, max_counts=m) for r, m, _ in joints]
    counts = [c for _, _, c in joints] + [acts[0].max_counts, -acts[0].max_counts - 1]
    acts = acts + [acts[0], acts[0]]
    assert torque_drive(acts)(counts) == [a.to_nm(c) for a, c in zip(acts, counts)]


def test_vector_forms_refuse_a_vector_of_the_wrong_length():
    """The unrolled forms unpack their arguments: a vector for another number of joints is a ValueError (the
    strict zip of the loop form), never a silently truncated or padded result."""
    encs = [Encoder(4096)] * 3
    acts = [TorqueActuator(10.0, max_counts=1000)] * 3
    for call in (lambda: sampler(encs)([0.0, 0.0], [0.0, 0.0, 0.0]), lambda: sampler(encs)([0.0] * 3, [0.0] * 4),
                 lambda: decoder(encs)([1, 2, 3], [1, 2]), lambda: torque_quantizer(acts)([0.0] * 4),
                 lambda: torque_drive(acts)([1, 2])):  # fmt: skip
        with pytest.raises(ValueError):
            call()
    with pytest.raises(ValueError, match="no joints"):
        sampler([])
