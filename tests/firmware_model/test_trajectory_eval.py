"""Cosine.eval folds its per-joint constants once: bit-identical to the formula of (5.118) / (6.54) as written."""

from __future__ import annotations

import math

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model.trajectory import Cosine, TwoLinkCartesianCosine

_f = st.floats(-10.0, 10.0, allow_nan=False)


def _reference(traj: Cosine, t: float):
    w = traj.omega
    q, dq, ddq = [], [], []
    for o, a, ph in zip(traj.offset, traj.amplitude, traj.phase, strict=True):
        c, s = math.cos(w * t + ph), math.sin(w * t + ph)
        q.append(o + a * c)
        dq.append(-a * w * s)
        ddq.append(-a * w * w * c)
    return q, dq, ddq


@settings(max_examples=400, deadline=None)
@given(data=st.data(), n=st.integers(1, 4), omega=st.floats(0.01, 100.0), t=st.floats(0.0, 1000.0),
       with_phase=st.booleans())  # fmt: skip
def test_cosine_eval_is_bit_identical_to_the_formula(data, n, omega, t, with_phase):
    vec = st.lists(_f, min_size=n, max_size=n).map(tuple)
    phase = data.draw(vec) if with_phase else ()
    traj = Cosine(data.draw(vec), data.draw(vec), omega, phase)
    assert traj.eval(t) == _reference(traj, t)
    assert traj.position_velocity(t) == _reference(traj, t)[:2]


@settings(max_examples=100, deadline=None)
@given(t=st.floats(0.0, 100.0))
def test_position_velocity_of_the_other_trajectories_is_eval(t):
    traj = TwoLinkCartesianCosine(0.4, 0.4, 0.0, 0.35, 0.35, 0.0, math.pi)
    assert traj.position_velocity(t) == traj.eval(t)[:2]


def test_folded_constants_are_not_part_of_equality():
    a = Cosine((0.0, -1.0), (-0.5, -0.5), math.pi / 3.0)
    b = Cosine((0.0, -1.0), (-0.5, -0.5), math.pi / 3.0, (0.0, 0.0))
    assert a == b and hash(a) == hash(b)
