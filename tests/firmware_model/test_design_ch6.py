"""Ch.6 design check: rho of the interpolated desired values against its small-T asymptote,
alpha / beta / a_k on degenerate boxes, gamma and condition (6.44), overrides."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from firmware_model.design import worst_case as wc
from firmware_model.design.ch6 import _worst_alpha_beta_a, design_ch6, interpolation_rho, rho_small_T
from firmware_model.trajectory import Cosine
from plant_sim.models import ThreeDof

# Tables 6.3-6.5, (6.54)
NOMINAL = dict(I1z=0.4, m2=8.0, I2x=0.4, I2y=0.4, I2z=0.4, lg2=0.25, la=0.5, m3=9.0, I3x=0.6, I3y=0.6,
               I3z=0.6, lg3=0.25)  # fmt: skip
RANGES = dict(m3=(6.0, 12.0), I3x=(0.3, 0.9), I3y=(0.3, 0.9), I3z=(0.3, 0.9))
TRAJ = Cosine(offset=(-1.0, 0.0, -1.0), amplitude=(0.5, -0.5, -0.5), omega=math.pi / 3)
A_PRINTED = [1.518, 0.794, 0.478, 3.399, 3.569, 1.700, 1.194]
PRINTED = dict(alpha=0.58, beta=2.22, a=A_PRINTED, gamma=1.5e-3, rho=8.0e-6)
SETUP = dict(T=8e-3, T_high=0.5e-3, lam=1.0, k=0.3, p=3.0, theta_max=math.pi, dtheta_max=2.0, ddtheta_max=5.0,
             trajectory=TRAJ, duration=3.0)  # fmt: skip
FAST = dict(samples=1500, seed=0)


def design(**kw):
    args = dict(SETUP, eps=0.002, printed=PRINTED, **FAST)
    args.update(kw)
    return design_ch6(ThreeDof(), NOMINAL, RANGES, **args)


def analytic_rho_small_T(traj: Cosine, T: float, lam: float) -> float:
    """T^2/8 sup_t ||dddtheta_d + lam ddtheta_d||: all joints share the phase omega t, so
    dddtheta_j + lam ddtheta_j = a_j omega^2 (omega sin - lam cos) and the sup is closed-form."""
    w = traj.omega
    amp = math.sqrt(sum(a * a for a in traj.amplitude))
    return T * T / 8.0 * amp * w * w * math.sqrt(w * w + lam * lam)


# --- rho (6.27)


def test_rho_matches_small_T_asymptote():
    rhos = {}
    for T, T_high in ((16e-3, 1e-3), (8e-3, 0.5e-3)):
        r = interpolation_rho(TRAJ, T, T_high, 1.0, 3.0)
        # next term of the expansion is O(T^4 omega^2): relative 1e-5 here
        assert r["rho"] == pytest.approx(analytic_rho_small_T(TRAJ, T, 1.0), rel=1e-4)
        assert r["rho"] == max(r["rho_lower_grid"], r["rho_fine_grid"])
        rhos[T] = r["rho"]
    assert rhos[16e-3] / rhos[8e-3] == pytest.approx(4.0, rel=1e-4)
    assert rho_small_T(TRAJ, 8e-3, 1.0, 3.0) == pytest.approx(analytic_rho_small_T(TRAJ, 8e-3, 1.0), rel=1e-6)


def test_rho_parts_at_8ms():
    r = interpolation_rho(TRAJ, 8e-3, 0.5e-3, 1.0, 3.0)
    assert r["rho"] == pytest.approx(1.100e-5, rel=2e-3)
    assert r["rho_velocity"] == pytest.approx(7.96e-6, rel=2e-3)
    assert r["rho_position"] == pytest.approx(7.60e-6, rel=2e-3)


def test_rho_is_zero_on_the_upper_samples():
    # the lower grid includes t = iT where the interpolation is exact; one step per period gives 0
    r = interpolation_rho(TRAJ, 8e-3, 8e-3, 1.0, 3.0, subdivisions=1)
    assert r["rho_lower_grid"] < 1e-15


# --- alpha, beta, a_k


def test_degenerate_box_gives_identity_and_no_uncertainty():
    model = ThreeDof()
    box = wc.ParamBox.build(model, NOMINAL, {k: (NOMINAL[k], NOMINAL[k]) for k in RANGES})
    th = np.full(3, math.pi)
    r = _worst_alpha_beta_a(model, box, th, np.full(3, 2.0), 1e-9, 500, 0)
    assert r["alpha"] == pytest.approx(1.0, abs=1e-6)
    assert r["beta"] == pytest.approx(1.0, abs=1e-6)
    assert max(r["a"]) < 1e-12


def test_a_k_bound_a_direct_evaluation():
    # the sampled sup must dominate the value at any admissible point, e.g. a vertex of the box
    model = ThreeDof()
    box = wc.ParamBox.build(model, NOMINAL, RANGES)
    r = _worst_alpha_beta_a(model, box, np.full(3, math.pi), np.full(3, 2.0), 8e-3, 1500, 0)
    phi = model.phi_from_physical(dict(NOMINAL, m3=6.0, I3x=0.3, I3y=0.3, I3z=0.3))
    q = [0.3, 1.2, -0.7]
    Minv = np.linalg.inv(np.array(model.mass_matrix(phi, q)))
    dE = np.array(model.E(phi)) - np.array(model.E(box.phi_hat(model)))
    for k, (lo, hi) in enumerate(model.blocks):
        assert r["a"][k] >= np.linalg.norm(Minv @ dE[:, lo:hi], 2) - 1e-12
    A = np.linalg.solve(
        np.array(model.mass_matrix(phi, q)), np.array(model.mass_matrix(box.phi_hat(model), q))
    )
    assert r["alpha"] <= np.linalg.eigvalsh(0.5 * (A + A.T))[0] + 1e-12
    assert r["beta"] >= np.linalg.norm(A, 2) - 1e-12
    assert r["alpha"] < 0.58 < 1.0 < 2.22 < r["beta"]  # the sup/inf lie beyond Table 6.5's values


# --- gamma and (6.44)


@pytest.fixture(scope="module")
def with_printed():
    ov = dict(alpha=0.58, beta=2.22, a=A_PRINTED, rho=8.0e-6, g_max=11.35)
    return {eps: design(eps=eps, overrides=ov) for eps in (0.002, 0.0045, 0.001)}


def test_gamma_from_the_printed_constants(with_printed):
    tab = with_printed[0.002]
    gamma = 8.0e-6 * (1.0 + 2.22 / 0.58) * (1.0 + 11.35 / 0.3)  # (6.29)
    assert tab.value("gamma") == pytest.approx(gamma, rel=1e-12)
    assert tab.value("gamma") == pytest.approx(1.5e-3, rel=0.01)
    assert tab.value("delta") == pytest.approx(0.002 - 8.0e-6)  # (6.45)
    assert tab.get_check("eps lam > gamma").holds and tab.get_check("delta > gamma - rho").holds
    assert with_printed[0.0045].get_check("eps lam > gamma").holds
    assert not with_printed[0.001].get_check("eps lam > gamma").holds


def test_overrides_keep_computed_values(with_printed):
    tab = with_printed[0.002]
    for name in ("alpha", "beta", "a", "rho", "g_max"):
        e = tab[name]
        assert e.source == "given" and e.computed_value is not None
    assert tab["rho"].computed_value == pytest.approx(1.100e-5, rel=2e-3)
    assert "velocity part" in tab["rho"].note
    assert len(tab["a"].computed_value) == len(ThreeDof.blocks) + 1
    assert "imply g_max" in tab["g_max"].note
    json.dumps(tab.to_dict())
    assert "gamma" in tab.format_text()


def test_computed_chain_is_consistent():
    tab = design()
    v = tab.value
    assert v("gamma") == pytest.approx(
        v("rho") * (1 + v("beta") / v("alpha")) * (1 + v("g_max") / 0.3), rel=1e-12
    )
    assert all(
        e.source == "computed" for e in tab.entries if e.name in ("alpha", "beta", "a", "rho", "g_max")
    )
    # full mechanical state sets (6.3)-(6.4): g_max far above the value Table 6.5 implies
    assert v("g_max") > 11.35
    assert tab.get_check("eps lam > gamma").holds == (0.002 > v("gamma"))


def test_single_rate_has_no_interpolation_error():
    tab = design(T=5e-3, T_high=None, k=0.0, eps=0.0295, overrides=dict(a=A_PRINTED[:-1] + [0.0]))
    assert tab.value("rho") == 0.0
    assert tab.value("gamma") == 0.0
    assert tab.get_check("eps lam > gamma").holds


def test_bad_inputs():
    with pytest.raises(ValueError, match="K \\+ 1"):
        design(overrides=dict(a=[1.0, 2.0]))
    with pytest.raises(ValueError, match="cannot override"):
        design(overrides=dict(gamma=1.0))
    with pytest.raises(ValueError, match="T_high"):
        design(T_high=1e-2)


# --- two readings of the state set of (6.28), the tube conditions, the verdict

G_MAX_ROW = "g_max computed (6.28)"


def g_of(y: np.ndarray, a) -> np.ndarray:
    """(6.53) straight from its definition: sum_k a_k ||y_k|| + a_{K+1}, blocks of ThreeDof."""
    blocks = ThreeDof.blocks
    return sum(a[k] * np.linalg.norm(y[:, lo:hi], axis=1) for k, (lo, hi) in enumerate(blocks)) + a[len(blocks)]


def brute_force_g_tube(eps: float, lam: float, T: float, a, count: int, seed: int) -> tuple[float, float, float]:
    """Independent estimate of g_max over the tube: samples uniform in the balls ||e|| <= eps,
    ||de|| <= 2 lam eps (and half of them on the spheres) around the trajectory at the sample time
    t_s = max(iT - T, 0), the desired values of r at iT. Returns (max g, max |theta|, max |dtheta|)."""
    model = ThreeDof()
    rng = np.random.default_rng(seed)
    n = model.n

    def in_ball(r: float) -> np.ndarray:
        d = rng.standard_normal((count, n))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        rad = np.where(rng.random(count) < 0.5, 1.0, rng.random(count) ** (1.0 / n))
        return r * d * rad[:, None]

    t_up = rng.uniform(0.0, 3.0, count)
    q_s, dq_s, _ = wc.trajectory_samples(TRAJ, np.maximum(t_up - T, 0.0))
    _, dqd, ddqd = wc.trajectory_samples(TRAJ, t_up)
    q0 = q_s + in_ball(eps)
    dq0 = dq_s + in_ball(2.0 * lam * eps)
    r = ddqd - lam * (dq0 - dqd)
    y = np.array([model.regressor(x, v, w) for x, v, w in zip(q0.tolist(), dq0.tolist(), r.tolist())])
    return float(g_of(y, a).max()), float(np.abs(q0).max()), float(np.abs(dq0).max())


@pytest.fixture(scope="module")
def tube_ii():
    ov = dict(alpha=0.58, beta=2.22, a=A_PRINTED)
    return design(eps=0.0045, p=1.0, overrides=ov, state_set="tube", samples=4000)


def test_tube_g_max_is_below_the_mechanical_one_and_matches_brute_force(tube_ii):
    rd = tube_ii.readings
    g_tube, g_mech = rd.get(G_MAX_ROW, "tube"), rd.get(G_MAX_ROW, "mechanical")
    assert tube_ii.value("g_max") == g_tube  # the reading in force
    # the tube is a subset of Omega_p x Omega_d: every sample of it lies in the joint box ...
    bf, q_abs, dq_abs = brute_force_g_tube(0.0045, 1.0, 8e-3, A_PRINTED, count=20000, seed=7)
    assert q_abs <= math.pi and dq_abs <= 2.0
    # ... so its sup is below the box's: far below here (the box allows dtheta up to 2 rad/s)
    assert g_tube < g_mech
    assert g_mech > 5.0 * g_tube
    # the search and an independent brute-force sample agree (both are inner estimates of the sup)
    assert bf <= g_tube * (1.0 + 1e-6)
    assert bf >= 0.97 * g_tube
    # the reported worst case is a point of the tube and attains g_max
    where = tube_ii.info["worst_case_at"]["g_max"]
    t = where["t"]
    qd, dqd_s, _ = TRAJ.eval(max(t - 8e-3, 0.0))
    assert np.linalg.norm(np.subtract(where["theta"], qd)) <= 0.0045 + 1e-5
    assert np.linalg.norm(np.subtract(where["dtheta"], dqd_s)) <= 2.0 * 0.0045 + 1e-5
    _, dqd, ddqd = TRAJ.eval(t)
    r = [ddqd[j] - (where["dtheta"][j] - dqd[j]) for j in range(3)]
    y = np.array([ThreeDof().regressor(where["theta"], where["dtheta"], r)])
    assert g_of(y, A_PRINTED)[0] == pytest.approx(g_tube, rel=1e-4)


def test_both_readings_gamma_and_6_44(tube_ii):
    rd = tube_ii.readings
    v = tube_ii.value
    for ss in ("mechanical", "tube"):
        gamma = v("rho") * (1 + 2.22 / 0.58) * (1 + rd.get(G_MAX_ROW, ss) / 0.3)  # (6.29)
        assert rd.get("gamma (6.29)", ss) == pytest.approx(gamma, rel=1e-12)
        assert rd.get("(6.44) eps lam > gamma", ss) == (0.0045 > gamma)
    assert rd.get("(6.44) eps lam > gamma", "tube") and not rd.get("(6.44) eps lam > gamma", "mechanical")
    assert v("gamma") == rd.get("gamma (6.29)", "tube")
    assert tube_ii.get_check("eps lam > gamma").holds
    assert tube_ii.get_check("tube conditions (proof of Theorem 6.1)").holds
    json.dumps(tube_ii.to_dict())


def test_tube_conditions_report_a_violation():
    from firmware_model.design.ch6 import tube_conditions

    th, dth = np.full(3, math.pi), np.full(3, 2.0)
    ok = tube_conditions(TRAJ, 3.0, th, dth, 1.0, 0.002, np.zeros(6))
    assert ok == []
    # just inside: ||e(0)|| < eps and ||de(0) + lam e(0)|| < lam eps
    assert tube_conditions(TRAJ, 3.0, th, dth, 1.0, 0.002, np.array([0.0012, 0.0012, 0, -0.0012, -0.0012, 0])) == []
    out = tube_conditions(TRAJ, 3.0, th, dth, 1.0, 0.002, np.array([0.003, 0.0, 0.0, 0.0, 0.0, 0.0]))
    assert any("initial error ||e(0)|| = 0.003 is not < eps = 0.002 (outside the tube)" in u for u in out)
    # inside in e but s(0) = de(0) + lam e(0) outside (6.41)
    out = tube_conditions(TRAJ, 3.0, th, dth, 1.0, 0.002, np.array([0.0, 0.0, 0.0, 0.0025, 0.0, 0.0]))
    assert len(out) == 1 and "||s(0)||" in out[0]
    # the tube leaves Omega_d: max |dtheta_d| = pi/6 = 0.5236, + 2 lam eps = 0.004
    out = tube_conditions(TRAJ, 3.0, th, np.full(3, 0.526), 1.0, 0.002, np.zeros(6))
    assert len(out) == 1 and "Omega_d" in out[0]


def test_initial_error_outside_the_tube_fails_the_design():
    ov = dict(alpha=0.58, beta=2.22, a=A_PRINTED, rho=8.0e-6, g_max=11.35)  # Table 6.5: (6.44) holds at 0.002
    tab = design(overrides=ov, state_set="tube", e0=[0.003, 0.0, 0.0, 0.0, 0.0, 0.0])
    c = tab.get_check("tube conditions (proof of Theorem 6.1)")
    assert not c.holds and "outside the tube" in c.detail
    v = tab.verdict()
    assert not v.ok and not v.guaranteed
    assert v.failed == ("tube conditions (proof of Theorem 6.1)",)
    assert v.text.startswith("design: tube conditions (proof of Theorem 6.1) fails under the tube reading")
    assert tab.readings.get("tube conditions", "tube") == "NOT met"
    # the mechanical reading needs no condition: the same start is no failure there
    mech = design(overrides=ov, state_set="mechanical", e0=[0.003, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert mech.ok and "tube conditions (proof of Theorem 6.1)" not in [c.name for c in mech.checks]


def test_verdict_lines(with_printed):
    ok = with_printed[0.002].verdict()
    assert ok.ok and ok.guaranteed and ok.failed == () and ok.state_set == "mechanical"
    assert ok.text.startswith(f"design: all {len(with_printed[0.002].checks)} checks pass under the mechanical reading")
    assert "Theorem 6.1 guarantees ||e(t)|| < eps = 0.002 and ||de/dt|| < 2 lam eps = 0.004" in ok.text
    bad = with_printed[0.001].verdict()
    assert not bad.ok and not bad.guaranteed
    assert bad.failed == ("(6.44) eps lam > gamma", "(6.31) delta > gamma - rho")
    assert bad.text == (
        "design: (6.44) eps lam > gamma and (6.31) delta > gamma - rho fail under the mechanical reading: "
        "Theorem 6.1 guarantees nothing for eps = 0.001; the run is held to eps as a target only"
    )
    assert "\n" not in bad.text and with_printed[0.001].to_dict()["verdict"]["text"] == bad.text


def test_single_rate_verdict_is_a_target_not_a_guarantee():
    tab = design(T=5e-3, T_high=None, k=0.0, eps=0.0295, overrides=dict(a=A_PRINTED[:-1] + [0.0]))
    v = tab.verdict()
    assert v.ok and not v.guaranteed
    assert "single-rate loop is sampled at T = 5 ms: eps = 0.0295 is a design target, not a guarantee" in v.text


def test_text_table_fits_100_columns(tube_ii, with_printed):
    for tab, in_force in ((tube_ii, "tube"), (with_printed[0.001], "mechanical")):
        text = tab.format_text()
        assert max(len(ln) for ln in text.splitlines()) <= 100
        assert f"state sets, both readings (design.state_set = {in_force})" in text
        assert f"{in_force} (in force)" in text


def test_unknown_state_set_is_refused():
    with pytest.raises(ValueError, match="state_set"):
        design(state_set="ball")
    with pytest.raises(ValueError, match="2n"):
        design(e0=[0.0, 0.0])
