"""The thesis's claims, checked on the shipped examples through `hil simulate` (in-process, quantized).

Ch.5 (sec. 5.5): ||e(t)|| < omega = 0.065 over 0-6 s for kappa = 0 and 3; kappa = 3 cuts the total
variation of u1 at least 10x and the mean switching gain z w g at least 2x.
Ch.6 (sec. 6.6): cases (ii) and (iii) keep ||e|| < eps and ||de|| < 2 lam eps; at eps = 0.0045 the
non-hierarchical scheme (T = 5 ms) violates its bound while the hierarchical one does not.
Ch.2 (sec. 2.5, Experiment I): the adaptive scheme reaches ||e|| < eps_P after the second period.
"""

from __future__ import annotations

import functools

import pytest

from hil import config
from hil.simulate import simulate


@functools.cache
def run(name: str, **changes) -> dict:
    cfg = config.load(name)
    if changes:
        cfg = cfg.with_overrides({key.replace("__", "."): value for key, value in changes.items()})
    summary, _ = simulate(cfg, None)
    return summary


@pytest.mark.parametrize("name", ["ch5_fig5_4", "ch5_fig5_5"])
def test_ch5_error_stays_below_omega(name):
    s = run(name)
    assert s["error_bound"] == pytest.approx(0.065)
    assert s["duration_s"] == pytest.approx(6.0)
    assert s["max_error_norm"] < 0.065
    assert s["bound_holds"] is True


def test_ch5_weighting_function_cuts_chattering_and_gain():
    s0, s3 = run("ch5_fig5_4"), run("ch5_fig5_5")
    tv0 = s0["chattering"]["total_variation_per_s"][0]
    tv3 = s3["chattering"]["total_variation_per_s"][0]
    assert tv0 >= 10.0 * tv3, (tv0, tv3)
    assert s0["switching_gain_mean"] >= 2.0 * s3["switching_gain_mean"]
    # the weighting keeps the ripple down too, not only the sum of steps
    assert s0["chattering"]["ripple_amplitude"][0] > s3["chattering"]["ripple_amplitude"][0]


@pytest.mark.parametrize("name", ["ch6_case_ii", "ch6_case_iii"])
def test_ch6_hierarchical_meets_theorem_6_1(name):
    s = run(name)
    cfg = config.load(name)
    eps, lam = cfg.firmware.get("eps"), cfg.firmware.get("lam")
    assert s["error_bound"] == pytest.approx(eps)
    assert s["velocity_bound"] == pytest.approx(2 * lam * eps)
    assert s["max_error_norm"] < eps
    assert s["max_error_velocity_norm"] < 2 * lam * eps
    assert s["bound_holds"] and s["velocity_bound_holds"]


def test_ch6_non_hierarchical_fails_where_hierarchical_holds():
    flat = run("ch6_case_i", firmware__eps=0.0045)
    hier = run("ch6_case_ii")
    assert hier["error_bound"] == flat["error_bound"] == pytest.approx(0.0045)
    assert flat["bound_holds"] is False
    assert hier["bound_holds"] is True


def test_ch6_non_hierarchical_holds_at_its_own_eps():
    s = run("ch6_case_i")
    assert s["error_bound"] == pytest.approx(0.0295)
    assert s["bound_holds"] is True


def test_ch2_adaptive_reaches_precision_after_second_period():
    s = run("ch2_adaptive_robust")
    assert s["bound_evaluated_from_s"] == pytest.approx(2.0)
    assert s["max_error_norm"] < 0.03
    assert s["max_error_velocity_norm"] < 0.6
