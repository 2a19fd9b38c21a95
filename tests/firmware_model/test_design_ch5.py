"""Ch.5 design procedure: the printed-input chain of sec. 5.5, first-principles pieces, the algebra
of delta(w) and its inverses, the zeta bound, and the worst-case search on degenerate boxes."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model.design import worst_case as wc
from firmware_model.design.ch5 import Ch5Bound, design_ch5, eps_t, worst_case_ch5
from firmware_model.design.table import DesignError
from firmware_model.linear import ch5_linear
from firmware_model.trajectory import Cosine
from plant_sim.models import TwoLinkPlanar

# Tables 5.1-5.2 and sec. 5.5
NOMINAL = dict(m1=5.0, I1=0.104, l1=0.5, lg1=0.25, m2=6.0, I2=0.125, l2=0.5, lg2=0.25)
RANGES = dict(m2=(5.0, 7.0), I2=(0.104, 0.1456))
TRAJ = Cosine(offset=(0.0, -1.0), amplitude=(-0.5, -0.5), omega=math.pi / 3)  # (5.118)
PRINTED = dict(eps_t=4.357e-3, alpha_m=1.032, alpha_M=1.250, nu=3.0e-7, T_p=1.0e-5, g_bar=0.47, g_max=1.0,
               w_max=2.12, eps_min_plus_eps_t=0.0575, w_bar=1.252, w_under=0.992, omega=0.065)  # fmt: skip
PRINTED_WORST = {k: PRINTED[k] for k in ("alpha_m", "alpha_M", "nu", "T_p", "g_bar", "g_max")}
SETUP = dict(T=1e-3, lam=1.0, k1=-1.0, k2=-1.0, q1=0.01, q2=0.0, q3=0.01, theta_max=math.pi, dtheta_max=0.7,
             ddtheta_max=3.0, omega_0=0.08, e0=[0.02, 0.0, 0.0, 0.0], trajectory=TRAJ, duration=6.0)  # fmt: skip
FAST = dict(samples=1500, seed=0)


def design(**kw):
    args = dict(SETUP, omega_d=0.065, printed=PRINTED, **FAST)
    args.update(kw)
    return design_ch5(TwoLinkPlanar(), NOMINAL, RANGES, **args)


@pytest.fixture(scope="module")
def printed_chain():
    return design(overrides=PRINTED_WORST, w=0.992, kappa=3.0)


@pytest.fixture(scope="module")
def lin():
    return ch5_linear(2, 1e-3, 1.0, -1.0, -1.0, 0.01, 0.0, 0.01)


# --- first principles


def test_eps_t_from_first_principles():
    assert eps_t(1e-3, 1.0, [0.7, 0.7], [3.0, 3.0]) == pytest.approx(4.357e-3, abs=5e-7)


def test_lyapunov_P_and_T_p(lin):
    P, A_M, Q = lin.P, lin.A_M, lin.Q
    assert np.max(np.abs(A_M.T @ P @ A_M - P + Q)) < 1e-12  # (5.40)
    assert np.allclose(P[:2, :2], 15.005 * np.eye(2), atol=5e-4)
    assert np.allclose(P[:2, 2:], 4.9975 * np.eye(2), atol=5e-5)
    assert np.allclose(P[2:, 2:], 10.0025 * np.eye(2), atol=5e-5)
    tab = design(overrides=PRINTED_WORST)
    T_p = tab["T_p"].computed_value
    assert T_p == pytest.approx(1.00075e-5, rel=1e-5)
    BPB = lin.B.T @ lin.P @ lin.B
    assert T_p == pytest.approx(BPB[0, 0], rel=1e-12)  # (5.48)
    assert tab.get_check("T_p equals B^T P B").holds
    assert tab.value("c") == pytest.approx(0.61807, abs=2e-5)
    assert tab.value("sigma_BtPAM") == pytest.approx(0.011178, abs=2e-6)


# --- the printed-input chain of sec. 5.5


def test_printed_chain_reproduces_thesis(printed_chain):
    tab = printed_chain
    assert tab.value("w_max") == pytest.approx(1.0 / 0.47, rel=1e-12)  # 2.128, printed 2.12
    assert tab.value("eps_min_plus_eps_t") == pytest.approx(0.0575, rel=3e-3)
    assert tab.value("w_bar") == pytest.approx(1.252, rel=3e-3)
    assert tab.value("w_under") == pytest.approx(0.992, rel=3e-3)
    assert tab.value("omega") == pytest.approx(0.065)
    # with the printed T_p = 1.0e-5 given
    assert tab.value("w_bar") == pytest.approx(1.2548, abs=1e-4)
    assert tab.value("w_under") == pytest.approx(0.99181, abs=1e-5)
    assert tab.ok, tab.format_text()


def test_printed_chain_with_computed_T_p():
    ov = {k: v for k, v in PRINTED_WORST.items() if k != "T_p"}
    tab = design(overrides=ov)
    assert tab["T_p"].source == "computed"
    assert tab.value("w_bar") == pytest.approx(1.2540, abs=1e-4)
    assert tab.value("w_under") == pytest.approx(0.99183, abs=1e-5)
    assert tab.value("w") == tab.value("w_under")  # the default choice


def test_overrides_are_given_with_computed_kept(printed_chain):
    for name, v in PRINTED_WORST.items():
        e = printed_chain[name]
        assert e.source == "given"
        assert e.value == v
        assert e.computed_value is not None and math.isfinite(e.computed_value)
        assert e.printed_value == v
    am = printed_chain["alpha_m"]
    assert am.computed_value < 1.0 < am.value
    assert "not reachable" in am.note and "differs from printed" in am.note
    assert printed_chain["eps_t"].source == "computed"


def test_table_renders(printed_chain):
    d = printed_chain.to_dict()
    json.dumps(d)
    names = [e["name"] for e in d["entries"]]
    assert names.index("alpha_m") < names.index("w_max") < names.index("w_bar")
    assert {"name", "holds", "detail", "equation"} <= set(d["checks"][0])
    text = printed_chain.format_text()
    assert "w_bar" in text and "given" in text and "[ok]" in text


def test_precision_below_eps_min_raises():
    with pytest.raises(DesignError, match="below eps_min") as ei:
        design(overrides=PRINTED_WORST, omega_d=0.05)
    assert "\n" not in str(ei.value)
    assert ei.value.table is not None and "eps_min_plus_eps_t" in ei.value.table


def test_window_and_zeta_checks(printed_chain):
    assert printed_chain.get_check("w_under <= w <= w_bar").holds
    outside = design(overrides=PRINTED_WORST, w=1.3)
    assert not outside.get_check("w_under <= w <= w_bar").holds
    assert outside["w"].source == "given" and outside["w"].computed_value == outside.value("w_under")
    zb = printed_chain.value("zeta_bound")
    assert 0.0 < zb < printed_chain.value("delta_w")
    ok = design(overrides=PRINTED_WORST, zeta=0.9 * zb)
    assert ok.get_check("zeta <= zeta_max").holds and ok.get_check("zeta < delta(w)").holds
    bad = design(overrides=PRINTED_WORST, zeta=1.1 * zb)
    assert not bad.get_check("zeta <= zeta_max").holds


def test_unknown_override_is_refused():
    with pytest.raises(ValueError, match="cannot override"):
        design(overrides={"alpha": 1.0})


# --- algebra of delta(w), (5.50)-(5.52), (5.88)-(5.89), (5.108)


def bound(**kw) -> Ch5Bound:
    b = dict(lam_m_Q=0.01, T_p=1.0e-5, g_bar=0.47, nu=3.0e-7, sigma_BtPAM=0.011178, alpha_m=1.032, alpha_M=1.25,
             c=0.61807, lam_m_P=6.9153, lam_M_P=18.092)  # fmt: skip
    b.update(kw)
    return Ch5Bound(**b)


@settings(max_examples=60, deadline=None)
@given(w=st.floats(1.0, 20.0))
def test_w1_inverts_eps_above_1(w):
    b = bound()
    assert b.w1(b.eps(w)) == pytest.approx(w, rel=1e-9)


@settings(max_examples=60, deadline=None)
@given(w=st.floats(0.0, 0.999))
def test_w2_inverts_eps_below_1(w):
    b = bound()
    assert b.w2(b.eps(w)) == pytest.approx(w, abs=1e-9)


def test_round_trip_in_eps():
    b = bound()
    for eps in np.linspace(b.eps(1.0) * 1.0001, b.eps(0.0) * 0.999, 7):
        assert b.delta(b.w2(eps)) / b.c == pytest.approx(eps, rel=1e-10)
    for eps in np.linspace(b.eps(1.0) * 1.0001, b.eps(10.0), 7):
        assert b.delta(b.w1(eps)) / b.c == pytest.approx(eps, rel=1e-10)


def test_delta_decreasing_then_increasing():
    b = bound()
    below = [b.delta(w) for w in np.linspace(0.0, 0.999, 200)]
    above = [b.delta(w) for w in np.linspace(1.0, 10.0, 200)]
    assert all(x > y for x, y in zip(below, below[1:]))
    assert all(x < y for x, y in zip(above, above[1:]))
    assert b.w1(b.eps(1.0)) == pytest.approx(1.0, rel=1e-9)  # both branches meet at w = 1
    assert b.w2(b.eps(1.0)) == pytest.approx(1.0, abs=1e-9)


@pytest.mark.parametrize("w", [0.5, 0.992, 1.0, 1.2])
def test_zeta_bound_is_equality_of_5_113(w):
    b = bound()
    z = b.zeta_bound(w)
    d = b.delta(w)
    assert 0.0 < z < d
    assert b.lemma54_lhs(z, w) == pytest.approx(b.lam_m_P * d * d, rel=1e-10)


# --- worst cases


def worst(ranges, T=1e-3, samples=1500, **kw):
    model = TwoLinkPlanar()
    box = wc.ParamBox.build(model, NOMINAL, ranges)
    lin = ch5_linear(2, T, 1.0, -1.0, -1.0, 0.01, 0.0, 0.01)
    return worst_case_ch5(model, box, lin, dtheta_max=np.array([0.7, 0.7]), ddtheta_max=np.array([3.0, 3.0]),
                          omega_0=0.08, trajectory=TRAJ, duration=6.0, samples=samples, seed=1, **kw)  # fmt: skip


def test_degenerate_box_gives_identity():
    r = worst({"m2": (6.0, 6.0), "I2": (0.125, 0.125)}, T=1e-7, samples=500)
    assert r.alpha_m == pytest.approx(1.0, abs=1e-5)
    assert r.alpha_M == pytest.approx(1.0, abs=1e-5)
    assert r.g_bar < 1e-4  # exact model: the linearization leaves nothing (5.44)
    assert r.delta_ddtheta_sup < 1e-4


def test_no_uncertain_parameter_is_the_nominal_point():
    r = worst({}, T=1e-7, samples=300)
    assert r.alpha_m == pytest.approx(1.0, abs=1e-5)


def test_first_principles_worst_cases_on_table_5_1():
    r = worst(RANGES)
    # alpha_m <= 1 always (phi_hat is in the box); the thesis's 1.032 is not reachable
    assert 0.80 < r.alpha_m < 0.83
    assert 1.27 < r.alpha_M < 1.30
    assert r.g_bar > 1.0  # box of desired accelerations
    traj = worst(RANGES, accel_set="trajectory")
    assert 0.44 < traj.g_bar < 0.48  # along the reference, close to the printed 0.47


def test_printed_alpha_m_matches_the_real_parameters():
    # diagnosis, not design: over phi = real value only (m2 = 5.0, I2 = 0.104) the printed 1.032 appears
    r = worst({"m2": (5.0, 5.0), "I2": (0.104, 0.104)})
    assert r.alpha_m == pytest.approx(1.032, abs=2e-3)


def test_first_principles_design_reports_infeasibility():
    # the tube (5.115)-(5.116) of sec. 5.4.2, as sec. 5.5 uses it
    with pytest.raises(DesignError, match="below eps_min") as ei:
        design(state_set="tube")
    tab = ei.value.table
    assert tab["alpha_m"].source == "computed" and tab.value("alpha_m") < 1.0
    assert tab["g_bar"].printed_value == 0.47
    assert "differs from printed" in tab["g_bar"].note
    assert not tab.get_check("eps_min + eps_t <= omega_d <= omega_0").holds


# --- two readings of the state sets, the tube conditions, the verdict


@pytest.fixture(scope="module")
def both_readings():
    return {ss: design(overrides=PRINTED_WORST, w=0.992, state_set=ss, accel_set="trajectory", samples=3000)
            for ss in ("mechanical", "tube")}  # fmt: skip


def test_tube_worst_cases_are_inside_the_mechanical_ones(both_readings):
    rd = both_readings["tube"].readings
    get = rd.get
    # the tube (5.115)-(5.116) lies inside the joint box ((5.90)-(5.91) hold): sups below, infs above
    assert both_readings["tube"].get_check("tube conditions (proof of Theorem 5.2)").holds
    assert get("alpha_m (5.11) computed", "tube") >= get("alpha_m (5.11) computed", "mechanical")
    assert get("alpha_M (5.12) computed", "tube") <= get("alpha_M (5.12) computed", "mechanical")
    assert get("g_bar (5.49) computed", "tube") <= get("g_bar (5.49) computed", "mechanical")
    assert get("nu (5.46) computed", "tube") <= get("nu (5.46) computed", "mechanical")
    # the Appendix's g_max needs the reference: over the whole box e = x - x_M makes it negative
    assert get("g_max (5.A12) computed", "mechanical") < 0.0 < get("g_max (5.A12) computed", "tube")
    # the same computation, whichever reading is in force
    m = both_readings["mechanical"].readings
    for label, vals in rd.rows:
        if label.endswith("computed"):
            assert m.get(label, "tube") == vals["tube"] and m.get(label, "mechanical") == vals["mechanical"]
    # all worst cases given: the chain in force is the printed one under both readings
    assert get("eps_min + eps_t (5.95)", "tube") == get("eps_min + eps_t (5.95)", "mechanical")
    assert any("given" in note for note in rd.notes)


def test_tube_in_force_takes_its_computed_values():
    tab = design(overrides={"T_p": 1.0e-5}, state_set="tube", accel_set="trajectory", samples=1500)
    rd = tab.readings
    assert tab.value("alpha_m") == rd.get("alpha_m (5.11) computed", "tube")
    assert tab.value("g_bar") == rd.get("g_bar (5.49) computed", "tube")
    assert tab.info["state_set"] == "tube"


def test_initial_error_outside_the_tube_is_reported():
    # e(0) = 0.07: eps_0 + eps_t > omega_0 = 0.08, the initial state is outside the tube
    tab = design(overrides=PRINTED_WORST, w=0.992, state_set="tube", e0=[0.07, 0.0, 0.0, 0.0])
    c = tab.get_check("tube conditions (proof of Theorem 5.2)")
    assert not c.holds and "initial error outside the tube" in c.detail
    assert tab.readings.get("tube conditions", "tube") == "NOT met"
    v = tab.verdict()
    assert not v.ok and "tube conditions (proof of Theorem 5.2)" in v.failed
    assert "guarantees nothing for omega_d = 0.065" in v.text


def test_verdict_lines_ch5(printed_chain):
    v = printed_chain.verdict()
    assert v.ok and v.guaranteed and v.state_set == "mechanical"
    assert v.text == (f"design: all {len(printed_chain.checks)} checks pass under the mechanical reading: "
                      "Theorem 5.2 guarantees ||e(t)|| < omega = 0.065 for all t >= 0 (5.101)")  # fmt: skip
    bad = design(overrides=PRINTED_WORST, w=1.3).verdict()  # above w_bar = 1.252
    assert not bad.ok and bad.failed == ("(5.99)-(5.100) w_under <= w <= w_bar",)
    assert bad.text.startswith("design: (5.99)-(5.100) w_under <= w <= w_bar fails under the mechanical reading: "
                               "Theorem 5.2 guarantees nothing for omega_d = 0.065")  # fmt: skip


def test_text_fits_100_columns(printed_chain):
    text = printed_chain.format_text()
    assert max(len(ln) for ln in text.splitlines()) <= 100
    assert "state sets, both readings (design.state_set = mechanical)" in text
