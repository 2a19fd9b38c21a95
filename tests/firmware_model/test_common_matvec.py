"""common.matvec_sum is the built-in sum() over each row's products, bit for bit (signed zeros included)."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from firmware_model.controllers.common import matvec_sum

_x = st.one_of(st.floats(allow_nan=False, allow_infinity=False, width=64), st.sampled_from([0.0, -0.0, 1e-310, -1e308]))


@given(st.integers(1, 4).flatmap(lambda n: st.tuples(st.lists(st.lists(_x, min_size=n, max_size=n), min_size=n, max_size=n),
                                                     st.lists(_x, min_size=n, max_size=n))))  # fmt: skip
def test_matvec_sum_equals_the_generator_sum(Mv):
    M, v = Mv
    n = len(v)
    want = [sum(M[r][c] * v[c] for c in range(n)) for r in range(n)]
    got = matvec_sum(M, v)
    assert [(x, math.copysign(1.0, x)) if x == x else "nan" for x in got] == [
        (x, math.copysign(1.0, x)) if x == x else "nan" for x in want
    ]


def test_an_all_negative_zero_row_sums_to_positive_zero_as_sum_does():
    assert math.copysign(1.0, sum(x for x in [-0.0, -0.0])) == 1.0
    assert math.copysign(1.0, matvec_sum([[-0.0, 1.0]], [1.0, -0.0])[0]) == 1.0
