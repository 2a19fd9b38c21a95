"""metrics.summarize's samples from bound_after_s on: a slice where they are a suffix of the run (sorted
times), the boolean index otherwise; the same figures as the boolean index in every case."""

from __future__ import annotations

import json

import numpy as np
import pytest

from hil.metrics import summarize


def _reference(t, e, de, after_s):
    mask = t >= int(round(after_s * 1e9))
    if not mask.any():
        return float("nan"), None, float("nan")
    return float(np.max(e[mask])), float(t[mask][np.argmax(e[mask])] * 1e-9), float(np.max(de[mask]))


@pytest.mark.parametrize("case", ["sorted", "unsorted", "none_after", "all_after", "nan", "tie", "empty"])
def test_the_bound_window_gives_the_boolean_index_figures(case):
    rng = np.random.default_rng(3)
    t = np.arange(5000, dtype=np.int64) * 100_000
    e, de = rng.random(5000), rng.random(5000)
    after = 0.2
    if case == "unsorted":
        t = rng.permutation(t)
    elif case == "none_after":
        after = 1.0
    elif case == "all_after":
        after = 0.0
    elif case == "nan":
        e[3000] = np.nan
    elif case == "tie":
        e[[2500, 4000]] = 2.0
    elif case == "empty":
        t, e, de = t[:0], e[:0], de[:0]
    s = summarize(truth_t_ns=t, error_norm=e, error_velocity_norm=de, fw_t_ns=t[::10], u_applied=np.zeros((len(t[::10]), 2)),
                  switching_gain=np.zeros(0), duration_s=0.5, bound={"error_bound": 0.9}, bound_after_s=after,
                  ripple_window_s=0.04)  # fmt: skip
    got = (s["max_error_norm"], s["max_error_norm_at_s"], s["max_error_velocity_norm"])
    assert json.dumps(got) == json.dumps(_reference(t, e, de, after))  # NaN == NaN here
