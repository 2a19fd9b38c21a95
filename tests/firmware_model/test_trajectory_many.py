"""Trajectory.eval_many (the design's worst-case searches) is eval bit for bit, at every t."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_model.trajectory import Cosine, TwoLinkCartesianCosine


@pytest.mark.parametrize("traj", [
    Cosine(offset=(0.1, -0.4, 0.7), amplitude=(0.5, 0.25, -0.3), omega=2.0 * math.pi / 8.0, phase=(0.0, 0.3, -1.1)),
    Cosine(offset=(0.0, 0.0), amplitude=(1.0, 0.6), omega=math.pi),
    TwoLinkCartesianCosine(l1=0.3, l2=0.3, x0=0.0, ax=0.35, y0=0.35, ay=0.0, omega=math.pi),
])  # fmt: skip
def test_eval_many_is_eval_at_every_t(traj):
    rng = np.random.default_rng(5)
    ts = np.concatenate([[0.0, 0.5, 1.0, 2.0], rng.uniform(0.0, 30.0, 4000)])
    q, dq, ddq = traj.eval_many(ts)
    ref = [traj.eval(float(t)) for t in ts]
    for got, k in ((q, 0), (dq, 1), (ddq, 2)):
        want = np.array([r[k] for r in ref], dtype=float)
        assert got.shape == (len(ts), traj.n) and got.tobytes() == want.tobytes()
    empty = traj.eval_many(np.empty(0))
    assert [a.shape for a in empty] == [(0, traj.n)] * 3
